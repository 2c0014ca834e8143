"""scripts/publish_results.py: results/README.md is the printed output of the `morphcomp analyze`
commands it shows, `check` catches a table edited by hand, and the published results/ (once it
exists) reproduces from its own CSVs."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import sqlite3
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pandas as pd
import pytest

from tests.analysis_helpers import synthetic_study
from tests.cli_helpers import morphcomp

ROOT = Path(__file__).resolve().parents[1]


def _load_script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("publish_results", ROOT / "scripts" / "publish_results.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["publish_results"] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


publish_results = _load_script()


def _with_evogym(runs: pd.DataFrame, rng_seed: int) -> pd.DataFrame:
    """``runs`` with the transfer group's columns: EvoGym fitness a noisy 80 % of the fast one."""
    rng = np.random.default_rng(rng_seed)
    evogym = 0.8 * runs["fitness"] + rng.normal(0, 0.3, len(runs))
    ratio = np.where(runs["fitness"] > 0, evogym / runs["fitness"], np.nan)
    return runs.assign(evogym_fitness=evogym, transfer_ratio=ratio, transfer_episodes=1, transfer_error="")


def _write(folder: Path, runs: pd.DataFrame, curves: pd.DataFrame) -> None:
    folder.mkdir(parents=True)
    runs.to_csv(folder / "runs.csv", index=False)
    curves.to_csv(folder / "curves.csv", index=False)


def _study(**kwargs) -> tuple[pd.DataFrame, pd.DataFrame]:
    return synthetic_study(eval_every=12_800, timesteps=102_400, **kwargs)


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    """A results/ folder of synthetic studies shaped as issue 15's four published ones, with its README."""
    results = tmp_path_factory.mktemp("published") / "results"
    runs, curves = _study(controllers=((256, 256),))
    _write(results / "reproduction", _with_evogym(runs, 1), curves)
    runs, curves = _study(n_bodies=9, tasks=("Walker-v0",), controllers=((256, 256),), seeds=(0, 1, 2))
    _write(results / "reproduction-seeds", _with_evogym(runs, 2), curves)
    runs, curves = _study(n_bodies=27, tasks=("Walker-v0",), controllers=((256, 256),), rng_seed=3)
    _write(results / "reproduction-paper-preset", _with_evogym(runs, 3), curves)
    controllers = ((16, 16), (32, 32), (64, 64), (128, 128), (256, 256))
    runs, curves = _study(n_bodies=27, tasks=("Walker-v0",), controllers=controllers, rng_seed=4)
    _write(results / "control-sweep", _with_evogym(runs, 4), curves)
    clocks = {
        name: {"runs": {"done": 81}, "batches": [{}] * 3, "training_s": 3600.0 * (i + 1), "outcomes_s": 60.0}
        for i, name in enumerate(publish_results.STUDIES[:4])
    }
    provenance = {"studies": clocks, "published_on": {"cpu": "a CPU", "cores": 2}, "commit": "abc1234"}
    (results / publish_results.PROVENANCE).write_text(json.dumps(provenance))
    publish_results.write_readme(results)
    return results


def test_every_table_is_the_commands_output(results: Path) -> None:
    blocks = publish_results.readme_blocks((results / "README.md").read_text())
    # Only the analyses of published studies: issue 28's are not in this folder yet.
    assert [args for args, _ in blocks] == [
        a.args
        for a in publish_results.analyses("results")
        if a.studies("results") <= set(publish_results.STUDIES[:4])
    ]
    assert [args[0] for args, _ in blocks] == [
        "results/reproduction/runs.csv", "results/reproduction/runs.csv", "results/reproduction/runs.csv",
        "results/reproduction/runs.csv", "results/reproduction/runs.csv",
        "results/reproduction-seeds/runs.csv", "results/reproduction-paper-preset/runs.csv",
        "results/reproduction-paper-preset/runs.csv", "results/control-sweep/runs.csv",
        "results/control-sweep/runs.csv",
    ]  # fmt: skip
    # The main table, run as a user runs it, from the folder above results/.
    args, published = blocks[0]
    printed = morphcomp("analyze", *args, cwd=results.parent)
    assert printed.returncode == 0, printed.stderr
    assert printed.stdout.rstrip("\n") == published.rstrip("\n")
    assert "Against the paper's Table 2" in published and "  paper " in published
    assert (results / "figures" / "budget-sensitivity.png").stat().st_size > 10_000
    assert publish_results.check(results) == []


