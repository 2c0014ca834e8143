"""A co-design's report: ``DIR/report/report.html`` and ``report.md``, with the archive's heatmap of
best fitness over body bin × controller size, the iso-fitness frontier (for each composite bin, the
least control complexity whose elite reaches a given fitness), QD-score, coverage and best fitness
against env steps (beside other co-design folders' with ``compare``), the elites' gallery, the
retrained elites with their EvoGym fitness, and the best elite's GIF in EvoGym."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from morphcomp.dataset.rows import study_frame
from morphcomp.errors import MorphcompError
from morphcomp.fileio import staged_folder
from morphcomp.report.gif import render_gif
from morphcomp.report.page import Page, format_cell
from morphcomp.report.writer import prepare_out_dir, write_pages
from morphcomp.sim.tasks import finish_line_return, task_spec
from morphcomp.studies.store import StudyStore

FRONTIER_QUANTILES = (0.5, 0.75, 0.9)
"""The fitness thresholds of the frontier: these quantiles of the elites' fitness."""
GALLERY_SIZE = 8
RETRAINED_COLUMNS = ["rank", "child", "run_key", "controller", "status", "fitness", "log2_flops"]


def codesign_frames(study_dir: Path) -> dict[str, Any]:
    """What a co-design folder's store holds, as frames: its settings, generations, final elites
    (with each elite's run, controller and log2 FLOPs) and retrained elites (with fitness,
    evogym_fitness where the outcome stage measured it, and finish_line_return where the task ends
    at a finish line: ``sim.tasks.finish_line_return``) and every trained child (its generation
    and fitness, with finish_line_return likewise)."""
    with StudyStore(study_dir) as store:
        identity = json.loads(store.get_meta("spec_json") or "{}")
        if "codesign" not in identity:
            raise MorphcompError(f"{study_dir} is a study, not a co-design: use morphcomp report for it")
        generations = pd.DataFrame(store.query("SELECT * FROM codesign_generations ORDER BY generation"))
        if generations.empty:
            raise MorphcompError(f"{study_dir}: no generation is done yet; run the co-design first")
        elites = pd.DataFrame(store.query(
            "SELECT a.cell, a.child, a.fitness, c.size, c.run_key, r.log2_flops, runs.controller, bodies.body_text, "
            "bodies.grid_json FROM codesign_archive a JOIN codesign_children c USING (child) "
            "JOIN results r ON r.run_key = c.run_key JOIN runs ON runs.run_key = c.run_key "
            "JOIN bodies ON bodies.body_key = runs.body_key WHERE a.generation = ? ORDER BY a.fitness DESC",
            (int(generations["generation"].max()),),
        ))  # fmt: skip
        retrained = pd.DataFrame(store.query(
            "SELECT t.rank, t.child, t.run_key, runs.controller, runs.status, r.fitness, r.log2_flops, "
            "bodies.grid_json FROM codesign_retrained t JOIN runs USING (run_key) "
            "JOIN bodies ON bodies.body_key = runs.body_key LEFT JOIN results r USING (run_key) ORDER BY t.rank"
        ), columns=[*RETRAINED_COLUMNS, "grid_json"])  # fmt: skip
        children = pd.DataFrame(store.query(
            "SELECT c.child, c.generation, r.fitness, bodies.grid_json FROM codesign_children c "
            "JOIN results r USING (run_key) JOIN runs USING (run_key) "
            "JOIN bodies ON bodies.body_key = runs.body_key ORDER BY c.child"
        ), columns=["child", "generation", "fitness", "grid_json"])  # fmt: skip
    task = identity["study"]["tasks"][0]
    for frame in (retrained, children):
        if task_spec(task).success_x is not None:
            frame["finish_line_return"] = [
                finish_line_return(task, np.array(json.loads(grid))) for grid in frame["grid_json"]
            ]
        frame.drop(columns=["grid_json"], inplace=True)
    if not retrained.empty:
        dataset = study_frame(study_dir)
        if "evogym_fitness" in dataset:
            retrained = retrained.merge(dataset[["run_key", "evogym_fitness"]], on="run_key", how="left")
    elites["cell"] = elites["cell"].map(lambda text: tuple(json.loads(text)))
    return {
        "identity": identity,
        "generations": generations,
        "elites": elites,
        "retrained": retrained,
        "children": children,
    }


