"""morphcomp.sim.kernel_numba: the compiled env step against the NumPy reference, robot by robot."""

from __future__ import annotations

import numpy as np
import pytest

from morphcomp.sim import batched as bt
from morphcomp.sim import kernel_numba as kn
from morphcomp.sim.padding import padding_for
from morphcomp.sim.reference import ReferenceSim
from morphcomp.sim.tasks import task_world
from tests.sim_helpers import TASK_IDS, action_sequence, grid_of, random_bodies

GRIDS = [
    grid_of("33333/33333/33333/33333/33333"),
    grid_of("33333/30303/33033/33333"),  # two pinch corners
    grid_of("11111/13331/12221/14441/11111"),
    *random_bodies(1, seed=5),
]
STEPS = 100
# Max over the 100 steps, 4 bodies and 3 tasks (Intel Xeon, AVX-512; deterministic over reruns):
POS_ATOL = 1e-13  # metres; measured 9.3e-15 (BidirectionalWalker-v0), 11x
VEL_ATOL = 1e-10  # m/s; measured 5.8e-12 (BidirectionalWalker-v0), 17x
VEL_TRUE_ATOL = 2e-10  # m/s, (new - old position) / 1e-4 s; measured 1.3e-11, 15x


def _batch(task: str, grids: list[np.ndarray]):
    bt.enable_x64()  # the kernel is float64; so must the padded arrays be
    worlds = [task_world(task, g) for g in grids]
    pad = padding_for(worlds)
    stacked = bt.stack([bt.body_params(w, pad) for w in worlds])
    body = {name: np.asarray(getattr(stacked, name)) for name, _ in kn._BODY_FIELDS}
    terrain = kn.host_terrain(bt.terrain_params(worlds[0]))
    return worlds, pad, np.asarray(stacked.pos0), body, terrain


def _kernel_errors(task: str) -> dict[str, np.ndarray]:
    """Steps the kernel (all ``GRIDS`` in one batch) and the NumPy reference side by side for
    ``STEPS`` env steps; per-step max |difference| over bodies of positions (m), velocities and
    true velocities (m/s)."""
    worlds, pad, pos, body, terrain = _batch(task, GRIDS)
    refs = [ReferenceSim(w) for w in worlds]
    states = [r.initial_state() for r in refs]
    vel, vel_true = np.zeros_like(pos), np.zeros_like(pos)
    actions = [action_sequence("sinusoid", r.n_actuators, STEPS, seed=4) for r in refs]
    errors = {name: np.zeros(STEPS) for name in ("pos", "vel", "vel_true")}
    for t in range(STEPS):
        padded = np.zeros((len(refs), pad.actuators))
        for i, a in enumerate(actions):
            padded[i, : a.shape[1]] = a[t]
        pos, vel, vel_true, unstable = kn.env_step(body, terrain, pos, vel, vel_true, padded)
        for i, ref in enumerate(refs):
            states[i], ref_unstable = ref.env_step(states[i], actions[i][t])
            assert bool(unstable[i]) == ref_unstable
            n = ref.n
            for name, ours in (("pos", pos), ("vel", vel), ("vel_true", vel_true)):
                theirs = getattr(states[i], name)
                errors[name][t] = max(errors[name][t], float(np.abs(ours[i, :n] - theirs).max()))
            assert (pos[i, n:] == 0).all()  # padded points never move
    return errors


@pytest.mark.parametrize("task", TASK_IDS)
def test_kernel_matches_reference(task: str) -> None:
    # The kernel sums spring and strain-limit terms in the reference's order and contact forces
    # in its own fixed order, so the two differ by rounding only. Measured over the 4 bodies and
    # 3 tasks: positions bit-identical after 1 step; 1e-15 m (a few ulp) rather than 0, as the
    # reference's np.tanh and the kernel's libm tanh differ in the last bit for about a quarter of
    # random arguments here (the first step's friction arguments are tiny enough to agree).
    errors = _kernel_errors(task)
    assert errors["pos"][0] <= 1e-15
    assert errors["pos"].max() <= POS_ATOL
    assert errors["vel"].max() <= VEL_ATOL
    assert errors["vel_true"].max() <= VEL_TRUE_ATOL


def test_nan_state_is_unstable_and_kept() -> None:
    # A NaN point makes its voxels' boxes overlap everything (no comparison with NaN is true), so
    # EvoGym's instability rule fires and the step returns the state it was given, as the reference.
    worlds, pad, pos, body, terrain = _batch("Walker-v0", [GRIDS[0]])
    pos = pos.copy()
    pos[0, 7] = np.nan
    zeros = np.zeros_like(pos)
    new_pos, new_vel, _, unstable = kn.env_step(body, terrain, pos, zeros, zeros, np.ones((1, pad.actuators)))
    ref = ReferenceSim(worlds[0])
    state = type(ref.initial_state())(pos=pos[0], vel=zeros[0], vel_true=zeros[0])
    _, ref_unstable = ref.env_step(state, np.ones(ref.n_actuators))
    assert bool(unstable[0]) and ref_unstable
    np.testing.assert_array_equal(new_pos, pos)
    assert (new_vel == 0).all()
