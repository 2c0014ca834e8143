"""Runs the published studies (issue 15's four, issue 28's) and co-design (issue 30's) and publishes
their results in ``results/``.

    python scripts/publish_results.py run      [--studies DIR]   # run or resume every study, then publish
    python scripts/publish_results.py run      --study NAME      # run or resume that one only (repeatable)
    python scripts/publish_results.py run      --study codesign-walker   # the co-design, three algorithms
    python scripts/publish_results.py publish  [--studies DIR]   # export, report and write README.md
    python scripts/publish_results.py check                      # README.md against fresh analyses

``run`` is resumable: stop it at any moment and run it again (each study resumes from its store and
its batches from their last checkpoint). Each start and stop of a study is appended to
``DIR/segments.jsonl`` with the machine it ran on, which ``publish`` merges into ``results/``'s.

``publish`` exports the runs and learning curves of each study DIR holds as CSV, writes the reports
(Markdown and PNG figures) of the reproduction and the control sweep, keeps the published CSVs of a
study DIR does not hold, and then writes ``results/README.md``. Every table in the README is the
printed output of the ``morphcomp analyze`` command shown above it, run on the published CSVs, so
anyone can reproduce it; ``check`` re-runs those commands and fails if any output differs. An
analysis of a study not published yet is left out until it is.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import re
import shlex
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
STUDIES = (
    "reproduction",
    "reproduction-paper-preset",
    "reproduction-seeds",
    "control-sweep",
    "seeds-other-tasks",
    "control-sweep-obstacle",
    "control-sweep-bidirectional",
    "reproduction-bidirectional",
    "paper-budget-walker",
)
"""The specs in studies/ that make up the published results, in the order ``run`` runs them: issue
15's four, then issue 28's (held-out fitness), which join results/ as each is done."""
REPORT_STUDIES = ("reproduction", "control-sweep")
"""The studies whose report (Markdown and PNG figures) is published: issue 15's two studies. The
others are read through the README's analyses; their reports, like the reports' SVG copies and the
studies' GIFs (about 0.8 MB a task), would take results/ past :data:`SIZE_LIMIT_BYTES`
(``morphcomp report`` on their study folders draws them)."""
CODESIGN = "codesign-walker"
"""Issue 30's published co-design: ``studies/codesign-walker.toml``, once per algorithm, each in its
own folder (:func:`codesign_folder`), published in ``results/codesign/``."""
CODESIGN_ALGORITHMS = ("map-elites", "ga", "random")
CODESIGN_RESULTS = "codesign"
SIZE_LIMIT_BYTES = 8_000_000
"""results/ stays a small download beside the code: the CSVs its tables are computed from, the
figures people look at, one GIF (the co-design's best elite)."""
SEGMENTS = "segments.jsonl"
PROVENANCE = "provenance.json"
COMMAND_PROMPT = "$ "


def _morphcomp(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "morphcomp", *args], cwd=cwd, capture_output=True, text=True, check=False
    )


def _machine() -> dict[str, object]:
    """The machine facts a reader needs to compare wall times: CPU model, cores, memory."""
    model = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        found = re.search(r"^model name\s*:\s*(.+)$", cpuinfo.read_text(), re.MULTILINE)
        model = found.group(1).strip() if found else model
    memory_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return {"cpu": model, "cores": os.cpu_count(), "memory_gib": round(memory_gib, 1)}


def _commit() -> str:
    found = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True)
    return found.stdout.strip() or "unknown"


def _log_segment(studies_dir: Path, record: dict[str, object]) -> None:
    with (studies_dir / SEGMENTS).open("a") as log:
        log.write(json.dumps(record) + "\n")
        log.flush()
        os.fsync(log.fileno())


def codesign_folder(algorithm: str) -> str:
    """The folder of the published co-design's run with ``algorithm``."""
    return CODESIGN if algorithm == CODESIGN_ALGORITHMS[0] else f"{CODESIGN}-{algorithm}"


def _run_logged(studies_dir: Path, name: str, command: list[str]) -> int:
    """Runs ``command`` (a study or a co-design), logging its start and stop in segments.jsonl."""
    start = {"study": name, "started": time.time(), "commit": _commit(), **_machine()}
    _log_segment(studies_dir, {**start, "event": "start"})
    study = subprocess.Popen([sys.executable, "-m", "morphcomp", *command])
    try:
        status = study.wait()
    except KeyboardInterrupt:  # the study got the same SIGINT: let it finish its own stop
        status = study.wait()
    _log_segment(studies_dir, {**start, "event": "stop", "stopped": time.time(), "returncode": status})
    if status != 0:
        print(f"study {name} stopped with exit status {status}; run the same command again to resume")
    return status


