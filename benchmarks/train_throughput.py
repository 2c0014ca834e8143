"""Env steps per second of PPO training on Walker-v0: the paper preset against the sane preset,
and (``--fast``) the fast backend's batched JAX PPO against SB3 on EvoGym on every core.

Both presets, and the bare simulator as the baseline, are measured in the same process, one after
the other, with one torch thread; the ratios are what to compare across machines.

With ``--fast``, in the same run, for every preset of ``--presets`` and every hidden size of
``--sizes`` (default: ``sane`` and ``paper``, 256×256 and 64×64; both backends use the same
preset and architecture):

- SB3 on EvoGym trains ``--sb3-runs`` MAP-Elites bodies, one process per core at a time (its
  aggregate rate is the sum over the cores of the per-run rates): the baseline of that preset and
  size;
- the fast backend trains ``--fast-bodies`` of them (default all 81 of the default archive, one
  seed each) as one batch. Both rates exclude evaluations (the fast one also XLA's compilation,
  timed apart);
- the bound (``benchmarks/ppo_bound.py``'s measurements, on the same bodies): the simulator alone
  (measured once, as it does not depend on the preset or the networks), ``ppo_jax``'s update alone
  on a replayed real rollout, and the rate their sum allows, 1 / (1/sim + 1/update).

Each row prints its rate, its ratio to the same preset and size's SB3 baseline, its fraction of
the bound, and the paper-scale study (81 bodies × 3 tasks × 1e6 steps) extrapolated from it, under
a header naming the machine (CPU model, cores, L3, JAX version).

    .venv/bin/python benchmarks/train_throughput.py [--timesteps 4096] [--body 33333/33333/33333/33333/33333]
    .venv/bin/python benchmarks/train_throughput.py --fast [--fast-timesteps 4096] [--presets sane paper] [--sizes 256,256 64,64]
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from morphcomp.bodies.body import Body
from morphcomp.tasks import make_env
from morphcomp.training import train

TASK = "Walker-v0"


def simulator_steps_per_s(body: Body, steps: int) -> float:
    """The baseline: EvoGym alone, random actions, no policy."""
    env = make_env(TASK, body, seed=0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(0.6, 1.6, size=(steps, body.n_actuators))
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def _sb3_rate(job: tuple[list[list[int]], str, str, int, tuple[int, ...]]) -> float:
    grid, out, preset, timesteps, hidden = job
    result = train(
        body=Body.from_grid(grid), task=TASK, out_dir=Path(out), preset=preset, hidden=hidden,
        timesteps=timesteps, progress=False,
    )  # fmt: skip
    return result.env_steps_per_s


def _fast_rate(
    args: argparse.Namespace, bodies: list[Body], preset: str, hidden: tuple[int, ...]
) -> tuple[float, float]:
    """The fast backend's aggregate training rate (excluding compilation and evaluations) and wall time."""
    from morphcomp.training.fast import train_fast
    from morphcomp.training.run_folder import BatchRun

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        results = train_fast(
            runs=[BatchRun(body=b, seed=0, out_dir=Path(tmp) / f"fast-{i}") for i, b in enumerate(bodies)],
            task=TASK,
            preset=preset,
            hidden=hidden,
            timesteps=args.fast_timesteps,
            progress=False,
        )
        wall = time.perf_counter() - start
    return sum(r.timesteps for r in results) / results[0].train_time_s, wall


def _sb3_rates(
    args: argparse.Namespace, bodies: list[Body], preset: str, hidden: tuple[int, ...]
) -> list[float]:
    """Per-run SB3 rates, one process per core at a time."""
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [
            (body.grid.tolist(), f"{tmp}/sb3-{i}", preset, args.timesteps, hidden)
            for i, body in enumerate(bodies)
        ]
        with ProcessPoolExecutor(cores, mp_context=multiprocessing.get_context("spawn")) as pool:
            return list(pool.map(_sb3_rate, jobs))


