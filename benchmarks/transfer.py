"""Transfer of fast-trained controllers to real EvoGym (issue 8's recorded experiment).

MAP-Elites bodies (the default archive, spread over the composite complexity) on Walker-v0, preset
sane, several seeds each, trained twice: by the JAX PPO on the batched simulator (one batch, every
run a lane) and by Stable-Baselines3 on real EvoGym (one process per run, ``--workers`` at once).
Each fast-trained best policy is then re-evaluated in EvoGym. Printed per run and summarised:

- ``keep``: EvoGym return of the fast-trained policy / its fast-sim fitness (target >= 0.8);
- the mean over bodies of the fast-trained policies' EvoGym returns against the mean of the
  EvoGym-trained fitness values (target: within 10 %).

    .venv/bin/python benchmarks/transfer.py [--bodies 8] [--seeds 3] [--first-seed 0] [--timesteps 2e5] [--out DIR]
    .venv/bin/python benchmarks/transfer.py --combine DIR [DIR ...]   # one summary over several runs
                                                                   # (a stopped one: its finished pairs)

Everything is written under ``--out`` (run folders and ``transfer.json``).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from morphcomp.bodies.body import Body
from morphcomp.bodies.map_elites import MapElitesConfig, run_map_elites
from morphcomp.bodies.metrics import compute_metrics
from morphcomp.evaluation.replay import evaluate_run
from morphcomp.studies.driver import StudyBody, spread_subset
from morphcomp.training import train
from morphcomp.training.fast import train_fast
from morphcomp.training.run_folder import BatchRun

TASK = "Walker-v0"


def _train_evogym(job: tuple[list[list[int]], int, str, int, tuple[int, ...]]) -> dict:
    grid, seed, out, timesteps, hidden = job
    result = train(
        body=Body.from_grid(grid),
        task=TASK,
        out_dir=Path(out),
        preset="sane",
        hidden=hidden,
        timesteps=timesteps,
        seed=seed,
        progress=False,
    )
    return {"fitness": result.fitness, "status": result.status, "steps_per_s": result.env_steps_per_s}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--bodies", type=int, default=8)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--first-seed", type=int, default=0, help="seeds are first-seed, first-seed + 1, ...")
    parser.add_argument(
        "--combine", nargs="+", metavar="DIR", help="summarise earlier --out folders together"
    )
    parser.add_argument("--timesteps", type=float, default=2e5)
    parser.add_argument("--hidden", default="64,64")
    parser.add_argument("--workers", type=int, default=2, help="EvoGym training processes at once")
    parser.add_argument("--out", default="benchmarks/out/transfer")
    args = parser.parse_args()
    if args.combine:
        summarise([row for folder in args.combine for row in recorded_rows(Path(folder))])
        return
    timesteps = int(args.timesteps)
    hidden = tuple(int(h) for h in args.hidden.split(","))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=False)

    archive = run_map_elites(MapElitesConfig(), progress=False)
    elites = [StudyBody(elite.body, tuple(elite.cell)) for elite in archive.elites]
    elites.sort(key=lambda b: (compute_metrics(b.body).composite, b.cell))
    bodies = [b.body for b in spread_subset(elites, args.bodies)]
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    print(
        f"{len(bodies)} bodies x {len(seeds)} seeds, {TASK}, preset sane, {args.hidden}, {timesteps:,} steps"
    )

    start = time.perf_counter()
    fast = train_fast(
        runs=[
            BatchRun(body=body, seed=seed, out_dir=out / "fast" / f"b{i}-s{seed}")
            for i, body in enumerate(bodies)
            for seed in seeds
        ],
        task=TASK,
        preset="sane",
        hidden=hidden,
        timesteps=timesteps,
    )
    fast_wall = time.perf_counter() - start
    print(f"fast backend: {len(fast)} runs in {fast_wall:.0f} s")

    jobs = [
        (body.grid.tolist(), seed, str(out / "evogym" / f"b{i}-s{seed}"), timesteps, hidden)
        for i, body in enumerate(bodies)
        for seed in seeds
    ]
    start = time.perf_counter()
    with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        evogym = list(pool.map(_train_evogym, jobs))
    evogym_wall = time.perf_counter() - start
    print(f"EvoGym (SB3): {len(evogym)} runs in {evogym_wall:.0f} s with {args.workers} processes")

    rows = []
    for k, result in enumerate(fast):
        transferred = evaluate_run(Path(result.run_dir), simulator="evogym")[0]
        rows.append(
            {
                "body": result.body_text,
                "seed": result.seed,
                "fast_fitness": result.fitness,
                "fast_in_evogym": transferred,
                "keep": transferred / result.fitness if result.fitness and result.fitness > 0 else None,
                "evogym_fitness": evogym[k]["fitness"],
            }
        )
    (out / "transfer.json").write_text(
        json.dumps({"fast_wall_s": fast_wall, "evogym_wall_s": evogym_wall, "runs": rows}, indent=2) + "\n"
    )
    summarise(rows)


def recorded_rows(folder: Path) -> list[dict]:
    """The rows of an earlier ``--out`` folder: its transfer.json, or, for a run stopped before
    the end, every (body, seed) whose fast and EvoGym runs both finished, evaluated now."""
    summary = folder / "transfer.json"
    if summary.exists():
        return json.loads(summary.read_text())["runs"]
    rows = []
    for fast_dir in sorted((folder / "fast").iterdir()):
        evogym_json = folder / "evogym" / fast_dir.name / "run.json"
        if not (fast_dir / "run.json").exists() or not evogym_json.exists():
            continue
        fast = json.loads((fast_dir / "run.json").read_text())
        transferred = evaluate_run(fast_dir, simulator="evogym")[0]
        fitness = fast["fitness"]
        rows.append(
            {
                "body": fast["body_text"],
                "seed": fast["seed"],
                "fast_fitness": fitness,
                "fast_in_evogym": transferred,
                "keep": transferred / fitness if fitness and fitness > 0 else None,
                "evogym_fitness": json.loads(evogym_json.read_text())["fitness"],
            }
        )
    return rows


def summarise(rows: list[dict]) -> None:
    """Prints every run and the two transfer criteria."""
    print(f"{'body':<30} seed  fast fit  fast→EvoGym   keep  EvoGym-trained")
    for row in rows:
        keep = "   n/a" if row["keep"] is None else f"{row['keep']:6.3f}"
        print(
            f"{row['body']:<30} {row['seed']:>4} {row['fast_fitness']:9.4f} {row['fast_in_evogym']:12.4f} "
            f"{keep} {row['evogym_fitness']:14.4f}"
        )
    bodies = sorted({r["body"] for r in rows})
    per_body_fast = [statistics.mean(r["fast_in_evogym"] for r in rows if r["body"] == b) for b in bodies]
    per_body_evogym = [statistics.mean(r["evogym_fitness"] for r in rows if r["body"] == b) for b in bodies]
    print(f"{'body':<30} mean over seeds: fast-trained in EvoGym  EvoGym-trained")
    for body, fast, evogym in zip(bodies, per_body_fast, per_body_evogym, strict=True):
        print(f"{body:<30} {fast:40.4f} {evogym:15.4f}")
    mean_fast, mean_evogym = statistics.mean(per_body_fast), statistics.mean(per_body_evogym)
    keeps = [r["keep"] for r in rows if r["keep"] is not None]
    seeds = sorted({r["seed"] for r in rows})
    print(
        f"{len(bodies)} bodies x {len(seeds)} seeds; mean over bodies: fast-trained in EvoGym {mean_fast:.4f}, "
        f"EvoGym-trained {mean_evogym:.4f} ({100 * (mean_fast - mean_evogym) / abs(mean_evogym):+.1f} %; "
        "target within ±10 %)"
    )
    print(
        f"keep >= 0.8: {sum(k >= 0.8 for k in keeps)} of {len(keeps)} runs with a positive fast fitness "
        f"(min {min(keeps) if keeps else None})"
    )


if __name__ == "__main__":
    main()
