"""morphcomp.sim.env / batched: the JAX simulator, batched over bodies, stepped against real EvoGym 2.0.0."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from morphcomp.errors import MorphcompError
from morphcomp.sim.env import MAX_GOALS, BatchedTask, draw_goals
from morphcomp.sim.reference import ReferenceSim, orientation_parts
from morphcomp.sim.tasks import task_world
from tests.sim_helpers import (
    action_sequence,
    evogym_all_pos,
    evogym_goals,
    evogym_robot_pos,
    grid_of,
    make_evogym,
    random_bodies,
)

GRIDS = [
    grid_of("33333/33333/33333/33333/33333"),
    grid_of("333/303/330"),
    grid_of("11111/13331/12221/14441/11111"),
    grid_of("3"),
    *random_bodies(3, seed=11),
]
STEPS = 100
#: Parity with EvoGym over ``STEPS`` env steps of the sinusoidal gait, max over the batch of
#: ``GRIDS`` and the three tasks, per backend (Intel Xeon with AVX-512, identical over reruns).
#: Measured -> tolerance: first observation 5.6e-16 (both backends) -> 1e-14 (18x);
#: positions after 1 step: Numba 0 (bit-identical) -> 1e-15 m (a few ulp: libm's tanh on
#: another machine may differ in the last bit), JAX 3.6e-15 -> 5e-14 m (14x; XLA fuses
#: multiply-adds); positions over 100 steps: Numba 1.9e-13 -> 3e-12 m (16x), JAX 3.0e-13 ->
#: 5e-12 m (16x); rewards over 100 steps: Numba 3.2e-14 -> 5e-13 (16x), JAX 5.2e-14 -> 1e-12
#: (19x); observations over 100 steps, less the two ill-conditioned entries below (the
#: velocities, position differences over an env step, carry the largest errors): Numba
#: 1.4e-11 -> 2e-10 (14x), JAX 2.3e-11 -> 3e-10 (13x). These imply the issue's acceptance
#: bounds (1e-8 m after 1 step, 1e-4 m after 100, rewards to 1e-8), each at least 1e4 times
#: looser.
FIRST_OBS_ATOL = 1e-14
TOLERANCES = {
    "numba": {"step 1": 1e-15, "pos": 3e-12, "reward": 5e-13, "obs": 2e-10},
    "jax": {"step 1": 5e-14, "pos": 5e-12, "reward": 1e-12, "obs": 3e-10},
}
#: Gates of the two ill-conditioned observation entries (ObstacleTraverser-v1), measured over the
#: JAX run (35 orientation flips, 202 floor-column mismatches; Numba: 0 and 4): EvoGym's cross sum
#: at a flip <= 1.8e-14 -> 3e-13 (16x); |ours + EvoGym's - 2 * 3.1415926| <= 1.2e-14 -> 2e-13
#: (17x); a mismatched floor column's terrain point within 3.8e-14 voxel of its edge -> 5e-13
#: voxel (13x).
FLIP_CROSS_ATOL = 3e-13
FLIP_ATOL = 2e-13
BOUNDARY_ATOL = 5e-13  # voxels


def _orientation_flip_is_rounding(env, n: int, ours: float, theirs: float) -> bool:
    """True when EvoGym's orientation and ours differ only by EvoGym's side rule on a zero cross sum.

    EvoGym reports 2*pi - angle when the sum of cross products is positive; for mirror-symmetric
    deformation that sum is zero up to rounding, so states a rounding apart can land on either side.
    """
    _, cross = orientation_parts(evogym_robot_pos(env, n), evogym_all_pos(env)[:n])
    return abs(cross) <= FLIP_CROSS_ATOL and abs(ours + theirs - 2 * 3.1415926) <= FLIP_ATOL


def _floor_columns_on_a_boundary(env, n: int, columns: np.ndarray, terrain_pos: np.ndarray) -> bool:
    """True when each listed floor-observation column has a terrain point within BOUNDARY_ATOL voxel
    of its edge.

    EvoGym bins terrain points into open intervals (com_x + i - 0.5, com_x + i + 0.5) voxels; for a
    mirror-symmetric robot the centre of mass stays on a half-integer, terrain points sit exactly on
    the interval ends, and which column sees them depends on the last bits of the positions.
    """
    com_x = float(np.mean(evogym_robot_pos(env, n)[:, 0] / 0.1))
    tx = terrain_pos[:, 0] / 0.1
    for j in columns:
        edges = com_x + (j - 5) + np.array([-0.5, 0.5])
        if np.min(np.abs(tx[:, None] - edges[None])) > BOUNDARY_ATOL:
            return False
    return True


BACKENDS = ["jax", "numba"]


def _parity_errors(task: str, backend: str) -> dict:
    """Steps the batch of ``GRIDS`` and one EvoGym env per body side by side for ``STEPS`` steps.

    Returns the first observation's error, per-step per-body errors of positions (m) and rewards,
    and the largest observation error outside the two ill-conditioned entries (their mismatches
    beyond the backend's observation tolerance must pass the gates above).
    """
    sim = BatchedTask.build(task, GRIDS, backend=backend)
    assert sim.backend == backend
    envs = [make_evogym(task, g) for g in GRIDS]
    try:
        goals = np.zeros((len(GRIDS), MAX_GOALS), np.int64)
        n_goals = np.ones(len(GRIDS), np.int64)
        for i, (env, _) in enumerate(envs):
            drawn = evogym_goals(env)
            if drawn:
                goals[i, : len(drawn)], n_goals[i] = drawn, len(drawn)
        state, obs = jax.jit(jax.vmap(sim.reset_with_goals))(
            sim.params, jnp.asarray(goals), jnp.asarray(n_goals)
        )
        first_obs = 0.0
        for i, (_, first) in enumerate(envs):
            first_obs = max(first_obs, float(np.abs(np.asarray(obs[i, : sim.obs_dims[i]]) - first).max()))
            assert not np.asarray(obs[i, sim.obs_dims[i] :]).any()  # padding is zero
        step = jax.jit(jax.vmap(sim.step))
        actions = [action_sequence("sinusoid", int(k), STEPS, seed=3) for k in sim.act_dims]
        pos_err = np.zeros((STEPS, len(GRIDS)))
        rew_err = np.zeros((STEPS, len(GRIDS)))
        obs_atol = TOLERANCES[backend]["obs"]
        obs_err = 0.0
        for t in range(STEPS):
            padded = np.zeros((len(GRIDS), sim.padding.actuators))
            for i, a in enumerate(actions):
                padded[i, : a.shape[1]] = a[t]
            state, obs, reward, _, info = step(state, jnp.asarray(padded))
            assert not np.asarray(info["overflow"]).any()
            for i, (env, _) in enumerate(envs):
                n = int(sim.params.n_points[i])
                their_obs, their_reward, terminated, _, _ = env.step(actions[i][t].copy())
                assert bool(info["terminated"][i]) == terminated
                pos_err[t, i] = np.abs(evogym_robot_pos(env, n) - np.asarray(state.phys.pos[i, :n])).max()
                rew_err[t, i] = abs(float(reward[i]) - their_reward)
                diff = np.abs(np.asarray(obs[i, : sim.obs_dims[i]]) - their_obs)
                if task == "ObstacleTraverser-v1" and diff[2] > obs_atol:
                    assert _orientation_flip_is_rounding(env, n, float(obs[i, 2]), float(their_obs[2])), (
                        i,
                        t,
                    )
                    diff[2] = 0.0
                if task == "ObstacleTraverser-v1" and diff[-11:].max() > obs_atol:
                    bad = np.flatnonzero(diff[-11:] > obs_atol)
                    assert _floor_columns_on_a_boundary(env, n, bad, np.asarray(sim.terrain.pos)), (i, t)
                    diff[-11:] = 0.0
                obs_err = max(obs_err, float(diff.max()))
    finally:
        for env, _ in envs:
            env.close()
    return {"first_obs": first_obs, "pos": pos_err, "reward": rew_err, "obs": obs_err}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("task", ["Walker-v0", "BidirectionalWalker-v0", "ObstacleTraverser-v1"])
def test_batched_parity_with_evogym(task: str, backend: str) -> None:
    # A batch of 7 different bodies against one EvoGym env each; tolerances and measured
    # figures: TOLERANCES. Only summation order (and, on JAX, fused multiply-adds) differs.
    errors, tol = _parity_errors(task, backend), TOLERANCES[backend]
    assert errors["first_obs"] <= FIRST_OBS_ATOL
    assert errors["pos"][0].max() <= tol["step 1"]
    assert errors["pos"].max() <= tol["pos"]
    assert errors["reward"].max() <= tol["reward"]
    assert errors["obs"] <= tol["obs"]


@pytest.mark.parametrize("backend", BACKENDS)
def test_batching_contact_overflow_and_time_limit(backend: str) -> None:
    # One small configuration (two compiles) checks three things: environments of a batch are
    # independent, too few contact slots are reported (JAX; the numba kernel has no slots), and
    # the time limit truncates.
    sim = BatchedTask.build("Walker-v0", [grid_of("34343"), grid_of("3/4")], max_contacts=2, backend=backend)
    n_envs = 3
    params = jax.tree.map(lambda x: jnp.repeat(x, n_envs, axis=0), sim.params)  # (B*E, ...)
    keys = jax.random.split(jax.random.key(0), 2 * n_envs)
    state, _ = jax.vmap(sim.reset)(keys, params)
    state = state._replace(t=state.t.at[0].set(sim.spec.max_steps - 1))
    rng = np.random.default_rng(0)
    actions = jnp.asarray(rng.uniform(0.6, 1.6, (2 * n_envs, sim.padding.actuators)))
    batched, obs, _, done, info = jax.jit(jax.vmap(sim.step))(state, actions)
    single = jax.jit(sim.step)
    # Measured, batch against alone: positions 0 (bit-identical; 1e-15 m allows a few ulp), the
    # observations 1.8e-15 (JAX) and 4.4e-16 (Numba): XLA fuses multiply-adds in the observation
    # differently for different shapes (docs/simulator.md, "Floating point in JAX").
    obs_atol = {"jax": 2e-14, "numba": 5e-15}[backend]  # 11x
    for j in range(2 * n_envs):
        one = jax.tree.map(lambda x, j=j: x[j], state)
        alone, alone_obs, *_ = single(one, actions[j])
        np.testing.assert_allclose(
            np.asarray(batched.phys.pos[j]), np.asarray(alone.phys.pos), rtol=0, atol=1e-15
        )
        np.testing.assert_allclose(np.asarray(obs[j]), np.asarray(alone_obs), rtol=0, atol=obs_atol)
    if backend == "jax":
        assert np.asarray(info["overflow"][:n_envs]).all()  # a 5-wide body lands on more than 2 contacts
    else:
        assert not np.asarray(info["overflow"]).any()
    assert bool(done[0]) and bool(info["truncated"][0]) and not bool(info["terminated"][0])
    assert not np.asarray(done[1:]).any()


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_goal_draws_follow_evogym_rule(seed: int) -> None:
    goals, count = draw_goals(jax.random.key(seed))
    goals, count = np.asarray(goals), int(count)
    assert ((goals >= 20) & (goals <= 49)).all()
    path = np.cumsum(np.abs(np.diff(np.concatenate([[35], goals]))))
    assert 1 <= count <= MAX_GOALS
    assert path[count - 1] >= 100
    assert count == 1 or path[count - 2] < 100


@pytest.mark.filterwarnings("error::FutureWarning")  # no silent float64 -> float32 casts
def test_float32_option_stays_float32() -> None:
    sim = BatchedTask.build(
        "ObstacleTraverser-v1", [grid_of("333/303/330")], dtype=np.float32, backend="auto"
    )
    assert sim.backend == "jax"  # the numba kernel is float64 only
    state, obs = sim.reset(jax.random.key(0), sim.body(0))
    state, obs, reward, _, _ = jax.jit(sim.step)(state, jnp.full(sim.padding.actuators, 1.3, jnp.float32))
    assert state.phys.pos.dtype == obs.dtype == reward.dtype == jnp.float32
    assert np.isfinite(np.asarray(obs)).all()


def test_backend_choice_errors() -> None:
    with pytest.raises(MorphcompError, match="unknown simulator backend 'gpu'"):
        BatchedTask.build("Walker-v0", [grid_of("3")], backend="gpu")
    with pytest.raises(MorphcompError, match="float64 only"):
        BatchedTask.build("Walker-v0", [grid_of("3")], backend="numba", dtype=np.float32)
    assert BatchedTask.build("Walker-v0", [grid_of("3")]).backend == "numba"  # CPU, float64


@pytest.mark.parametrize("backend", BACKENDS)
def test_instability_ends_the_step_with_the_pre_step_state(backend: str) -> None:
    # EvoGym's rule: more overlapping non-neighbour pairs of surface voxels than surface voxels.
    # Fold a full 5x5 body in two about its middle column: its outer columns land on each other.
    grid = grid_of("33333/33333/33333/33333/33333")
    sim = BatchedTask.build("Walker-v0", [grid], backend=backend)
    state, _ = sim.reset(jax.random.key(0), sim.body(0))
    pos = np.asarray(state.phys.pos)
    middle = pos[:, 0].mean()
    crushed = pos.copy()
    crushed[:, 0] = np.where(
        pos[:, 0] > middle, 2 * middle - pos[:, 0] + 0.03, pos[:, 0]
    )  # no zero-length sides
    state = state._replace(phys=state.phys._replace(pos=jnp.asarray(crushed)))
    before_obs = sim.observe(state)
    reference = ReferenceSim(task_world("Walker-v0", grid))
    boxes = (crushed[reference.r_points].min(axis=1), crushed[reference.r_points].max(axis=1))
    assert reference.is_unstable(boxes)
    new, obs, reward, done, info = jax.jit(sim.step)(state, jnp.ones(sim.padding.actuators))
    assert bool(info["unstable"]) and bool(info["terminated"]) and bool(done)
    assert float(reward) == -3.0  # the com has not moved: EvoGym keeps its last snapshot
    np.testing.assert_array_equal(np.asarray(new.phys.pos), crushed)
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(before_obs))
    # Reference: same verdict and the same pre-step state.
    ref_state = reference.initial_state()
    ref_state = type(ref_state)(pos=crushed, vel=ref_state.vel, vel_true=ref_state.vel_true)
    after, unstable = reference.env_step(ref_state, np.ones(reference.n_actuators))
    assert unstable and after is ref_state