def run_studies(studies_dir: Path, names: tuple[str, ...] = (*STUDIES, CODESIGN)) -> int:
    """Runs or resumes the studies ``names`` (default every one of :data:`STUDIES`, then the
    co-design with each of :data:`CODESIGN_ALGORITHMS`), in that order; returns the first non-zero
    exit status."""
    studies_dir.mkdir(parents=True, exist_ok=True)
    # A shell that starts a command in the background without job control makes it ignore SIGINT,
    # and its children with it; SIGINT is how this driver and its studies stop cleanly.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    commands = [
        (name, ["study", "run", str(REPO / "studies" / f"{name}.toml"), "--out", str(studies_dir / name)])
        for name in STUDIES
        if name in names
    ]
    if CODESIGN in names:
        spec = str(REPO / "studies" / f"{CODESIGN}.toml")
        commands += [
            (
                folder,
                [
                    "codesign",
                    spec,
                    "--out",
                    str(studies_dir / folder),
                    "--algorithm",
                    algorithm,
                    "--no-report",
                ],
            )
            for algorithm in CODESIGN_ALGORITHMS
            if (folder := codesign_folder(algorithm))
        ]
    for name, command in commands:
        if (status := _run_logged(studies_dir, name, command)) != 0:
            return status
    return 0


# --------------------------------------------------------------------------------------------------
# Export


def _study_clocks(study_dir: Path) -> dict[str, object]:
    """Training wall time per batch, read from the study's store: the longest clock of its runs (a
    batch's clock is kept in its checkpoints, so work lost to a kill is not in it; where a retry
    trained some of its runs in a second batch, only the longer batch counts). A study's batch is a
    task × controller; a co-design's is that within one generation, or its retraining. And the
    outcome stage's time summed over runs (its runs may overlap on two workers, so it is no wall
    time)."""
    store = sqlite3.connect(f"file:{study_dir / 'study.sqlite'}?mode=ro", uri=True)
    try:
        codesign = store.execute("SELECT 1 FROM sqlite_master WHERE name = 'codesign_children'").fetchone()
        generation = "c.generation" if codesign else "NULL"
        children = "LEFT JOIN codesign_children c USING (run_key) " if codesign else ""
        batches = store.execute(
            "SELECT r.task, r.controller, COUNT(*), COALESCE(MAX(s.wall_time_s), 0), SUM(s.timesteps) FROM runs r "
            f"JOIN results s USING (run_key) {children}WHERE r.status = 'done' "
            f"GROUP BY r.task, r.controller, r.algo, {generation}"
        ).fetchall()
        outcome_s = store.execute("SELECT COALESCE(SUM(wall_time_s), 0) FROM outcomes").fetchone()[0]
        counts = dict(store.execute("SELECT status, COUNT(*) FROM runs GROUP BY status").fetchall())
    finally:
        store.close()
    return {
        "runs": counts,
        "batches": [
            {"task": t, "controller": c, "runs": n, "wall_s": w, "env_steps": steps}
            for t, c, n, w, steps in batches
        ],
        "training_s": sum(w for *_, w, _ in batches),
        "outcomes_s": outcome_s,
    }


def publish_study(
    study_dir: Path, out: Path, *, report: bool, replicates: Path | None = None
) -> dict[str, object]:
    """Exports one finished study into ``out``: runs.csv, curves.csv and, if ``report``, report/ with
    report.md and its PNG figures (no GIF, no HTML, no SVG), its seed-noise ceiling from
    ``replicates`` where given; returns its clocks (:func:`_study_clocks`)."""
    clocks = _study_clocks(study_dir)
    if set(clocks["runs"]) != {"done"}:  # type: ignore[arg-type]
        raise SystemExit(f"{study_dir}: not finished ({clocks['runs']}); run `run` again to finish it")
    out.mkdir(parents=True, exist_ok=True)
    exported = _morphcomp(
        "study", "export", str(study_dir), "--out", str(out / "runs.csv"), "--curves", str(out / "curves.csv"),
        cwd=REPO,
    )  # fmt: skip
    steps = [exported]
    if report:
        noise = [] if replicates is None else ["--replicates", str(replicates)]
        steps.append(
            _morphcomp("report", str(study_dir), "--out", str(out / "report"), "--no-gif", *noise, cwd=REPO)
        )
    for step in steps:
        if step.returncode != 0:
            raise SystemExit(f"{' '.join(map(str, step.args[2:]))} failed: {step.stderr.strip()}")
    if report:
        # The HTML embeds the PNGs again, and report.md links the PNGs, not their SVG copies.
        for copy in [out / "report" / "report.html", *(out / "report").rglob("*.svg")]:
            copy.unlink(missing_ok=True)
    return clocks


