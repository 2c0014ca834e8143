"""The analysis: dataset validation, the regression against an independent numpy/scipy computation,
the degenerate-input warnings, and the sensitivity analysis.

``synthetic_study`` here is the study-like fixture the plot and report tests use too.
"""

from __future__ import annotations

import json
import math
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats

from morphcomp import cli
from morphcomp.analysis.regression import PAPER_REGRESSION, analyze, fit_ols, paper_row
from morphcomp.analysis.tables import format_fit, format_text, paper_verdicts
from morphcomp.bodies.metrics import METRIC_NAMES
from morphcomp.dataset.validated import LEVEL_COLUMNS, NORM_COLUMNS, load_csv_dataset, prepare_dataset
from morphcomp.errors import MorphcompError
from tests.analysis_helpers import PAPER_COEFFICIENTS, cluster_robust_by_hand, synthetic_study
from tests.cli_helpers import assert_one_line_error, morphcomp

# --------------------------------------------------------------------------------------------------
# A study-like dataset


# --------------------------------------------------------------------------------------------------
# The regression, against numpy.linalg.lstsq and the textbook formulas


def reference_ols(design: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray | float]:
    """OLS by ``numpy.linalg.lstsq`` and the textbook formulas, independent of statsmodels."""
    n, k = design.shape
    beta, *_ = np.linalg.lstsq(design, y, rcond=None)
    residuals = y - design @ beta
    ssr = float(residuals @ residuals)
    tss = float(((y - y.mean()) ** 2).sum())
    dof = n - k
    se = np.sqrt(np.diag(ssr / dof * np.linalg.inv(design.T @ design)))
    t_crit = stats.t.ppf(0.975, dof)
    r2 = 1 - ssr / tss
    return {
        "beta": beta,
        "se": se,
        "ci95": np.column_stack([beta - t_crit * se, beta + t_crit * se]),
        "p": 2 * stats.t.sf(np.abs(beta / se), dof),
        "r2": r2,
        "r2_adj": 1 - (1 - r2) * (n - 1) / dof,
        "standardized": beta[1:] * design[:, 1:].std(axis=0, ddof=1) / y.std(ddof=1),
    }


def assert_betas_close(got: np.ndarray, want: np.ndarray, design: np.ndarray, y: np.ndarray) -> None:
    """Each coefficient to 1e-9 on the scale of its term: ``|Δβ_j|·rms(x_j) <= 1e-9·rms(y)``.

    With x2 = raw FLOPs (about 1e5) the coefficients differ in size by 1e5 and any two solvers differ
    in the last digits of the small ones; measured on the term's scale, the agreement is scale-free.
    """
    scale = np.sqrt((design**2).mean(axis=0)) / max(np.sqrt((y**2).mean()), 1e-300)
    np.testing.assert_array_less(np.abs(np.asarray(got) - want) * scale, 1e-9)


@st.composite
def regression_data(draw: st.DrawFn) -> dict:
    """A random dataset with known coefficients: controller sizes (a few distinct FLOPs, each shifted
    a little by the body's obs/act sizes), composite on [0, 1], optional noise and interaction."""
    n = draw(st.integers(6, 120))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    x2 = draw(st.sampled_from(["log2_flops", "flops"]))
    interaction = draw(st.booleans())
    noise = draw(st.sampled_from([0.0, 0.0, 0.3, 5.0]))
    coefficients = np.array(
        [draw(st.floats(-20, 20, allow_nan=False)) for _ in range(4 if interaction else 3)]
    )
    # A non-zero β2, so the fitness varies (constant fitness has its own test).
    coefficients[2] = draw(st.floats(0.05, 20)) * draw(st.sampled_from([-1, 1]))
    composite = rng.uniform(0, 1, n)
    sizes = rng.integers(2_000, 400_000, draw(st.integers(2, 6)))
    flops = rng.choice(sizes, n) + rng.integers(0, 500, n)
    flops[:2] = [1_000, 500_000]  # at least two controller sizes
    x2_values = np.log2(flops) if x2 == "log2_flops" else flops.astype(float)
    columns = [composite, x2_values] + ([composite * x2_values] if interaction else [])
    design = np.column_stack([np.ones(n), *columns])
    fitness = design @ coefficients + noise * rng.normal(size=n)
    frame = pd.DataFrame({"task": "Walker-v0", "composite": composite, "flops": flops, "fitness": fitness})
    return {
        "frame": frame,
        "x2": x2,
        "interaction": interaction,
        "noise": noise,
        "coefficients": coefficients,
    }


