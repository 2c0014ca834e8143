"""Episodes of a run's policy, recorded or perturbed: EvoGym's one after another through Gymnasium
wrappers (:func:`evogym_records`, :func:`evogym_play`), and those of a backend whose simulator
offers episode lanes (:attr:`~morphcomp.training.backends.TrainingBackend.episode_lanes`) every
episode a lane of one vmapped step (:class:`LanePlayer`)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.evaluation.measures import UNSTABLE_PENALTY, EpisodeLane, EpisodeRecord, actuator_work
from morphcomp.evaluation.replay import run_env, trained_on
from morphcomp.sim import constants as c
from morphcomp.training.backends import EVOGYM, TrainingBackend
from morphcomp.training.episodes import NonFiniteObservation, run_episode


class _Recorder(gym.Wrapper):
    """Records the actions EvoGym applies and the robot's centre of mass at reset and at the end."""

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        self.actions: list[np.ndarray] = []
        self.com_start = self._com_x()
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        self.actions.append(np.clip(np.asarray(action, dtype=np.float64), c.ACTION_LOW, c.ACTION_HIGH))
        return self.env.step(action)

    def _com_x(self) -> float:
        # EvoGym's own centre of mass (the mean of the robot's points, in metres), which its rewards use.
        return float(self.env.unwrapped.get_pos_com_obs("robot")[0])

    def record(self, episode: Any) -> EpisodeRecord:
        """The episode just played, from its :class:`~morphcomp.training.episodes.Episode`."""
        return EpisodeRecord(
            total_return=episode.total_return,
            length=episode.length,
            actions=np.array(self.actions).reshape(len(self.actions), -1),
            distance=self._com_x() - self.com_start,
            work=math.nan,
        )


def evogym_records(run_dir: Path, run: dict[str, Any], model: Any, seeds: list[int]) -> list[EpisodeRecord]:
    recorders: list[_Recorder] = []

    def around(inner: gym.Env) -> gym.Env:
        recorders.append(_Recorder(inner))
        return recorders[-1]

    env = run_env(run, simulator=EVOGYM, around_simulator=around)
    try:
        records = []
        for seed in seeds:
            episode = run_episode(model, env, seed=seed)
            records.append(recorders[0].record(episode))
        return records
    except NonFiniteObservation as err:
        raise MorphcompError(f"{run_dir}: measuring the energy outcomes failed: {err}") from None
    finally:
        env.close()


class _Noise(gym.Wrapper):
    """Adds a lane's Gaussian noise to EvoGym's actions (before it clips them) and observations."""

    lane: EpisodeLane | None = None
    total = 0.0  # the finite rewards of the episode so far, for one that diverges

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        return self._observed(obs), info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        lane = self.lane
        if lane is not None and lane.kind == "action":
            noise = lane.rng.standard_normal(np.shape(action))
            action = (
                np.asarray(action, dtype=np.float64) + lane.sigma * (c.ACTION_HIGH - c.ACTION_LOW) * noise
            )
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.total += float(reward) if math.isfinite(float(reward)) else 0.0
        return self._observed(obs), reward, terminated, truncated, info

    def _observed(self, obs: Any) -> Any:
        lane = self.lane
        if lane is not None and lane.kind == "obs":
            return obs + lane.sigma * lane.rng.standard_normal(np.shape(obs))
        return obs


def evogym_play(
    run_dir: Path, run: dict[str, Any], model: Any, lanes: list[EpisodeLane]
) -> list[float | None]:
    """Each lane's return in EvoGym, one episode after another (None for a diverged baseline)."""
    noises: list[_Noise] = []

    def around(inner: gym.Env) -> gym.Env:
        noises.append(_Noise(inner))
        return noises[-1]

    env = run_env(run, simulator=EVOGYM, around_simulator=around)
    returns: list[float | None] = []
    try:
        for lane in lanes:
            noises[0].lane, noises[0].total = lane, 0.0
            try:
                returns.append(run_episode(model, env, seed=lane.reset_seed).total_return)
            except NonFiniteObservation:
                # A perturbed simulation that blows up ends as an unstable one does in EvoGym.
                returns.append(None if lane.baseline else noises[0].total + UNSTABLE_PENALTY)
    finally:
        env.close()
    return returns


