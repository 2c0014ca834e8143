"""The report: a self-contained HTML page and Markdown, rendered by headless Chromium without broken
images, with the table beside the paper's, the figures, the caveats, and a real GIF where a run exists."""

from __future__ import annotations

import base64
import html as html_module
import io
import json
import os
import re
import shutil
import subprocess
import tempfile
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from morphcomp.analysis.regression import PAPER_REGRESSION, analyze
from morphcomp.analysis.tables import format_coefficient
from morphcomp.bodies.body import Body
from morphcomp.bodies.metrics import METRIC_NAMES
from morphcomp.dataset.validated import load_csv_dataset, prepare_dataset
from morphcomp.errors import MorphcompError
from morphcomp.report.inputs import MARKER, ReportInputs
from morphcomp.report.writer import write_report
from tests.analysis_helpers import PAPER_COEFFICIENTS, synthetic_study
from tests.cli_helpers import assert_one_line_error, morphcomp
from tests.run_folders import one_run_report_inputs

CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)
# Appended to a copy of the page: after load, counts the images and those that failed to decode.
IMAGE_CHECK = """<script>
window.addEventListener("load", () => {
  const images = Array.from(document.images);
  const broken = images.filter((img) => !(img.complete && img.naturalWidth > 0));
  document.body.dataset.images = String(images.length);
  document.body.dataset.broken = String(broken.length);
});
</script>"""


# Appended to a copy of the page: after load, writes what Chromium laid out as JSON into <pre id="probe">:
# the cells of the first table under the regression heading, and every image's alt text, decoded
# size and box on the page.
LAYOUT_PROBE = """<script>
window.addEventListener("load", () => {
  let node = document.getElementById("regression");
  while (node && node.tagName !== "TABLE") node = node.nextElementSibling;
  const rows = node ? Array.from(node.rows, (row) => Array.from(row.cells, (cell) => cell.textContent)) : [];
  const images = Array.from(document.images, (img) => {
    const box = img.getBoundingClientRect();
    return {alt: img.alt, natural: [img.naturalWidth, img.naturalHeight],
            box: [box.left + window.scrollX, box.top + window.scrollY, box.width, box.height]};
  });
  const out = document.createElement("pre");
  out.id = "probe";
  out.textContent = JSON.stringify({table: rows, tableHeight: node ? node.offsetHeight : 0, images});
  document.body.appendChild(out);
});
</script>"""


def page_layout(page: Path, tmp_path: Path, window: str) -> dict:
    """What Chromium lays out for ``page`` in a window of ``window`` (``W,H``): see LAYOUT_PROBE."""
    probe = tmp_path / f"layout-{page.stem}.html"
    probe.write_text(page.read_text().replace("</body>", LAYOUT_PROBE + "</body>"))
    result = chromium("--virtual-time-budget=15000", f"--window-size={window}", "--dump-dom", probe.as_uri())
    found = re.search(r'<pre id="probe">(.*?)</pre>', result.stdout, re.S)
    assert found, result.stdout[:500] + result.stderr[-2000:]
    return json.loads(html_module.unescape(found.group(1)))