def analyze_json(path: Path, *args: str) -> dict:
    """``morphcomp analyze PATH --json ARGS`` in this process (the console script's code path)."""
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli.main(["analyze", str(path), "--json", *args]) == 0
    return json.loads(out.getvalue())


@given(data=regression_data())
def test_analyze_json_agrees_with_numpy_lstsq_and_recovers_exact_coefficients(data: dict) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "data.csv"
        data["frame"].to_csv(path, index=False)
        args = ["--x2", data["x2"], *(["--interaction"] if data["interaction"] else [])]
        result = analyze_json(path, *args)["regression"]["Walker-v0"]
        read = pd.read_csv(path)  # the reference sees exactly what the command read
    x2 = np.log2(read["flops"]) if data["x2"] == "log2_flops" else read["flops"].astype(float)
    columns = [read["composite"], x2] + ([read["composite"] * x2] if data["interaction"] else [])
    design = np.column_stack([np.ones(len(read)), *columns])
    y = read["fitness"].to_numpy()
    ref = reference_ols(design, y)
    k = design.shape[1]
    got = np.array([result[f"beta{i}"] for i in range(k)])
    assert result["n"] == len(read)
    assert_betas_close(got, ref["beta"], design, y)
    assert abs(result["r2"] - ref["r2"]) <= 1e-9
    assert abs(result["r2_adj"] - ref["r2_adj"]) <= 1e-9 * max(1, (len(y) - 1) / (len(y) - k))
    if data["noise"] == 0:
        assert_betas_close(got, data["coefficients"], design, y)
        assert result["r2"] == pytest.approx(1, abs=1e-9)
        assert any("exactly on the fitted plane" in w for w in result["warnings"])
    else:
        # Standard errors, CIs, p and standardised coefficients: the textbook formulas.
        np.testing.assert_allclose(result["se"], ref["se"], rtol=1e-6)
        np.testing.assert_allclose(
            np.array(result["ci95"]), ref["ci95"], rtol=1e-6, atol=1e-6 * ref["se"].max()
        )
        np.testing.assert_allclose(result["p"], ref["p"], rtol=1e-5, atol=1e-12)
        np.testing.assert_allclose(result["standardized"][1:], ref["standardized"], rtol=1e-6, atol=1e-9)
    assert result["standardized"][0] is None
    few = len(y) < 10 * k
    assert any("fewer than 10 per coefficient" in w for w in result["warnings"]) == few


def test_standardised_coefficients_equal_a_fit_on_z_scores() -> None:
    runs, _ = synthetic_study(n_bodies=30, tasks=("Walker-v0",), rng_seed=3)
    fit = analyze(prepare_dataset(runs, source="test")).regression["Walker-v0"]
    z = runs[["fitness", "composite", "log2_flops"]].apply(lambda c: (c - c.mean()) / c.std(ddof=1))
    beta, *_ = np.linalg.lstsq(
        np.column_stack([np.ones(len(z)), z["composite"], z["log2_flops"]]), z["fitness"]
    )
    assert fit.standardized is not None
    np.testing.assert_allclose(fit.standardized[1:], beta[1:], rtol=1e-9)


def test_the_paper_coefficients_are_recovered_from_a_noise_free_study() -> None:
    runs, _ = synthetic_study(noise=0.0)
    analysis = analyze(prepare_dataset(runs, source="test"))
    for task, (b0, b1, b2) in PAPER_COEFFICIENTS.items():
        fit = analysis.regression[task]
        assert fit.n == 81 * 3
        np.testing.assert_allclose(fit.params, [b0, b1, b2], rtol=1e-9, atol=1e-9)
        row = paper_row(task)
        assert row is not None and (row.beta0, row.beta1, row.beta2) == (b0, b1, b2)


# --------------------------------------------------------------------------------------------------
# Degenerate input: warnings instead of meaningless numbers


def small_frame(n: int, **columns: object) -> pd.DataFrame:
    rng = np.random.default_rng(n)
    frame = pd.DataFrame(
        {
            "task": "Walker-v0",
            "composite": rng.uniform(0, 1, n),
            "flops": rng.choice([10_000, 40_000, 150_000], n),
            "fitness": rng.normal(size=n),
        }
    )
    for name, value in columns.items():
        frame[name] = value
    return frame