def test_a_study_joins_the_readme_with_its_analyses_once_published(results: Path, tmp_path: Path) -> None:
    grown = tmp_path / "results"
    shutil.copytree(results, grown)
    assert "Not published yet" in (grown / "README.md").read_text()
    assert "`studies/control-sweep-obstacle.toml`" in (grown / "README.md").read_text()
    controllers = ((16, 16), (32, 32), (64, 64), (128, 128), (256, 256))
    runs, curves = _study(n_bodies=27, tasks=("ObstacleTraverser-v1",), controllers=controllers, rng_seed=5)
    _write(grown / "control-sweep-obstacle", _with_evogym(runs, 5), curves)
    publish_results.write_readme(grown)
    text = (grown / "README.md").read_text()
    assert "## 11. Control sweep on ObstacleTraverser-v1\n" in text
    assert "## 12. Control sweep on ObstacleTraverser-v1: transfer\n" in text
    assert "`studies/control-sweep-obstacle.toml`" not in text and "control-sweep-bidirectional" in text
    assert "SE clustered by body (27 bodies)" in text
    assert (grown / "figures" / "control-sweep-obstacle.png").stat().st_size > 10_000
    drawn = (grown / "figures" / "control-sweep-obstacle.png").stat().st_mtime_ns
    assert publish_results.check(grown) == []
    assert (
        grown / "figures" / "control-sweep-obstacle.png"
    ).stat().st_mtime_ns == drawn  # check draws elsewhere


def test_check_names_a_table_edited_by_hand(results: Path, tmp_path: Path) -> None:
    edited = tmp_path / "results"
    shutil.copytree(results, edited)
    text = (edited / "README.md").read_text()
    walker = next(line for line in text.splitlines() if line.startswith("Walker-v0   "))
    n = walker.split()[-1]
    (edited / "README.md").write_text(text.replace(walker, walker.removesuffix(n) + str(int(n) + 1), 1))
    assert publish_results.check(edited) == ["morphcomp analyze results/reproduction/runs.csv"]


def test_check_names_prose_or_a_computed_table_edited_by_hand(results: Path, tmp_path: Path) -> None:
    edited = tmp_path / "results"
    shutil.copytree(results, edited)
    text = (edited / "README.md").read_text()
    (edited / "README.md").write_text(text.replace("| 1.00 h |", "| 0.50 h |"))
    assert publish_results.check(edited) == [
        "the text outside the analyses' outputs (tables computed by this script, prose)"
    ]
    # A README with one analysis left out names that analysis.
    blocks = text.split("## 2. ")
    (edited / "README.md").write_text(blocks[0] + "## 3. " + blocks[1].split("## 3. ", 1)[1])
    assert publish_results.check(edited) == [
        "morphcomp analyze results/reproduction/runs.csv --outcome evogym_fitness"
    ]


def test_the_wall_times_table(results: Path) -> None:
    text = (results / "README.md").read_text()
    assert "| reproduction | 81 | 3 | 1.00 h | 1.0 min |" in text
    assert "| control-sweep | 81 | 3 | 4.00 h | 1.0 min |" in text
    assert "| all | | | 10.00 h | |" in text  # 1 + 2 + 3 + 4 h of training


TINY_SPEC = """
name = "tiny"
tasks = ["Walker-v0"]
controllers = [[8]]
preset = "sane"
timesteps = 128
seeds = [0, 1]

[bodies]
source = "folder"
path = "bodies"

[overrides]
eval_interval = 64

[outcomes]
transfer = true
"""


