"""Runs issue 15's four studies and publishes their results in ``results/``.

    python scripts/publish_results.py run      [--studies DIR]   # run or resume every study, then publish
    python scripts/publish_results.py run      --study NAME      # run or resume that one only (repeatable)
    python scripts/publish_results.py publish  [--studies DIR]   # export, report and write README.md
    python scripts/publish_results.py check                      # README.md against fresh analyses

``run`` is resumable: stop it at any moment and run it again (each study resumes from its store and
its batches from their last checkpoint). Each start and stop of a study is appended to
``DIR/segments.jsonl`` with the machine it ran on, which ``publish`` copies into ``results/``.

``publish`` exports each study's runs and learning curves as CSV, writes the reports (Markdown and
PNG figures) of the reproduction and the control sweep, and then ``results/README.md``. Every table in the README is the printed output of the
``morphcomp analyze`` command shown above it, run on the published CSVs, so anyone can reproduce it;
``check`` re-runs those commands and fails if any output differs.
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

REPO = Path(__file__).resolve().parent.parent
STUDIES = ("reproduction", "reproduction-paper-preset", "reproduction-seeds", "control-sweep")
"""The specs in studies/ that make up the published results, in the order ``run`` runs them."""
RUNNING_STUDIES = (
    "seeds-other-tasks",
    "control-sweep-obstacle",
    "control-sweep-bidirectional",
    "paper-budget-walker",
)
"""Issue 28's studies (held-out fitness), which ``run`` runs after :data:`STUDIES`; they join the
published set once they are done."""
REPORT_STUDIES = ("reproduction", "control-sweep")
"""The studies whose report (Markdown and PNG figures) is published: the issue's two studies. The
other two are read through the README's analyses; their reports, like the reports' SVG copies and
the GIFs (about 0.8 MB a task), would take results/ past its 5 MB (``morphcomp report`` on their
study folders draws them)."""
SIZE_LIMIT_BYTES = 5_000_000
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


def run_studies(studies_dir: Path, names: tuple[str, ...] = STUDIES) -> int:
    """Runs or resumes the studies ``names`` (default every one of :data:`STUDIES`), in the order of
    :data:`STUDIES` then :data:`RUNNING_STUDIES`; returns the first non-zero exit status."""
    studies_dir.mkdir(parents=True, exist_ok=True)
    # A shell that starts a command in the background without job control makes it ignore SIGINT,
    # and its children with it; SIGINT is how this driver and its studies stop cleanly.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for name in (n for n in (*STUDIES, *RUNNING_STUDIES) if n in names):
        spec = REPO / "studies" / f"{name}.toml"
        start = {"study": name, "started": time.time(), "commit": _commit(), **_machine()}
        _log_segment(studies_dir, {**start, "event": "start"})
        study = subprocess.Popen(
            [sys.executable, "-m", "morphcomp", "study", "run", str(spec), "--out", str(studies_dir / name)]
        )
        try:
            status = study.wait()
        except KeyboardInterrupt:  # the study got the same SIGINT: let it finish its own stop
            status = study.wait()
        _log_segment(studies_dir, {**start, "event": "stop", "stopped": time.time(), "returncode": status})
        if status != 0:
            print(f"study {name} stopped with exit status {status}; run the same command again to resume")
            return status
    return 0


# --------------------------------------------------------------------------------------------------
# Export


def _study_clocks(study_dir: Path) -> dict[str, object]:
    """Training wall time per task × controller, read from the study's store: the longest clock of
    its runs (a batch's clock is kept in its checkpoints, so work lost to a kill is not in it; where a
    retry trained some of its runs in a second batch, only the longer batch counts). And the outcome
    stage's time summed over runs (its runs may overlap on two workers, so it is no wall time)."""
    store = sqlite3.connect(f"file:{study_dir / 'study.sqlite'}?mode=ro", uri=True)
    try:
        batches = store.execute(
            "SELECT r.task, r.controller, COUNT(*), COALESCE(MAX(s.wall_time_s), 0), SUM(s.timesteps) FROM runs r "
            "JOIN results s USING (run_key) WHERE r.status = 'done' GROUP BY r.task, r.controller, r.algo"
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


def publish(studies_dir: Path, results_dir: Path) -> None:
    """Exports every study in ``studies_dir`` into ``results_dir`` and writes its README.md."""
    missing = [name for name in STUDIES if not (studies_dir / name / "study.sqlite").exists()]
    if missing:
        raise SystemExit(f"{studies_dir}: no study folder for {', '.join(missing)}; run `run` first")
    unfinished = {
        name: runs for name in STUDIES if set(runs := _study_clocks(studies_dir / name)["runs"]) != {"done"}
    }  # type: ignore[arg-type]
    if unfinished:
        raise SystemExit(f"not finished: {unfinished}; run `run` again to finish them")
    provenance: dict[str, object] = {"studies": {}, "published_on": _machine(), "commit": _commit()}
    for name in STUDIES:
        provenance["studies"][name] = publish_study(  # type: ignore[index]
            studies_dir / name,
            results_dir / name,
            report=name in REPORT_STUDIES,
            replicates=studies_dir / "reproduction-seeds" if name == "reproduction" else None,
        )
    segments = studies_dir / SEGMENTS
    if segments.exists():
        shutil.copyfile(segments, results_dir / SEGMENTS)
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


def analyses(results: str) -> list[Analysis]:
    """The README's analyses, with paths under ``results`` (relative to the repository root)."""
    repro, seeds = f"{results}/reproduction", f"{results}/reproduction-seeds"
    paper, sweep = f"{results}/reproduction-paper-preset", f"{results}/control-sweep"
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
            (f"{sweep}/runs.csv", "--interaction-comparison", "--confounded", f"{repro}/runs.csv"),
            "27 bodies × Walker-v0 × hidden sizes 16 to 256 (two layers). Here x2 varies within each "
            "body, so it is not confounded with morphology as in the paper's design: the paper's model "
            "and the interaction model, then this design's β2 against the reproduction's.",
        ),
        Analysis(
            "Control sweep: transfer",
            (f"{sweep}/runs.csv", "--transfer"),
            "The sweep's runs re-evaluated in real EvoGym.",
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
        "| study | runs | task × controller | training wall time | outcome stage, summed over runs |",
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
        "Wall times from the study stores: a batch's training clock is kept in its checkpoints, so "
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

It runs `studies/reproduction.toml`, `studies/reproduction-paper-preset.toml`,
`studies/reproduction-seeds.toml` and `studies/control-sweep.toml` (102,400 env steps per run, the
paper's 1e6 being out of reach here; the arithmetic is in `studies/reproduction.toml`), and then
publishes this folder. Each study's CSVs are in its own folder, with the report (Markdown and PNG
figures) of the reproduction and of the control sweep; `morphcomp report` on a study folder draws
the others, and `morphcomp render` a run's GIF:
"""


def _figure_output(args: tuple[str, ...], cwd: Path, scratch: Path | None) -> str:
    """``_run_analysis``, with a ``--figure`` written into ``scratch`` where one is given and the
    printed path put back, so that a check leaves the published figure as it is."""
    if scratch is None or "--figure" not in args:
        return _run_analysis(args, cwd)
    rerun = list(args)
    at = rerun.index("--figure") + 1
    published, rerun[at] = rerun[at], str(scratch / Path(rerun[at]).name)
    output = _run_analysis(tuple(rerun), cwd)
    return output.replace(str(Path(rerun[at]).with_suffix("")), str(Path(published).with_suffix("")))


def readme_text(results_dir: Path, *, scratch: Path | None = None) -> str:
    """The README of ``results_dir``: every analysis run afresh on its CSVs.

    Args:
        results_dir: the published folder (its CSVs and provenance.json).
        scratch: where a figure goes instead of ``results_dir/figures`` (for :func:`check`).
    """
    (scratch or results_dir / "figures").mkdir(exist_ok=True)
    sections = [HEADER]
    sections.append(
        "\n".join(
            (f"- [{n}]({n}/report/report.md): " if n in REPORT_STUDIES else f"- {n}: ")
            + f"`{n}/runs.csv`, `{n}/curves.csv`"
            for n in STUDIES
        )
    )
    for number, analysis in enumerate(analyses(results_dir.name), start=1):
        output = _figure_output(analysis.args, results_dir.parent, scratch)
        sections += [f"## {number}. {analysis.title}", analysis.intro, _render(analysis.args, output)]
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
        choices=(*STUDIES, *RUNNING_STUDIES),
        help="run only this study (repeatable), and publish nothing; default: the published four, then publish",
    )
    args = parser.parse_args()
    if args.action == "run":
        status = run_studies(args.studies, tuple(args.study or STUDIES))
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