class LanePlayer:
    """Episodes of a policy on a backend's episode lanes, every episode a lane of one vmapped step.

    Each lane runs the policy on its own observation, exactly as the backend's evaluation does; a
    single lane is bit-identical to the backend's environment and so to the run's fitness.

    Args:
        run: the run's run.json.
        backend: the backend whose simulator plays (one with ``episode_lanes``).
        own: the run was trained on that backend (its ``sim_padding`` is then used, so that the
            simulator runs the arithmetic of its training).
    """

    def __init__(self, run: dict[str, Any], backend: TrainingBackend, *, own: bool) -> None:
        from morphcomp.sim.padding import Padding

        if backend.episode_lanes is None:
            raise MorphcompError(f"the {backend.name} simulator plays no episode lanes")
        padding = None
        if own and run.get("sim_padding") is not None:
            try:
                padding = Padding(**{name: int(run["sim_padding"][name]) for name in Padding._fields})
            except (KeyError, TypeError, ValueError):
                raise MorphcompError(
                    f"run.json's sim_padding {run['sim_padding']!r} is not a padding; train the run again"
                ) from None
        self.sim, self._reset, self._step = backend.episode_lanes(
            run["task"], Body.from_json(run["body"]).text, padding
        )
        self.obs_dim, self.act_dim = int(self.sim.obs_dims[0]), int(self.sim.act_dims[0])
        if (self.obs_dim, self.act_dim) != (run["obs_dim"], run["act_dim"]):
            raise MorphcompError(
                f"run.json's body and task give observations ({self.obs_dim},) and actions ({self.act_dim},), "
                f"its obs_dim and act_dim say ({run['obs_dim']},) and ({run['act_dim']},): the run folder "
                "was edited; train the run again"
            )
        self.max_steps = int(self.sim.spec.max_steps)

    def _to_env(self, rescale: bool) -> Callable[[np.ndarray], np.ndarray] | None:
        if not rescale:
            return None
        from gymnasium.spaces import Box
        from gymnasium.wrappers.utils import rescale_box

        box = Box(c.ACTION_LOW, c.ACTION_HIGH, shape=(self.act_dim,), dtype=np.float64)
        return rescale_box(box, -1.0, 1.0)[2]  # the function gymnasium's RescaleAction applies

    def play(
        self, model: Any, lanes: Sequence[EpisodeLane], *, rescale: bool, trajectory: list | None = None
    ) -> list[float | None]:
        """Each lane's return; None for a baseline lane (no noise) whose simulation diverged.

        Args:
            model: the policy (``predict(obs, deterministic=True)``).
            lanes: the episodes.
            rescale: the policy acts in [-1, 1].
            trajectory: for a single lane, filled with ``(state at the step's start, padded action)``
                of every step, and the final state last.
        """
        import jax
        import jax.numpy as jnp

        from morphcomp.sim.gym import next_reset_key

        n = len(lanes)
        to_env = self._to_env(rescale)
        params = jax.tree.map(lambda x: jnp.repeat(x, n, axis=0), self.sim.params)
        if any(lane.kind == "stiffness" for lane in lanes):
            scales = np.array([lane.stiffness for lane in lanes])
            body = params.body._replace(edge_k=params.body.edge_k * jnp.asarray(scales)[:, None])
            params = params._replace(body=body)
        keys = jnp.stack([next_reset_key(jax.random.key(lane.reset_seed))[1] for lane in lanes])
        state, obs = self._reset(keys, params)
        actions = np.zeros((n, self.sim.padding.actuators))
        totals = [0.0] * n
        done = [False] * n
        diverged = [False] * n
        point_mask = np.asarray(self.sim.params.body.point_mask[0])
        t = 0
        while not all(done):
            seen = np.asarray(obs)
            for i, lane in enumerate(lanes):
                if done[i]:
                    continue
                observation = seen[i, : self.obs_dim]
                if lane.kind == "obs":
                    observation = observation + lane.sigma * lane.rng.standard_normal(self.obs_dim)
                action, _ = model.predict(observation, deterministic=True)
                action = action if to_env is None else to_env(action)
                if lane.kind == "action":
                    noise = lane.rng.standard_normal(self.act_dim)
                    action = action + lane.sigma * (c.ACTION_HIGH - c.ACTION_LOW) * noise
                actions[i, : self.act_dim] = action
            state = self._pushed(state, lanes, t, point_mask)
            if trajectory is not None:
                trajectory.append((state.phys, actions.copy()))
            state, obs, reward, _, info = self._step(state, jnp.asarray(actions))
            rewards = np.asarray(reward)
            ended = np.asarray(info["terminated"]) | np.asarray(info["truncated"])
            seen = np.asarray(obs)
            for i in range(n):
                if done[i]:
                    continue
                value = float(rewards[i])
                if not (np.all(np.isfinite(seen[i, : self.obs_dim])) and math.isfinite(value)):
                    done[i] = diverged[i] = True
                    continue
                totals[i] += value
                done[i] = bool(ended[i])
            t += 1
        if trajectory is not None:
            trajectory.append(state.phys)
        # A perturbed simulation that blows up ends as an unstable one does in EvoGym.
        return [
            (None if lane.baseline else total + UNSTABLE_PENALTY) if bad else total
            for lane, total, bad in zip(lanes, totals, diverged, strict=True)
        ]

    def _pushed(self, state: Any, lanes: Sequence[EpisodeLane], t: int, point_mask: np.ndarray) -> Any:
        """``state`` with the kick of every lane whose push is due at step ``t`` added to its points."""
        due = [lane.kind == "push" and lane.push_step == t for lane in lanes]
        if not any(due):
            return state
        kick = np.array([lane.push_velocity if now else 0.0 for lane, now in zip(lanes, due, strict=True)])
        import jax.numpy as jnp

        # Only the robot's real points move; a padded point must stay at rest.
        dv = np.zeros(state.phys.vel.shape)
        dv[:, :, 0] = kick[:, None] * point_mask[None, :]
        phys = state.phys._replace(
            vel=state.phys.vel + jnp.asarray(dv), vel_true=state.phys.vel_true + jnp.asarray(dv)
        )
        return state._replace(phys=phys)

    def record(self, model: Any, seeds: list[int], *, rescale: bool) -> list[EpisodeRecord]:
        """The unperturbed episodes reset with ``seeds``, one lane at a time, with their work."""
        import jax

        records = []
        for seed in seeds:
            trajectory: list = []
            lane = EpisodeLane(reset_seed=seed, baseline=True)
            total = self.play(model, [lane], rescale=rescale, trajectory=trajectory)[0]
            if total is None:
                raise MorphcompError("measuring the energy outcomes failed: the simulation diverged")
            final = trajectory.pop()
            states = jax.tree.map(lambda *xs: np.concatenate(xs), *(s for s, _ in trajectory))
            actions = np.concatenate([a for _, a in trajectory])
            work, overflow = actuator_work(self.sim, states, actions)
            mask = np.asarray(self.sim.params.body.point_mask[0])
            com = [float(np.asarray(s.pos)[0, mask, 0].mean()) for s in (trajectory[0][0], final)]
            records.append(
                EpisodeRecord(
                    total_return=total,
                    length=len(trajectory),
                    actions=np.clip(actions[:, : self.act_dim], c.ACTION_LOW, c.ACTION_HIGH),
                    distance=com[1] - com[0],
                    work=math.nan if overflow else float(work.sum()),
                )
            )
        return records


def lane_player(run_dir: Path, run: dict[str, Any], backend: TrainingBackend) -> LanePlayer | None:
    """A :class:`LanePlayer` of ``run`` on ``backend``'s simulator, or None where it has no lanes."""
    if backend.episode_lanes is None:
        return None
    return LanePlayer(run, backend, own=trained_on(run_dir, run).name == backend.name)
