"""The fast backend's evaluation episodes at this tree's code against a baseline commit's, in one run.

A fast batch evaluates each lane as a batch of one (so that ``morphcomp evaluate`` reproduces the
fitness bit for bit), one env step per call, and on BidirectionalWalker-v0 those evaluations were
most of a study's wall time. This plays the same episodes (the same bodies, seeded random
policies and reset seeds) with :class:`~morphcomp.training.fast_evaluation.LaneEvaluator` as the
baseline commit has it and as this tree has it, each in a process of its own, one thread, and
prints the time per env step of each, their ratio, and whether every episode's return, length
and instability flag are the same.

    .venv/bin/python benchmarks/lane_evaluation.py [--baseline 312f10a] [--bodies 4] [--episodes 2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TASKS = ("Walker-v0", "BidirectionalWalker-v0", "ObstacleTraverser-v1")


def _play(bodies: int, episodes: int) -> dict:
    """Child process: every task's episodes with the LaneEvaluator importable here, timed."""
    import numpy as np
    from ppo_bound import archive_bodies

    from morphcomp.sim.env import BatchedTask
    from morphcomp.training.fast_evaluation import LaneEvaluator
    from morphcomp.training.portable import PortablePolicy

    grids = [body.grid for body in archive_bodies(bodies)]
    out = {}
    for task in TASKS:
        sim = BatchedTask.build(task, grids, backend="numba")
        evaluator = LaneEvaluator(sim, np.arange(len(grids)))
        rng = np.random.default_rng(0)
        played, seconds, steps = [], 0.0, 0
        for lane in range(len(grids)):
            obs_dim, act_dim = int(sim.obs_dims[lane]), int(sim.act_dims[lane])
            shapes = ((obs_dim, 64), (64, 64), (64, act_dim))
            policy = PortablePolicy(
                kernels=tuple(rng.normal(0.0, 0.3, shape) for shape in shapes),
                biases=tuple(rng.normal(0.0, 0.3, shape[1]) for shape in shapes),
                log_std=np.zeros(act_dim),
                rescale_actions=True,
            )
            evaluator.run(lane, policy, 0)  # compiles, untimed
            for seed in range(1, episodes + 1):
                start = time.perf_counter()
                episode = evaluator.run(lane, policy, seed)
                seconds += time.perf_counter() - start
                assert episode is not None, "a random policy's episode diverged"
                steps += episode.length
                played.append([episode.total_return, episode.length, episode.unstable])
        out[task] = {"ms_per_step": 1e3 * seconds / steps, "episodes": played}
    return out


def _run_child(src: Path, bodies: int, episodes: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    args = [sys.executable, __file__, "--child", "--bodies", str(bodies), "--episodes", str(episodes)]
    done = subprocess.run(args, env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="312f10a", help="commit whose evaluator is the baseline")
    parser.add_argument("--bodies", type=int, default=4, help="default-archive bodies (lanes)")
    parser.add_argument("--episodes", type=int, default=2, help="timed episodes per lane and task")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(_play(args.bodies, args.episodes)))
        return
    from ppo_bound import machine_description

    print(f"machine: {machine_description()}")
    print(f"{args.bodies} default-archive bodies x {args.episodes} episodes per task, 2x64 random policies")
    archive = subprocess.run(
        ["git", "-C", str(REPO), "archive", args.baseline, "src"], capture_output=True, check=True
    ).stdout
    with tempfile.TemporaryDirectory() as scratch:
        with tarfile.open(fileobj=BytesIO(archive)) as tar:
            tar.extractall(scratch, filter="data")
        baseline = _run_child(Path(scratch) / "src", args.bodies, args.episodes)
    current = _run_child(REPO / "src", args.bodies, args.episodes)
    print(f"| task | {args.baseline} ms/step (baseline) | this tree ms/step | speed-up | same episodes |")
    print("|---|---|---|---|---|")
    for task in TASKS:
        old, new = baseline[task], current[task]
        ratio = old["ms_per_step"] / new["ms_per_step"]
        same = old["episodes"] == new["episodes"]
        print(f"| {task} | {old['ms_per_step']:.3f} | {new['ms_per_step']:.3f} | {ratio:.2f}x | {same} |")


if __name__ == "__main__":
    main()
