"""Env steps per second of PPO training on Walker-v0: the paper preset against the sane preset.

Both presets, and the bare simulator as the baseline, are measured in the same process, one after
the other, with one torch thread; the ratios are what to compare across machines.

    .venv/bin/python benchmarks/train_throughput.py [--timesteps 4096] [--body 33333/33333/33333/33333/33333]
"""

from __future__ import annotations

import argparse
import tempfile
import time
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--timesteps", type=int, default=4096, help="training steps per preset (default 4096)"
    )
    parser.add_argument(
        "--body", default="33333/33333/33333/33333/33333", help="body text (default full 5x5)"
    )
    args = parser.parse_args()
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
