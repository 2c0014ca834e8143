"""The run folder: what both training backends write, and how evaluation reads it back.

One module owns the contract of ``RUN_DIR``:

- the file names (:data:`RUN_JSON`, the policy files of each format);
- :class:`RunResult`, run.json's schema, and :class:`EvalPoint`, one evaluation;
- :class:`RunRecord`, what training collects, and :func:`build_result`, the one way a result is
  made from it, whichever backend trained;
- :func:`staged_run_folder`, which writes a run into a staging folder and renames it into place
  once complete, so a crash never leaves a half-written run;
- :func:`load_run`, which reads run.json back and checks every field a replay needs.

Files: ``run.json``, ``evals.csv``, ``train_episodes.csv``, ``learning_curve.png``, ``body.json``,
``progress.csv`` (the training log), and the policies: ``policy_best.npz`` / ``policy_final.npz``
(:class:`~morphcomp.training.portable.PortablePolicy`), from every backend, and beside them for
Stable-Baselines3 runs SB3's own ``policy_best.zip`` / ``policy_final.zip``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import platform
import tarfile
import time
from collections.abc import Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from io import BytesIO
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from morphcomp import limits
from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError, first_line
from morphcomp.fileio import atomic_write_text, refuse_links, staged_folder
from morphcomp.training.presets import HELD_OUT, LEGACY_FITNESS_PROTOCOL

if TYPE_CHECKING:
    from morphcomp.training.presets import TrainConfig
    from morphcomp.training.spec import ControllerSpec

RUN_JSON = "run.json"
LEGACY_BACKEND = "evogym"
"""The backend of a run.json without one: runs written before the field were all trained with
Stable-Baselines3 on EvoGym (:mod:`morphcomp.training.sb3`)."""
PROGRESS_CSV = "progress.csv"
SB3_POLICY_FILES = {"best": "policy_best.zip", "final": "policy_final.zip"}
"""The Stable-Baselines3 policy files (``evogym`` runs)."""
PORTABLE_POLICY_FILES = {"best": "policy_best.npz", "final": "policy_final.npz"}
"""The :class:`~morphcomp.training.portable.PortablePolicy` files (every run; a ``fast`` run's only policies)."""
EVAL_SEED_OFFSET = 1_000_000
"""Episode ``k`` of every evaluation of a run with seed ``s`` is reset with ``s + EVAL_SEED_OFFSET + k``."""
HELDOUT_SEED_OFFSET = 2_000_000
"""Held-out episode ``k`` of a run with seed ``s`` is reset with ``s + HELDOUT_SEED_OFFSET + k``: with
at most ``limits.EPISODES`` (10,000) episodes of each kind, and training envs seeded below
``EVAL_SEED_OFFSET``, no held-out seed is a selection or a training seed."""
VERSIONED_PACKAGES = ("morphcomp", "evogym", "stable-baselines3", "torch", "gymnasium", "numpy")
# What replaying a run's policy reads from its run.json.
_REPLAY_KEYS = ("task", "algo", "body", "eval_seed", "settings", "hidden", "obs_dim", "act_dim")


@dataclass(frozen=True, kw_only=True)
class BatchRun:
    """One run to train: a body, a seed and the folder its outputs go to (alone, or in a batch)."""

    body: Body
    seed: int
    out_dir: Path


class EpisodeLike(Protocol):
    """An evaluation episode (:class:`morphcomp.evaluation.replay.Episode`)."""

    total_return: float
    length: int
    unstable: bool


@dataclass(frozen=True, kw_only=True)
class EvalPoint:
    """One evaluation during training: the deterministic episodes played at ``timestep``.

    Args:
        timestep: env steps trained when the evaluation was made.
        returns: each episode's return (every step's reward summed).
        lengths: each episode's length.
        unstable: how many episodes a simulator instability ended.
    """

    timestep: int
    returns: tuple[float, ...]
    lengths: tuple[int, ...]
    unstable: int

    @property
    def mean_return(self) -> float:
        """The evaluation's value: the mean return over its episodes."""
        return float(sum(self.returns) / len(self.returns))

    @classmethod
    def of(cls, timestep: int, episodes: Sequence[EpisodeLike]) -> EvalPoint:
        """The evaluation made of ``episodes`` at ``timestep``."""
        return cls(
            timestep=int(timestep),
            returns=tuple(float(e.total_return) for e in episodes),
            lengths=tuple(int(e.length) for e in episodes),
            unstable=sum(bool(e.unstable) for e in episodes),
        )


@dataclass
class RunRecord:
    """What training collects for a run: evaluations, episodes, the best result, instabilities."""

    evals: list[EvalPoint] = field(default_factory=list)
    episodes: list[tuple[int, float, int, bool]] = field(default_factory=list)
    best: float | None = None
    best_timestep: int | None = None
    eval_time_s: float = 0.0
    unstable_count: int = 0
    eval_unstable_count: int = 0
    progress: list[dict[str, Any]] = field(default_factory=list)
    """The training log's rows, for a trainer that does not write ``progress.csv`` itself (SB3 does)."""

    def add_evaluation(self, point: EvalPoint) -> bool:
        """Records an evaluation; returns whether it is the best so far (its policy is then kept)."""
        self.evals.append(point)
        self.eval_unstable_count += point.unstable
        mean = point.mean_return
        if self.best is None or mean > self.best:
            self.best, self.best_timestep = mean, point.timestep
            return True
        return False


@dataclass(kw_only=True)
class RunResult:
    """The outcome of one training run, as written to ``run.json``.

    Args:
        status: ``done``, or ``failed`` (then ``error`` says why).
        error: the reason of a failure, or None.
        task: EvoGym task id.
        algo: ``ppo``, ``sac`` or ``td3``.
        preset: ``paper`` or ``sane``.
        seed: the training seed.
        eval_seed: episode ``k`` of every evaluation is reset with ``eval_seed + k``.
        body: the body's JSON form, ``{"grid": [[...]]}``.
        body_text: the body as text, e.g. ``33333/30303``.
        body_key: :attr:`Body.key`.
        controller: hidden sizes as text, e.g. ``256x256``.
        hidden: hidden sizes.
        obs_dim: observation size of the real environment.
        act_dim: action size (actuators).
        flops: ``2 * sum(in * out)`` of the actor.
        log2_flops: ``log2(flops)``.
        flops_detailed: ``flops`` plus bias adds and one operation per activation.
        fitness: ``held-out`` protocol: the mean return of the selected (best) policy on the held-out
            episodes (``heldout_seed + k``); ``best-eval``: the best evaluation's mean return
            (EvoGym's convention). None if no evaluation finished.
        best_timestep: when the best evaluation was made.
        final_return: the last evaluation's mean return (made at the end of training).
        timesteps: env steps actually trained (PPO rounds up to whole rollouts of ``n_steps``).
        timesteps_requested: the budget asked for.
        wall_time_s: seconds for the whole run, set-up and evaluations included.
        train_time_s: seconds spent training, evaluations excluded.
        env_steps_per_s: ``timesteps / train_time_s``.
        unstable_count: training episodes ended by a simulator instability.
        eval_unstable_count: evaluation episodes ended by a simulator instability.
        train_episodes: training episodes completed.
        evals: ``(timestep, mean_return)`` of every evaluation.
        hyperparameters: the SB3 constructor arguments used.
        settings: the run settings used (:class:`~morphcomp.training.presets.RunSettings`).
        versions: package versions and the Python version.
        started_at: UTC start time, ISO 8601.
        finished_at: UTC end time, ISO 8601.
        run_dir: where the outputs are.
        backend: where the controller was trained (a :mod:`morphcomp.training.backends` name);
            a run.json without it is an ``evogym`` run.
        sim_padding: fast runs: the batched simulator's array sizes during training, with which
            a re-evaluation in the fast simulator reproduces the fitness bit for bit.
        fitness_protocol: how ``fitness`` was measured (``presets.FITNESS_PROTOCOLS``); a run.json
            without it is ``best-eval``.
        best_eval_return: the best evaluation's mean return, the policy's selection score (the
            paper's fitness); for a run.json without it, ``fitness``.
        heldout_seed: held-out episode ``k`` is reset with ``heldout_seed + k``; None under
            ``best-eval``.
        heldout_returns: each held-out episode's return.
    """

    status: str
    error: str | None
    task: str
    algo: str
    preset: str
    seed: int
    eval_seed: int
    body: dict[str, Any]
    body_text: str
    body_key: str
    controller: str
    hidden: list[int]
    obs_dim: int
    act_dim: int
    flops: int
    log2_flops: float
    flops_detailed: int
    fitness: float | None
    best_timestep: int | None
    final_return: float | None
    timesteps: int
    timesteps_requested: int
    wall_time_s: float
    train_time_s: float
    env_steps_per_s: float
    unstable_count: int
    eval_unstable_count: int
    train_episodes: int
    evals: list[tuple[int, float]] = field(default_factory=list)
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=dict)
    started_at: str = ""
    finished_at: str = ""
    run_dir: str = ""
    backend: str = LEGACY_BACKEND
    sim_padding: dict[str, int] | None = None
    fitness_protocol: str = LEGACY_FITNESS_PROTOCOL
    best_eval_return: float | None = None
    heldout_seed: int | None = None
    heldout_returns: list[float] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """A JSON-serialisable dict (evals as lists of two)."""
        data = dataclasses.asdict(self)
        data["evals"] = [[int(t), float(r)] for t, r in self.evals]
        return data

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RunResult:
        """Reads the dict :meth:`to_json` wrote (e.g. a run.json)."""
        names = {f.name for f in dataclasses.fields(cls)}
        values = {key: value for key, value in data.items() if key in names}
        values["evals"] = [(int(t), float(r)) for t, r in values.get("evals", [])]
        return cls(**values)