def test_constant_flops_is_refused_with_the_reason_and_the_fix(tmp_path) -> None:
    frame = small_frame(60, flops=142_848)
    rng = np.random.default_rng(1)
    for name in METRIC_NAMES:
        frame[f"{name}_norm"] = rng.uniform(0, 1, 60)
    frame.to_csv(tmp_path / "data.csv", index=False)
    result = analyze_json(tmp_path / "data.csv")
    fit = result["regression"]["Walker-v0"]
    assert fit["beta0"] is None and fit["beta1"] is None and fit["beta2"] is None
    assert fit["r2"] is None and fit["se"] is None and fit["p"] is None
    (warning,) = fit["warnings"]
    assert "log2_flops is constant (17.1241)" in warning and "vary the controller hidden sizes" in warning
    # The per-metric regression leaves the constant FLOPs out and still estimates the metrics.
    per_metric = result["sensitivity"]["Walker-v0"]["metric_regression"]
    assert per_metric["terms"] == ["const", *NORM_COLUMNS]
    assert per_metric["beta1"] is not None
    assert "log2_flops is constant" in per_metric["warnings"][0]
    text = morphcomp("analyze", str(tmp_path / "data.csv"))
    assert text.returncode == 0, text.stderr
    assert "not estimated: log2_flops is constant" in text.stdout
    walker = next(line for line in text.stdout.splitlines() if line.startswith("Walker-v0 "))
    assert walker.split()[1:] == ["-", "-", "-", "-", "60"]


@pytest.mark.parametrize(
    ("n", "refused"),
    [(2, True), (3, True), (4, False), (29, False)],
)
def test_too_few_runs(n: int, refused: bool) -> None:
    fit = fit_ols(small_frame(n), "fitness", ("composite", "flops"))
    if refused:
        assert not fit.ok and fit.params is None and fit.r2 is None
        assert f"N = {n} runs is too few to fit 3 coefficients (at least 4 are needed" in fit.warnings[0]
    else:
        assert fit.ok
        assert any(f"only N = {n} runs for 3 coefficients" in w for w in fit.warnings)


def test_collinear_predictors_are_refused() -> None:
    frame = small_frame(40)
    frame["log2_flops"] = 3 * frame["composite"] + 10
    fit = fit_ols(frame, "fitness", ("composite", "log2_flops"))
    assert not fit.ok
    assert "collinear (design rank 2 < 3)" in fit.warnings[0]


def test_constant_fitness_has_no_r2() -> None:
    fit = fit_ols(small_frame(40, fitness=2.5), "fitness", ("composite", "flops"))
    assert fit.ok and fit.r2 is None and fit.r2_adj is None
    assert fit.params is not None and fit.params[0] == pytest.approx(2.5, abs=1e-9)
    assert fit.standardized == (None, None, None)
    assert "fitness is constant" in fit.warnings[0]


def test_one_controller_size_still_has_flops_varying_with_the_body() -> None:
    # One architecture, but obs/act sizes differ between bodies: log2 FLOPs is not constant.
    runs, _ = synthetic_study(n_bodies=40, tasks=("Walker-v0",), controllers=((256, 256),), rng_seed=5)
    fit = analyze(prepare_dataset(runs, source="test")).regression["Walker-v0"]
    assert fit.ok and runs["log2_flops"].nunique() > 1


# --------------------------------------------------------------------------------------------------
# The dataset


