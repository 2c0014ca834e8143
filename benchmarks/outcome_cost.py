"""What the robustness outcome stage costs per run: 100 perturbed episodes played as lanes of one
batched fast-simulator call, against the same 100 episodes played one after another in EvoGym.

Run: .venv/bin/python benchmarks/outcome_cost.py [--episodes 100] [--body 33333/33333/33333]

One small fast-backend run (16×16, a few thousand steps, Walker-v0) is trained into a temporary
folder first; its best policy is then played in ``--episodes`` episodes with Gaussian action noise
(σ = 0.1), plus its unperturbed evaluation episode, by
:func:`morphcomp.evaluation.outcomes.robustness_outcomes` in each simulator. The fast figure is given
with and without its first call's compilation (a study's outcome stage compiles once per task and
controller size, then reuses it for every run). Both play full episodes of the task's length unless
the robot finishes or goes unstable, so the two sides do the same number of env steps up to the
episodes' own ends. Nothing else should run at the same time.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from morphcomp.bodies.body import Body
from morphcomp.evaluation.outcomes import Perturbations, robustness_outcomes
from morphcomp.training.fast import train_fast
from morphcomp.training.run_folder import BatchRun

TASK = "Walker-v0"


def _timed(run_dir: Path, simulator: str, episodes: int) -> float:
    only_action_noise = Perturbations(
        action_sigmas=(0.1,), obs_sigmas=(), push_speed=0.0, stiffness_spread=0.0
    )
    start = time.perf_counter()
    robustness_outcomes(run_dir, episodes=episodes, simulator=simulator, perturbations=only_action_noise)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--body", default="33333/33333/33333")
    parser.add_argument("--timesteps", type=int, default=4096)
    args = parser.parse_args()
    print(
        f"machine: {os.cpu_count()} CPU cores; {TASK}, body {args.body}, {args.episodes} perturbed episodes"
    )
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        train_fast(runs=[BatchRun(body=Body.from_text(args.body), seed=0, out_dir=run_dir)], task=TASK,
                   preset="sane", hidden=(16, 16), timesteps=args.timesteps, progress=False)  # fmt: skip
        first = _timed(run_dir, "fast", args.episodes)
        warm = _timed(run_dir, "fast", args.episodes)
        evogym = _timed(run_dir, "evogym", args.episodes)
    print(f"fast simulator, one batched call, first (compiles): {first:8.1f} s")
    print(
        f"fast simulator, one batched call, compiled:          {warm:8.1f} s  ({evogym / warm:.1f}x EvoGym)"
    )
    print(f"EvoGym, one episode after another:                   {evogym:8.1f} s  (baseline)")
    print(
        f"per perturbed episode: fast {warm / args.episodes * 1e3:.0f} ms, EvoGym {evogym / args.episodes * 1e3:.0f} ms"
    )


if __name__ == "__main__":
    main()
