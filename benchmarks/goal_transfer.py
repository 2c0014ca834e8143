"""BidirectionalWalker-v0's transfer to EvoGym, with EvoGym's goals and with the fast simulator's.

A run's deterministic evaluation episode is reset with its ``eval_seed``, and that seed draws the
task's goal sequence: from Python's ``random`` in EvoGym, from a JAX key in :mod:`morphcomp.sim`, so
the two simulators play the same seed with different goals (docs/fast_training.md). The
``[outcomes] transfer`` group re-evaluates a fast run's best policy in EvoGym with the fast
simulator's goals (before 2026-12-21, with EvoGym's: another goal sequence as well as another
simulator). This measures what each choice gives: for every fast-trained
BidirectionalWalker-v0 run of a study whose policies are still on disk, it plays the best policy's
evaluation episode in EvoGym twice, with EvoGym's goals for the seed and with the goals the fast
simulator drew for it, and writes one row per run (fast-sim fitness, both EvoGym returns, the
stored transfer outcome) to ``--out``, then prints the means and the rank correlations.

    .venv/bin/python benchmarks/goal_transfer.py STUDY_DIR [--out goal_transfer.csv]
"""

from __future__ import annotations

import argparse
import sqlite3
from pathlib import Path

import pandas as pd

from morphcomp.bodies.body import Body
from morphcomp.tasks import make_env
from morphcomp.training.backends import BACKENDS
from morphcomp.training.episodes import run_episode, wrap_env
from morphcomp.training.portable import PortablePolicy
from morphcomp.training.run_folder import load_run

TASK = "BidirectionalWalker-v0"


def evogym_return(policy: PortablePolicy, body: Body, seed: int, goals: list[int] | None) -> float:
    """The deterministic episode's return in EvoGym reset with ``seed``, playing ``goals`` (None:
    EvoGym's own draw for the seed)."""
    replay = None if goals is None else lambda _seed: goals
    env = wrap_env(make_env(TASK, body, seed=seed, goals_for_seed=replay), rescale_actions=True)
    try:
        return run_episode(policy, env, seed=seed).total_return
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study", type=Path)
    parser.add_argument("--out", type=Path, default=Path("goal_transfer.csv"))
    args = parser.parse_args()
    with sqlite3.connect(f"file:{args.study / 'study.sqlite'}?mode=ro", uri=True) as conn:
        stored = dict(
            conn.execute(
                "SELECT run_key, json_extract(values_json, '$.evogym_fitness') FROM outcomes "
                "WHERE outcome_group = 'transfer' AND status = 'done'"
            ).fetchall()
        )
    fast_goal_sequence = BACKENDS["fast"].goal_sequence
    rows = []
    for run_dir in sorted((args.study / "runs").glob(f"*-{TASK}-*")):
        run = load_run(run_dir)
        if run.get("backend") != "fast":
            continue
        policy = PortablePolicy.load(run_dir / "policy_best.npz")
        body, seed = Body.from_text(run["body_text"]), int(run["eval_seed"])
        rows.append(
            {
                "run_key": run_dir.name,
                "fitness": run["fitness"],
                "evogym_own_goals": evogym_return(policy, body, seed, None),
                "evogym_fast_goals": evogym_return(policy, body, seed, fast_goal_sequence(TASK, seed)),
                "stored_transfer": stored.get(run_dir.name, float("nan")),
            }
        )
        print(
            ", ".join(f"{k} {v:.4f}" if isinstance(v, float) else str(v) for k, v in rows[-1].items()),
            flush=True,
        )
    frame = pd.DataFrame(rows)
    frame.to_csv(args.out, index=False)
    values = frame.drop(columns="run_key")
    print(f"{len(frame)} runs; means:", ", ".join(f"{k} {v:.4f}" for k, v in values.mean().items()))
    print("Spearman with the fast-sim fitness:", ", ".join(
        f"{k} {frame['fitness'].corr(frame[k], method='spearman'):.3f}" for k in ("evogym_own_goals", "evogym_fast_goals")
    ))  # fmt: skip
    for column in ("evogym_own_goals", "evogym_fast_goals"):
        gap = (frame["stored_transfer"] - frame[column]).abs().max()
        print(f"max |stored transfer - {column}|: {gap:.3g}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