def test_only_log2_flops_is_enough_and_flops_are_derived() -> None:
    frame = small_frame(20)
    frame["log2_flops"] = np.log2(frame.pop("flops"))
    dataset = prepare_dataset(frame, source="t")
    np.testing.assert_allclose(np.log2(dataset.frame["flops"]), frame["log2_flops"], rtol=1e-15)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda f: f.drop(columns=["fitness"]), "missing column(s) fitness"),
        (lambda f: f.drop(columns=["flops"]), "missing column(s) flops or log2_flops"),
        (lambda f: f.drop(columns=["task", "composite"]), "missing column(s) task, composite"),
        (
            lambda f: f.assign(fitness=["x", *f["fitness"][1:]]),
            "column 'fitness' has 1 non-numeric values (first: 'x'",
        ),
        (lambda f: f.assign(flops=[0, *f["flops"][1:]]), "column 'flops' has values <= 0"),
        (
            lambda f: f.assign(composite=[math.inf, *f["composite"][1:]]),
            "column 'composite' has infinite values",
        ),
        (
            lambda f: f.assign(log2_flops=np.log2(f["flops"]) + 0.01),
            "flops and log2_flops disagree in 20 rows",
        ),
        (lambda f: f.iloc[:0], "the dataset has no runs"),
        (lambda f: f.assign(fitness=np.nan), "no row has fitness, composite and FLOPs all filled in"),
        (lambda f: f.assign(heterogeneity_level=-1), "'heterogeneity_level' must hold whole numbers >= 0"),
        (lambda f: f.assign(symmetry_level=0.5), "'symmetry_level' must hold whole numbers >= 0"),
    ],
)
def test_bad_datasets_are_clear_errors(change, message: str) -> None:
    with pytest.raises(MorphcompError, match=r"^t: ") as err:
        prepare_dataset(change(small_frame(20)), source="t")
    assert message in str(err.value)


def test_rows_with_missing_values_are_dropped_and_noted() -> None:
    frame = small_frame(20)
    frame.loc[[3, 7], "fitness"] = np.nan
    dataset = prepare_dataset(frame, source="t")
    assert len(dataset.frame) == 18
    assert dataset.notes == ("dropped 2 of 20 rows with missing values (fitness 2)",)


def test_a_missing_flops_cell_is_filled_from_the_other_column_and_rows_lacking_both_are_dropped(
    tmp_path,
) -> None:
    frame = small_frame(40)
    frame["log2_flops"] = np.log2(frame["flops"])
    expected = frame.copy()
    frame.loc[3, "log2_flops"] = np.nan  # derivable from flops
    frame.loc[5, "flops"] = np.nan  # derivable from log2_flops
    frame.loc[9, ["flops", "log2_flops"]] = np.nan  # lacks both: dropped
    frame.to_csv(tmp_path / "d.csv", index=False)
    dataset = load_csv_dataset(tmp_path / "d.csv")
    assert dataset.notes == ("dropped 1 of 40 rows with missing values (flops 1)",)
    kept = expected.drop(index=9).reset_index(drop=True)
    np.testing.assert_allclose(dataset.frame["log2_flops"], kept["log2_flops"], rtol=1e-15)
    np.testing.assert_allclose(dataset.frame["flops"], kept["flops"], rtol=1e-12)
    fit = analyze(dataset).regression["Walker-v0"]
    assert fit.ok and fit.n == 39


def test_the_flops_columns_are_compared_only_where_both_are_filled() -> None:
    frame = small_frame(20)
    frame["log2_flops"] = np.log2(frame["flops"])
    frame.loc[0, "log2_flops"] = np.nan
    frame.loc[4, "log2_flops"] += 0.01
    with pytest.raises(
        MorphcompError, match=r"^t: flops and log2_flops disagree in 1 rows \(first: data row 5"
    ):
        prepare_dataset(frame, source="t")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda f: f.drop(columns=["flops"]).assign(log2_flops=[1100.0, *np.log2(f["flops"][1:])]),
            "t: column 'log2_flops' gives non-finite FLOPs in data row 1 (2**1100 overflows)",
        ),
        (
            lambda f: f.assign(fitness=[*f["fitness"][:2], -math.inf, *f["fitness"][3:]]),
            "t: column 'fitness' has infinite values in 1 rows (first: data row 3)",
        ),
        (
            lambda f: f.assign(flops=[math.inf, *f["flops"][1:]]),
            "t: column 'flops' has infinite values in 1 rows (first: data row 1)",
        ),
    ],
)
def test_non_finite_values_are_one_line_errors_naming_the_column_and_row(change, message: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow RuntimeWarning on the way
        with pytest.raises(MorphcompError) as err:
            prepare_dataset(change(small_frame(20)), source="t")
    assert message in str(err.value) and "\n" not in str(err.value)


def test_levels_are_derived_at_the_tertiles_over_bodies_when_absent() -> None:
    # Nine bodies with values 0.1 .. 0.9; body 0 is trained three times (counted once).
    values = np.round(np.arange(1, 10) / 10, 2)
    frame = pd.DataFrame({"body_key": [f"b{i}" for i in range(9)], "v": values})
    frame = pd.concat([frame, frame.iloc[[0, 0]]], ignore_index=True)
    runs = small_frame(len(frame))
    for name in NORM_COLUMNS:
        runs[name] = frame["v"]
    runs["body_key"] = frame["body_key"]
    runs["symmetry_norm"] = 0.5  # all tied: one level
    dataset = prepare_dataset(runs, source="t")
    # Tertiles of 0.1..0.9 are 0.3667 and 0.6333: 0.1-0.3 low, 0.4-0.6 mid, 0.7-0.9 high.
    assert dataset.frame["heterogeneity_level"].tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2, 0, 0]
    assert set(dataset.frame["symmetry_level"]) == {0}
    assert dataset.has_metrics
    assert (
        "levels 0-2 derived at the tertiles" in dataset.notes[0]
        and "not the MAP-Elites bins" in dataset.notes[0]
    )


