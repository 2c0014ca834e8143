"""Running a co-design: generation after generation, ask the search for children, train them all on
the fast backend (one batch per controller size), tell the archive their fitness, and store the
archive; then retrain the best elites at a longer budget and re-evaluate them in real EvoGym.

It is a study of its own kind in a study folder: the same store (``study.sqlite``, the children as
its runs, their folders in ``runs/``), the same batches, checkpoints, executors and outcome stage.
Its own tables record which children each generation asked for and, once the generation is told,
the archive and its statistics, in one transaction. A co-design killed at any moment resumes:
the told generations are replayed from the store (the search is deterministic given the seed and
the fitness it was told, :mod:`morphcomp.codesign.search`), the generation in flight asks for the
same children again, and its batches resume from their checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from morphcomp import __version__
from morphcomp.bodies.body import Body
from morphcomp.bodies.metrics import compute_metrics
from morphcomp.codesign.search import SEARCHES, Child, Descriptors, ScoringArchive, Search, survivor_count
from morphcomp.codesign.spec import CodesignSpec
from morphcomp.errors import MorphcompError
from morphcomp.studies.driver import add_planned_runs, make_executor, train_runs, training_executor
from morphcomp.studies.outcome_stage import run_outcome_stage
from morphcomp.studies.spec import ExecutorSpec, RunPlan, run_key
from morphcomp.studies.store import StudyStore
from morphcomp.studies.workers import Worker, compute_outcomes, execute
from morphcomp.training.backends import get_backend

TABLES = """
CREATE TABLE IF NOT EXISTS codesign_children (
    child INTEGER PRIMARY KEY,
    generation INTEGER NOT NULL,
    run_key TEXT NOT NULL REFERENCES runs(run_key),
    size INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS codesign_generations (
    generation INTEGER PRIMARY KEY,
    evaluations INTEGER NOT NULL,
    env_steps INTEGER NOT NULL,
    coverage REAL NOT NULL,
    qd_score REAL NOT NULL,
    best REAL,
    told_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS codesign_archive (
    generation INTEGER NOT NULL REFERENCES codesign_generations(generation),
    cell TEXT NOT NULL,
    child INTEGER NOT NULL REFERENCES codesign_children(child),
    fitness REAL NOT NULL,
    PRIMARY KEY (generation, cell)
);
CREATE TABLE IF NOT EXISTS codesign_retrained (
    rank INTEGER PRIMARY KEY,
    child INTEGER NOT NULL REFERENCES codesign_children(child),
    run_key TEXT NOT NULL REFERENCES runs(run_key)
);
"""
RETRAIN_SEED_OFFSET = 1_000_000_000
"""A retrained elite's training seed is its child id plus this, so its run is a run of its own."""


@dataclass(frozen=True)
class Generation:
    """One told generation: the children trained so far, their env steps, and the archive's
    coverage (a fraction of its cells), QD-score and best fitness (NaN while empty)."""

    generation: int
    evaluations: int
    env_steps: int
    coverage: float
    qd_score: float
    best: float


@dataclass(frozen=True)
class CodesignResult:
    """What a finished co-design gives: its generations, final elites and retrained elites."""

    generations: list[Generation]
    elites: list[tuple[tuple[int, ...], int, float, Child]]
    retrained: list[tuple[int, str]]


def _child_task(spec: CodesignSpec, child: Child, child_id: int, protocol: str, *, retrain: bool) -> RunPlan:
    body = Body.from_grid(child.grid)
    hidden = spec.sizes[child.size]
    seed = child_id + (RETRAIN_SEED_OFFSET if retrain else 0)
    overrides = dict(spec.study.overrides)
    overrides.setdefault("fitness_protocol", protocol)
    return RunPlan(
        run_key=run_key(body, spec.task, spec.study.algo, hidden, seed),
        grid=body.grid.tolist(),
        task=spec.task,
        algo=spec.study.algo,
        preset=spec.study.preset,
        hidden=hidden,
        timesteps=spec.search.retrain_timesteps if retrain else spec.study.timesteps,
        seed=seed,
        overrides=overrides,
    )


class _Codesign:
    """The state of one co-design in its folder: the store, the archive, the search."""

    def __init__(self, spec: CodesignSpec, spec_text: str, out_dir: Path) -> None:
        self.spec = spec
        self.out_dir = Path(out_dir)
        self.store = StudyStore(self.out_dir, create=True)
        try:
            self.protocol = self.store.init_spec(
                spec_hash=spec.spec_hash,
                spec_text=spec_text,
                spec_json=json.dumps(spec.identity(), sort_keys=True),
                version=__version__,
                fitness_protocol=spec.study.fitness_protocol,
            )
            with self.store.transaction() as db:
                for statement in TABLES.split(";"):
                    if statement.strip():
                        db.execute(statement)
        except BaseException:
            self.store.close()
            raise
        n_sizes = len(spec.sizes)
        self.archive = ScoringArchive(
            Descriptors(spec.search, n_sizes),
            grid=spec.search.grid,
            qd_score_offset=spec.search.qd_score_offset,
        )
        self.search: Search = SEARCHES[spec.search.algorithm](spec.search, n_sizes)
        self.generations: list[Generation] = []
        self.env_steps = 0

    # --- the store ---------------------------------------------------------------------------

    def _fitness(self, tasks: list[RunPlan]) -> tuple[np.ndarray, int]:
        """Each run's fitness (NaN where it failed) and the env steps the done ones trained."""
        rows = {row["run_key"]: row for row in self.store.done_rows()}
        fitness = np.array(
            [float(rows[t.run_key]["fitness"]) if t.run_key in rows else math.nan for t in tasks]
        )
        return fitness, sum(int(rows[t.run_key]["timesteps"]) for t in tasks if t.run_key in rows)

    def record_children(self, generation: int, tasks: list[RunPlan], children: list[Child]) -> None:
        """Adds a generation's bodies, runs and children to the store, or checks them against those
        stored (a resumed generation must ask for the same children)."""
        first_id = self.search.evaluated
        bodies = [Body.from_grid(c.grid) for c in children]
        self.store.add_bodies(
            (body.key, body.text, body.grid.tolist(), None, compute_metrics(body).to_json())
            for body in bodies
        )
        add_planned_runs(self.store, tasks)
        with self.store.transaction() as db:
            for i, (task, child) in enumerate(zip(tasks, children, strict=True)):
                stored = db.execute(
                    "SELECT run_key FROM codesign_children WHERE child = ?", (first_id + i,)
                ).fetchone()
                if stored is None:
                    db.execute(
                        "INSERT INTO codesign_children (child, generation, run_key, size) VALUES (?, ?, ?, ?)",
                        (first_id + i, generation, task.run_key, child.size),
                    )
                elif stored["run_key"] != task.run_key:
                    raise MorphcompError(
                        f"{self.store.db_path}: child {first_id + i} was {stored['run_key']!r:.80}, the search now "
                        f"asks for {task.run_key!r:.80}: the store was made by another morphcomp; use a new --out"
                    )

    def _told(self) -> list[dict[str, Any]]:
        return self.store.query("SELECT * FROM codesign_generations ORDER BY generation")

    def record_generation(self, generation: Generation) -> None:
        with self.store.transaction() as db:
            db.execute(
                "INSERT INTO codesign_generations (generation, evaluations, env_steps, coverage, qd_score, best, "
                "told_at) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (generation.generation, generation.evaluations, generation.env_steps, generation.coverage,
                 generation.qd_score, None if math.isnan(generation.best) else generation.best, time.time()),
            )  # fmt: skip
            db.executemany(
                "INSERT INTO codesign_archive (generation, cell, child, fitness) VALUES (?, ?, ?, ?)",
                [
                    (generation.generation, json.dumps(cell), child, fitness)
                    for cell, child, fitness, _ in self.archive.elites()
                ],
            )

    # --- the loop ----------------------------------------------------------------------------

    def plan(self, generation: int) -> tuple[list[Child], list[RunPlan]]:
        children = self.search.ask(generation, self.archive)
        if not children:
            raise MorphcompError(
                f"the {self.spec.search.algorithm} search asked for no children with budget left"
            )
        first = self.search.evaluated
        tasks = [
            _child_task(self.spec, c, first + i, self.protocol, retrain=False) for i, c in enumerate(children)
        ]
        return children, tasks

    def tell(self, generation: int, children: list[Child], tasks: list[RunPlan]) -> Generation:
        fitness, steps = self._fitness(tasks)
        first = self.search.evaluated
        self.archive.tell(children, fitness, np.arange(first, first + len(children)))
        self.search.tell(children, fitness)
        self.env_steps += steps
        coverage, qd_score, best = self.archive.stats()
        told = Generation(generation, self.search.evaluated, self.env_steps, coverage, qd_score, best)
        self.generations.append(told)
        return told

    def replay(self) -> int:
        """Tells the generations the store has told already, in order, checking that they ask for
        the children they asked for then and give the counts they gave; returns the next one."""
        told = self._told()
        for row in told:
            generation = int(row["generation"])
            children, tasks = self.plan(generation)
            self.record_children(generation, tasks, children)
            replayed = self.tell(generation, children, tasks)
            if (row["evaluations"], row["env_steps"]) != (replayed.evaluations, replayed.env_steps):
                raise MorphcompError(
                    f"{self.store.db_path}: generation {generation} replays differently from how it was stored; "
                    "the store was made by another morphcomp: use a new --out"
                )
        return len(told)

    def elites_to_retrain(self) -> list[tuple[int, Child]]:
        """The ``retrain_top_k`` fittest elites (ties in cell order), as (child id, child)."""
        ranked = sorted(self.archive.elites(), key=lambda elite: -elite[2])
        return [(child_id, child) for _, child_id, _, child in ranked[: self.spec.search.retrain_top_k]]


def _postfix(told: Generation | None, generation: int, generations: int) -> str:
    if told is None:
        return f"generation {generation + 1}/{generations}"
    best = "-" if math.isnan(told.best) else f"{told.best:.3f}"
    return (
        f"generation {generation + 1}/{generations}, {told.env_steps:,} env steps, coverage {told.coverage:.0%}, "
        f"QD-score {told.qd_score:.2f}, best {best}"
    )


def generations_needed(spec: CodesignSpec) -> int:
    """How many generations the budget takes (the GA's shrink as its survivors fall)."""
    settings = spec.search
    if settings.algorithm != "ga":
        return math.ceil(settings.evaluations / settings.batch_size)
    evaluated, generations = min(settings.batch_size, settings.evaluations), 1
    while evaluated < settings.evaluations:
        evaluated += min(
            settings.batch_size - survivor_count(settings, evaluated), settings.evaluations - evaluated
        )
        generations += 1
    return generations


def run_codesign(
    spec: CodesignSpec,
    spec_text: str,
    out_dir: Path,
    *,
    algorithm: str | None = None,
    executor: ExecutorSpec | None = None,
    progress: bool = True,
    worker: Worker = execute,
) -> CodesignResult:
    """Runs (or resumes) a co-design in ``out_dir`` until its budget is trained, then retrains its
    best elites and measures the spec's outcomes of those (``[outcomes] transfer`` re-evaluates
    them in real EvoGym).

    Args:
        spec: the validated spec.
        spec_text: its TOML text, kept in the store.
        out_dir: the co-design's folder; an existing one resumes if its spec (and algorithm) is the same.
        algorithm: overrides the spec's ``codesign.algorithm`` (a folder holds one algorithm's run).
        executor: how to run the batches; default the spec's.
        progress: show a progress bar of children trained.
        worker: the batch worker (tests substitute one that is killed).
    """
    if algorithm is not None:
        spec = dataclasses.replace(spec, search=dataclasses.replace(spec.search, algorithm=algorithm))
    from tqdm import tqdm

    backend = get_backend(spec.study.backend)
    outcomes_executor = executor or spec.study.executor
    executor = training_executor(outcomes_executor, backend)
    state = _Codesign(spec, spec_text, out_dir)
    with state.store as store:
        store.recover_interrupted()
        generation = state.replay()
        total = generations_needed(spec)
        with tqdm(total=spec.search.evaluations, initial=state.search.evaluated, desc=f"codesign {spec.name}",
                  unit="child", disable=not progress, dynamic_ncols=True) as bar:  # fmt: skip
            told = state.generations[-1] if state.generations else None
            while state.search.remaining > 0:
                bar.set_postfix_str(_postfix(told, generation, total))
                children, tasks = state.plan(generation)
                state.record_children(generation, tasks, children)
                train_runs(
                    store, tasks, backend=backend, executor=executor, study_dir=state.out_dir, worker=worker
                )
                told = state.tell(generation, children, tasks)
                state.record_generation(told)
                bar.update(len(children))
                generation += 1
            bar.set_postfix_str(_postfix(told, generation - 1, total))
        retrained = _retrain(
            state,
            backend=backend,
            executor=executor,
            outcomes_executor=outcomes_executor,
            worker=worker,
            write=print if progress else None,
        )
        return CodesignResult(state.generations, state.archive.elites(), retrained)


def _retrain(
    state: _Codesign,
    *,
    backend: Any,
    executor: ExecutorSpec,
    outcomes_executor: ExecutorSpec,
    worker: Worker,
    write: Any,
) -> list[tuple[int, str]]:
    """Retrains the best elites at ``retrain_timesteps`` with ``executor`` and computes the spec's
    outcomes of them with ``outcomes_executor``."""
    spec, store = state.spec, state.store
    chosen = state.elites_to_retrain()
    if not chosen:
        return []
    tasks = [_child_task(spec, child, child_id, state.protocol, retrain=True) for child_id, child in chosen]
    add_planned_runs(store, tasks)
    with store.transaction() as db:
        db.executemany(
            "INSERT OR IGNORE INTO codesign_retrained (rank, child, run_key) VALUES (?, ?, ?)",
            [
                (rank, child_id, task.run_key)
                for rank, ((child_id, _), task) in enumerate(zip(chosen, tasks, strict=True))
            ],
        )
    if write is not None:
        write(
            f"codesign {spec.name}: retraining the best {len(tasks)} elites at {spec.search.retrain_timesteps:,} steps"
        )
    train_runs(store, tasks, backend=backend, executor=executor, study_dir=state.out_dir, worker=worker)
    if spec.study.outcomes.groups:
        run_outcome_stage(
            store,
            spec.study.outcomes,
            schedule=make_executor(outcomes_executor, compute_outcomes).run,
            max_attempts=executor.max_attempts,
            batched=backend.batched,
            write=write or (lambda line: None),
            run_keys={t.run_key for t in tasks},
        )
    return [(child_id, task.run_key) for (child_id, _), task in zip(chosen, tasks, strict=True)]
