"""morphcomp.sim: full episodes of the sinusoidal gait against real EvoGym 2.0.0 (issue 7, returns).

Each (task, body) gets the strictest of three criteria that holds, listed in ``CRITERIA``, and the
test fails too when a run meets a stricter one than listed (no silent fallback):

- ``"trajectory"``: the fast simulator's point positions stay within ``TRAJECTORY_ATOL`` of EvoGym's
  over the whole episode, and its return matches EvoGym's to ``RETURN_ATOL`` (and to 5 %).
- ``"issue"``: the issue's criterion, the return within 5 % of EvoGym's. These gaits are chaotic
  through contact: the trajectories part by millimetres or more before the episode ends.
- ``"ensemble"``: the 5 % criterion is unreachable in principle. (a) EvoGym against itself, with its
  first action shifted by k * 1e-15 (k = 1..ENSEMBLE, a few ulp), returns a value beyond 5 % of its
  unperturbed return; (b) the fast simulator's return lies in that ensemble's range [min, max]
  widened on each side by half the range, the strictest widening (of none, a quarter and half the
  range) that holds for the runs listed here.

Measured figures and the divergence-over-time plot: ``benchmarks/sim_divergence.py`` and
docs/simulator.md, "Divergence over time".
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
import pytest

from morphcomp.sim.tasks import task_spec
from tests.sim_helpers import GAIT_BODIES, TASK_IDS, evogym_gait_episode, fast_gait_episodes

pytestmark = pytest.mark.slow

BODIES = GAIT_BODIES
ISSUE_RTOL = 0.05
TRAJECTORY_ATOL = 1e-6  # metres, every point, every env step
RETURN_ATOL = 1e-6
#: The strictest criterion each run meets (measured: docs/simulator.md, "Full-episode returns").
CRITERIA = {
    ("Walker-v0", "full 5x5"): "issue",
    ("Walker-v0", "random 0"): "trajectory",
    ("Walker-v0", "hollow rigid"): "trajectory",
    ("BidirectionalWalker-v0", "full 5x5"): "issue",
    ("BidirectionalWalker-v0", "random 0"): "issue",
    ("BidirectionalWalker-v0", "hollow rigid"): "trajectory",
    ("ObstacleTraverser-v1", "full 5x5"): "trajectory",
    ("ObstacleTraverser-v1", "random 0"): "issue",
    ("ObstacleTraverser-v1", "hollow rigid"): "trajectory",
    ("Walker-v0", "ring with a pinch"): "issue",
    ("BidirectionalWalker-v0", "ring with a pinch"): "ensemble",
    ("ObstacleTraverser-v1", "ring with a pinch"): "ensemble",
}
ENSEMBLE = 4  # benchmarks/sim_divergence.py runs 8; 4 already shows both points and halves the cost
SHIFT = 1e-15
ENSEMBLE_WIDENING = 0.5  # of the ensemble's range, on each side


class Episode(NamedTuple):
    """One episode: robot point positions after each env step (steps, n, 2), in metres, and the return."""

    positions: np.ndarray
    total: float


def _evogym_episode(task: str, grid: np.ndarray, shift: float = 0.0) -> Episode:
    return Episode(*evogym_gait_episode(task, grid, shift))


def _fast_episodes(task: str, grids: list[np.ndarray]) -> list[Episode]:
    return [Episode(*episode) for episode in fast_gait_episodes(task, grids)]


@pytest.fixture(scope="module")
def episodes():
    """(task) -> {body: (EvoGym's episode, the fast simulator's)}, each task run once per module."""

    @functools.cache
    def run(task: str) -> dict[str, tuple[Episode, Episode]]:
        fast = _fast_episodes(task, list(BODIES.values()))
        return {
            name: (_evogym_episode(task, grid), ours)
            for (name, grid), ours in zip(BODIES.items(), fast, strict=True)
        }

    return run


def test_criteria_cover_every_run() -> None:
    assert set(CRITERIA) == {(task, body) for task in TASK_IDS for body in BODIES}
    assert set(CRITERIA.values()) <= {"trajectory", "issue", "ensemble"}


@pytest.mark.parametrize(("task", "body"), list(CRITERIA))
def test_full_episode_return_matches_evogym(episodes, task: str, body: str) -> None:
    theirs, ours = episodes(task)[body]
    criterion = CRITERIA[task, body]
    # Both run the whole episode (no instability, no early success), so the returns are comparable.
    assert len(theirs.positions) == len(ours.positions) == task_spec(task).max_steps
    drift = float(np.abs(ours.positions - theirs.positions).max())
    error = abs(ours.total - theirs.total)
    within_issue = error <= ISSUE_RTOL * abs(theirs.total)
    on_trajectory = drift <= TRAJECTORY_ATOL and error <= RETURN_ATOL
    if criterion == "trajectory":
        assert on_trajectory and within_issue, (drift, ours.total, theirs.total)
    elif criterion == "issue":
        assert within_issue, (ours.total, theirs.total)
        assert not on_trajectory, f"{task}, {body} stays on EvoGym's trajectory: list it as 'trajectory'"
    else:
        assert not within_issue, f"{task}, {body} is within 5 % of EvoGym: list it as 'issue'"
        perturbed = np.array(
            [_evogym_episode(task, BODIES[body], shift=k * SHIFT).total for k in range(1, ENSEMBLE + 1)]
        )
        # (a) EvoGym itself, a few ulp away, breaks the 5 % criterion.
        assert (np.abs(perturbed - theirs.total) > ISSUE_RTOL * abs(theirs.total)).any(), perturbed
        # (b) the fast simulator is within EvoGym's own spread.
        low, high = perturbed.min(), perturbed.max()
        margin = ENSEMBLE_WIDENING * (high - low)
        assert low - margin <= ours.total <= high + margin, (ours.total, perturbed)