def test_bodies_outside_the_archive_make_every_level_derived() -> None:
    runs, _ = synthetic_study(n_bodies=20, tasks=("Walker-v0",), controllers=((64, 64),), rng_seed=2)
    runs = runs.astype({c: object for c in LEVEL_COLUMNS})
    runs.loc[:4, list(LEVEL_COLUMNS)] = None  # as the store writes bodies given explicitly
    dataset = prepare_dataset(runs, source="t")
    assert "5 of 20 rows have no MAP-Elites level" in dataset.notes[0]
    expected = prepare_dataset(runs.drop(columns=list(LEVEL_COLUMNS)), source="t").frame
    assert dataset.frame[list(LEVEL_COLUMNS)].equals(expected[list(LEVEL_COLUMNS)])


def test_unreadable_files_are_clear_errors(tmp_path) -> None:
    assert_one_line_error(morphcomp("analyze", str(tmp_path / "none.csv")), "no such dataset file")
    (tmp_path / "bad.csv").write_text("task,fitness\nWalker-v0,1\n")
    with pytest.raises(MorphcompError, match=r"bad\.csv: missing column\(s\) composite"):
        load_csv_dataset(tmp_path / "bad.csv")
    (tmp_path / "binary.csv").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(MorphcompError, match=r"binary\.csv: not a readable CSV dataset"):
        load_csv_dataset(tmp_path / "binary.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(MorphcompError, match=r"empty\.csv: not a readable CSV dataset"):
        load_csv_dataset(tmp_path / "empty.csv")


# --------------------------------------------------------------------------------------------------
# Sensitivity


def test_level_summaries_and_kruskal_wallis_by_hand() -> None:
    fitness = [1.0, 3.0, 2.0, 10.0, 20.0, 30.0, 40.0]
    frame = pd.DataFrame(
        {
            "task": "Walker-v0",
            "fitness": fitness,
            "composite": np.linspace(0, 1, 7),
            "log2_flops": [12.0, 12.0, 14.0, 14.0, 17.0, 17.0, 17.0],
            **{c: np.linspace(0, 1, 7) ** (i + 1) for i, c in enumerate(NORM_COLUMNS)},
            **{c: [0, 0, 0, 1, 1, 2, 2] for c in LEVEL_COLUMNS},
        }
    )
    sens = analyze(prepare_dataset(frame, source="t")).sensitivity["Walker-v0"]
    het = sens.metrics[0]
    assert het.levels == (0, 1, 2)
    assert [s.n for s in het.response] == [3, 2, 2]
    assert [s.median for s in het.response] == [2.0, 15.0, 35.0]
    assert [s.mean for s in het.response] == [2.0, 15.0, 35.0]
    assert (het.response[0].q1, het.response[0].q3) == (1.5, 2.5)  # linear interpolation
    assert [s.median for s in het.log2_flops] == [12.0, 15.5, 17.0]
    # Kruskal-Wallis by hand: ranks 1,3,2 | 4,5 | 6,7; H = 12/(n(n+1)) Σ R_i²/n_i - 3(n+1), no ties.
    h = 12 / (7 * 8) * (6**2 / 3 + 9**2 / 2 + 13**2 / 2) - 3 * 8
    assert het.response_p == pytest.approx(stats.chi2.sf(h, 2), rel=1e-12)


def test_the_sensitivity_tables_use_the_chosen_outcome() -> None:
    # evogym_fitness is fitness reversed, one run has none (NaN): by hand, per heterogeneity level,
    # the medians of the runs that have it; the per-metric regression fits it, not fitness.
    fitness = [1.0, 3.0, 2.0, 10.0, 20.0, 30.0, 40.0]
    evogym = [40.0, 30.0, np.nan, 20.0, 10.0, 3.0, 1.0]
    frame = pd.DataFrame(
        {
            "task": "Walker-v0",
            "fitness": fitness,
            "evogym_fitness": evogym,
            "composite": np.linspace(0, 1, 7),
            "log2_flops": [12.0, 12.0, 14.0, 14.0, 17.0, 17.0, 17.0],
            **{c: np.linspace(0, 1, 7) ** (i + 1) for i, c in enumerate(NORM_COLUMNS)},
            **{c: [0, 0, 0, 1, 1, 2, 2] for c in LEVEL_COLUMNS},
        }
    )
    analysis = analyze(prepare_dataset(frame, source="t"), outcome="evogym_fitness")
    sens = analysis.sensitivity["Walker-v0"]
    het = sens.metrics[0]
    assert [s.n for s in het.response] == [2, 2, 2]
    assert [s.median for s in het.response] == [35.0, 15.0, 2.0]
    assert [s.n for s in het.log2_flops] == [2, 2, 2]
    assert sens.outcome == "evogym_fitness" and sens.metric_regression.n == 6
    h = 12 / (6 * 7) * (11**2 / 2 + 7**2 / 2 + 3**2 / 2) - 3 * 7  # ranks 6,5 | 4,3 | 2,1
    assert het.response_p == pytest.approx(stats.chi2.sf(h, 2), rel=1e-12)
    text = format_text(analysis)
    assert "median evogym_fitness [runs]" in text and "p(evogym_fitness)" in text
    assert "per-metric regression: evogym_fitness ~" in text
    as_json = analysis.to_json()["sensitivity"]["Walker-v0"]
    assert as_json["outcome"] == "evogym_fitness"
    assert as_json["metrics"]["heterogeneity"]["levels"]["0"]["evogym_fitness"]["median"] == 35.0


def test_per_metric_regression_recovers_metric_coefficients() -> None:
    runs, _ = synthetic_study(n_bodies=40, tasks=("Walker-v0",), rng_seed=4)
    weights = np.array([1.5, -2.0, 0.5, 3.0])
    runs["fitness"] = 0.7 + runs[list(NORM_COLUMNS)].to_numpy() @ weights + 0.25 * runs["log2_flops"]
    fit = analyze(prepare_dataset(runs, source="t")).sensitivity["Walker-v0"].metric_regression
    assert fit.terms == ("const", *NORM_COLUMNS, "log2_flops")
    np.testing.assert_allclose(fit.params, [0.7, *weights, 0.25], rtol=1e-9, atol=1e-9)
    sd = runs[[*NORM_COLUMNS, "log2_flops"]].std(ddof=1).to_numpy()
    np.testing.assert_allclose(
        fit.standardized[1:], np.array([*weights, 0.25]) * sd / runs["fitness"].std(ddof=1)
    )


# --------------------------------------------------------------------------------------------------
# Text and JSON output


def test_text_output_is_the_paper_table_with_the_paper_rows(tmp_path) -> None:
    runs, _ = synthetic_study()
    runs.to_csv(tmp_path / "study.csv", index=False)
    result = morphcomp("analyze", str(tmp_path / "study.csv"))
    assert result.returncode == 0, result.stderr
    data = analyze_json(tmp_path / "study.csv")
    lines = result.stdout.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("Task"))
    assert lines[header].split() == ["Task", "β0", "β1", "β2", "R²", "N"]
    for offset, task in enumerate(PAPER_COEFFICIENTS):
        ours, paper = lines[header + 1 + 2 * offset].split(), lines[header + 2 + 2 * offset].split()
        fit = data["regression"][task]
        assert ours == [task, *(f"{fit[f'beta{i}']:.6f}" for i in range(3)), f"{fit['r2']:.6f}", "243"]
        row = PAPER_REGRESSION[task.split("-")[0]]
        assert paper == [
            "paper",
            "-",  # β0 is not compared: it moves with any rescaling of FLOPs
            f"{row.beta1:.6f}",
            f"{row.beta2:.6f}",
            f"{row.r2:.6f}",
            "-",
        ]
    assert data["paper"]["Walker-v0"] == {
        "beta0": -7.169022,
        "beta1": 0.605433,
        "beta2": 0.581487,
        "r2": 0.193674,
    }
    sens = data["sensitivity"]["Walker-v0"]
    assert set(sens["metrics"]) == set(METRIC_NAMES)
    assert set(sens["metrics"]["symmetry"]["levels"]["2"]) == {"log2_flops", "fitness"}
    assert "Sensitivity: median fitness [runs] per metric level" in result.stdout