def test_a_real_study_is_published_with_its_clocks(results: Path, tmp_path: Path) -> None:
    from morphcomp.bodies.body import Body

    (tmp_path / "bodies").mkdir()
    Body.from_text("333/303").save(tmp_path / "bodies" / "a.json")
    (tmp_path / "tiny.toml").write_text(TINY_SPEC)
    study = tmp_path / "studies" / "seeds-other-tasks"
    ran = morphcomp("study", "run", str(tmp_path / "tiny.toml"), "--out", str(study), "--no-progress")
    assert ran.returncode == 0, ran.stderr
    # The study's two seeds of one body are replicates of each other: the report gets its noise ceiling.
    clocks = publish_results.publish_study(study, tmp_path / "out", report=True, replicates=study)
    with sqlite3.connect(study / "study.sqlite") as conn:
        walls = [w for (w,) in conn.execute("SELECT wall_time_s FROM results")]
        outcome_walls = [w for (w,) in conn.execute("SELECT wall_time_s FROM outcomes")]
        evals = conn.execute("SELECT COUNT(*) FROM evals").fetchone()[0]
    assert clocks["runs"] == {"done": 2}
    assert clocks["batches"] == [
        {"task": "Walker-v0", "controller": "8", "runs": 2, "wall_s": max(walls), "env_steps": 256}
    ]
    assert clocks["training_s"] == max(walls) and clocks["outcomes_s"] == pytest.approx(sum(outcome_walls))
    runs = pd.read_csv(tmp_path / "out" / "runs.csv")
    assert len(runs) == 2 and runs["evogym_fitness"].tolist() == runs["fitness"].tolist()  # trained in EvoGym
    assert len(pd.read_csv(tmp_path / "out" / "curves.csv")) == evals
    report = tmp_path / "out" / "report"
    assert (report / "report.md").exists() and not (report / "report.html").exists()
    assert list(report.rglob("*.png")) and not list(report.rglob("*.gif")) and not list(report.rglob("*.svg"))
    assert "| Walker-v0 | 1 | 2 |" in (report / "report.md").read_text()  # 1 replicate group of 2 runs
    linked = re.findall(r"\]\(([^)]+\.png)\)", (report / "report.md").read_text())
    assert linked and all((report / link).exists() for link in linked)

    # Published beside the folder's other studies, which have no store here and keep their CSVs; its
    # segments join the published ones, each once.
    published = tmp_path / "results"
    shutil.copytree(results, published)
    kept = (published / "reproduction" / "runs.csv").read_bytes()
    old, new = (
        {"study": name, "cpu": "a CPU", "cores": 2, "memory_gib": 8}
        for name in ("reproduction", "seeds-other-tasks")
    )
    (published / "segments.jsonl").write_text(json.dumps(old) + "\n")
    (study.parent / "segments.jsonl").write_text(f"{json.dumps(new)}\n{json.dumps(old)}\n")
    publish_results.publish(study.parent, published)
    assert (published / "reproduction" / "runs.csv").read_bytes() == kept
    assert pd.read_csv(published / "seeds-other-tasks" / "runs.csv").equals(runs)
    provenance = json.loads((published / "provenance.json").read_text())
    assert list(provenance["studies"]) == [*publish_results.STUDIES[:5]]
    assert provenance["studies"]["seeds-other-tasks"] == clocks
    assert (published / "segments.jsonl").read_text().splitlines() == [json.dumps(old), json.dumps(new)]
    text = (published / "README.md").read_text()
    assert "- seeds-other-tasks: `seeds-other-tasks/runs.csv`" in text
    assert "results/reproduction/runs.csv --noise-ceiling results/seeds-other-tasks/runs.csv" in text
    assert publish_results.check(published) == []


@pytest.mark.skipif(not (ROOT / "results" / "README.md").exists(), reason="results/ is not published yet")
def test_the_published_results_reproduce_from_their_csvs() -> None:
    assert publish_results.check(ROOT / "results") == []


TINY_CODESIGN = """
name = "codesign-tiny"
tasks = ["Walker-v0"]
controllers = [[8, 8], [16, 16]]
preset = "sane"
backend = "fast"
timesteps = 512

[overrides]
eval_interval = 256

[codesign]
evaluations = 4
batch_size = 2
composite_bins = 3
reference = 500
retrain_top_k = 1
retrain_timesteps = 512

[executor]
max_attempts = 1

[outcomes]
transfer = true
"""


@pytest.fixture(scope="module")
def codesigns(tmp_path_factory) -> Path:
    """Real tiny co-designs, MAP-Elites and random, in the folders the published one uses."""
    from morphcomp.codesign.driver import run_codesign
    from morphcomp.codesign.spec import CodesignSpec

    studies = tmp_path_factory.mktemp("codesigns")
    # The random search retrains nothing, to keep the suite short; MAP-Elites retrains its best.
    for algorithm, text in (
        ("map-elites", TINY_CODESIGN),
        ("random", TINY_CODESIGN.replace("retrain_top_k = 1", "retrain_top_k = 0")),
    ):
        (studies / f"{algorithm}.toml").write_text(text)
        folder = studies / publish_results.codesign_folder(algorithm)
        run_codesign(
            CodesignSpec.load(studies / f"{algorithm}.toml"),
            text,
            folder,
            algorithm=algorithm,
            progress=False,
        )
    return studies


