"""An OLS fit of one response on named terms (:func:`fit_ols`, statsmodels), refused with reasons
where it would be meaningless, with standard errors clustered by body where bodies repeat
(:func:`body_clusters`): every regression of the analyses is one."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from morphcomp.dataset.validated import _CONSTANT_RTOL, RUNS_PER_COEFFICIENT


def none_if_nan(value: float) -> float | None:
    """``value`` as a float, or None where it is NaN or infinite (printed as "-", stored as null)."""
    value = float(value)
    return None if math.isnan(value) or math.isinf(value) else value


@dataclass(frozen=True)
class OlsFit:
    """An OLS fit of one response on named terms. Every number is None when the fit was refused.

    Attributes:
        response: the response column.
        terms: ``"const"`` then the predictors (an interaction is named ``"a:b"``).
        n: number of runs.
        params: the coefficients β0, β1, ... in ``terms`` order.
        se: their standard errors.
        ci95: their 95% confidence intervals (t distribution, n - k degrees of freedom).
        p: their two-sided p-values (t test of β = 0).
        standardized: ``β_j · sd(x_j) / sd(y)`` for each non-constant term (None for ``const``): the
            change in y, in standard deviations, per standard deviation of x_j.
        r2: R²; None when the response is constant.
        r2_adj: adjusted R².
        warnings: why a fit was refused, or why its numbers need care.
        se_kind: which standard errors: ``"OLS"``, or ``"clustered by body (G bodies)"`` where the
            runs hold several runs of one body (statsmodels' cluster-robust covariance, CR1, with
            t on G - 1 degrees of freedom).
    """

    response: str
    terms: tuple[str, ...]
    n: int
    params: tuple[float, ...] | None = None
    se: tuple[float | None, ...] | None = None
    ci95: tuple[tuple[float | None, float | None], ...] | None = None
    p: tuple[float | None, ...] | None = None
    standardized: tuple[float | None, ...] | None = None
    r2: float | None = None
    r2_adj: float | None = None
    warnings: tuple[str, ...] = field(default_factory=tuple)
    se_kind: str = "OLS"

    @property
    def ok(self) -> bool:
        """Whether the fit was made (its numbers are not None)."""
        return self.params is not None

    def predict(self, columns: Mapping[str, np.ndarray]) -> np.ndarray:
        """The fitted value at the predictor values ``columns`` (arrays of one shape), keyed by term."""
        if self.params is None:
            raise ValueError("the fit was refused; it has no coefficients")
        total = np.full(np.shape(next(iter(columns.values()))), self.params[0], dtype=float)
        for term, beta in zip(self.terms[1:], self.params[1:], strict=True):
            factors = term.split(":")
            total = total + beta * np.prod([np.asarray(columns[f], dtype=float) for f in factors], axis=0)
        return total

    def to_json(self) -> dict[str, Any]:
        """``{"terms", "beta0", "beta1", ..., "r2", "r2_adj", "n", "se", "ci95", "p", "standardized",
        "warnings"}``; numbers are null where the fit was refused or a value is undefined."""
        out: dict[str, Any] = {"terms": list(self.terms)}
        for i in range(len(self.terms)):
            out[f"beta{i}"] = None if self.params is None else self.params[i]
        out.update(
            r2=self.r2,
            r2_adj=self.r2_adj,
            n=self.n,
            se=None if self.se is None else list(self.se),
            ci95=None if self.ci95 is None else [list(pair) for pair in self.ci95],
            p=None if self.p is None else list(self.p),
            standardized=None if self.standardized is None else list(self.standardized),
            se_kind=self.se_kind,
            warnings=list(self.warnings),
        )
        return out


def is_constant(values: np.ndarray) -> bool:
    return bool(np.ptp(values) <= _CONSTANT_RTOL * max(1.0, float(np.abs(values).max())))


def body_clusters(frame: pd.DataFrame) -> np.ndarray | None:
    """Each run's body as a cluster code, where some body has several runs (seeds, controller sizes);
    None where every run has a body of its own or the frame names no body (``body_key`` or ``body``)."""
    column = next((c for c in ("body_key", "body") if c in frame), None)
    if column is None or frame[column].isna().any():
        return None
    codes, uniques = pd.factorize(frame[column])
    return codes if len(uniques) < len(frame) else None


def _refusals(
    columns: dict[str, np.ndarray], design: np.ndarray, constant_hints: Mapping[str, str]
) -> list[str]:
    """Why an OLS fit of this design cannot be made (no residual degree of freedom, a constant
    predictor, collinear predictors); empty where it can."""
    n, k = design.shape
    refused: list[str] = []
    if n < k + 1:
        refused.append(
            f"N = {n} runs is too few to fit {k} coefficients (at least {k + 1} are needed for standard "
            "errors); add bodies, controllers or seeds"
        )
    for name, values in columns.items():
        if n and is_constant(values):
            hint = constant_hints.get(name, "")
            refused.append(
                f"{name} is constant ({values[0]:.6g}) across all {n} runs, so its coefficient cannot be "
                f"estimated{'; ' + hint if hint else ''}"
            )
    if not refused and np.linalg.matrix_rank(design) < k:
        refused.append(
            f"the predictors {', '.join(columns)} are collinear (design rank "
            f"{np.linalg.matrix_rank(design)} < {k}), so their effects cannot be separated"
        )
    return refused


def _clusters(frame: pd.DataFrame, cluster_by_body: bool, notes: list[str]) -> tuple[np.ndarray | None, int]:
    """The runs' body clusters and their count, or None where the SEs are OLS's (noted when too few)."""
    clusters = body_clusters(frame) if cluster_by_body else None
    groups = 0 if clusters is None else int(clusters.max()) + 1
    if clusters is not None and groups < 3:
        notes.append(f"only {groups} bodies: the standard errors are OLS's, too few bodies to cluster by")
        clusters = None
    return clusters, groups


def fit_ols(
    frame: pd.DataFrame,
    response: str,
    predictors: Sequence[str],
    *,
    interaction: tuple[str, str] | None = None,
    constant_hints: Mapping[str, str] | None = None,
    cluster_by_body: bool = True,
) -> OlsFit:
    """Fits ``response ~ const + predictors [+ a:b]`` by OLS (statsmodels), or refuses with reasons.

    A fit is refused when there are fewer runs than coefficients plus one (no residual degree of
    freedom, so no standard error), when a predictor is constant, or when the predictors are
    collinear. It is made with a warning when there are fewer than
    :data:`RUNS_PER_COEFFICIENT` runs per coefficient, when the response is constant, or when the
    residuals are all zero.

    Where the runs hold several runs of one body (:func:`body_clusters`), they share that body's
    effect and are not independent: the standard errors, intervals and p-values are then
    statsmodels' cluster-robust ones, clustered by body (``OlsFit.se_kind`` says so); the
    coefficients are OLS's either way.

    Args:
        frame: the runs.
        response: the response column.
        predictors: predictor columns.
        interaction: two predictors whose product is added as the term ``"a:b"``.
        constant_hints: per predictor, a sentence added to the warning when it is constant.
        cluster_by_body: cluster the standard errors by body where bodies repeat.
    """
    import statsmodels.api as sm
    from scipy import stats

    columns = {name: frame[name].to_numpy(dtype=float) for name in predictors}
    if interaction is not None:
        a, b = interaction
        columns[f"{a}:{b}"] = columns[a] * columns[b]
    terms = ("const", *columns)
    n, k = len(frame), len(terms)
    y = frame[response].to_numpy(dtype=float)
    design = np.column_stack([np.ones(n), *columns.values()]) if n else np.zeros((0, k))
    refused = _refusals(columns, design, constant_hints or {})
    if refused:
        return OlsFit(response=response, terms=terms, n=n, warnings=tuple(refused))

    notes: list[str] = []
    if n < RUNS_PER_COEFFICIENT * k:
        notes.append(
            f"only N = {n} runs for {k} coefficients (fewer than {RUNS_PER_COEFFICIENT} per coefficient): "
            "estimates are unstable and standard errors unreliable"
        )
    clusters, groups = _clusters(frame, cluster_by_body, notes)
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        # statsmodels warns (divide by zero) for an exact fit; that case is reported below instead.
        warnings.simplefilter("ignore", RuntimeWarning)
        if clusters is None:
            result = sm.OLS(y, design).fit()
            dof = n - k
        else:
            result = sm.OLS(y, design).fit(cov_type="cluster", cov_kwds={"groups": clusters}, use_t=True)
            dof = groups - 1
        params = np.asarray(result.params, dtype=float)
        se = np.asarray(result.bse, dtype=float)
        half = stats.t.ppf(0.975, dof) * se
        with np.errstate(divide="ignore", invalid="ignore"):
            t_values = params / se
        p = 2 * stats.t.sf(np.abs(t_values), dof)
        ssr, tss = float(result.ssr), float(np.sum((y - y.mean()) ** 2))
    y_constant = is_constant(y)
    if y_constant:
        notes.append(f"{response} is constant, so R² and standardised coefficients are undefined")
    elif ssr <= 1e-20 * tss:
        notes.append("the runs lie exactly on the fitted plane (zero residuals): SE, CI and p are degenerate")
    sd_y = float(np.std(y, ddof=1))
    standardized = (
        None,
        *(
            None if y_constant else none_if_nan(beta * np.std(values, ddof=1) / sd_y)
            for beta, values in zip(params[1:], columns.values(), strict=True)
        ),
    )
    r2 = None if y_constant else 1.0 - ssr / tss
    return OlsFit(
        response=response,
        terms=terms,
        n=n,
        params=tuple(float(v) for v in params),
        se=tuple(none_if_nan(v) for v in se),
        ci95=tuple((none_if_nan(b - h), none_if_nan(b + h)) for b, h in zip(params, half, strict=True)),
        p=tuple(none_if_nan(v) for v in p),
        standardized=standardized,
        r2=r2,
        r2_adj=None if r2 is None else 1.0 - (1.0 - r2) * (n - 1) / (n - k),
        warnings=tuple(notes),
        se_kind="OLS" if clusters is None else f"clustered by body ({groups} bodies)",
    )