def package_versions(*extra: str) -> dict[str, str]:
    """The versions of the packages a run depends on (and of ``extra`` ones), and Python's."""
    versions = {"python": platform.python_version()}
    for name in (*VERSIONED_PACKAGES, *extra):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def utc_now() -> str:
    """The current UTC time, ISO 8601, to the second."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def jsonable(value: Any) -> Any:
    """A hyperparameter as JSON: numbers, strings, bools and None as they are, else its text."""
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    return str(value)


def check_seed(seed: Any) -> None:
    """Refuses a seed that is not an integer in NumPy's legacy seed range, which SB3 sets (32 bits)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise MorphcompError(
            f"seed must be a non-negative integer below 2**32 (NumPy's seed range), got {seed!r}"
        )


def build_result(
    *,
    record: RunRecord,
    status: str,
    error: str | None,
    task: str,
    config: TrainConfig,
    spec: ControllerSpec,
    body: Body,
    seed: int,
    obs_dim: int,
    act_dim: int,
    timesteps: int,
    train_time_s: float,
    started: float,
    started_at: str,
    run_dir: Path,
    backend: str,
    squash_output: bool,
    versions: dict[str, str],
    sim_padding: dict[str, int] | None = None,
    heldout: EvalPoint | None = None,
) -> RunResult:
    """run.json's content for a run that ``record`` describes; ``started`` is its perf_counter start.

    ``heldout`` is the selected policy's held-out evaluation (``held-out`` protocol; None where the
    run failed before it), whose mean return is then the fitness.
    """
    from morphcomp.training.spec import flops, flops_detailed, log2_flops

    protocol = config.settings.fitness_protocol
    held_out = None if heldout is None else heldout.mean_return
    fitness = held_out if protocol == HELD_OUT else record.best

    result = RunResult(
        status=status,
        error=error,
        task=task,
        algo=config.algo,
        preset=config.preset,
        seed=seed,
        eval_seed=seed + EVAL_SEED_OFFSET,
        body=body.to_json(),
        body_text=body.text,
        body_key=body.key,
        controller=spec.name,
        hidden=list(spec.hidden),
        obs_dim=obs_dim,
        act_dim=act_dim,
        flops=flops(obs_dim, act_dim, spec.hidden),
        log2_flops=log2_flops(obs_dim, act_dim, spec.hidden),
        flops_detailed=flops_detailed(obs_dim, act_dim, spec.hidden, squash_output=squash_output),
        fitness=fitness,
        best_timestep=record.best_timestep,
        final_return=record.evals[-1].mean_return if status == "done" and record.evals else None,
        timesteps=timesteps,
        timesteps_requested=config.settings.timesteps,
        wall_time_s=0.0,
        train_time_s=train_time_s,
        env_steps_per_s=timesteps / train_time_s,
        unstable_count=record.unstable_count,
        eval_unstable_count=record.eval_unstable_count,
        train_episodes=len(record.episodes),
        evals=[(e.timestep, e.mean_return) for e in record.evals],
        hyperparameters={key: jsonable(value) for key, value in config.hyperparameters.items()},
        settings=dataclasses.asdict(config.settings),
        versions=versions,
        started_at=started_at,
        run_dir=str(run_dir),
        backend=backend,
        sim_padding=sim_padding,
        fitness_protocol=protocol,
        best_eval_return=record.best,
        heldout_seed=seed + HELDOUT_SEED_OFFSET if protocol == HELD_OUT else None,
        heldout_returns=[] if heldout is None else list(heldout.returns),
    )
    result.finished_at = utc_now()
    result.wall_time_s = time.perf_counter() - started
    return result