def frontier(elites: pd.DataFrame, quantiles: tuple[float, ...] = FRONTIER_QUANTILES) -> pd.DataFrame:
    """For each threshold (a quantile of the elites' fitness) and composite bin (the cell's first
    index), the least log2 FLOPs of an elite of that bin whose fitness reaches the threshold."""
    rows = []
    for q in quantiles:
        threshold = float(np.quantile(elites["fitness"], q))
        reached = elites[elites["fitness"] >= threshold]
        for composite_bin, group in reached.groupby(reached["cell"].map(lambda cell: cell[0])):
            rows.append({"threshold": threshold, "quantile": q, "composite_bin": int(composite_bin),
                         "log2_flops": float(group["log2_flops"].min())})  # fmt: skip
    return pd.DataFrame(rows, columns=["threshold", "quantile", "composite_bin", "log2_flops"])


def _heatmap(frames: dict[str, Any]) -> tuple[np.ndarray, list[str], list[str], str]:
    identity, elites = frames["identity"], frames["elites"]
    sizes = [tuple(c) for c in identity["study"]["controllers"]]
    settings = identity["codesign"]
    mean_flops = elites.groupby("size")["log2_flops"].mean()
    size_labels = [
        "x".join(map(str, hidden)) + (f" ({mean_flops[i]:.1f})" if i in mean_flops else "")
        for i, hidden in enumerate(sizes)
    ]
    if settings["descriptors"] == "tradeoff":
        rows = list(range(settings["composite_bins"]))
        labels = [f"bin {k}" for k in rows]
        axis = "composite morphological complexity (quantile bin)"
    else:  # only the body cells that hold an elite: 81 rows would be mostly empty
        rows = sorted({cell[:-1] for cell in elites["cell"]})
        labels = ["".join(map(str, cell)) for cell in rows]
        axis = "metric levels (heterogeneity, connectivity, symmetry, actuators)"
    position = {row: i for i, row in enumerate(rows)}
    grid = np.full((len(rows), len(sizes)), np.nan)
    for cell, fitness in zip(elites["cell"], elites["fitness"], strict=True):
        key = cell[0] if settings["descriptors"] == "tradeoff" else cell[:-1]
        grid[position[key], cell[-1]] = fitness
    return grid, labels, size_labels, axis


def _curves(study_dir: Path, frames: dict[str, Any], compare: list[Path]) -> pd.DataFrame:
    parts = []
    for folder, data in [(study_dir, frames), *((c, codesign_frames(c)) for c in compare)]:
        generations = data["generations"].copy()
        generations["label"] = f"{data['identity']['codesign']['algorithm']} ({Path(folder).name})"
        parts.append(generations)
    return pd.concat(parts, ignore_index=True)


