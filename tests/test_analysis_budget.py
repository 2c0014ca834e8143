"""morphcomp.analysis.budget: budget sensitivity, noise ceiling and the interaction model, on
constructed data whose answers are known exactly or computed by hand."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy import stats

from morphcomp.analysis.budget import (
    budget_sensitivity,
    conclusion,
    fitness_at_checkpoints,
    half_budget_conclusions,
    noise_ceiling,
    protocol_mismatches,
    r2_confidence_interval,
)
from morphcomp.analysis.comparisons import (
    design_comparison,
    interaction_comparison,
    own_goals_transfer_summary,
    paired_comparison,
    transfer_summary,
)
from morphcomp.analysis.ols import fit_ols
from morphcomp.dataset.validated import Dataset, prepare_dataset
from morphcomp.errors import MorphcompError
from morphcomp.plots.budget import budget_sensitivity_figure
from tests.cli_helpers import assert_one_line_error, morphcomp

STEPS = (1000, 2000, 3000, 4000)
# Per checkpoint: (β0, β1, β2) of the exact plane the constructed returns lie on; each rises with the
# step, and composite and log2 FLOPs are positive, so every run's return rises too and the best
# evaluation so far is the latest one.
PLANES = {1000: (-2.0, 0.5, 0.10), 2000: (-1.5, 0.8, 0.15), 3000: (-1.0, 1.1, 0.20), 4000: (-0.5, 1.4, 0.30)}


def _runs(n: int = 24, task: str = "Walker-v0", seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    return pd.DataFrame(
        {
            "run_key": [f"{task}-r{i}" for i in range(n)],
            "task": task,
            "body_key": [f"b{i}" for i in range(n)],
            "controller": "256x256",
            "composite": rng.uniform(0.2, 0.9, n),
            "log2_flops": rng.uniform(11.0, 17.5, n),
        }
    )


def _exact_study(tasks: tuple[str, ...] = ("Walker-v0", "ObstacleTraverser-v1")):
    """A dataset and learning curves whose returns at every checkpoint lie exactly on PLANES."""
    runs = pd.concat([_runs(task=task, seed=i) for i, task in enumerate(tasks)], ignore_index=True)
    curves = []
    for step in STEPS:
        b0, b1, b2 = PLANES[step]
        curves.append(
            pd.DataFrame(
                {
                    "run_key": runs["run_key"],
                    "timestep": step,
                    "mean_return": b0 + b1 * runs["composite"] + b2 * runs["log2_flops"],
                }
            )
        )
    curves = pd.concat(curves, ignore_index=True)
    runs["fitness"] = curves.groupby("run_key")["mean_return"].max().loc[runs["run_key"]].to_numpy()
    return prepare_dataset(runs, source="constructed"), curves


# --- budget sensitivity ---------------------------------------------------------------------------


def test_budget_sensitivity_recovers_the_plane_of_every_checkpoint() -> None:
    dataset, curves = _exact_study()
    frame = budget_sensitivity(curves, dataset)
    assert list(dict.fromkeys(frame["task"])) == dataset.tasks
    assert len(frame) == 2 * len(STEPS) * 3
    for step, (_, b1, b2) in PLANES.items():
        at = frame[frame["timestep"] == step].set_index(["task", "quantity"])
        for task in dataset.tasks:
            assert at.loc[(task, "beta1"), "estimate"] == pytest.approx(b1, abs=1e-9)
            assert at.loc[(task, "beta2"), "estimate"] == pytest.approx(b2, abs=1e-9)
            assert at.loc[(task, "r2"), "estimate"] == pytest.approx(1.0, abs=1e-12)
            assert (at.loc[(task, "r2"), "ci_low"], at.loc[(task, "r2"), "ci_high"]) == (1.0, 1.0)
            assert at.loc[(task, "beta1"), "n"] == 24
            assert at.loc[(task, "beta2"), "term"] == "log2_flops"


def test_the_last_checkpoint_is_the_datasets_fitness() -> None:
    dataset, curves = _exact_study(("Walker-v0",))
    at = fitness_at_checkpoints(curves, dataset)
    last = at[at["timestep"] == max(STEPS)].set_index("run_key")["fitness"]
    expected = dataset.frame.set_index("run_key")["fitness"]
    np.testing.assert_array_equal(last.loc[expected.index].to_numpy(), expected.to_numpy())


def test_best_and_last_by_hand() -> None:
    runs = _runs(n=2)
    runs["fitness"] = [3.0, 5.0]
    dataset = prepare_dataset(runs, source="constructed")
    # Run 0: evaluations 1, 3, 2 at 10, 20, 30; run 1 stopped training after 20, and its first
    # evaluation was at 20, so it has no value at 10 or at 30.
    curves = pd.DataFrame(
        {
            "run_key": ["Walker-v0-r0"] * 3 + ["Walker-v0-r1"],
            "timestep": [10, 20, 30, 20],
            "mean_return": [1.0, 3.0, 2.0, 5.0],
        }
    )
    for statistic, expected in (("best", [1.0, 3.0, 5.0, 3.0]), ("last", [1.0, 3.0, 5.0, 2.0])):
        at = fitness_at_checkpoints(curves, dataset, statistic=statistic)
        assert at["timestep"].tolist() == [10, 20, 20, 30]
        assert at["run_key"].tolist() == ["Walker-v0-r0", "Walker-v0-r0", "Walker-v0-r1", "Walker-v0-r0"]
        assert at["fitness"].tolist() == expected
    # A checkpoint between evaluations takes the value of the latest one before it (run 1's
    # training ended at 20, before 25).
    at = fitness_at_checkpoints(curves, dataset, statistic="last", checkpoints=[25])
    assert at["run_key"].tolist() == ["Walker-v0-r0"] and at["fitness"].tolist() == [3.0]


def test_a_checkpoint_with_too_few_runs_is_refused_not_fitted() -> None:
    dataset, curves = _exact_study(("Walker-v0",))
    curves = curves[(curves["timestep"] > 1000) | curves["run_key"].isin(["Walker-v0-r0", "Walker-v0-r1"])]
    frame = budget_sensitivity(curves, dataset)
    first = frame[frame["timestep"] == 1000]
    assert first["estimate"].isna().all()
    assert "too few" in first["note"].iloc[0]
    assert frame[frame["timestep"] == 2000]["estimate"].notna().all()


def test_bad_curves_are_one_clear_error() -> None:
    dataset, curves = _exact_study(("Walker-v0",))
    with pytest.raises(MorphcompError, match="missing column"):
        fitness_at_checkpoints(curves.drop(columns="timestep"), dataset)
    with pytest.raises(MorphcompError, match="no learning curve belongs"):
        fitness_at_checkpoints(curves.assign(run_key="other"), dataset)
    with pytest.raises(MorphcompError, match="not a finite number"):
        fitness_at_checkpoints(curves.assign(mean_return="x"), dataset)
    with pytest.raises(MorphcompError, match="unknown statistic"):
        fitness_at_checkpoints(curves, dataset, statistic="mean")  # type: ignore[arg-type]


def _budget_row(task: str, step: int, quantity: str, estimate: float, lo: float, hi: float) -> dict:
    return {"task": task, "timestep": step, "n": 30, "quantity": quantity, "term": "", "estimate": estimate,
            "ci_low": lo, "ci_high": hi, "p": math.nan, "note": ""}  # fmt: skip


def test_half_budget_conclusions_by_hand() -> None:
    rows = []
    for step in (100, 250, 400, 600):
        # β1 is negative at every checkpoint; β2 only becomes significant after 250 steps.
        rows.append(_budget_row("T", step, "beta1", -1.0, -1.5, -0.5))
        rows.append(_budget_row("T", step, "beta2", 0.2, 0.1 if step > 250 else -0.1, 0.3))
        rows.append(_budget_row("T", step, "r2", 0.3, 0.1, 0.5))
    checks = half_budget_conclusions(pd.DataFrame(rows))
    by = {c.quantity: c for c in checks}
    # Half of 600 is 300; the latest checkpoint at or before it is 250.
    assert by["beta1"].half_step == 250 and by["beta1"].final_step == 600
    assert (by["beta1"].final, by["beta1"].half, by["beta1"].holds) == ("negative", "negative", True)
    assert (by["beta2"].final, by["beta2"].half, by["beta2"].holds) == ("positive", "not significant", False)
    assert "does not hold" in by["beta2"].sentence() and "holds" in by["beta1"].sentence()


def test_conclusion_categories() -> None:
    assert conclusion(1.0, 0.5, 1.5) == "positive"
    assert conclusion(-1.0, -1.5, -0.5) == "negative"
    assert conclusion(0.1, -0.5, 0.7) == "not significant"
    assert conclusion(math.nan, math.nan, math.nan) == "not estimated"


def test_r2_interval_solves_its_defining_equations() -> None:
    n, k, r2 = 40, 2, 0.35
    lo, hi = r2_confidence_interval(r2, n, k)
    df2 = n - k - 1
    f = (r2 / k) / ((1 - r2) / df2)
    # ρ² = λ / (λ + n)  <=>  λ = n ρ² / (1 − ρ²)
    for rho2, probability in ((lo, 0.975), (hi, 0.025)):
        lam = n * rho2 / (1 - rho2)
        assert stats.ncf.cdf(f, k, df2, lam) == pytest.approx(probability, abs=1e-8)
    lo90, hi90 = r2_confidence_interval(r2, n, k, level=0.90)
    assert 0 < lo < lo90 < hi90 < hi < 1


def test_r2_interval_edges() -> None:
    # F = 0: P(F' <= 0) = 0 for every λ, so both limits are at λ = 0.
    assert r2_confidence_interval(0.0, 20, 2) == (0.0, 0.0)
    # A small R²: even λ = 0 leaves P(F' <= F) below 0.975, so the lower limit is 0.
    assert r2_confidence_interval(0.01, 20, 2)[0] == 0.0
    with pytest.raises(MorphcompError, match="n > k"):
        r2_confidence_interval(0.5, 3, 2)


def test_budget_figure_draws_every_task_and_quantity(tmp_path) -> None:
    from morphcomp.plots import save_figure

    dataset, curves = _exact_study()
    frame = budget_sensitivity(curves, dataset)
    figure = budget_sensitivity_figure(frame)
    axes = figure.get_axes()
    assert len(axes) == 3 * 2
    # Row-major: the first row is β1; its line holds the four checkpoints' estimates.
    line = axes[0].get_lines()[0]
    np.testing.assert_allclose(line.get_ydata(), [PLANES[s][1] for s in STEPS], atol=1e-9)
    assert axes[0].get_title() == "Walker-v0 (N = 24)"
    written = save_figure(figure, tmp_path / "budget.png")
    assert written[0].stat().st_size > 10_000


# --- noise ceiling --------------------------------------------------------------------------------


def _replicates(
    fitness: list[float], bodies: list[str], controllers: list[str] | None = None
) -> pd.DataFrame:
    n = len(fitness)
    return pd.DataFrame(
        {
            "run_key": [f"r{i}" for i in range(n)],
            "task": "Walker-v0",
            "body_key": bodies,
            "controller": controllers or ["256x256"] * n,
            "composite": [0.5] * n,
            "log2_flops": [17.0] * n,
            "fitness": fitness,
        }
    )


def test_noise_ceiling_by_hand() -> None:
    # Groups: a = {1, 3} (SS 2), b = {4, 6, 8} (SS 8), c = {5} (one run, left out).
    # N = 5, G = 2: s_w² = 10 / 3. The five runs' mean is 4.4, SS_T = 29.2, s_T² = 7.3.
    frame = _replicates([1, 3, 4, 6, 8, 5], ["a", "a", "b", "b", "b", "c"])
    result = noise_ceiling(prepare_dataset(frame, source="constructed"))["Walker-v0"]
    assert (result.groups, result.runs, result.within_dof, result.total_runs) == (2, 5, 3, 5)
    assert result.within_variance == pytest.approx(10 / 3, abs=1e-12)
    assert result.between_seed_sd == pytest.approx(math.sqrt(10 / 3), abs=1e-12)
    assert result.total_variance == pytest.approx(7.3, abs=1e-12)
    assert result.ceiling == pytest.approx(1 - (10 / 3) / 7.3, abs=1e-12)
    assert result.r2_cell_means == pytest.approx(1 - 10 / 29.2, abs=1e-12)
    assert not result.reference
    # σ_w² lies in [SS_w / χ²(0.975, 3), SS_w / χ²(0.025, 3)] = [10 / 9.3484, 10 / 0.21580].
    low, high = result.ceiling_ci
    assert low == pytest.approx(1 - 10 / 0.2157953 / 7.3, rel=1e-6)
    assert high == pytest.approx(1 - 10 / 9.3484036 / 7.3, rel=1e-6)
    assert low < result.ceiling < high


def test_noise_ceiling_against_a_reference_study() -> None:
    frame = _replicates([1, 3, 4, 6, 8], ["a", "a", "b", "b", "b"])
    # The reference's six runs: mean 5, SS 70, s_T² = 14.
    reference = _replicates([0, 2, 4, 6, 8, 10], list("uvwxyz"))
    result = noise_ceiling(
        prepare_dataset(frame, source="constructed"), reference=prepare_dataset(reference, source="ref")
    )["Walker-v0"]
    assert (result.total_variance, result.total_runs, result.reference) == (pytest.approx(14.0), 6, True)
    assert result.ceiling == pytest.approx(1 - (10 / 3) / 14, abs=1e-12)


def test_runs_of_other_controllers_or_presets_are_not_replicates() -> None:
    frame = _replicates([1, 3, 4, 6], ["a", "a", "a", "a"], ["16x16", "16x16", "64x64", "64x64"])
    result = noise_ceiling(prepare_dataset(frame, source="constructed"))["Walker-v0"]
    assert result.groups == 2 and result.within_variance == pytest.approx((2 + 2) / 2)
    frame = frame.assign(controller="16x16", preset=["sane", "paper", "sane", "paper"])
    result = noise_ceiling(prepare_dataset(frame, source="constructed"))["Walker-v0"]
    # Groups {1, 4} (sane) and {3, 6} (paper): SS 4.5 each, s_w² = 9 / 2.
    assert result.groups == 2 and result.within_variance == pytest.approx(4.5)


def test_noise_ceiling_without_replicates_is_one_clear_error() -> None:
    frame = _replicates([1, 2, 3], ["a", "b", "c"])
    with pytest.raises(MorphcompError, match="no task has two runs of one body and controller"):
        noise_ceiling(prepare_dataset(frame, source="constructed"))


def _with_task(frame: pd.DataFrame, task: str, protocol: str | None) -> pd.DataFrame:
    frame = frame.assign(task=task, run_key=[f"{task}-{key}" for key in frame["run_key"]])
    return frame if protocol is None else frame.assign(fitness_protocol=protocol)


def test_a_goal_task_is_not_compared_across_fitness_protocols() -> None:
    replicates = pd.concat(
        [
            _with_task(_replicates([1, 3, 4, 6, 8], ["a", "a", "b", "b", "b"]), task, "held-out")
            for task in ("BidirectionalWalker-v0", "ObstacleTraverser-v1")
        ],
        ignore_index=True,
    )
    # The reference predates protocols (no column), so its fitness is the best evaluation return.
    reference = pd.concat(
        [
            _with_task(_replicates([0, 2, 4, 6, 8, 10], list("uvwxyz")), task, None)
            for task in ("BidirectionalWalker-v0", "ObstacleTraverser-v1", "Walker-v0")
        ],
        ignore_index=True,
    )
    replicates_set = prepare_dataset(replicates, source="seeds")
    reference_set = prepare_dataset(reference, source="reproduction")
    refused = protocol_mismatches(replicates_set, reference_set)
    assert list(refused) == ["BidirectionalWalker-v0"]
    assert "held-out against the reference's best-eval" in refused["BidirectionalWalker-v0"]
    # ObstacleTraverser-v1 is deterministic: both protocols give the same number, so it is compared;
    # Walker-v0 has no replicates and is left out.
    result = noise_ceiling(replicates_set, reference=reference_set)
    assert list(result) == ["ObstacleTraverser-v1"]
    assert result["ObstacleTraverser-v1"].ceiling == pytest.approx(1 - (10 / 3) / 14, abs=1e-12)
    only_goals = prepare_dataset(replicates[replicates["task"] == "BidirectionalWalker-v0"], source="seeds")
    with pytest.raises(MorphcompError, match="fitness protocols differ"):
        noise_ceiling(only_goals, reference=reference_set)
    held_out_reference = prepare_dataset(reference.assign(fitness_protocol="held-out"), source="rerun")
    assert protocol_mismatches(only_goals, held_out_reference) == {}
    assert list(noise_ceiling(only_goals, reference=held_out_reference)) == ["BidirectionalWalker-v0"]


def test_replicates_that_share_no_task_with_the_reference_are_one_clear_error() -> None:
    replicates = prepare_dataset(_replicates([1, 3, 4, 6], ["a", "a", "b", "b"]), source="seeds")
    reference = prepare_dataset(
        _with_task(_replicates([0, 2, 4], list("uvw")), "Climber-v0", None), source="ref"
    )
    with pytest.raises(MorphcompError, match="share no task"):
        noise_ceiling(replicates, reference=reference)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.integers(min_value=2, max_value=4), min_size=3, max_size=8),
    st.integers(min_value=0, max_value=2**32 - 1),
)
def test_ceiling_is_the_adjusted_r2_of_cell_means_and_bounds_any_body_controller_model(
    sizes: list[int], seed: int
) -> None:
    """Invariants, proved so:

    - R²_cells = 1 − SS_w/SS_T is in [0, 1], since 0 ≤ SS_w ≤ SS_T (group means minimise the
      squared error within each group, and the grand mean is one candidate for each).
    - ceiling = 1 − (SS_w/(N − G)) / (SS_T/(N − 1)) = 1 − (1 − R²_cells)(N − 1)/(N − G), and as
      N − 1 ≥ N − G it is at most R²_cells (it can be negative, so [0, 1] is not an invariant).
    - Every predictor of the paper's model is constant within a group, so its design's columns lie
      in the span of the group indicators: its least-squares residual is at least SS_w, so its
      R² is at most R²_cells.
    """
    rng = np.random.default_rng(seed)
    groups = len(sizes)
    # Two controllers and several bodies: each group one body × controller, composite the body's.
    bodies = [f"b{g // 2}" for g in range(groups)]
    controllers = ["16x16" if g % 2 else "64x64" for g in range(groups)]
    composite = {b: rng.uniform(0, 1) for b in set(bodies)}
    rows = []
    for g, size in enumerate(sizes):
        log2_flops = 12.0 + 2.0 * (g % 2) + composite[bodies[g]]
        for _ in range(size):
            rows.append(
                {"task": "T", "body_key": bodies[g], "controller": controllers[g],
                 "composite": composite[bodies[g]], "log2_flops": log2_flops,
                 "fitness": rng.normal(g % 3, 1.0)}
            )  # fmt: skip
    frame = pd.DataFrame(rows)
    result = noise_ceiling(prepare_dataset(frame, source="constructed"))["T"]
    n = len(frame)
    assert 0.0 <= result.r2_cell_means <= 1.0
    assert result.ceiling <= result.r2_cell_means + 1e-12
    adjusted = 1 - (1 - result.r2_cell_means) * (n - 1) / (n - groups)
    assert result.ceiling == pytest.approx(adjusted, abs=1e-9)
    fit = fit_ols(frame, "fitness", ("composite", "log2_flops"))
    assume(fit.ok)
    assert fit.r2 is not None and fit.r2 <= result.r2_cell_means + 1e-9


# --- interaction model ----------------------------------------------------------------------------


def test_interaction_model_recovers_the_slope_at_the_mean() -> None:
    runs = _runs(n=40)
    c = runs["composite"] - runs["composite"].mean()
    f = runs["log2_flops"] - runs["log2_flops"].mean()
    runs["fitness"] = 0.5 + 2.0 * c + 3.0 * f + 4.0 * c * f
    result = interaction_comparison(prepare_dataset(runs, source="constructed")).set_index("model")
    assert result.loc["interaction", "beta2"] == pytest.approx(3.0, abs=1e-9)
    assert result.loc["interaction", "beta3"] == pytest.approx(4.0, abs=1e-9)
    assert result.loc["interaction", "r2"] == pytest.approx(1.0, abs=1e-12)
    assert math.isnan(result.loc["paper", "beta3"])
    expected = np.corrcoef(runs["composite"], runs["log2_flops"])[0, 1]
    assert result.loc["paper", "corr_composite_x2"] == pytest.approx(expected, abs=1e-12)


def test_without_interaction_both_models_give_the_same_beta2() -> None:
    runs = _runs(n=40)
    runs["fitness"] = -7.0 + 0.6 * runs["composite"] + 0.58 * runs["log2_flops"]
    result = interaction_comparison(prepare_dataset(runs, source="constructed")).set_index("model")
    assert result.loc["paper", "beta2"] == pytest.approx(0.58, abs=1e-9)
    assert result.loc["interaction", "beta2"] == pytest.approx(0.58, abs=1e-9)
    assert result.loc["interaction", "beta3"] == pytest.approx(0.0, abs=1e-9)


def _beta2_and_se(frame: pd.DataFrame) -> tuple[float, float]:
    """β2 of fitness ~ composite + log2_flops and its SE, by the normal equations in NumPy."""
    design = np.column_stack([np.ones(len(frame)), frame["composite"], frame["log2_flops"]])
    y = frame["fitness"].to_numpy()
    beta = np.linalg.solve(design.T @ design, design.T @ y)
    sigma2 = ((y - design @ beta) ** 2).sum() / (len(y) - 3)
    return float(beta[2]), float(math.sqrt(sigma2 * np.linalg.inv(design.T @ design)[2, 2]))


def test_design_comparison_by_hand(tmp_path) -> None:
    from tests.analysis_helpers import cluster_robust_by_hand, synthetic_study

    sizes = ((16, 16), (32, 32), (64, 64), (128, 128), (256, 256))
    free_runs, _ = synthetic_study(n_bodies=27, tasks=("Walker-v0",), controllers=sizes, rng_seed=11)
    confounded_runs, _ = synthetic_study(
        tasks=("Walker-v0", "ObstacleTraverser-v1"), controllers=((256, 256),)
    )
    free = prepare_dataset(free_runs, source="free")
    confounded = prepare_dataset(confounded_runs, source="confounded")
    [(task, c)] = design_comparison(free, confounded).items()  # the task both have
    assert task == "Walker-v0"
    # The free design's 27 bodies are the first 27 of the same archive: left out of the other fit.
    walker = confounded_runs[confounded_runs["task"] == task]
    disjoint = walker[~walker["body_key"].isin(set(free_runs["body_key"]))]
    assert (c.free_n, c.confounded_n, c.shared_bodies) == (135, 54, 27) and len(disjoint) == 54
    (b_free, _), (b_conf, se_conf) = _beta2_and_se(free_runs), _beta2_and_se(disjoint)
    # The free design repeats each body over 5 controllers: its SE is clustered by body (CR1).
    design = np.column_stack([np.ones(len(free_runs)), free_runs["composite"], free_runs["log2_flops"]])
    codes = pd.factorize(free_runs["body_key"])[0]
    se_free = float(cluster_robust_by_hand(design, free_runs["fitness"].to_numpy(), codes)[2])
    assert (c.free_se_kind, c.confounded_se_kind) == ("clustered by body (27 bodies)", "OLS")
    assert (c.free_beta2, c.free_se) == pytest.approx((b_free, se_free), rel=1e-9)
    assert (c.confounded_beta2, c.confounded_se) == pytest.approx((b_conf, se_conf), rel=1e-9)
    assert c.difference == pytest.approx(b_free - b_conf, rel=1e-9)
    assert c.difference_se == pytest.approx(math.sqrt(se_free**2 + se_conf**2), rel=1e-9)
    z = (b_free - b_conf) / math.sqrt(se_free**2 + se_conf**2)
    assert c.p == pytest.approx(2 * (1 - stats.norm.cdf(abs(z))), rel=1e-9)
    assert c.free_corr == pytest.approx(np.corrcoef(free_runs["composite"], free_runs["log2_flops"])[0, 1])
    free_runs.to_csv(tmp_path / "free.csv", index=False)
    confounded_runs.to_csv(tmp_path / "confounded.csv", index=False)
    args = ("analyze", str(tmp_path / "free.csv"), "--confounded", str(tmp_path / "confounded.csv"))
    result = morphcomp(*args)
    assert result.returncode == 0, result.stderr
    verdict = "differ" if c.p < 0.05 else "do not differ"
    line = (
        f"  the two designs' β2 {verdict} at p < 0.05; the confounded fit leaves out the 27 bodies both train"
    )
    assert line in result.stdout.splitlines()
    document = json.loads(morphcomp(*args, "--json").stdout)
    assert document["design_comparison"][task]["confounded_n"] == 54


def test_the_extra_analyses_refuse_outcome_and_interaction(tmp_path) -> None:
    data = tmp_path / "data.csv"
    _transfer_dataset().frame.to_csv(data, index=False)
    for flag in (("--outcome", "evogym_fitness"), ("--interaction",)):
        assert_one_line_error(morphcomp("analyze", str(data), "--transfer", *flag), "regression table only")


def test_paired_comparison_by_hand(tmp_path) -> None:
    here = _runs(n=5).assign(seed=0, fitness=[1.0, 2.0, 3.0, 4.0, 5.0])
    # The other dataset holds runs 0-3 of the same bodies (run 4 is its own), another seed of body 0,
    # and one run of another controller: only the four same configurations pair.
    there = pd.concat(
        [
            here.iloc[:4].assign(fitness=[1.0, 1.5, 3.5, 3.0]),
            here.iloc[:1].assign(seed=1, fitness=9.0),
            here.iloc[:1].assign(controller="16x16", fitness=9.0),
        ]
    )
    [(task, c)] = paired_comparison(
        prepare_dataset(here, source="h"), prepare_dataset(there, source="t")
    ).items()
    assert task == "Walker-v0" and c.n == 4
    # Differences 0, 0.5, -0.5, 1: mean 0.25, sample variance (0.0625 + 0.0625 + 0.5625 + 0.5625) / 3.
    assert (c.mean, c.other_mean, c.difference) == pytest.approx((2.5, 2.25, 0.25), abs=1e-12)
    half = 3.182446305284263 * math.sqrt(1.25 / 3 / 4)  # t(0.975, 3), from tables
    assert (c.difference_ci_low, c.difference_ci_high) == pytest.approx((0.25 - half, 0.25 + half), abs=1e-9)
    assert (c.better, c.worse, c.ties, c.largest_difference) == (2, 1, 1, 1.0)
    here.to_csv(tmp_path / "h.csv", index=False)
    there.to_csv(tmp_path / "t.csv", index=False)
    row = next(
        line
        for line in morphcomp(
            "analyze", str(tmp_path / "h.csv"), "--paired", str(tmp_path / "t.csv")
        ).stdout.splitlines()
        if line.startswith("Walker-v0")
    )
    assert row.split()[:7] == ["Walker-v0", "4", "5", "6", "2.5000", "2.2500", "0.2500"]
    assert row.split()[-4:] == ["2", "1", "1", "1"]
    assert (c.runs, c.other_runs) == (5, 6)


def test_paired_comparison_names_what_it_cannot_pair(tmp_path) -> None:
    here = pd.concat([_runs(n=3), _runs(n=2, task="ObstacleTraverser-v1")]).assign(seed=0, fitness=1.0)
    there = here[here["task"] == "Walker-v0"].assign(seed="0", fitness=2.0)  # the seed read as text
    here.to_csv(tmp_path / "h.csv", index=False)
    there.to_csv(tmp_path / "t.csv", index=False)
    result = morphcomp("analyze", str(tmp_path / "h.csv"), "--paired", str(tmp_path / "t.csv"))
    assert result.returncode == 0, result.stderr
    assert f"  no run paired in ObstacleTraverser-v1 of {tmp_path / 'h.csv'}" in result.stdout.splitlines()
    # Two presets' runs of the same configurations in one file cannot be paired one to one.
    pd.concat([there, there.assign(preset="paper")]).to_csv(tmp_path / "both.csv", index=False)
    assert_one_line_error(
        morphcomp("analyze", str(tmp_path / "h.csv"), "--paired", str(tmp_path / "both.csv")),
        "several runs of one body, task, controller and seed",
    )


def test_paired_comparison_without_shared_runs_is_one_clear_error(tmp_path) -> None:
    here = _runs(n=3).assign(seed=0, fitness=1.0)
    there = here.assign(seed=1)
    here.to_csv(tmp_path / "h.csv", index=False)
    there.to_csv(tmp_path / "t.csv", index=False)
    assert_one_line_error(
        morphcomp("analyze", str(tmp_path / "h.csv"), "--paired", str(tmp_path / "t.csv")), "nothing to pair"
    )


# --- transfer -------------------------------------------------------------------------------------


def _transfer_dataset() -> Dataset:
    """Five Walker-v0 runs, one with a negative training fitness, and an NaN EvoGym value left out."""
    frame = _runs(n=6)
    frame["fitness"] = [1.0, 2.0, 3.0, 4.0, -1.0, 2.5]
    frame["evogym_fitness"] = [0.5, 2.0, 2.7, 4.4, 0.2, math.nan]
    return prepare_dataset(frame, source="constructed")


def test_transfer_summary_by_hand() -> None:
    summary = transfer_summary(_transfer_dataset())["Walker-v0"]
    assert summary.n == 5
    assert summary.fitness_mean == pytest.approx(9.0 / 5, abs=1e-12)
    assert summary.evogym_mean == pytest.approx(9.8 / 5, abs=1e-12)
    # Differences -0.5, 0, -0.3, 0.4, 1.2: mean 0.16, sample variance 1.812 / 4 = 0.453, 5 runs.
    assert summary.difference == pytest.approx(0.16, abs=1e-12)
    half = 2.7764451051977987 * math.sqrt(0.453 / 5)  # t(0.975, 4), from tables
    assert (summary.difference_ci_low, summary.difference_ci_high) == pytest.approx(
        (0.16 - half, 0.16 + half), abs=1e-9
    )
    # Ranks: fitness 2 3 4 5 1, EvoGym 2 3 4 5 1: the same order.
    assert summary.spearman == pytest.approx(1.0, abs=1e-12)
    fast, evogym = np.array([1.0, 2.0, 3.0, 4.0, -1.0]), np.array([0.5, 2.0, 2.7, 4.4, 0.2])
    expected = ((fast - fast.mean()) * (evogym - evogym.mean())).sum() / math.sqrt(
        ((fast - fast.mean()) ** 2).sum() * ((evogym - evogym.mean()) ** 2).sum()
    )
    assert summary.pearson == pytest.approx(expected, abs=1e-12)
    # Ratios over the four positive fitness values: 0.5, 1.0, 0.9, 1.1.
    assert summary.ratio_runs == 4
    assert summary.ratio_median == pytest.approx(0.95, abs=1e-12)
    assert summary.kept_80 == pytest.approx(0.75, abs=1e-12)


def test_the_transfer_with_evogyms_own_goal_draws_is_its_own_table_for_random_goal_tasks(tmp_path) -> None:
    # Walker-v0 repeats its EvoGym fitness in the own-goals column (its episodes are deterministic);
    # BidirectionalWalker-v0's own-goals values are other numbers, summarised by hand.
    walker = _runs(n=4).assign(fitness=[1.0, 2.0, 3.0, 4.0], evogym_fitness=[1.0, 2.0, 3.0, 4.0])
    walker["evogym_own_goals_fitness"] = walker["evogym_fitness"]
    goals = _runs(n=4, task="BidirectionalWalker-v0", seed=1).assign(
        fitness=[1.0, 2.0, 4.0, -1.0], evogym_fitness=[1.0, 2.0, 4.0, -1.0],
        evogym_own_goals_fitness=[0.5, 1.0, 5.0, 0.0],
    )  # fmt: skip
    dataset = prepare_dataset(pd.concat([walker, goals], ignore_index=True), source="constructed")
    own = own_goals_transfer_summary(dataset)
    assert list(own) == ["BidirectionalWalker-v0"]
    summary = own["BidirectionalWalker-v0"]
    assert (summary.n, summary.fitness_mean, summary.evogym_mean) == (
        4,
        pytest.approx(1.5),
        pytest.approx(1.625),
    )
    assert summary.difference == pytest.approx(0.125)  # differences -0.5, -1, 1, 1
    assert summary.spearman == pytest.approx(1.0)  # ranks 2 3 4 1 in both
    # Ratios over the three positive fitness values: 0.5, 0.5, 1.25.
    assert (summary.ratio_runs, summary.ratio_median, summary.kept_80) == (3, 0.5, pytest.approx(1 / 3))
    assert transfer_summary(dataset)["BidirectionalWalker-v0"].difference == 0.0  # the episodes' goals

    data = tmp_path / "data.csv"
    dataset.frame.to_csv(data, index=False)
    shown = morphcomp("analyze", str(data), "--transfer")
    assert shown.returncode == 0, shown.stderr
    title = "with EvoGym's own goal draws"
    assert shown.stdout.count(title) == 1
    own_rows = [
        line for line in shown.stdout.split(title)[1].splitlines() if line.startswith(("Walker", "Bidir"))
    ]
    assert [row.split()[:2] for row in own_rows] == [["BidirectionalWalker-v0", "4"]]
    document = json.loads(morphcomp("analyze", str(data), "--transfer", "--json").stdout)
    assert list(document["transfer_own_goals"]) == ["BidirectionalWalker-v0"]
    assert document["transfer_own_goals"]["BidirectionalWalker-v0"]["evogym_mean"] == pytest.approx(1.625)
    walker_only = tmp_path / "walker.csv"
    prepare_dataset(walker, source="w").frame.to_csv(walker_only, index=False)
    assert title not in morphcomp("analyze", str(walker_only), "--transfer").stdout


def test_transfer_needs_the_evogym_column(tmp_path) -> None:
    dataset, _ = _exact_study(("Walker-v0",))
    with pytest.raises(MorphcompError, match=r"\[outcomes\] transfer = true"):
        transfer_summary(dataset)
    data = tmp_path / "data.csv"
    dataset.frame.to_csv(data, index=False)
    assert_one_line_error(morphcomp("analyze", str(data), "--transfer"), "evogym_fitness")


def test_transfer_of_a_task_without_both_values_is_said_and_valid_json(tmp_path) -> None:
    frame = _runs(n=4)
    frame["fitness"] = [1.0, 2.0, 3.0, 4.0]
    frame["evogym_fitness"] = [1.0, math.nan, math.nan, math.nan]  # one run: no CI, no correlation
    other = _runs(n=3, task="ObstacleTraverser-v1")
    other["fitness"], other["evogym_fitness"] = [1.0, 2.0, 3.0], math.nan  # none
    data = tmp_path / "data.csv"
    pd.concat([frame, other]).to_csv(data, index=False)
    document = json.loads(morphcomp("analyze", str(data), "--transfer", "--json").stdout)
    walker = document["transfer"]["Walker-v0"]
    assert walker["n"] == 1 and walker["difference"] == 0.0 and walker["difference_ci_low"] is None
    assert document["transfer"]["ObstacleTraverser-v1"]["n"] == 0
    text = morphcomp("analyze", str(data), "--transfer").stdout
    row = next(line for line in text.splitlines() if line.startswith("ObstacleTraverser-v1"))
    assert row.split(None, 2)[1:] == ["0", "no run has both a finite fitness and a finite evogym_fitness"]


def test_cli_prints_the_transfer_table(tmp_path) -> None:
    data = tmp_path / "data.csv"
    _transfer_dataset().frame.to_csv(data, index=False)
    result = morphcomp("analyze", str(data), "--transfer")
    assert result.returncode == 0, result.stderr
    row = next(line for line in result.stdout.splitlines() if line.startswith("Walker-v0"))
    assert row.split()[:5] == ["Walker-v0", "5", "1.8000", "1.9600", "0.1600"]
    assert row.split()[-3:] == ["4", "0.950", "0.750"]


# --- command line ---------------------------------------------------------------------------------


def test_cli_prints_the_three_analyses_as_json(tmp_path) -> None:
    dataset, curves = _exact_study(("Walker-v0",))
    data, curves_csv, figure = tmp_path / "data.csv", tmp_path / "curves.csv", tmp_path / "budget.png"
    frame = dataset.frame.copy()
    # Two seeds of every body, the second 0.5 higher: s_w² = 0.125 in every group.
    seeds = frame.assign(fitness=frame["fitness"] + 0.5, run_key=frame["run_key"] + "-s1")
    replicates = tmp_path / "seeds.csv"
    pd.concat([frame, seeds]).to_csv(replicates, index=False)
    frame.to_csv(data, index=False)
    curves.to_csv(curves_csv, index=False)
    result = morphcomp(
        "analyze", str(data), "--budget-sensitivity", "--curves", str(curves_csv), "--figure", str(figure),
        "--noise-ceiling", str(replicates), "--interaction-comparison", "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    document = json.loads(result.stdout)
    rows = document["budget_sensitivity"]["rows"]
    beta2 = {r["timestep"]: r["estimate"] for r in rows if r["quantity"] == "beta2"}
    assert beta2 == {s: pytest.approx(PLANES[s][2], abs=1e-9) for s in STEPS}
    assert [c["quantity"] for c in document["budget_sensitivity"]["half_budget"]] == ["beta1", "beta2"]
    ceiling = document["noise_ceiling"]["Walker-v0"]
    assert ceiling["within_variance"] == pytest.approx(0.125, abs=1e-12)
    assert ceiling["total_variance"] == pytest.approx(float(np.var(frame["fitness"], ddof=1)), abs=1e-12)
    assert ceiling["r2"] == pytest.approx(1.0, abs=1e-12)
    assert [r["model"] for r in document["interaction_comparison"]] == ["paper", "interaction"]
    assert figure.with_suffix(".png").stat().st_size > 10_000 and figure.with_suffix(".svg").exists()


def test_cli_needs_curves_for_a_dataset_file(tmp_path) -> None:
    dataset, _ = _exact_study(("Walker-v0",))
    data = tmp_path / "data.csv"
    dataset.frame.to_csv(data, index=False)
    assert_one_line_error(morphcomp("analyze", str(data), "--budget-sensitivity"), "--curves")