def chromium(*args: str) -> subprocess.CompletedProcess[str]:
    """Debian's chromium, headless, with a fresh profile; scripts/setup.sh installs it."""
    binary = shutil.which("chromium")
    assert binary, "chromium is not installed: run scripts/setup.sh, which installs Debian's chromium"
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run(
            [binary, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )


def image_counts(page: Path, tmp_path: Path, extra: str = "") -> tuple[int, int]:
    """(images, broken images) of ``page`` as Chromium loads it."""
    probe = tmp_path / f"probe-{page.stem}.html"
    probe.write_text(page.read_text().replace("</body>", extra + IMAGE_CHECK + "</body>"))
    result = chromium("--virtual-time-budget=15000", "--dump-dom", probe.as_uri())
    found = re.search(r'<body data-images="(\d+)" data-broken="(\d+)"', result.stdout)
    assert found, result.stdout[:500] + result.stderr[-2000:]
    return int(found.group(1)), int(found.group(2))


class _Images(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.sources: list[str] = []
        self.external: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        values = dict(attrs)
        if tag == "img":
            self.sources.append(values.get("src") or "")
        for name in ("href", "src"):
            value = values.get(name) or ""
            if value and not value.startswith(("data:", "#")):
                self.external.append(value)


@pytest.fixture(scope="module")
def csv_report(tmp_path_factory):
    """``morphcomp report study.csv --curves curves.csv`` on the 81-body, 3-task synthetic study."""
    folder = tmp_path_factory.mktemp("csv-report")
    runs, curves = synthetic_study()
    runs.to_csv(folder / "study.csv", index=False)
    curves.to_csv(folder / "curves.csv", index=False)
    result = morphcomp(
        "report",
        str(folder / "study.csv"),
        "--curves",
        str(folder / "curves.csv"),
        "--out",
        str(folder / "out"),
    )
    assert result.returncode == 0, result.stderr
    return folder, result


def test_report_command_says_what_it_wrote(csv_report) -> None:
    folder, result = csv_report
    lines = result.stdout.splitlines()
    assert lines[0] == f"wrote {folder / 'out' / 'report.html'}"
    assert lines[1].startswith(f"wrote {folder / 'out' / 'report.md'} (19 figure files")
    assert lines[2:] == [
        f"note: {task}: no GIF: the report was made from a CSV dataset, without the study's runs"
        for task in PAPER_COEFFICIENTS
    ]


def test_html_is_self_contained_and_every_image_decodes(csv_report) -> None:
    folder, _ = csv_report
    parser = _Images()
    parser.feed((folder / "out" / "report.html").read_text())
    assert parser.external == []
    # 3 trade-off scatters, 3 sensitivity figures, the learning curves, budget sensitivity, 3 best bodies.
    assert len(parser.sources) == 11
    for src in parser.sources:
        header, data = src.split(",", 1)
        assert header == "data:image/png;base64"
        image = Image.open(io.BytesIO(base64.b64decode(data, validate=True)))
        pixels = np.asarray(image.convert("RGB"), dtype=float)
        assert pixels.std() > 20


def test_the_table_stands_beside_the_papers(csv_report) -> None:
    folder, _ = csv_report
    markdown = (folder / "out" / "report.md").read_text()
    analysis = analyze(load_csv_dataset(folder / "study.csv"))
    for task, fit in analysis.regression.items():
        ours = f"| {task} | this study | " + " | ".join(f"{v:.6f}" for v in fit.params)
        ours += f" | {fit.r2:.6f} | {fit.r2_adj:.6f} | {fit.n} |"
        paper = PAPER_REGRESSION[task.split("-")[0]]
        theirs = f"| {task} | paper | - | {paper.beta1:.6f} | {paper.beta2:.6f} | {paper.r2:.6f} | - | - |"
        lines = markdown.splitlines()
        assert lines[lines.index(ours) + 1] == theirs
    html = (folder / "out" / "report.html").read_text()
    assert html.count('<tr class="paper">') == 3
    assert (
        '<td class="num">0.605433</td>' in html and "-7.169022" not in html
    )  # the paper's β0 is not compared


def test_markdown_links_resolve_and_every_section_is_there(csv_report) -> None:
    folder, _ = csv_report
    out = folder / "out"
    markdown = (out / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", markdown)
    assert len(links) == 11 and all((out / link).is_file() for link in links)
    assert all((out / link).with_suffix(".svg").is_file() for link in links if link.startswith("figures/"))
    for heading in (
        "## Study spec",
        "## Regression: fitness on morphological and control complexity",
        "## Trade-off between morphological and control complexity",
        "## Sensitivity to each morphology metric",
        "## Outcomes beyond fitness: cost and robustness",
        "## Learning curves",
        "## Beyond the paper: training budget, seed noise, transfer",
        "## MAP-Elites archive",
        "## Best robot per task",
        "## Caveats",
        "## Software versions",
    ):
        assert heading in markdown
    assert (
        "Walker-v0: N = 243 runs, 81 bodies, 3 controller sizes, 1 seed(s) per body and controller."
        in markdown
    )
    assert "Each body-controller pair was trained once" in markdown
    # The synthetic study has no outcome columns: the section says how a study computes them.
    assert "an \\[outcomes\\] table with energy = true and robustness = true" in markdown
    assert "| statsmodels |" in markdown
    for metric in METRIC_NAMES:
        assert f"| {metric} |" in markdown
    assert (out / MARKER).is_file()


def test_the_verdicts_budget_noise_ceiling_and_transfer_are_the_analyses_own(tmp_path) -> None:
    from morphcomp.analysis.budget import budget_sensitivity, half_budget_conclusions, noise_ceiling
    from morphcomp.analysis.comparisons import transfer_summary
    from morphcomp.analysis.tables import paper_verdicts

    runs, curves = synthetic_study(n_bodies=27, tasks=("Walker-v0",), eval_every=250_000)
    runs = runs.assign(evogym_fitness=runs["fitness"] * 0.9)
    seeds, _ = synthetic_study(n_bodies=9, tasks=("Walker-v0",), seeds=(0, 1, 2), rng_seed=5)
    dataset, replicates = prepare_dataset(runs, source="runs"), prepare_dataset(seeds, source="seeds")
    inputs = ReportInputs(dataset=dataset, title="t", curves=curves, replicates=replicates)
    files = write_report(inputs, tmp_path / "report", render_gifs=False)
    markdown = files.markdown.read_text()
    for v in paper_verdicts(analyze(dataset))["Walker-v0"]:
        assert (
            f"| {v.term} | {format_coefficient(v.estimate)} |" in markdown and f"| {v.words()} |" in markdown
        )
    for check in half_budget_conclusions(budget_sensitivity(curves, dataset)):
        assert f"- {check.sentence()}" in markdown
    assert (tmp_path / "report" / "figures" / "budget-sensitivity.png").is_file()
    c = noise_ceiling(replicates, reference=dataset)["Walker-v0"]
    r2 = analyze(dataset).regression["Walker-v0"].r2
    assert (
        f"| Walker-v0 | {c.groups} | {c.runs} | {c.between_seed_sd:.4g} | {c.ceiling:.4f} | {r2:.4f} |"
        in markdown
    )
    t = transfer_summary(dataset)["Walker-v0"]
    assert f"| Walker-v0 | {t.n} | {t.fitness_mean:.4f} | {t.evogym_mean:.4f} |" in markdown
    # Without replicates or an EvoGym column, each part says why it is absent.
    bare = write_report(ReportInputs(dataset=prepare_dataset(runs.drop(columns="evogym_fitness"), source="r"), title="b"),
                        tmp_path / "bare", render_gifs=False).markdown.read_text()  # fmt: skip
    assert "Not available: it needs learning curves" in bare
    assert "Not computed: give runs repeated over seeds" in bare
    assert "Not available: the runs were not re-evaluated in EvoGym" in bare
    # An EvoGym column that is all NaN (every re-evaluation failed) is said, not tabled.
    failed = write_report(ReportInputs(dataset=prepare_dataset(runs.assign(evogym_fitness=np.nan), source="f"),
                                       title="f"), tmp_path / "failed", render_gifs=False).markdown.read_text()  # fmt: skip
    assert "Not available: no run has a finite evogym_fitness" in failed


def test_chromium_renders_the_page_with_no_broken_image(csv_report, tmp_path) -> None:
    folder, _ = csv_report
    page = folder / "out" / "report.html"
    assert image_counts(page, tmp_path) == (11, 0)
    # The probe does catch a broken image.
    assert image_counts(page, tmp_path, '<img alt="bad" src="data:image/png;base64,AAAA">') == (12, 1)
    shot = tmp_path / "report.png"
    result = chromium(f"--screenshot={shot}", "--window-size=1280,2400", page.as_uri())
    assert shot.is_file(), result.stderr[-2000:]
    pixels = np.asarray(Image.open(shot).convert("L"), dtype=float)
    assert pixels.shape == (2400, 1280)
    assert (pixels < 128).mean() > 0.01  # text, tables and the first figure are drawn
    assert pixels[:120].min() < 64  # the title

    # The regression table, beside the paper's, as Chromium lays it out.
    layout = page_layout(page, tmp_path, "1280,2400")
    analysis = analyze(load_csv_dataset(folder / "study.csv"))
    table = layout["table"]
    assert layout["tableHeight"] > 0 and table[0][:2] == ["Task", "source"]
    for task, fit in analysis.regression.items():
        ours = [task, "this study", *(f"{v:.6f}" for v in fit.params), f"{fit.r2:.6f}", f"{fit.r2_adj:.6f}"]
        paper = PAPER_REGRESSION[task.split("-")[0]]
        theirs = [task, "paper", "-", *(f"{v:.6f}" for v in (paper.beta1, paper.beta2, paper.r2))]
        row = table.index([*ours, str(fit.n)])
        assert table[row + 1] == [*theirs, "-", "-"]
    # Each task's trade-off and box-plot figure is on the page, decoded at the size of its PNG.
    images = {image["alt"]: image for image in layout["images"]}
    for task in analysis.regression:
        for alt, name in (
            (f"{task}: trade-off scatter over the fitted plane", f"tradeoff-{task}.png"),
            (f"{task}: log2 FLOPs and fitness by metric level", f"sensitivity-{task}.png"),
        ):
            assert images[alt]["natural"] == list(Image.open(folder / "out" / "figures" / name).size)
            assert images[alt]["box"][2] > 300 and images[alt]["box"][3] > 100
    # And the first trade-off figure is painted: its box in a screenshot tall enough to hold it is in colour.
    left, top, width, height = images[
        f"{next(iter(analysis.regression))}: trade-off scatter over the fitted plane"
    ]["box"]
    bottom = int(top + height) + 20
    shot = tmp_path / "tradeoff.png"
    chromium(f"--screenshot={shot}", f"--window-size=1280,{bottom}", page.as_uri())
    box = np.asarray(Image.open(shot).convert("RGB"), dtype=float)[
        int(top) + 2 : int(top + height) - 2, int(left) + 2 : int(left + width) - 2
    ]
    colourful = (box.max(axis=2) - box.min(axis=2)) > 60  # viridis points and contour, not grey text
    assert colourful.mean() > 0.10


def test_an_existing_folder_that_is_not_a_report_is_never_replaced(tmp_path) -> None:
    runs, _ = synthetic_study(n_bodies=10, tasks=("Walker-v0",))
    runs.to_csv(tmp_path / "study.csv", index=False)
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "data.txt").write_text("keep me")
    result = morphcomp("report", str(tmp_path / "study.csv"), "--out", str(tmp_path / "precious"))
    assert_one_line_error(result, "is not a morphcomp report folder; choose another --out")
    assert (tmp_path / "precious" / "data.txt").read_text() == "keep me"


def test_bad_learning_curve_files_are_clear_errors(tmp_path) -> None:
    runs, _ = synthetic_study(n_bodies=5, tasks=("Walker-v0",))
    runs.to_csv(tmp_path / "study.csv", index=False)
    with pytest.raises(MorphcompError, match="no such learning-curves file"):
        ReportInputs.from_csv(tmp_path / "study.csv", curves_csv=tmp_path / "none.csv")
    (tmp_path / "curves.csv").write_text("run_key,task,timestep\nk,Walker-v0,0\n")
    with pytest.raises(MorphcompError, match=r"missing column\(s\) controller, mean_return"):
        ReportInputs.from_csv(tmp_path / "study.csv", curves_csv=tmp_path / "curves.csv")


def _stand_in_png(path: Path, colour: tuple[int, int, int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.zeros((120, 200, 3), dtype=np.uint8)
    image[20:100, 30:170] = colour
    Image.fromarray(image).save(path)


def test_study_folder_figures_degenerate_fits_and_replacing_a_report(tmp_path) -> None:
    runs, curves = synthetic_study(n_bodies=12, tasks=("Walker-v0", "ObstacleTraverser-v1"), rng_seed=8)
    obstacle = runs["task"] == "ObstacleTraverser-v1"
    runs.loc[obstacle, "flops"] = 142_848
    runs.loc[obstacle, "log2_flops"] = np.log2(142_848)
    study = tmp_path / "study"
    _stand_in_png(study / "bodies" / "archive.png", (200, 30, 30))
    _stand_in_png(study / "bodies" / "gallery.png", (30, 30, 200))
    (study / "runs").mkdir()
    inputs = ReportInputs(
        dataset=prepare_dataset(runs, source="study"),
        title="study",
        spec_text='[study]\nname = "demo"\n',
        curves=curves,
        study_dir=study,
    )
    out = tmp_path / "study" / "report"
    files = write_report(inputs, out)
    markdown = files.markdown.read_text()
    assert '```\n[study]\nname = "demo"\n```' in markdown
    assert "![MAP-Elites archive](figures/map-elites-archive.png)" in markdown
    assert "![Body gallery](figures/map-elites-gallery.png)" in markdown
    assert "Not estimated: log2_flops is constant (17.1241) across all 36 runs" in markdown
    assert (
        "ObstacleTraverser-v1: N = 36 runs, 12 bodies, 3 controller sizes, 1 seed(s) per body and controller. "
        "No regression was fitted" in markdown
    )
    missing = study / "runs" / runs.loc[runs[obstacle]["fitness"].idxmax(), "run_key"]
    assert f"ObstacleTraverser-v1: no GIF: the run folder {missing} is missing" in files.notes
    assert (out / "figures" / "tradeoff-ObstacleTraverser-v1.svg").is_file()

    # A new report replaces the previous one whole: nothing stale is left, nothing temporary beside it.
    walker = ReportInputs(dataset=prepare_dataset(runs[~obstacle], source="walker"), title="walker")
    replaced = write_report(walker, out, render_gifs=False)
    assert not (out / "figures" / "tradeoff-ObstacleTraverser-v1.svg").exists()
    assert sorted(p.relative_to(out).as_posix() for p in replaced.figures) == sorted(
        p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file() and p.parent != out
    )
    assert sorted(p.name for p in study.iterdir()) == ["bodies", "report", "runs"]
    assert "Walker-v0: no GIF: rendering was turned off (--no-gif)" in replaced.notes


@pytest.mark.slow
def test_a_real_run_gets_its_gif_in_the_report(tmp_path) -> None:
    from morphcomp.training import train

    study = tmp_path / "study"
    body = Body.from_text("33333/33333")
    run_key = f"{body.key}-Walker-v0-ppo-8x8-s0"
    result = train(
        body=body,
        task="Walker-v0",
        out_dir=study / "runs" / run_key,
        hidden=(8, 8),
        timesteps=256,
        overrides={"eval_interval": 128, "n_steps": 128},
        progress=False,
    )
    inputs = one_run_report_inputs(result, run_key=run_key, study_dir=study)
    files = write_report(inputs, tmp_path / "report")
    gif = tmp_path / "report" / "best" / "Walker-v0.gif"
    assert gif in files.figures and files.notes == ()
    frames = Image.open(gif)
    assert frames.format == "GIF" and frames.n_frames > 10
    markdown = files.markdown.read_text()
    assert f"one deterministic episode of the best policy (return {result.fitness:.4g})" in markdown
    assert "N = 1 runs is too few to fit 3 coefficients" in markdown
    assert "data:image/gif;base64," in files.html.read_text()
    assert json.loads((study / "runs" / run_key / "run.json").read_text())["fitness"] == result.fitness


def test_task_file_names_are_distinct_for_distinct_tasks(tmp_path) -> None:
    from morphcomp.report.sections import task_slug

    assert task_slug("Walker-v0") == "Walker-v0"
    assert task_slug("a.b") == "a_2eb" and task_slug("a_b") == "a_5fb"
    runs, _ = synthetic_study(n_bodies=12, tasks=("Walker-v0",))
    runs = pd.concat([runs.assign(task="a.b"), runs.assign(task="a_b")], ignore_index=True)
    files = write_report(
        ReportInputs(dataset=prepare_dataset(runs, source="t"), title="t"), tmp_path / "r", render_gifs=False
    )
    tradeoff = sorted(p.name for p in files.figures if p.name.startswith("tradeoff-") and p.suffix == ".png")
    assert tradeoff == ["tradeoff-a_2eb.png", "tradeoff-a_5fb.png"]


@given(st.text(max_size=12), st.text(max_size=12))
def test_slug_is_injective_and_file_name_safe(first: str, second: str) -> None:
    from morphcomp.report.sections import task_slug

    assert (task_slug(first) == task_slug(second)) == (first == second)
    assert re.fullmatch(r"[A-Za-z0-9_-]*", task_slug(first))


def test_a_report_stranded_by_a_kill_between_the_two_renames_is_restored(tmp_path) -> None:
    runs, _ = synthetic_study(n_bodies=12, tasks=("Walker-v0",))
    inputs = ReportInputs(dataset=prepare_dataset(runs, source="t"), title="t")
    out = tmp_path / "report"
    write_report(inputs, out, render_gifs=False)
    page = (out / "report.html").read_text()
    # The state the two-rename fallback leaves when killed between its renames (and an empty
    # '.old-' folder from a kill before the first).
    stranded = tmp_path / ".report.old-k1ll3d"
    stranded.mkdir()
    os.replace(out, stranded / "report")
    (tmp_path / ".report.old-empty").mkdir()
    # Even a report that then fails leaves the previous one back in place, and no '.old-' folder.
    with pytest.raises(MorphcompError, match="unknown x2"):
        write_report(inputs, out, x2="x", render_gifs=False)  # type: ignore[arg-type]
    assert (out / "report.html").read_text() == page
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]
    # And a good one says what it restored.
    (tmp_path / ".report.old-again").mkdir()
    os.replace(out, tmp_path / ".report.old-again" / "report")
    files = write_report(inputs, out, render_gifs=False)
    assert any(
        note.startswith(f"restored the previous report from {tmp_path / '.report.old-again' / 'report'}")
        for note in files.notes
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]


def _one_task_study(tmp_path: Path) -> tuple[ReportInputs, Path]:
    runs, _ = synthetic_study(n_bodies=12, tasks=("Walker-v0",))
    study = tmp_path / "study"
    run_dir = study / "runs" / runs.loc[runs["fitness"].idxmax(), "run_key"]
    run_dir.mkdir(parents=True)
    inputs = ReportInputs(dataset=prepare_dataset(runs, source="t"), title="t", study_dir=study)
    return inputs, run_dir


def test_a_renderer_that_fails_costs_the_gif_not_the_report(tmp_path) -> None:
    # The real renderer, in its child process, on a run folder without the run's files.
    inputs, run_dir = _one_task_study(tmp_path)
    (run_dir / "run.json").write_text("{not json")
    files = write_report(inputs, tmp_path / "report")
    reason = (
        f"Walker-v0: no GIF: rendering failed (MorphcompError: {run_dir / 'run.json'}: unreadable run.json ("
    )
    assert [note for note in files.notes if "GIF" in note] == [
        note for note in files.notes if note.startswith(reason)
    ]
    assert len([note for note in files.notes if "GIF" in note]) == 1
    assert reason in files.markdown.read_text()


def test_a_renderer_killed_by_a_signal_costs_the_gif_not_the_report(tmp_path, monkeypatch) -> None:
    import morphcomp.report.gif

    inputs, _ = _one_task_study(tmp_path)
    # A stand-in for a native crash in the renderer (EvoGym's viewer segfaults on a broken display):
    # the child process really dies of SIGSEGV; the report's handling of that is what is tested.
    monkeypatch.setattr(
        morphcomp.report.gif, "_GIF_CHILD", "import os, signal; os.kill(os.getpid(), signal.SIGSEGV)"
    )
    files = write_report(inputs, tmp_path / "report")
    assert "Walker-v0: no GIF: rendering failed (worker died from signal SIGSEGV)" in files.notes
    assert files.html.is_file()
    assert (
        "Walker-v0: no GIF: rendering failed (worker died from signal SIGSEGV)." in files.markdown.read_text()
    )


def test_user_strings_cannot_inject_markup_into_report_md(tmp_path) -> None:
    evil = "<script>alert(1)</script> *bold* [link](http://x) | `code` # _u_ &amp;"
    runs, _ = synthetic_study(n_bodies=20, tasks=("Walker-v0",))
    runs["task"] = evil
    spec = 'name = "a ``` b"\n````\n<img src=x onerror=alert(1)>\n'
    inputs = ReportInputs(dataset=prepare_dataset(runs, source="csv"), title=evil, spec_text=spec)
    markdown = write_report(inputs, tmp_path / "r", render_gifs=False).markdown.read_text()
    escaped = r"\<script\>alert(1)\</script\> \*bold\* \[link\](http://x) \| \`code\` \# \_u\_ \&amp;"
    assert f"# morphcomp report: {escaped}" in markdown
    assert f"### {escaped}: coefficients" in markdown
    # The spec is verbatim inside a fence longer than its longest run of backticks (four).
    assert f"\n`````\n{spec.rstrip()}\n`````\n" in markdown
    outside_spec = markdown.replace(spec.rstrip(), "")
    # Every < left is escaped: no tag can open, so no HTML reaches a Markdown renderer.
    assert re.findall(r"(?<!\\)<", outside_spec) == []