def published_studies(results_dir: Path) -> list[str]:
    """The studies of :data:`STUDIES` that ``results_dir`` holds (their runs.csv), in that order."""
    return [name for name in STUDIES if (results_dir / name / "runs.csv").exists()]


def _merge_segments(studies_dir: Path, results_dir: Path) -> None:
    """Appends to ``results_dir``'s segments.jsonl the segments of ``studies_dir`` it lacks: a study
    folder's log holds the segments of its own machines, the published one every machine's."""
    published = results_dir / SEGMENTS
    kept = published.read_text().splitlines() if published.exists() else []
    new = (studies_dir / SEGMENTS).read_text().splitlines() if (studies_dir / SEGMENTS).exists() else []
    seen = set(kept)
    merged = kept + [line for line in new if line not in seen]
    if merged:
        published.write_text("\n".join(merged) + "\n")


def _stored_codesigns(studies_dir: Path) -> list[str]:
    folders = map(codesign_folder, CODESIGN_ALGORITHMS)
    return [folder for folder in folders if (studies_dir / folder / "study.sqlite").exists()]


def _codesign_unfinished(folder: Path) -> str | None:
    """Why the co-design in ``folder`` is not finished (its budget, its retrained elites), or None."""
    from morphcomp.report.codesign import codesign_frames

    frames = codesign_frames(folder)
    settings = frames["identity"]["codesign"]
    trained = int(frames["generations"]["evaluations"].iloc[-1])
    if trained < settings["evaluations"]:
        return f"{trained} of {settings['evaluations']} children trained"
    retrained = frames["retrained"]
    if len(retrained) < min(settings["retrain_top_k"], len(frames["elites"])) or set(retrained["status"]) - {
        "done"
    }:
        return "its best elites are not all retrained"
    if "evogym_fitness" in retrained and retrained["evogym_fitness"].isna().any():
        return "its retrained elites are not all re-evaluated in EvoGym"
    return None


def publish_codesign(studies_dir: Path, out: Path) -> dict[str, object]:
    """Exports each finished run of the co-design that ``studies_dir`` holds into ``out/FOLDER``
    (``report.codesign.export_codesign``), and, with the MAP-Elites run there, its report beside
    the others' curves into ``out/report`` (Markdown, PNG figures and the best elite's GIF); returns
    the runs' clocks. A run ``studies_dir`` does not hold keeps its published export."""
    from morphcomp.report.codesign import export_codesign, write_codesign_report

    folders = _stored_codesigns(studies_dir)
    unfinished = {f: why for f in folders if (why := _codesign_unfinished(studies_dir / f)) is not None}
    if unfinished:
        raise SystemExit(f"co-design not finished: {unfinished}; run `run --study {CODESIGN}` again")
    for folder in folders:
        export_codesign(studies_dir / folder, out / folder)
    if CODESIGN in folders:
        drawn = studies_dir / CODESIGN / "report"
        had_report = drawn.exists()
        others = [studies_dir / f for f in folders if f != CODESIGN]
        write_codesign_report(studies_dir / CODESIGN, compare=others)
        shutil.rmtree(out / "report", ignore_errors=True)
        (out / "report" / "figures").mkdir(parents=True)
        for name in ["report.md", *(p.name for p in drawn.glob("*.gif"))]:
            shutil.copyfile(drawn / name, out / "report" / name)
        for figure in (drawn / "figures").glob("*.png"):
            shutil.copyfile(figure, out / "report" / "figures" / figure.name)
        if not had_report:
            shutil.rmtree(drawn)
    return {folder: _study_clocks(studies_dir / folder) for folder in folders}


