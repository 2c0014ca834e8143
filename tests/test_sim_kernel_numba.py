"""morphcomp.sim.kernel_numba: the compiled env step against the NumPy reference, robot by robot."""

from __future__ import annotations

import numpy as np
import pytest

from morphcomp.sim import batched as bt
from morphcomp.sim import kernel_numba as kn
from morphcomp.sim.reference import ReferenceSim
from morphcomp.sim.tasks import task_world
from tests.sim_helpers import TASK_IDS, action_sequence, grid_of, random_bodies

GRIDS = [
    grid_of("33333/33333/33333/33333/33333"),
    grid_of("33333/30303/33033/33333"),  # two pinch corners
    grid_of("11111/13331/12221/14441/11111"),
    *random_bodies(1, seed=5),
]
STEPS = 10


def _batch(task: str, grids: list[np.ndarray]):
    bt.enable_x64()  # the kernel is float64; so must the padded arrays be
    worlds = [task_world(task, g) for g in grids]
    pad = bt.padding_for(worlds)
    stacked = bt.stack([bt.body_params(w, pad) for w in worlds])
    body = {name: np.asarray(getattr(stacked, name)) for name, _ in kn._BODY_FIELDS}
    terrain = kn.host_terrain(bt.terrain_params(worlds[0]))
    return worlds, pad, np.asarray(stacked.pos0), body, terrain


@pytest.mark.parametrize("task", TASK_IDS)
def test_kernel_matches_reference(task: str) -> None:
    # The kernel sums spring and strain-limit terms in the reference's order and contact forces
    # in its own fixed order, so the two agree to rounding: measured 0 after one step and
    # <= 5e-14 m after 100 steps (100 steps of the NumPy reference are too slow for CI).
    worlds, pad, pos, body, terrain = _batch(task, GRIDS)
    refs = [ReferenceSim(w) for w in worlds]
    states = [r.initial_state() for r in refs]
    vel, vel_true = np.zeros_like(pos), np.zeros_like(pos)
    actions = [action_sequence("sinusoid", r.n_actuators, STEPS, seed=4) for r in refs]
    for t in range(STEPS):
        padded = np.zeros((len(refs), pad.actuators))
        for i, a in enumerate(actions):
            padded[i, : a.shape[1]] = a[t]
        pos, vel, vel_true, unstable = kn.env_step(body, terrain, pos, vel, vel_true, padded)
        for i, ref in enumerate(refs):
            states[i], ref_unstable = ref.env_step(states[i], actions[i][t])
            assert bool(unstable[i]) == ref_unstable
            n = ref.n
            tol = 1e-15 if t == 0 else 1e-12
            np.testing.assert_allclose(pos[i, :n], states[i].pos, rtol=0, atol=tol)
            np.testing.assert_allclose(vel[i, :n], states[i].vel, rtol=0, atol=1e-9)
            np.testing.assert_allclose(vel_true[i, :n], states[i].vel_true, rtol=0, atol=1e-8)
            assert (pos[i, n:] == 0).all()  # padded points never move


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
