"""The Numba kernel reproduces its own frozen outputs bit for bit.

``tests/data/kernel_fixture.npz`` was recorded with ``python -m tests.test_kernel_fixture`` from the
kernel as it was before the speed work of issue 14 (commit 6cc6c10): six parity bodies on each of
the three tasks, under seeded random actions and under the sinusoidal gait, 100 env steps in one
batch through :class:`~morphcomp.sim.env.BatchedTask`. It holds the final positions, velocities and
true velocities, every step's reward and instability flag. A faster kernel must give the same bits;
a change that cannot (a reordered sum) needs a stated reason, a re-recording, and still has to pass
every EvoGym parity test. The EvoGym tests alone would not catch a change of a few ulp, which is
what a wrongly reordered sum or a contact pair lost at the edge of a neighbour list first shows.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.sim_helpers import GAIT_BODIES, TASK_IDS, action_sequence, grid_of, random_bodies

FIXTURE = Path(__file__).parent / "data" / "kernel_fixture.npz"
STEPS = 100
ACTION_KINDS = ("random", "sinusoid")
ACTION_SEED = 7
BODIES = [
    *GAIT_BODIES.values(),
    grid_of("33333/30303/33033/33333"),  # two pinch corners
    random_bodies(1, seed=5)[0],
]
FIELDS = ("pos", "vel", "vel_true", "reward", "unstable")


def run_fixture_case(task: str, kind: str) -> dict[str, np.ndarray]:
    """``STEPS`` env steps of all ``BODIES`` in one numba-backend batch: the arrays the fixture keeps."""
    import jax
    import jax.numpy as jnp

    from morphcomp.sim.env import BatchedTask

    sim = BatchedTask.build(task, BODIES, backend="numba")
    state, _ = jax.jit(jax.vmap(sim.reset))(jax.random.split(jax.random.key(0), len(BODIES)), sim.params)
    step = jax.jit(jax.vmap(sim.step))
    actions = np.zeros((STEPS, len(BODIES), sim.padding.actuators))
    for i, k in enumerate(sim.act_dims):
        actions[:, i, :k] = action_sequence(kind, int(k), STEPS, seed=ACTION_SEED + i)
    rewards, unstable = [], []
    for t in range(STEPS):
        state, _, reward, _, info = step(state, jnp.asarray(actions[t]))
        rewards.append(np.asarray(reward))
        unstable.append(np.asarray(info["unstable"]))
    return {
        "pos": np.asarray(state.phys.pos),
        "vel": np.asarray(state.phys.vel),
        "vel_true": np.asarray(state.phys.vel_true),
        "reward": np.array(rewards),
        "unstable": np.array(unstable),
    }


@pytest.mark.parametrize("task", TASK_IDS)
@pytest.mark.parametrize("kind", ACTION_KINDS)
def test_kernel_reproduces_its_frozen_outputs_bit_for_bit(task: str, kind: str) -> None:
    frozen = np.load(FIXTURE, allow_pickle=False)
    ours = run_fixture_case(task, kind)
    for field in FIELDS:
        theirs = frozen[f"{task}/{kind}/{field}"]
        assert ours[field].shape == theirs.shape, field
        differ = np.flatnonzero(ours[field].ravel() != theirs.ravel())
        assert differ.size == 0, f"{field}: {differ.size} values differ, the first at flat index {differ[:5]}"


def test_the_fixture_exercises_contact_and_motion() -> None:
    # A fixture of bodies that never touch the terrain, or never move, would freeze nothing.
    frozen = np.load(FIXTURE, allow_pickle=False)
    for task in TASK_IDS:
        for kind in ACTION_KINDS:
            pos0 = np.asarray(frozen[f"{task}/{kind}/pos"])
            assert np.abs(frozen[f"{task}/{kind}/reward"]).sum() > 1e-3
            assert np.abs(frozen[f"{task}/{kind}/vel"]).max() > 1e-3
            assert pos0[..., 1].min() < 0.011  # some point within a few mm of the ground or below it


def _record(path: Path) -> None:
    arrays = {
        f"{task}/{kind}/{field}": value
        for task in TASK_IDS
        for kind in ACTION_KINDS
        for field, value in run_fixture_case(task, kind).items()
    }
    np.savez_compressed(path, **arrays)
    print(f"recorded {len(arrays)} arrays into {path}")


if __name__ == "__main__":
    _record(Path(sys.argv[1]) if len(sys.argv) > 1 else FIXTURE)


def _kernel_run(task: str, skin: float, steps: int = 30) -> tuple[np.ndarray, ...]:
    """``steps`` kernel env steps of ``BODIES`` under the seeded random actions, at neighbour-list ``skin``."""
    from morphcomp.sim import batched as bt
    from morphcomp.sim import kernel_numba as kn
    from morphcomp.sim.padding import padding_for
    from morphcomp.sim.tasks import task_world

    bt.enable_x64()
    worlds = [task_world(task, g) for g in BODIES]
    pad = padding_for(worlds)
    stacked = bt.stack([bt.body_params(w, pad) for w in worlds])
    body = {name: np.asarray(getattr(stacked, name)) for name, _ in kn._BODY_FIELDS}
    terrain = kn.host_terrain(bt.terrain_params(worlds[0]))
    pos = np.asarray(stacked.pos0)
    vel, vel_true = np.zeros_like(pos), np.zeros_like(pos)
    actions = np.random.default_rng(ACTION_SEED).uniform(0.6, 1.6, (steps, len(BODIES), pad.actuators))
    for t in range(steps):
        pos, vel, vel_true, _ = kn.env_step(body, terrain, pos, vel, vel_true, actions[t], skin=skin)
    return pos, vel, vel_true


@settings(max_examples=8, deadline=None)
@given(skin=st.floats(min_value=1e-7, max_value=0.5), task=st.sampled_from(TASK_IDS))
def test_the_neighbour_lists_are_exact_at_any_skin(skin: float, task: str) -> None:
    # A skin too small rebuilds every substep (the full search); a large one lists far pairs. Either
    # way the lists hold every overlapping pair in the full search's order, so the bits agree.
    from morphcomp.sim.kernel_numba import DEFAULT_SKIN

    for ours, reference in zip(_kernel_run(task, skin), _kernel_run(task, DEFAULT_SKIN), strict=True):
        assert np.array_equal(ours, reference)
