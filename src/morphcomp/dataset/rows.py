"""A study's dataset as its store holds it: one record per done run (the run's spec, body, metrics,
control complexity and fitness), its outcome columns, and the learning curves, read from
``study.sqlite`` (:func:`study_frame`, :func:`load_eval_curves`) and written by ``morphcomp study
export`` (:func:`export_dataset`, :func:`export_curves`). :mod:`morphcomp.dataset.validated`
checks these rows into the :class:`~morphcomp.dataset.validated.Dataset` every analysis reads.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from morphcomp.bodies.metrics import METRIC_NAMES
from morphcomp.errors import MorphcompError, first_line
from morphcomp.fileio import atomic_write_bytes
from morphcomp.studies.schema import stored_json
from morphcomp.studies.store import StudyStore
from morphcomp.training.presets import FITNESS_PROTOCOLS, LEGACY_FITNESS_PROTOCOL


def load_spec_text(study_dir: Path) -> str:
    """The TOML text of the spec the study was started with."""
    with StudyStore(study_dir) as store:
        text = store.get_meta("spec_text")
    if text is None:
        raise MorphcompError(f"{study_dir}: the study has no spec recorded")
    return text


def dataset_records(store: StudyStore) -> list[dict[str, Any]]:
    """The dataset of docs/architecture.md: one flat record per done run.

    Raises:
        MorphcompError: a run's stored metrics or result are not what the store writes; one line.
    """
    records = []
    for row in store.done_rows():
        try:
            records.append(_dataset_record(store, row))
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as err:
            raise MorphcompError(
                f"{store.db_path}: run {row['run_key']!r:.80}'s stored metrics or result lack what the "
                f"dataset needs ({type(err).__name__}: {first_line(err):.80}); restore the store from a backup"
            ) from None
    return records


def _dataset_record(store: StudyStore, row: dict[str, Any]) -> dict[str, Any]:
    where = f"run {row['run_key']!r:.80}'s"
    metrics = stored_json(store, row["metrics_json"], f"{where} metrics_json")
    cell = stored_json(store, row["cell_json"], f"{where} cell_json") if row["cell_json"] else None
    result = stored_json(store, row["result_json"], f"{where} result_json")
    record: dict[str, Any] = {
        "run_key": row["run_key"],
        "task": row["task"],
        "algo": row["algo"],
        "preset": result.get("preset"),
        "controller": row["controller"],
        "seed": row["seed"],
        "timesteps": row["timesteps"],
        "body_key": row["body_key"],
        "body": row["body_text"],
    }
    for name in METRIC_NAMES:
        record[name] = metrics[name]
    for name in METRIC_NAMES:
        record[f"{name}_norm"] = metrics["normalized"][name]
    record["composite"] = metrics["composite"]
    for i, name in enumerate(METRIC_NAMES):
        record[f"{name}_level"] = None if cell is None else cell[i]
    for name in ("obs_dim", "act_dim", "flops", "log2_flops", "fitness", "final_return"):
        record[name] = row[name]
    # A result stored before protocols existed is best-eval: its fitness is the best evaluation.
    record["best_eval_return"] = result.get("best_eval_return", row["fitness"])
    record["fitness_protocol"] = result.get("fitness_protocol", LEGACY_FITNESS_PROTOCOL)
    if record["fitness_protocol"] not in FITNESS_PROTOCOLS:
        raise ValueError(
            f"fitness_protocol {record['fitness_protocol']!r:.40} is none of {FITNESS_PROTOCOLS}"
        )
    if not isinstance(record["preset"], str | None):
        raise TypeError(f"preset {record['preset']!r:.40} is not a name")
    numeric = [
        *METRIC_NAMES,
        *(f"{m}_norm" for m in METRIC_NAMES),
        "composite",
        *(f"{m}_level" for m in METRIC_NAMES),
        "best_eval_return",
    ]
    for name in numeric:
        value = record[name]
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise TypeError(f"{name} {value!r:.40} is not a number")
    return record


def outcome_records(store: StudyStore) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """The outcome columns of each done run (keyed by run_key), and every such column in order.

    A group's columns are its values' keys (docs/outcomes.md), then ``<group>_error``: empty where
    the group was computed, the reason where it failed (its values are then missing). A group no
    run has gives no columns, so a study without outcomes exports exactly :func:`dataset_columns`.
    """
    by_run: dict[str, dict[str, Any]] = {}
    columns: dict[str, list[str]] = {}
    for row in store.outcome_rows():
        group = row["outcome_group"]
        names = columns.setdefault(group, [])
        record = by_run.setdefault(row["run_key"], {})
        if row["values_json"] is not None:
            values = stored_json(store, row["values_json"], f"run {row['run_key']!r:.80}'s {group} outcomes")
            if not isinstance(values, dict) or not all(
                v is None or isinstance(v, int | float | str) for v in values.values()
            ):
                raise MorphcompError(
                    f"{store.db_path}: run {row['run_key']!r:.80}'s {group} outcomes are not a table of "
                    "plain values; the store was edited or is damaged: restore it from a backup"
                )
            names += [name for name in values if name not in names]
            record.update({k: math.nan if v is None else v for k, v in values.items()})
        record[f"{group}_error"] = row["error"] or ""
    ordered = [name for group in sorted(columns) for name in (*columns[group], f"{group}_error")]
    return by_run, ordered


def study_frame(study_dir: Path):
    """The study's rows as a pandas DataFrame (columns of docs/architecture.md), with the
    outcome columns of docs/outcomes.md where the study computed outcomes."""
    import pandas as pd

    with StudyStore(study_dir) as store:
        records = dataset_records(store)
        outcomes, outcome_columns = outcome_records(store)
    for record in records:
        record.update(outcomes.get(record["run_key"], {}))
    return pd.DataFrame.from_records(records, columns=dataset_columns(outcome_columns))


def dataset_columns(outcome_columns: Sequence[str] = ()) -> list[str]:
    """Column order of the exported dataset, then ``outcome_columns`` (see :func:`outcome_records`)."""
    return [
        "run_key", "task", "algo", "preset", "controller", "seed", "timesteps", "body_key", "body",
        *METRIC_NAMES, *(f"{m}_norm" for m in METRIC_NAMES), "composite",
        *(f"{m}_level" for m in METRIC_NAMES),
        "obs_dim", "act_dim", "flops", "log2_flops", "fitness", "final_return", "best_eval_return",
        "fitness_protocol", *outcome_columns,
    ]  # fmt: skip


def load_eval_curves(study_dir: Path):
    """Evaluation curves of done runs: run_key, task, controller, body_key, seed, timestep, mean_return."""
    import pandas as pd

    with StudyStore(study_dir) as store:
        rows = store.eval_rows()
    return pd.DataFrame.from_records(
        rows, columns=["run_key", "task", "controller", "body_key", "seed", "timestep", "mean_return"]
    )


def export_dataset(study_dir: Path, out: Path) -> int:
    """Writes the dataset (one row per done run) as CSV or Parquet, atomically; returns the rows."""
    out = Path(out)
    if out.suffix not in (".csv", ".parquet"):
        raise MorphcompError(f"cannot export to {out.name}: use a .csv or .parquet file name")
    frame = study_frame(Path(study_dir))
    buffer = io.BytesIO()
    if out.suffix == ".csv":
        frame.to_csv(buffer, index=False)
    else:
        frame.to_parquet(buffer, index=False)
    _write_atomically(out, buffer.getvalue())
    return len(frame)


def export_curves(study_dir: Path, out: Path) -> int:
    """Writes the done runs' learning curves (``run_key``, ``task``, ``controller``, ``body_key``,
    ``seed``, ``timestep``, ``mean_return``) as CSV, atomically; returns the points written."""
    out = Path(out)
    if out.suffix != ".csv":
        raise MorphcompError(f"cannot export learning curves to {out.name}: use a .csv file name")
    frame = load_eval_curves(Path(study_dir))
    _write_atomically(out, frame.to_csv(index=False).encode())
    return len(frame)


def _write_atomically(out: Path, data: bytes) -> None:
    try:
        atomic_write_bytes(out, data)
    except OSError as err:
        raise MorphcompError(f"cannot write {out}: {err.strerror}") from None