def fast_against_sb3(args: argparse.Namespace) -> None:
    """Aggregate training env-steps/s: the fast backend's batch against SB3 on every core and against
    the bound, for every preset and size."""
    # The sibling benchmark holds the bound's measurements; run as a script, its folder is on sys.path.
    from ppo_bound import (
        PAPER_SCALE_STEPS,
        archive_bodies,
        build_sim,
        combined_rate,
        machine_description,
        parse_sizes,
        ppo_config,
        simulator_rate,
        time_update,
    )

    cores = os.cpu_count() or 1
    bodies = archive_bodies(args.fast_bodies)
    sb3_bodies = archive_bodies(args.sb3_runs)
    print(f"machine: {machine_description()}")
    print(
        f"{TASK}; SB3: {len(sb3_bodies)} runs of {args.timesteps} steps per preset and size, {cores} at a "
        f"time; fast: {len(bodies)} bodies x 1 seed, {args.fast_timesteps} steps each, one batch; bound: "
        f"simulator alone and update alone (ppo_bound.py), medians of {args.bound_repeats}"
    )
    sim = build_sim(bodies)
    sim_rate = simulator_rate(sim, n_steps=128, repeats=args.bound_repeats)
    print(f"fast simulator alone, {len(bodies)} robots (random actions): {sim_rate:.0f} env steps/s")
    print(
        f"{'preset':<7} {'hidden':<8} {'backend':<44} {'env steps/s':>12} {'x SB3':>7} {'x bound':>8} {'paper-scale study':>18}"
    )
    for preset, hidden in itertools.product(args.presets, parse_sizes(args.sizes)):
        per_run = _sb3_rates(args, sb3_bodies, preset, hidden)
        sb3 = cores * sum(per_run) / len(per_run)
        fast, wall = _fast_rate(args, bodies, preset, hidden)
        timing = time_update(sim, ppo_config(preset, hidden), args.bound_repeats)
        bound = combined_rate(sim_rate, timing.update_rate)
        size = ",".join(map(str, hidden))
        for name, rate, of_bound in (
            (f"SB3 on EvoGym, {cores} processes (baseline)", sb3, "-"),
            (f"fast, {len(bodies)} lanes", fast, f"{fast / bound:.2f}"),
            (f"bound: sim {sim_rate:.0f} + update {timing.update_rate:.0f} alone", bound, "1.00"),
        ):
            print(
                f"{preset:<7} {size:<8} {name:<44} {rate:>12.0f} {rate / sb3:>7.2f} {of_bound:>8} "
                f"{PAPER_SCALE_STEPS / rate / 3600:>16.1f} h"
            )
        print(
            f"  per-run SB3 rates: {', '.join(f'{r:.0f}' for r in per_run)}; fast batch wall {wall:.0f} s "
            "(compilation and evaluations included; the rate above excludes them); ppo_jax's rollout "
            f"alone (simulator + policy forward passes) {timing.rollout_rate:.0f} env steps/s",
            flush=True,
        )
    print("the paper-scale extrapolation assumes every task trains at Walker-v0's rate")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--timesteps", type=int, default=4096, help="training steps per preset (default 4096)"
    )
    parser.add_argument(
        "--body", default="33333/33333/33333/33333/33333", help="body text (default full 5x5)"
    )
    parser.add_argument("--fast", action="store_true", help="compare the fast backend with SB3 on every core")
    parser.add_argument(
        "--presets",
        nargs="+",
        default=["sane", "paper"],
        help="--fast: presets of both backends (default sane paper)",
    )
    parser.add_argument(
        "--sizes",
        nargs="+",
        default=["256,256", "64,64"],
        help="--fast: hidden sizes (default 256,256 64,64)",
    )
    parser.add_argument("--fast-bodies", type=int, default=81, help="--fast: lanes of the batch (default 81)")
    parser.add_argument("--fast-timesteps", type=int, default=4096, help="--fast: steps per lane")
    parser.add_argument(
        "--sb3-runs", type=int, default=4, help="--fast: SB3 runs per preset and size (default 4)"
    )
    parser.add_argument(
        "--bound-repeats", type=int, default=3, help="--fast: timed calls per bound measurement"
    )
    args = parser.parse_args()
    if args.fast:
        fast_against_sb3(args)
        return
    body = Body.from_text(args.body)

    baseline = simulator_steps_per_s(body, args.timesteps)
    rows = [("simulator only (random actions)", baseline)]
    with tempfile.TemporaryDirectory() as tmp:
        for preset in ("paper", "sane"):
            result = train(
                body=body,
                task=TASK,
                out_dir=Path(tmp) / preset,
                preset=preset,
                timesteps=args.timesteps,
                progress=False,
            )
            rows.append(
                (f"PPO {preset} (batch_size {result.hyperparameters['batch_size']})", result.env_steps_per_s)
            )
    print(f"{TASK}, body {body.text}, {args.timesteps} steps each, 1 torch thread")
    print(f"{'configuration':<36} {'env steps/s':>12} {'x simulator':>12} {'x paper':>9}")
    paper = rows[1][1]
    for name, rate in rows:
        print(f"{name:<36} {rate:>12.0f} {rate / baseline:>12.2f} {rate / paper:>9.2f}")


if __name__ == "__main__":
    main()
