"""Aggregate env-steps/s of a small study with 1 and with 2 local workers, measured in one run.

    .venv/bin/python benchmarks/study_throughput.py [--timesteps 4096] [--runs 4]

Each worker trains one run at a time with one torch thread, so on a 2-core machine 2 workers
should give close to twice the aggregate throughput of 1. Prints both and their ratio.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from morphcomp.bodies.body import Body
from morphcomp.studies.driver import run_study
from morphcomp.studies.spec import ExecutorSpec, StudySpec

BODIES = ["33333/33333/33333", "44444/40004/40004", "34343/30003/33333", "33433/33033/33033"]


def measure(workers: int, timesteps: int, runs: int, root: Path) -> float:
    bodies = root / f"bodies-{workers}"
    bodies.mkdir()
    for i, text in enumerate(BODIES[:runs]):
        Body.from_text(text).save(bodies / f"{i}.json")
    spec = StudySpec.from_dict(
        {
            "name": f"throughput-{workers}",
            "tasks": ["Walker-v0"],
            "controllers": [[64, 64]],
            "preset": "sane",
            "timesteps": timesteps,
            "bodies": {"source": "folder", "path": str(bodies)},
        }
    )
    started = time.perf_counter()
    counts = run_study(
        spec, "", root / f"study-{workers}", executor=ExecutorSpec(workers=workers), progress=False
    )
    wall = time.perf_counter() - started
    assert counts["done"] == runs, counts
    return runs * timesteps / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=4096)
    parser.add_argument("--runs", type=int, default=4, choices=range(1, len(BODIES) + 1))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        one = measure(1, args.timesteps, args.runs, Path(tmp))
        two = measure(2, args.timesteps, args.runs, Path(tmp))
    print(
        f"{args.runs} runs x {args.timesteps} steps, Walker-v0, preset sane, 64x64 (incl. evaluation and start-up)"
    )
    print(f"1 worker : {one:8.1f} env-steps/s")
    print(f"2 workers: {two:8.1f} env-steps/s")
    print(f"ratio    : {two / one:8.2f}x")


if __name__ == "__main__":
    main()