def write_codesign_report(
    study_dir: Path, *, compare: list[Path] | None = None, render_gifs: bool = True
) -> Path:
    """Writes the report of the co-design in ``study_dir`` to ``study_dir/report``; returns its HTML."""
    from morphcomp.plots import save_figure
    from morphcomp.plots.analysis import body_figure
    from morphcomp.plots.codesign import archive_heatmap, frontier_figure, search_curves

    study_dir = Path(study_dir)
    frames = codesign_frames(study_dir)
    identity, elites, retrained = frames["identity"], frames["elites"], frames["retrained"]
    settings, task = identity["codesign"], identity["study"]["tasks"][0]
    out_dir = study_dir / "report"
    notes = prepare_out_dir(out_dir)
    last = frames["generations"].iloc[-1]
    with staged_folder(out_dir, "report") as tmp:
        page = Page(tmp)
        page.heading(1, f"Co-design {identity['study']['name']}: {task}")
        page.paragraph(
            f"{settings['algorithm']} over {settings['descriptors']} descriptors: {int(last['evaluations'])} children "
            f"in {len(frames['generations'])} generations, {int(last['env_steps']):,} env steps; coverage "
            f"{last['coverage']:.0%}, QD-score {last['qd_score']:.3f}, best fitness {format_cell(last['best'])}."
        )
        children = frames["children"]
        if "finish_line_return" in children and not children.empty:
            finished = int((children["fitness"] >= children["finish_line_return"]).sum())
            page.paragraph(
                f"{finished} of {len(children)} children reached {task}'s finish line in training (fitness at or "
                "above their body's finish-line return, below), whose bodies' finish lines span "
                f"{children['finish_line_return'].min():.3f} to {children['finish_line_return'].max():.3f}."
            )
        if notes:
            page.bullets(notes)
        grid, body_labels, size_labels, axis = _heatmap(frames)
        path = save_figure(archive_heatmap(grid, body_labels=body_labels, size_labels=size_labels, body_axis=axis,
                                           title=f"{task}: best fitness per cell"), page.figures / "heatmap.png")[0]  # fmt: skip
        page.heading(2, "The archive")
        page.image(path, "best fitness over body bin × controller size (empty cells blank)")
        if settings["descriptors"] == "tradeoff" and len(elites) >= 2:
            table = frontier(elites)
            page.heading(2, "The iso-fitness frontier")
            path = save_figure(frontier_figure(table, title=f"{task}: least control complexity per fitness"),
                               page.figures / "frontier.png")[0]  # fmt: skip
            page.image(path, "for each composite bin, the least log2 FLOPs of an elite reaching the fitness")
            page.table(["fitness ≥", "composite bin", "least log2 FLOPs"],
                       [[format_cell(r.threshold), str(r.composite_bin), f"{r.log2_flops:.2f}"] for r in table.itertuples()])  # fmt: skip
        page.heading(2, "The search against env steps")
        path = save_figure(
            search_curves(_curves(study_dir, frames, compare or [])), page.figures / "curves.png"
        )[0]
        page.image(path, "coverage, QD-score and best fitness after each generation")
        page.heading(2, "The elites")
        page.table(["fitness", "controller", "log2 FLOPs", "cell", "body"],
                   [[format_cell(r.fitness), r.controller, f"{r.log2_flops:.2f}", str(r.cell), r.body_text]
                    for r in elites.head(20).itertuples()])  # fmt: skip
        for rank, row in enumerate(elites.head(GALLERY_SIZE).itertuples()):
            grid_codes = np.array(json.loads(row.grid_json))
            path = save_figure(body_figure(grid_codes, title=f"{row.fitness:.3f}, {row.controller}"),
                               page.figures / f"elite-{rank}.png")[0]  # fmt: skip
            page.image(path, f"elite {rank + 1}: fitness {row.fitness:.3f}, {row.controller}", width="30%")
        best_key = elites.iloc[0]["run_key"]
        if not retrained.empty:
            page.heading(2, f"Retrained at {settings['retrain_timesteps']:,} steps")
            columns = ["rank", "controller", "status", "fitness", "evogym_fitness", "finish_line_return"]
            columns = [c for c in columns if c in retrained]
            if "finish_line_return" in retrained:
                page.paragraph(
                    f"{task} ends when the robot's centre of mass crosses its finish line, with a bonus. "
                    "An episode that finishes scores its body's finish-line return (set by where the body's "
                    "mass starts) plus its last step's overshoot, however fast it walked: fitness at or "
                    "above it says the robot finished, and differences among finishers are the bodies' starts."
                )

            def cell(value: Any) -> str:  # three decimals: finishers differ in the second
                return f"{value:.3f}" if isinstance(value, float) else str(value)

            page.table(columns, [[cell(row[c]) for c in columns] for row in retrained.to_dict("records")])
            done = retrained.dropna(subset=["fitness"])
            if not done.empty:
                best_key = done.sort_values("fitness", ascending=False).iloc[0]["run_key"]
        if render_gifs:
            reason, caption = render_gif(study_dir, str(best_key), tmp / "best.gif")
            if reason is None:
                page.heading(2, "The best elite in EvoGym")
                page.image(tmp / "best.gif", caption, width="40%")
            else:
                page.paragraph(reason)
        write_pages(page, f"co-design {identity['study']['name']}")
    return out_dir / "report.html"