def publish(studies_dir: Path, results_dir: Path) -> None:
    """Exports every study of :data:`STUDIES` that ``studies_dir`` holds into ``results_dir`` and
    writes its README.md. A study without a folder there keeps its published export (a study's store
    outlives its machine only as study-runs/ keeps it), and one never published is left out until
    it is done."""
    stored = [name for name in STUDIES if (studies_dir / name / "study.sqlite").exists()]
    if not stored and not _stored_codesigns(studies_dir):
        raise SystemExit(
            f"{studies_dir}: no study folder of {', '.join(STUDIES)} or {CODESIGN}; run `run` first"
        )
    unfinished = {
        name: runs for name in stored if set(runs := _study_clocks(studies_dir / name)["runs"]) != {"done"}
    }  # type: ignore[arg-type]
    if unfinished:
        raise SystemExit(f"not finished: {unfinished}; run `run` again to finish them")
    if "reproduction" in stored and "reproduction-seeds" not in stored:
        raise SystemExit(
            f"{studies_dir}: the reproduction's report needs reproduction-seeds' folder there too"
        )
    old = results_dir / PROVENANCE
    provenance: dict[str, Any] = json.loads(old.read_text()) if old.exists() else {"studies": {}}
    provenance |= {"published_on": _machine(), "commit": _commit()}
    for name in stored:
        provenance["studies"][name] = publish_study(
            studies_dir / name,
            results_dir / name,
            report=name in REPORT_STUDIES,
            replicates=studies_dir / "reproduction-seeds" if name == "reproduction" else None,
        )
    for name in published_studies(results_dir):
        if name not in stored:
            print(f"kept the published export of {name} (no study folder in {studies_dir})")
    provenance["studies"] |= publish_codesign(studies_dir, results_dir / CODESIGN_RESULTS)
    order = [*STUDIES, *map(codesign_folder, CODESIGN_ALGORITHMS)]
    provenance["studies"] = {n: provenance["studies"][n] for n in order if n in provenance["studies"]}
    _merge_segments(studies_dir, results_dir)
    (results_dir / PROVENANCE).write_text(json.dumps(provenance, indent=2) + "\n")
    write_readme(results_dir)
    size = sum(p.stat().st_size for p in results_dir.rglob("*") if p.is_file())
    print(f"published {results_dir}: {size / 1e6:.2f} MB")
    if size > SIZE_LIMIT_BYTES:
        print(f"warning: {results_dir} is over {SIZE_LIMIT_BYTES / 1e6:.0f} MB; publish fewer reports")


# --------------------------------------------------------------------------------------------------
# README


@dataclass(frozen=True)
class Analysis:
    """One ``morphcomp analyze`` command of the README and what the README says about it."""

    title: str
    args: tuple[str, ...]
    intro: str

    def studies(self, results: str) -> set[str]:
        """The studies whose CSVs its arguments read (paths ``results/STUDY/...``)."""
        return {
            arg.split("/")[1]
            for arg in self.args
            if arg.startswith(f"{results}/") and arg.split("/")[1] in STUDIES
        }


def _sweep_analyses(results: str, study: str, task: str) -> list[Analysis]:
    """The control sweep of ``study`` on ``task``: its two models with clustered SEs and its
    figure, then its transfer to EvoGym."""
    sweep = f"{results}/{study}"
    figure = f"{results}/figures/{study}.png"
    return [
        Analysis(
            f"Control sweep on {task}",
            (f"{sweep}/runs.csv", "--interaction-comparison", "--sweep-figure", figure),
            f"27 bodies × {task} × hidden sizes 16 to 256 (two layers), held-out fitness. x2 varies "
            "within each body, so β2 is the slope of fitness on log2 FLOPs for a fixed body; its SE is "
            "clustered by body, the unit that varies composite.\n\n"
            f"![control sweep on {task}](figures/{study}.png)",
        ),
        Analysis(
            f"Control sweep on {task}: transfer",
            (f"{sweep}/runs.csv", "--transfer"),
            "The sweep's selected policies replayed in real EvoGym on their held-out episodes.",
        ),
    ]