def test_interaction_adds_beta3_and_text_has_no_paper_value_for_it(tmp_path) -> None:
    runs, _ = synthetic_study(n_bodies=30, tasks=("Walker-v0",), rng_seed=6)
    dataset = prepare_dataset(runs, source="t")
    analysis = analyze(dataset, interaction=True)
    fit = analysis.regression["Walker-v0"]
    assert fit.terms == ("const", "composite", "log2_flops", "composite:log2_flops")
    x1, x2 = runs["composite"].to_numpy(), runs["log2_flops"].to_numpy()
    design = np.column_stack([np.ones(len(runs)), x1, x2, x1 * x2])
    np.testing.assert_allclose(
        fit.predict({"composite": x1, "log2_flops": x2}), design @ np.array(fit.params)
    )
    text = format_text(analysis)
    assert "fitness ~ composite + log2_flops + composite:log2_flops" in text
    paper_line = next(line for line in text.splitlines() if line.startswith("  paper"))
    assert paper_line.split()[4] == "-"


def test_the_paper_agreement_lines_follow_our_intervals_signs_and_p_values() -> None:
    # Walker-v0 made with the paper's β0 and β2 but β1 = -3 and little noise: the paper's β1 is far
    # outside our interval and of the other sign; its β0 and β2 are the truth, so inside.
    b0, _, b2 = PAPER_COEFFICIENTS["Walker-v0"]
    runs, _ = synthetic_study(tasks=("Walker-v0",), coefficients={"Walker-v0": (b0, -3.0, b2)}, noise=0.05)
    analysis = analyze(prepare_dataset(runs, source="t"))
    fit = analysis.regression["Walker-v0"]
    lines = format_text(analysis).splitlines()
    start = lines.index("  Walker-v0:")
    assert lines[start - 1].startswith("Against the paper's Table 2")
    verdicts = [line.split(": ", 1)[1] for line in lines[start + 1 : start + 3]]
    assert verdicts == [
        "outside our CI; opposite sign; ours significant",
        "inside our CI; same sign; ours significant",
    ]  # β0 is not compared
    for line, i in zip(lines[start + 1 : start + 3], (1, 2), strict=True):
        lo, hi = fit.ci95[i]
        assert f"[{lo:.4g}, {hi:.4g}]" in line and f"{fit.params[i]:.6f}" in line
        assert f"std. {fit.standardized[i]:>7.3f}" in line
    assert lines[start + 3].split() == ["R²", f"{fit.r2:.6f}", "paper", "0.193674"]