def check_out_dir(out_dir: Path) -> None:
    """Refuses a run folder that exists and is not an empty directory."""
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise MorphcompError(f"{out_dir} already exists and is not empty: remove it or choose another --out")


def staged_run_folder(out_dir: Path) -> AbstractContextManager[Path]:
    """A staging folder beside ``out_dir`` to write a run into, renamed to ``out_dir`` on success
    (:func:`morphcomp.fileio.staged_folder`); on an exception ``out_dir`` stays empty or absent."""
    return staged_folder(Path(out_dir), "run")


def _write_csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    atomic_write_text(path, buffer.getvalue())


def _floats(values: Sequence[float]) -> str:
    # repr keeps every digit, so a re-evaluation can be compared exactly.
    return ";".join(repr(float(value)) for value in values)


def _learning_curve(path: Path, record: RunRecord, result: RunResult, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from morphcomp.plots import save_figure

    figure, axes = plt.subplots(figsize=(7, 4))
    if record.episodes:
        axes.plot(
            [e[0] for e in record.episodes],
            [e[1] for e in record.episodes],
            ".",
            color="0.7",
            markersize=5,
            label="training episode return",
        )
    if record.evals:
        axes.plot(
            [e.timestep for e in record.evals],
            [e.mean_return for e in record.evals],
            "o-",
            color="tab:blue",
            label="evaluation (deterministic)",
        )
        held_out = result.fitness_protocol == HELD_OUT
        axes.plot(
            [record.best_timestep],
            [record.best],
            "*",
            color="tab:red",
            markersize=14,
            label="best evaluation (selects the policy)" if held_out else "best = fitness",
        )
        if held_out and result.fitness is not None:
            axes.plot(
                [record.best_timestep],
                [result.fitness],
                "D",
                color="black",
                markersize=8,
                label=f"fitness: held-out ({len(result.heldout_returns)} episodes)",
            )
    axes.set_xlabel("env steps")
    axes.set_ylabel("episode return")
    axes.set_title(title, fontsize=9)
    axes.grid(alpha=0.3)
    if record.episodes or record.evals:
        axes.legend(fontsize=8)
    save_figure(figure, path, formats=("png",))
    plt.close(figure)


def write_run_outputs(work_dir: Path, result: RunResult, record: RunRecord) -> None:
    """Writes the run's tables, learning curve, body and run.json into ``work_dir``."""
    _write_csv(
        work_dir / "evals.csv",
        ["timestep", "mean_return", "returns", "lengths", "unstable_episodes"],
        [
            [e.timestep, repr(e.mean_return), _floats(e.returns), ";".join(map(str, e.lengths)), e.unstable]
            for e in record.evals
        ],
    )
    _write_csv(
        work_dir / "train_episodes.csv",
        ["timestep", "return", "length", "unstable"],
        [[t, repr(r), n, int(u)] for t, r, n, u in record.episodes],
    )
    title = f"{result.task}  {result.algo}/{result.preset}  {result.controller}  body {result.body_text}"
    _learning_curve(work_dir / "learning_curve.png", record, result, title)
    if record.progress:
        header = list(record.progress[0])
        _write_csv(work_dir / PROGRESS_CSV, header, [[row[key] for key in header] for row in record.progress])
    atomic_write_text(work_dir / "body.json", json.dumps(result.body) + "\n")
    atomic_write_text(work_dir / RUN_JSON, json.dumps(result.to_json(), indent=2) + "\n")


def load_run(run_dir: Path) -> dict[str, Any]:
    """Reads ``run_dir/run.json``, or raises MorphcompError naming what is missing or malformed.

    Every field a replay reads is checked here (types and ranges), so that a hand-edited or
    corrupt run.json is one clear line, not an error deep inside the simulator or SB3.
    """
    path = Path(run_dir) / RUN_JSON
    if not path.is_file():
        raise MorphcompError(
            f"{run_dir}: not a run directory (no {RUN_JSON}); train one with morphcomp train"
        )
    try:
        run = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        reason = "nested too deeply" if isinstance(err, RecursionError) else first_line(err)
        raise MorphcompError(f"{path}: unreadable run.json ({reason}); train the run again") from None
    if not isinstance(run, dict):
        raise MorphcompError(f"{path}: run.json holds no JSON object; train the run again")
    missing = [key for key in _REPLAY_KEYS if key not in run]
    if "settings" in run and not (isinstance(run["settings"], dict) and "rescale_actions" in run["settings"]):
        missing.append("settings.rescale_actions")
    if missing:
        raise MorphcompError(
            f"{path}: run.json lacks {', '.join(missing)}, needed to replay the policy; "
            "it was not written by morphcomp train (train the run again)"
        )
    if not isinstance(run_backend(run), str):
        raise MorphcompError(
            f"{path}: run.json's backend {run['backend']!r} is not a name; train the run again"
        )
    _check_replay_fields(path, run)
    return run


def selection_episodes(run: dict[str, Any]) -> tuple[int, int]:
    """(first reset seed, count) of the evaluation episodes of a run read by :func:`load_run`: each
    evaluation during training played them, and the best one selected the policy."""
    return run["eval_seed"], run["settings"].get("eval_episodes", 1)


def fitness_episodes(run: dict[str, Any]) -> tuple[int, int]:
    """(first reset seed, count) of the episodes a run read by :func:`load_run` measured its
    ``fitness`` on with its ``best`` policy: the held-out ones, or under ``best-eval`` the
    selection's."""
    if run.get("fitness_protocol", LEGACY_FITNESS_PROTOCOL) == HELD_OUT:
        return run["heldout_seed"], run["settings"]["heldout_episodes"]
    return selection_episodes(run)


def run_backend(run: dict[str, Any]) -> str:
    """The backend a run read by :func:`load_run` was trained on (:data:`LEGACY_BACKEND` for runs
    that predate the field)."""
    return run.get("backend", LEGACY_BACKEND)


def _check_replay_fields(path: Path, run: dict[str, Any]) -> None:
    from morphcomp.training.presets import ALGOS
    from morphcomp.training.spec import validate_hidden

    def refuse(what: str) -> MorphcompError:
        return MorphcompError(
            f"{path}: run.json's {what}: the file was edited or is corrupt; train the run again"
        )

    def is_int(value: Any) -> bool:
        return isinstance(value, int) and not isinstance(value, bool)

    if not isinstance(run["task"], str):
        raise refuse(f"task {run['task']!r} is not a task id")
    if run["algo"] not in ALGOS:
        raise refuse(f"algo {run['algo']!r} is none of {', '.join(ALGOS)}")
    if not (is_int(run["eval_seed"]) and 0 <= run["eval_seed"] < 2**32):
        raise refuse(f"eval_seed {run['eval_seed']!r} is not an integer in [0, 2**32)")
    for key in ("obs_dim", "act_dim"):
        if not (is_int(run[key]) and run[key] >= 1):
            raise refuse(f"{key} {run[key]!r} is not a positive integer")
    for key in ("fitness", "final_return"):
        value = run.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise refuse(f"{key} {str(value)[:40]!r} is not a number")
    from morphcomp.training.presets import FITNESS_PROTOCOLS

    protocol = run.get("fitness_protocol", LEGACY_FITNESS_PROTOCOL)
    if protocol not in FITNESS_PROTOCOLS:
        raise refuse(f"fitness_protocol {str(protocol)[:40]!r} is none of {', '.join(FITNESS_PROTOCOLS)}")
    counts = ["eval_episodes", "heldout_episodes"] if protocol == HELD_OUT else ["eval_episodes"]
    for key in counts:
        count = run["settings"].get(key, 1)
        if is_int(count):  # a count over the limit gets its line, which names the variable that raises it
            limits.EPISODES.check(count, f"{path}: run.json's settings.{key}")
        if not (is_int(count) and 1 <= count <= limits.EPISODES.value):
            raise refuse(
                f"settings.{key} {str(count)[:40]!r} is not a whole number in [1, {limits.EPISODES.value}]"
            )
    if protocol == HELD_OUT and not (is_int(run.get("heldout_seed")) and 0 <= run["heldout_seed"] < 2**32):
        raise refuse(f"heldout_seed {str(run.get('heldout_seed'))[:40]!r} is not an integer in [0, 2**32)")
    if not isinstance(run["settings"]["rescale_actions"], bool):
        raise refuse(f"settings.rescale_actions {run['settings']['rescale_actions']!r} is not true or false")
    hidden = run["hidden"]
    if not (isinstance(hidden, list) and all(is_int(h) for h in hidden)):
        raise refuse(f"hidden {hidden!r} is not a list of layer sizes")
    try:
        validate_hidden(hidden)
        Body.from_json(run["body"])
    except MorphcompError as err:
        raise refuse(str(err)) from None


def pack_run_dir(run_dir: Path) -> bytes:
    """The files of a run folder as an uncompressed tar (policies are already zip-compressed).

    Raises:
        LinkRefused: the folder holds a symbolic link, which the tar would carry to the worker.
    """
    refuse_links(run_dir)
    buffer = BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:") as tar:
        for path in sorted(Path(run_dir).rglob("*")):
            if path.is_file():
                tar.add(path, arcname=str(path.relative_to(run_dir)))
    return buffer.getvalue()