def analyses(results: str) -> list[Analysis]:
    """The README's analyses, with paths under ``results`` (relative to the repository root)."""
    repro, seeds = f"{results}/reproduction", f"{results}/reproduction-seeds"
    paper, sweep = f"{results}/reproduction-paper-preset", f"{results}/control-sweep"
    other_seeds, bidirectional = f"{results}/seeds-other-tasks", f"{results}/reproduction-bidirectional"
    walker_1e6 = f"{results}/paper-budget-walker"
    # Issue 15's analyses first, then issue 28's, so that a section keeps its number as studies join.
    return [
        Analysis(
            "Regression table beside the paper's (fast-simulator fitness)",
            (f"{repro}/runs.csv",),
            "The paper's model per task on all 81 bodies × 3 tasks (one 2×256 controller, preset `sane`, "
            "1 seed). `fitness` is the best evaluation return in the fast simulator, where the "
            "controllers were trained.",
        ),
        Analysis(
            "The same table on EvoGym fitness",
            (f"{repro}/runs.csv", "--outcome", "evogym_fitness"),
            "Every run's best policy re-evaluated in real EvoGym (the `[outcomes] transfer` group).",
        ),
        Analysis(
            "Transfer: fast-simulator fitness kept in EvoGym",
            (f"{repro}/runs.csv", "--transfer"),
            "How much of each run's fitness the same policy keeps in real EvoGym.",
        ),
        Analysis(
            "Budget sensitivity",
            (
                f"{repro}/runs.csv",
                "--budget-sensitivity",
                "--curves",
                f"{repro}/curves.csv",
                "--figure",
                f"{results}/figures/budget-sensitivity.png",
            ),
            "The regression refitted at every evaluation checkpoint (every 12,800 steps), on the best "
            "fitness each run had reached by then.\n\n![budget sensitivity](figures/budget-sensitivity.png)",
        ),
        Analysis(
            "Seed noise and the noise ceiling",
            (f"{repro}/runs.csv", "--noise-ceiling", f"{seeds}/runs.csv"),
            "9 bodies × Walker-v0 × seeds 0, 1, 2: the between-seed variance of fitness, and from it "
            "the highest R² any model of body and controller could reach, beside the paper model's R².",
        ),
        Analysis(
            "Runs repeated in a batch of another size",
            (f"{seeds}/runs.csv", "--paired", f"{repro}/runs.csv"),
            "Seed 0 of the seeds study repeats 9 runs of the reproduction, trained in a batch of 27 "
            "lanes instead of 81: `equal` counts those with the same fitness to the bit.",
        ),
        Analysis(
            "The paper's own preset",
            (f"{paper}/runs.csv",),
            "27 bodies × Walker-v0 at the same budget with preset `paper` (batch size 4, the paper's "
            "Table 1), to show what the preset changes.",
        ),
        Analysis(
            "The paper's preset against `sane` on the same bodies",
            (f"{paper}/runs.csv", "--paired", f"{repro}/runs.csv"),
            "Each of the 27 bodies' Walker-v0 run with preset `paper` (here) against its run with "
            "`sane` in the reproduction (there): same body, controller and seed.",
        ),
        Analysis(
            "Control complexity as its own variable",
            (
                f"{sweep}/runs.csv",
                "--interaction-comparison",
                "--confounded",
                f"{repro}/runs.csv",
                "--sweep-figure",
                f"{results}/figures/control-sweep.png",
            ),
            "27 bodies × Walker-v0 × hidden sizes 16 to 256 (two layers). Here x2 varies within each "
            "body, so it is not confounded with morphology as in the paper's design: the paper's model "
            "and the interaction model, then this design's β2 against the reproduction's.\n\n"
            "![control sweep on Walker-v0](figures/control-sweep.png)",
        ),
        Analysis(
            "Control sweep: transfer",
            (f"{sweep}/runs.csv", "--transfer"),
            "The sweep's runs re-evaluated in real EvoGym.",
        ),
        Analysis(
            "Seed noise on ObstacleTraverser-v1",
            (f"{repro}/runs.csv", "--noise-ceiling", f"{other_seeds}/runs.csv"),
            "9 bodies × ObstacleTraverser-v1 and BidirectionalWalker-v0 × seeds 0, 1, 2, held-out "
            "fitness, against the reproduction. ObstacleTraverser-v1 is deterministic, so its held-out "
            "fitness is the reproduction's protocol; BidirectionalWalker-v0's is not, and is refused here.",
        ),
        *_sweep_analyses(results, "control-sweep-obstacle", "ObstacleTraverser-v1"),
        Analysis(
            "BidirectionalWalker-v0 with held-out fitness",
            (f"{bidirectional}/runs.csv",),
            "The reproduction's BidirectionalWalker-v0 batch again (81 bodies, 2×256, `sane`, 102,400 "
            "steps), with 10 goal sequences to select each run's policy and 10 others to score it.",
        ),
        Analysis(
            "BidirectionalWalker-v0 with held-out fitness: transfer",
            (f"{bidirectional}/runs.csv", "--transfer"),
            "Its held-out episodes replayed in real EvoGym, with the fast simulator's goals and with "
            "EvoGym's own draws.",
        ),
        Analysis(
            "Seed noise on BidirectionalWalker-v0",
            (f"{bidirectional}/runs.csv", "--noise-ceiling", f"{other_seeds}/runs.csv"),
            "The same 9 bodies × 3 seeds against the held-out re-run of the reproduction's batch.",
        ),
        *_sweep_analyses(results, "control-sweep-bidirectional", "BidirectionalWalker-v0"),
        Analysis(
            "The paper's budget on Walker-v0",
            (
                f"{walker_1e6}/runs.csv",
                "--budget-sensitivity",
                "--curves",
                f"{walker_1e6}/curves.csv",
                "--figure",
                f"{results}/figures/budget-sensitivity-1e6.png",
            ),
            "The reproduction's 81 Walker-v0 bodies, one 2×256 controller, 1e6 steps each: the regression "
            "refitted at every evaluation (every 51,200 steps).\n\n"
            "![budget sensitivity to 1e6 steps](figures/budget-sensitivity-1e6.png)",
        ),
        Analysis(
            "The paper's budget on Walker-v0: transfer",
            (f"{walker_1e6}/runs.csv", "--transfer"),
            "Each 1e6-step run's selected policy re-evaluated in real EvoGym.",
        ),
    ]


