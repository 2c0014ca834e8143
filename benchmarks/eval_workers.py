"""A fast batch's evaluations with its lanes side by side (a thread per core) against one by one.

An evaluation steps each lane as a batch of one, so that its return is bit-identical to a
re-evaluation (``morphcomp evaluate``), and so one lane uses one core; in a paper-scale batch the
evaluations are a third of the wall time (BidirectionalWalker-v0: 8 evaluations x 81 lanes x 1,000
steps). ``train_fast(eval_workers=N)`` runs N lanes at once. This trains the same batch twice in one
process, with one worker and then with the default (a thread per core), for one rollout and its
evaluation, and prints for each the wall time and the time outside training: set-up, XLA's
compilation and the evaluation, of which only the evaluation differs between the two. The ratio of
those times is the figure to compare across machines, and a lower bound on the evaluation's own
speed-up. It also checks that both batches wrote the same fitness, bit for bit.

    .venv/bin/python benchmarks/eval_workers.py [--task BidirectionalWalker-v0] [--bodies 32]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from morphcomp.training.fast import train_fast
from morphcomp.training.run_folder import BatchRun


def _batch(bodies: list, task: str, root: Path, workers: int | None) -> tuple[float, float, list[float]]:
    """(wall s, wall outside training s, fitness per lane) of one batch."""
    runs = [BatchRun(body=body, seed=0, out_dir=root / str(i)) for i, body in enumerate(bodies)]
    start = time.perf_counter()
    results = train_fast(
        runs=runs, task=task, preset="sane", hidden=(256, 256), timesteps=128,
        overrides={"eval_interval": 128}, progress=False, eval_workers=workers,
    )  # fmt: skip
    wall = time.perf_counter() - start
    return wall, wall - max(r.train_time_s for r in results), [r.fitness for r in results]


def main() -> None:
    from ppo_bound import archive_bodies, machine_description

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="BidirectionalWalker-v0")
    parser.add_argument("--bodies", type=int, default=32, help="lanes (default-archive bodies)")
    args = parser.parse_args()
    bodies = archive_bodies(args.bodies)
    cores = len(os.sched_getaffinity(0))
    print(f"machine: {machine_description()}")
    print(f"{args.task}, {len(bodies)} lanes of 2x256, one rollout and its evaluation")
    rows = {}
    with tempfile.TemporaryDirectory() as scratch:
        for label, workers in (("1 worker", 1), (f"{cores} workers", None)):
            rows[label] = _batch(bodies, args.task, Path(scratch) / label.replace(" ", "-"), workers)
            wall, outside, _ = rows[label]
            print(f"  {label:<10} wall {wall:7.1f} s   outside training {outside:7.1f} s")
    (_, serial_outside, serial_fitness), (_, threaded_outside, threaded_fitness) = rows.values()
    print(f"same fitness, bit for bit: {serial_fitness == threaded_fitness}")
    # Set-up and compilation are the same work in both batches: the difference is the evaluation's.
    print(
        f"time outside training, 1 worker / {cores} workers: {serial_outside / threaded_outside:.2f}x "
        f"({serial_outside - threaded_outside:.1f} s saved per evaluation of {len(bodies)} lanes)"
    )


if __name__ == "__main__":
    main()