def test_a_codesign_is_published_with_its_curves_elites_and_retrained_elites(
    codesigns: Path, results: Path, tmp_path: Path
) -> None:
    from morphcomp.report.codesign import codesign_frames
    from morphcomp.sim.tasks import finish_line_return

    published = tmp_path / "results"
    shutil.copytree(results, published)
    assert "`studies/codesign-walker.toml`" in (published / "README.md").read_text()  # not published yet
    publish_results.publish(codesigns, published)
    out = published / "codesign"
    for algorithm, folder in (("map-elites", "codesign-walker"), ("random", "codesign-walker-random")):
        frames = codesign_frames(codesigns / folder)
        generations = pd.read_csv(out / folder / "generations.csv")
        assert (
            generations["env_steps"].tolist() == frames["generations"]["env_steps"].tolist() == [1024, 2048]
        )
        elites = pd.read_csv(out / folder / "elites.csv")
        assert elites["fitness"].max() == generations["best"].iloc[-1]
        retrained = pd.read_csv(out / folder / "retrained.csv")
        runs = pd.read_csv(out / folder / "runs.csv")
        text = (published / "README.md").read_text()
        assert f"| {algorithm} | 4 | 2 | 2,048 | " in text
        if algorithm == "random":
            assert retrained.empty and len(runs) == 4 and "| 0 | 0 | – | – | – | 2,048 |" in text
            continue
        assert len(retrained) == 1 and retrained["evogym_fitness"].notna().all()
        assert set(retrained["run_key"]) < set(runs["run_key"]) and len(runs) == 5  # 4 children, 1 retrained
        best, in_evogym = retrained["fitness"].max(), retrained["evogym_fitness"].max()
        body = json.loads(frames["elites"].set_index("child").loc[retrained["child"].iloc[0], "grid_json"])
        finish = finish_line_return("Walker-v0", np.array(body))
        assert retrained["finish_line_return"].tolist() == pytest.approx([finish], abs=1e-12)
        assert f"| 1 | 512 | {best:.3f} | {in_evogym:.3f} | {finish:.3f} | 2,560 |" in text
    assert (out / "report" / "report.md").exists() and (out / "report" / "figures" / "curves.png").exists()
    assert list((out / "report").glob("*.gif")), "the best retrained elite's GIF in EvoGym"
    assert not (codesigns / "codesign-walker" / "report").exists()  # drawn there, moved, not left behind
    assert "`studies/codesign-walker.toml`" not in (published / "README.md").read_text().split("## 1.")[0]
    provenance = json.loads((published / "provenance.json").read_text())
    assert list(provenance["studies"])[-2:] == ["codesign-walker", "codesign-walker-random"]
    # A co-design trains a batch per controller in each generation, and its retraining apart.
    with sqlite3.connect(codesigns / "codesign-walker" / "study.sqlite") as db:
        clocks = db.execute(
            "SELECT c.generation, r.controller, s.wall_time_s FROM runs r JOIN results s USING (run_key) "
            "LEFT JOIN codesign_children c USING (run_key)"
        ).fetchall()
    batch_clock: dict[tuple, float] = {}
    for generation, controller, wall in clocks:
        batch_clock[generation, controller] = max(batch_clock.get((generation, controller), 0.0), wall)
    assert len({g for g, _ in batch_clock}) == 3  # two generations and the retraining
    assert provenance["studies"]["codesign-walker"]["training_s"] == pytest.approx(sum(batch_clock.values()))
    assert publish_results.check(published) == []


def test_an_unfinished_codesign_is_not_published(codesigns: Path, tmp_path: Path) -> None:
    studies = tmp_path / "studies"
    shutil.copytree(codesigns / "codesign-walker", studies / "codesign-walker")
    with sqlite3.connect(studies / "codesign-walker" / "study.sqlite") as db:
        db.execute("DELETE FROM codesign_retrained")
    with pytest.raises(SystemExit, match="its best elites are not all retrained"):
        publish_results.publish(studies, tmp_path / "results")
    assert not (tmp_path / "results" / "codesign").exists()