def _fence(text: str) -> str:
    return "```text\n" + text.rstrip("\n") + "\n```"


def _render(args: tuple[str, ...], output: str) -> str:
    return _fence(f"{COMMAND_PROMPT}morphcomp analyze {shlex.join(args)}\n{output}")


def _run_analysis(args: tuple[str, ...], cwd: Path) -> str:
    """What ``morphcomp analyze ARGS`` prints, run from ``cwd`` (in this process: the same entry
    point as the command, without a second interpreter's start-up per analysis)."""
    from morphcomp.cli import main as morphcomp_main

    printed, errors = io.StringIO(), io.StringIO()
    with contextlib.chdir(cwd), contextlib.redirect_stdout(printed), contextlib.redirect_stderr(errors):
        status = morphcomp_main(["analyze", *args])
    if status != 0:
        raise SystemExit(f"morphcomp analyze {shlex.join(args)} failed: {errors.getvalue().strip()}")
    return printed.getvalue()


def _wall_times(results_dir: Path) -> str:
    provenance = json.loads((results_dir / PROVENANCE).read_text())
    lines = [
        "| study | runs | batches | training wall time | outcome stage, summed over runs |",
        "|---|---:|---:|---:|---:|",
    ]
    total = 0.0
    for name, clocks in provenance["studies"].items():
        runs = sum(clocks["runs"].values())
        total += clocks["training_s"]
        lines.append(
            f"| {name} | {runs} | {len(clocks['batches'])} | {clocks['training_s'] / 3600:.2f} h | "
            f"{clocks['outcomes_s'] / 60:.1f} min |"
        )
    lines.append(f"| all | | | {total / 3600:.2f} h | |")
    machines = set()
    segments = results_dir / SEGMENTS
    if segments.exists():
        for line in segments.read_text().splitlines():
            record = json.loads(line)
            machines.add(f"{record['cpu']}, {record['cores']} cores, {record['memory_gib']} GiB")
    published = provenance["published_on"]
    machine_lines = [f"- {m}" for m in sorted(machines)] or ["- not recorded (no segments.jsonl)"]
    return (
        "Wall times from the study stores: a batch (a study's task × controller; a co-design's within "
        "one generation, or its retraining) keeps its training clock in its checkpoints, so "
        "work lost to a stop is not counted; the outcome stage (each run's best policy re-evaluated "
        "in EvoGym) is the sum of its runs' times.\n\n"
        + "\n".join(lines)
        + "\n\nMachines the studies ran on (from `segments.jsonl`, one line per start of a study):\n\n"
        + "\n".join(machine_lines)
        + f"\n\nPublished at commit {provenance['commit']} on {published['cpu']}, {published['cores']} cores."
    )