def test_beta2_of_a_one_controller_design_is_marked_not_comparable() -> None:
    runs, _ = synthetic_study(tasks=("Walker-v0",), controllers=((256, 256),), noise=0.05)
    analysis = analyze(prepare_dataset(runs, source="t"))
    (beta1, beta2) = paper_verdicts(analysis)["Walker-v0"]
    low, high = runs["log2_flops"].min(), runs["log2_flops"].max()
    assert beta1.not_comparable is None
    assert beta2.not_comparable == (
        f"one controller, so log2 FLOPs moves only with the body ({low:.2f} to {high:.2f}, "
        f"{high - low:.2f} doublings)"
    )
    assert beta2.words().startswith("not comparable: one controller")


def test_the_paper_agreement_of_a_constant_fitness_says_what_is_not_estimated() -> None:
    runs, _ = synthetic_study(n_bodies=30, tasks=("Walker-v0",), rng_seed=9)
    text = format_text(analyze(prepare_dataset(runs.assign(fitness=2.0), source="t")))
    lines = text.splitlines()
    start = lines.index("  Walker-v0:")
    assert lines[start + 3].split() == ["R²", "-", "paper", "0.193674"]


def test_no_paper_agreement_for_a_model_that_is_not_the_papers() -> None:
    runs, _ = synthetic_study(n_bodies=30, tasks=("Walker-v0",), rng_seed=8)
    dataset = prepare_dataset(runs, source="t")
    assert "Against the paper" in format_text(analyze(dataset))
    for analysis in (
        analyze(dataset, interaction=True),
        analyze(dataset, x2="flops"),
        analyze(dataset, outcome="final_return"),
    ):
        assert "Against the paper" not in format_text(analysis)


