"""Env steps per second of PPO training on Walker-v0: the paper preset against the sane preset,
and (``--fast``) the fast backend's batched JAX PPO against SB3 on EvoGym on every core.

Both presets, and the bare simulator as the baseline, are measured in the same process, one after
the other, with one torch thread; the ratios are what to compare across machines.

With ``--fast``, in the same run: SB3 on EvoGym trains ``--sb3-runs`` MAP-Elites bodies, one
process per core at a time (its aggregate rate is the sum over the cores of the per-run rates),
then the fast backend trains ``--fast-bodies`` of them (default all 81 of the default archive, one
seed each) as one batch. Both use the same preset and architecture, and both rates exclude
evaluations (the fast one also XLA's compilation, timed apart). The paper-scale study (81 bodies ×
3 tasks × 1e6 steps) is extrapolated from both rates.

    .venv/bin/python benchmarks/train_throughput.py [--timesteps 4096] [--body 33333/33333/33333/33333/33333]
    .venv/bin/python benchmarks/train_throughput.py --fast [--fast-timesteps 4096] [--preset sane]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from morphcomp.body import Body
from morphcomp.control import train
from morphcomp.tasks import make_env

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


def _fast_simulator_rate(bodies: list[Body], steps: int) -> float:
    """The fast backend's bound: the batched simulator alone, random actions, one step per call."""
    import jax
    import jax.numpy as jnp

    from morphcomp.sim.env import BatchedTask

    sim = BatchedTask.build(TASK, [b.grid for b in bodies])
    state, _ = jax.jit(jax.vmap(sim.reset))(jax.random.split(jax.random.key(0), len(bodies)), sim.params)
    step = jax.jit(jax.vmap(sim.step))
    actions = np.random.default_rng(0).uniform(0.6, 1.6, (steps, len(bodies), sim.padding.actuators))
    state = step(state, jnp.asarray(actions[0]))[0]  # compiles
    jax.block_until_ready(state)
    start = time.perf_counter()
    for action in actions:
        state = step(state, jnp.asarray(action))[0]
    jax.block_until_ready(state)
    return steps * len(bodies) / (time.perf_counter() - start)


def fast_against_sb3(args: argparse.Namespace) -> None:
    """Aggregate training env-steps/s: the fast backend's batch against SB3 on every core."""
    from morphcomp.control.fast_training import train_fast
    from morphcomp.control.run_folder import BatchRun
    from morphcomp.map_elites import MapElitesConfig, run_map_elites
    from morphcomp.metrics import compute_metrics
    from morphcomp.study import StudyBody, spread_subset

    hidden = tuple(int(h) for h in args.hidden.split(","))
    archive = run_map_elites(MapElitesConfig(), progress=False)
    elites = [StudyBody(elite.body, tuple(elite.cell)) for elite in archive.elites]
    elites.sort(key=lambda b: (compute_metrics(b.body).composite, b.cell))
    bodies = [b.body for b in spread_subset(elites, args.fast_bodies)]
    cores = os.cpu_count() or 1
    sb3_bodies = [b.body for b in spread_subset(elites, args.sb3_runs)]
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [
            (body.grid.tolist(), f"{tmp}/sb3-{i}", args.preset, args.timesteps, hidden)
            for i, body in enumerate(sb3_bodies)
        ]
        with ProcessPoolExecutor(cores, mp_context=multiprocessing.get_context("spawn")) as pool:
            per_run = list(pool.map(_sb3_rate, jobs))
        sb3 = cores * sum(per_run) / len(per_run)
        start = time.perf_counter()
        results = train_fast(
            runs=[BatchRun(body=b, seed=0, out_dir=Path(tmp) / f"fast-{i}") for i, b in enumerate(bodies)],
            task=TASK,
            preset=args.preset,
            hidden=hidden,
            timesteps=args.fast_timesteps,
            progress=False,
        )
        wall = time.perf_counter() - start
    fast = sum(r.timesteps for r in results) / results[0].train_time_s
    bound = _fast_simulator_rate(bodies, steps=256)
    paper_scale = 81 * 3 * 1_000_000
    print(
        f"{TASK}, preset {args.preset}, {args.hidden}; {cores} cores; "
        f"SB3: {len(sb3_bodies)} runs of {args.timesteps} steps, {cores} at a time; "
        f"fast: {len(bodies)} bodies x 1 seed, {args.fast_timesteps} steps each, one batch"
    )
    print(f"{'backend':<40} {'env steps/s':>12} {'x SB3':>7} {'paper-scale study':>18}")
    for name, rate in (
        (f"SB3 on EvoGym, {cores} processes (baseline)", sb3),
        (f"fast, {len(bodies)} lanes", fast),
        (f"fast simulator alone, {len(bodies)} robots", bound),
    ):
        print(f"{name:<40} {rate:>12.0f} {rate / sb3:>7.2f} {paper_scale / rate / 3600:>16.1f} h")
    print(
        f"per-run SB3 rates: {', '.join(f'{r:.0f}' for r in per_run)}; fast batch wall {wall:.0f} s "
        f"(compilation and evaluations included; the rate above excludes them); the extrapolation "
        "assumes every task trains at Walker-v0's rate"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--timesteps", type=int, default=4096, help="training steps per preset (default 4096)"
    )
    parser.add_argument(
        "--body", default="33333/33333/33333/33333/33333", help="body text (default full 5x5)"
    )
    parser.add_argument("--fast", action="store_true", help="compare the fast backend with SB3 on every core")
    parser.add_argument("--preset", default="sane", help="--fast: the preset of both backends (default sane)")
    parser.add_argument("--hidden", default="256,256", help="--fast: hidden sizes (default 256,256)")
    parser.add_argument("--fast-bodies", type=int, default=81, help="--fast: lanes of the batch (default 81)")
    parser.add_argument("--fast-timesteps", type=int, default=4096, help="--fast: steps per lane")
    parser.add_argument("--sb3-runs", type=int, default=4, help="--fast: SB3 runs measured (default 4)")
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