HEADER = """# Results: the paper's study, run on the fast backend

Produced by `scripts/publish_results.py` from the study folders; do not edit by hand
(`python scripts/publish_results.py check` re-runs every command below and fails if its output
differs). Commentary that a person wrote is in [NOTES.md](NOTES.md) where it exists.

To reproduce, from the repository root after `make setup` (resumable: run it again after any stop):

```bash
.venv/bin/python scripts/publish_results.py run --studies out/results-studies
```

It runs the specs `studies/STUDY.toml` of the studies below in that order (102,400 env steps per
run, the paper's 1e6 being out of reach here except on Walker-v0 in `paper-budget-walker`; the
arithmetic is in `studies/reproduction.toml`), and then publishes this folder. A study joins it once
it is done; `publish --studies DIR` exports the studies DIR holds (`study-runs/` keeps the stores of
those that run across sessions) and keeps the others' published CSVs. Each study's CSVs are in its
own folder, with the report (Markdown and PNG figures) of the reproduction and of the control sweep;
`morphcomp report` on a study folder draws the others, and `morphcomp render` a run's GIF:
"""


FIGURE_FLAGS = ("--figure", "--sweep-figure")


def _figure_output(args: tuple[str, ...], cwd: Path, scratch: Path | None) -> str:
    """``_run_analysis``, with a figure (:data:`FIGURE_FLAGS`) written into ``scratch`` where one is
    given and the printed path put back, so that a check leaves the published figure as it is."""
    flags = [flag for flag in FIGURE_FLAGS if flag in args]
    if scratch is None or not flags:
        return _run_analysis(args, cwd)
    rerun = list(args)
    published = {}
    for flag in flags:
        at = rerun.index(flag) + 1
        published[flag], rerun[at] = rerun[at], str(scratch / Path(rerun[at]).name)
    output = _run_analysis(tuple(rerun), cwd)
    for flag in flags:
        scratch_path = Path(rerun[rerun.index(flag) + 1]).with_suffix("")
        output = output.replace(str(scratch_path), str(Path(published[flag]).with_suffix("")))
    return output


def _codesign_section(codesign_dir: Path) -> list[str]:
    """The README's co-design section, from the exported runs in ``codesign_dir`` (none: no section)."""
    from morphcomp.report.codesign import codesign_comparison

    folders = {
        a: codesign_dir / f
        for a in CODESIGN_ALGORITHMS
        if (codesign_dir / (f := codesign_folder(a))).is_dir()
    }
    if not folders:
        return []
    report = codesign_dir / "report" / "report.md"
    figure = codesign_dir / "report" / "figures" / "curves.png"
    links = []
    if report.exists():
        links.append(
            f"The MAP-Elites run's report: [{CODESIGN_RESULTS}/report/report.md]({CODESIGN_RESULTS}/report/report.md)."
        )
    if figure.exists():
        links.append(f"![co-design curves]({CODESIGN_RESULTS}/report/figures/curves.png)")
    if missing := [a for a in CODESIGN_ALGORITHMS if a not in folders]:
        links.append(
            f"Not published yet (still running; `study-runs/README.md` says how far): {', '.join(missing)}. "
            "Until they are, the table compares no algorithms."
        )
    return [
        "## Co-design on Walker-v0",
        f"`studies/{CODESIGN}.toml` with each algorithm at the same budget of children × steps "
        "(`morphcomp codesign --algorithm`), every child trained by the same batched PPO and told to the "
        "same scoring archive (composite bin × controller size); then each run's best elites retrained "
        "at the longer budget and re-evaluated in real EvoGym. CSVs per run in "
        f"`{CODESIGN_RESULTS}/FOLDER/` (generations, elites, retrained, runs).",
        *links,
        codesign_comparison(folders),
    ]