EXPORTED_TABLES = ("generations", "elites", "retrained")
"""The frames of :func:`codesign_frames` that :func:`export_codesign` writes, each as ``NAME.csv``."""
EVOGYM_GA_ANCHOR = (10.56, 2.6e7)
"""EvoGym's GA on Walker-v0 (shared notes, codesign.md): best reward 10.56 with 100 bodies × 500 PPO
iterations × 512 steps, about 2.6e7 env steps."""


def export_codesign(study_dir: Path, out_dir: Path) -> None:
    """Writes a co-design's ``generations.csv``, ``elites.csv`` (the final archive, without the
    grids that ``body`` spells) and ``retrained.csv`` into ``out_dir``, and ``runs.csv``, every
    child and retrained elite as a dataset row (``morphcomp study export``'s columns)."""
    from morphcomp.dataset.rows import export_dataset
    from morphcomp.fileio import atomic_write_text

    frames = codesign_frames(study_dir)
    frames["elites"] = (
        frames["elites"]
        .drop(columns=["grid_json"])
        .assign(cell=frames["elites"]["cell"].map(lambda cell: "/".join(map(str, cell))))
    )
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    for name in EXPORTED_TABLES:
        atomic_write_text(Path(out_dir) / f"{name}.csv", frames[name].to_csv(index=False))
    export_dataset(study_dir, Path(out_dir) / "runs.csv")


def codesign_comparison(folders: dict[str, Path]) -> str:
    """Markdown tables of exported co-designs (:func:`export_codesign`), one row per label: the
    search's final coverage, QD-score and best fitness at its env steps, then the retrained
    elites, the best one beside EvoGym's GA; and each search's statistics generation by
    generation."""
    summary = [
        "| algorithm | children | generations | search env steps | coverage | QD-score | best fitness "
        "| retrained | retraining env steps | best retrained (fast) | best retrained in EvoGym "
        "| its finish line | env steps in all |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    by_generation = ["| algorithm | generation | children | env steps | coverage | QD-score | best fitness |",
                     "|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip

    def value(number: float) -> str:  # three decimals: Walker-v0's finishers differ in the second
        return f"{number:.3f}" if math.isfinite(number) else "–"

    for label, folder in folders.items():
        generations = pd.read_csv(folder / "generations.csv")
        retrained = pd.read_csv(folder / "retrained.csv")
        runs = pd.read_csv(folder / "runs.csv")
        last = generations.iloc[-1]
        retraining_steps = int(runs.loc[runs["run_key"].isin(retrained["run_key"]), "timesteps"].sum())
        evogym = retrained["evogym_fitness"] if "evogym_fitness" in retrained else pd.Series(dtype=float)
        finish = math.nan
        if "finish_line_return" in retrained and evogym.notna().any():
            finish = float(retrained.loc[evogym.idxmax(), "finish_line_return"])
        summary.append(
            f"| {label} | {int(last['evaluations'])} | {len(generations)} | {int(last['env_steps']):,} "
            f"| {last['coverage']:.1%} | {last['qd_score']:.3f} | {value(last['best'])} | {len(retrained)} "
            f"| {retraining_steps:,} | {value(retrained['fitness'].max())} | {value(evogym.max())} "
            f"| {value(finish)} | {int(last['env_steps']) + retraining_steps:,} |"
        )
        by_generation += [
            f"| {label} | {int(g.generation)} | {int(g.evaluations)} | {int(g.env_steps):,} | {g.coverage:.1%} "
            f"| {g.qd_score:.3f} | {value(g.best)} |"
            for g in generations.itertuples()
        ]
    reward, steps = EVOGYM_GA_ANCHOR
    anchor = (
        f"EvoGym's GA on Walker-v0 reaches {reward} with about {steps / 1e7:.1f}e7 env steps (shared notes, "
        "codesign.md); `best retrained in EvoGym` is the number to set beside it. `its finish line` is "
        "what that elite's body scores by reaching Walker-v0's finish line (`sim.tasks.finish_line_return`): "
        "a return at or above it means the robot finished, and beyond it only the body's starting "
        "position and the last step's overshoot count."
    )
    return "\n".join(summary) + "\n\n" + anchor + "\n\n" + "\n".join(by_generation)