def test_tasks_outside_the_paper_have_no_paper_row() -> None:
    assert paper_row("Climber-v0") is None
    assert paper_row("ObstacleTraverser-v1") is PAPER_REGRESSION["ObstacleTraverser"]


def test_a_study_csv_round_trips(tmp_path) -> None:
    runs, _ = synthetic_study(n_bodies=10, tasks=("Walker-v0",))
    runs.to_csv(tmp_path / "s.csv", index=False)
    dataset = load_csv_dataset(tmp_path / "s.csv")
    assert dataset.notes == () and dataset.has_metrics
    pd.testing.assert_frame_equal(dataset.frame[["fitness", "log2_flops"]], runs[["fitness", "log2_flops"]])


def test_raw_flops_coefficients_keep_their_digits_and_the_paper_row_is_flagged() -> None:
    runs, _ = synthetic_study(n_bodies=30, tasks=("Walker-v0",), rng_seed=7)
    analysis = analyze(prepare_dataset(runs, source="t"), x2="flops")
    beta2 = analysis.regression["Walker-v0"].params[2]
    assert abs(beta2) < 0.01
    text = format_text(analysis)
    row = next(line for line in text.splitlines() if line.startswith("Walker-v0 "))
    assert row.split()[3] == f"{beta2:.6g}"
    assert "note: the paper's x2 is log2 FLOPs, so its β0 and β2 are on another scale" in text
    assert "note: the paper" not in format_text(analyze(prepare_dataset(runs, source="t")))


def test_the_x2_choices_are_defined_once_and_match_the_analysis_type() -> None:
    from typing import get_args

    from morphcomp.commands import analyze as analyze_command
    from morphcomp.commands import report as report_command
    from morphcomp.dataset.validated import X2Column

    assert report_command.X2_CHOICES is analyze_command.X2_CHOICES
    assert get_args(X2Column) == analyze_command.X2_CHOICES
    with pytest.raises(MorphcompError, match="unknown x2 'x': choose one of log2_flops, flops"):
        analyze(prepare_dataset(small_frame(40), source="t"), x2="x")  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------------
# Standard errors clustered by body


def test_repeated_bodies_get_standard_errors_clustered_by_body() -> None:
    # 12 bodies x 4 controller sizes: a body effect shared by its runs, as in the control sweep.
    rng = np.random.default_rng(8)
    bodies = np.repeat(np.arange(12), 4)
    composite = rng.uniform(0, 1, 12)[bodies]
    log2_flops = np.tile([10.0, 12.0, 14.0, 16.0], 12)
    fitness = 1 + 2 * composite + 0.5 * log2_flops + rng.normal(0, 1, 12)[bodies] + rng.normal(0, 0.3, 48)
    frame = pd.DataFrame(
        {
            "body_key": [f"b{b}" for b in bodies],
            "composite": composite,
            "log2_flops": log2_flops,
            "fitness": fitness,
        }
    )
    fit = fit_ols(frame, "fitness", ("composite", "log2_flops"))
    design = np.column_stack([np.ones(48), composite, log2_flops])
    expected = cluster_robust_by_hand(design, fitness, bodies)
    np.testing.assert_allclose(fit.se, expected, rtol=1e-10)
    assert fit.se_kind == "clustered by body (12 bodies)"
    half = stats.t.ppf(0.975, 11) * expected  # t on G - 1 degrees of freedom
    np.testing.assert_allclose([hi for _, hi in fit.ci95], np.asarray(fit.params) + half, rtol=1e-10)
    plain = fit_ols(frame, "fitness", ("composite", "log2_flops"), cluster_by_body=False)
    assert plain.se_kind == "OLS" and plain.params == fit.params
    # The body effect makes composite's OLS SE optimistic; clustering widens it.
    assert fit.se[1] > plain.se[1]
    one_each = frame.drop_duplicates("body_key")
    assert fit_ols(one_each, "fitness", ("composite", "log2_flops")).se_kind == "OLS"
    assert "SE clustered by body (12 bodies)" in "\n".join(format_fit(fit))