def readme_text(results_dir: Path, *, scratch: Path | None = None) -> str:
    """The README of ``results_dir``: every analysis run afresh on its CSVs.

    Args:
        results_dir: the published folder (its CSVs and provenance.json).
        scratch: where a figure goes instead of ``results_dir/figures`` (for :func:`check`).
    """
    (scratch or results_dir / "figures").mkdir(exist_ok=True)
    published = published_studies(results_dir)
    sections = [HEADER]
    sections.append(
        "\n".join(
            (f"- [{n}]({n}/report/report.md): " if n in REPORT_STUDIES else f"- {n}: ")
            + f"`{n}/runs.csv`, `{n}/curves.csv`"
            for n in published
        )
    )
    unpublished = [n for n in STUDIES if n not in published]
    if not (results_dir / CODESIGN_RESULTS).is_dir():
        unpublished.append(CODESIGN)
    if unpublished:
        sections.append(
            "Not published yet (still running across sessions; `study-runs/README.md` says how far "
            "each is): " + ", ".join(f"`studies/{n}.toml`" for n in unpublished) + "."
        )
    shown = [a for a in analyses(results_dir.name) if a.studies(results_dir.name) <= set(published)]
    for number, analysis in enumerate(shown, start=1):
        output = _figure_output(analysis.args, results_dir.parent, scratch)
        sections += [f"## {number}. {analysis.title}", analysis.intro, _render(analysis.args, output)]
    sections += _codesign_section(results_dir / CODESIGN_RESULTS)
    sections += ["## Wall times and machines", _wall_times(results_dir)]
    return "\n\n".join(sections) + "\n"


def write_readme(results_dir: Path) -> None:
    """Runs the README's analyses on the CSVs in ``results_dir`` and writes ``results_dir/README.md``."""
    (results_dir / "README.md").write_text(readme_text(results_dir))


def readme_blocks(text: str) -> list[tuple[tuple[str, ...], str]]:
    """The ``morphcomp analyze`` commands of a README and the output printed under each."""
    blocks = []
    for body in re.findall(r"^```text\n(.*?)^```$", text, flags=re.MULTILINE | re.DOTALL):
        first, _, output = body.partition("\n")
        prefix = f"{COMMAND_PROMPT}morphcomp analyze "
        if first.startswith(prefix):
            blocks.append((tuple(shlex.split(first.removeprefix(prefix))), output))
    return blocks


def check(results_dir: Path) -> list[str]:
    """Regenerates ``results_dir/README.md`` from its CSVs and compares the whole text.

    Returns:
        What differs: each ``morphcomp analyze`` command whose published output is not what it
        prints now (or that is missing), and a last line if text outside those outputs differs too.
        Empty when the README reproduces. Figures go to a temporary folder, so nothing is changed.
    """
    readme = results_dir / "README.md"
    if not readme.exists():
        raise SystemExit(f"{readme} does not exist: publish first (`publish_results.py publish`)")
    published = readme.read_text()
    with tempfile.TemporaryDirectory() as scratch:
        fresh = readme_text(results_dir, scratch=Path(scratch))
    if fresh == published:
        return []
    published_blocks = dict(readme_blocks(published))
    differing = [
        f"morphcomp analyze {shlex.join(args)}"
        for args, output in readme_blocks(fresh)
        if published_blocks.get(args, "").rstrip("\n") != output.rstrip("\n")
    ]
    return differing or ["the text outside the analyses' outputs (tables computed by this script, prose)"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("action", choices=("run", "publish", "check"))
    parser.add_argument(
        "--studies", type=Path, default=REPO / "out" / "results-studies", help="study folders"
    )
    parser.add_argument("--results", type=Path, default=REPO / "results", help="the published folder")
    parser.add_argument(
        "--study",
        action="append",
        choices=(*STUDIES, CODESIGN),
        help=f"run only this study (repeatable; {CODESIGN}: its three algorithms), and publish nothing; "
        "default: every study and the co-design, then publish",
    )
    args = parser.parse_args()
    if args.action == "run":
        status = run_studies(args.studies, tuple(args.study or (*STUDIES, CODESIGN)))
        if status != 0 or args.study:
            return status
    if args.action in ("run", "publish"):
        publish(args.studies, args.results)
        return 0
    differing = check(args.results)
    for command in differing:
        print(f"differs from {args.results / 'README.md'}: {command}")
    if not differing:
        print(f"every analysis in {args.results / 'README.md'} reproduces")
    return 1 if differing else 0


if __name__ == "__main__":
    sys.exit(main())
