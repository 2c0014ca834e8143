"""Deterministic evaluation of a policy, and re-evaluation of a saved run.

An evaluation runs full episodes with the deterministic policy (the Gaussian's mean for PPO) and
sums every step's reward, the last one included: EvoGym's own example zeroes the reward of the step
on which an episode ends, so its fitness misses the goal bonus and the -3 instability penalty.

Episode ``k`` of every evaluation during training starts with ``reset(seed=eval_seed + k)``, and
the best of those evaluations selects the policy. Under the ``held-out`` protocol (the default) the
fitness is that policy's mean return on other episodes, reset with ``heldout_seed + k``. The physics
is deterministic, so for most tasks the seeds only matter for BidirectionalWalker-v0, whose goal
sequence they fix: every evaluation of a run sees the same goals, the held-out episodes other
goals, and a re-evaluation of a saved policy reproduces its recorded return exactly.

A run is trained on one of the backends of :mod:`morphcomp.training.backends`, named by run.json's
``backend`` (``evogym`` when absent, as in runs written before the field existed); the backend
reads its policies and makes its simulator's environments. A run can be evaluated in any
backend's simulator; in another than its own it is a transfer check.

On BidirectionalWalker-v0 the two simulators draw the goal sequence from different generators
(Python's ``random`` in EvoGym, a JAX key in :mod:`morphcomp.sim`), so the same reset seed gives
different goals there. A fast run evaluated in EvoGym therefore replays the fast simulator's goals
for each seed (the backend's ``goal_sequence``): the transfer check plays the episodes the run's
fitness was measured on, in the other simulator. The fast simulator cannot replay EvoGym's goals
yet, so an EvoGym run evaluated there plays the fast simulator's own.
"""

from __future__ import annotations

import contextlib
import functools
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from morphcomp import limits
from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.training.backends import BACKENDS, TrainingBackend, get_backend, load_portable_policy
from morphcomp.training.episodes import NonFiniteObservation, evaluate_policy, wrap_env
from morphcomp.training.run_folder import (
    RUN_JSON,
    fitness_episodes,
    load_run,
    run_backend,
    selection_episodes,
)

if TYPE_CHECKING:
    from morphcomp.tasks import GoalsForSeed

POLICY_KINDS = ("best", "final")
"""A run's saved policies: at its best evaluation, and at the end of training."""


def build_env(
    task: str,
    body: Body,
    *,
    seed: int,
    rescale_actions: bool,
    render_mode: str | None = None,
    simulator: str = "evogym",
    sim_padding: dict[str, int] | None = None,
    around_simulator: Callable[[gym.Env], gym.Env] | None = None,
    goals_for_seed: GoalsForSeed | None = None,
) -> gym.Env:
    """The environment a policy of this run acts in: the task, optionally with actions in [-1, 1].

    Args:
        task: an EvoGym task id.
        body: the robot.
        seed: passed to :func:`morphcomp.tasks.make_env` (``evogym``); seeds the action space.
        rescale_actions: map the policy's [-1, 1] linearly onto EvoGym's [0.6, 1.6].
        render_mode: EvoGym's render mode, or None (the fast simulator does not render).
        simulator: ``evogym`` (real EvoGym) or ``fast`` (``morphcomp/<task>``, the
            :class:`~morphcomp.sim.gym.FastEnv` of :mod:`morphcomp.sim`).
        sim_padding: the fast simulator's array sizes (a fast run's ``sim_padding``), so that it
            runs the arithmetic the run was evaluated with; None fits the body.
        around_simulator: wraps the simulator's own environment before :func:`wrap_env` does, so
            that it sees actions in the simulator's box and observations as the simulator makes
            them (:mod:`morphcomp.evaluation.outcomes` records and perturbs episodes there).
        goals_for_seed: another simulator's goals for each reset seed, to replay (EvoGym only);
            None plays the simulator's own.
    """
    inner = get_backend(simulator, what="simulator").make_env(
        task, body, seed=seed, render_mode=render_mode, sim_padding=sim_padding, goals_for_seed=goals_for_seed
    )
    if around_simulator is not None:
        inner = around_simulator(inner)
    return wrap_env(inner, rescale_actions=rescale_actions)


def run_env(
    run: dict[str, Any],
    *,
    render_mode: str | None = None,
    simulator: str = "evogym",
    around_simulator: Callable[[gym.Env], gym.Env] | None = None,
    replay_goals: bool = True,
) -> gym.Env:
    """The evaluation environment of a run read by :func:`load_run` (its task, body and eval seed).

    Args:
        run: from :func:`load_run`.
        render_mode: EvoGym's render mode, or None.
        simulator: ``evogym`` or ``fast``, whichever backend the run was trained on.
        around_simulator: see :func:`build_env`.
        replay_goals: in another simulator than the run's own, play the goals the run was
            evaluated on (where its simulator can say them); False plays that simulator's own draws.
    """
    own = simulator == run_backend(run)
    # In another simulator, the goals the run was evaluated on where its own simulator can say them.
    trained = BACKENDS.get(run_backend(run))
    replay = None if own or trained is None or not replay_goals else trained.goal_sequence
    env = build_env(
        run["task"],
        Body.from_json(run["body"]),
        seed=run["eval_seed"],
        rescale_actions=run["settings"]["rescale_actions"],
        render_mode=render_mode,
        simulator=simulator,
        # The padding the run was evaluated with in training, where it trained; else the body's own.
        sim_padding=run.get("sim_padding") if own else None,
        around_simulator=around_simulator,
        goals_for_seed=None if replay is None else functools.partial(replay, run["task"]),
    )
    obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
    if obs_shape != (run["obs_dim"],) or act_shape != (run["act_dim"],):
        env.close()
        raise MorphcompError(
            f"run.json's body and task give observations {obs_shape} and actions {act_shape}, its "
            f"obs_dim and act_dim say ({run['obs_dim']},) and ({run['act_dim']},): the run folder was "
            "edited; train the run again"
        )
    return env


def load_policy(run_dir: Path, run: dict[str, Any], which: str, *, portable: bool = False) -> Any:
    """Loads the policy saved at the best evaluation (``best``) or at the end (``final``).

    Returns the run's backend's policy: an SB3 policy rebuilt by
    :func:`~morphcomp.training.episodes.load_sb3_policy` without
    unpickling anything, or a :class:`~morphcomp.training.portable.PortablePolicy`; both have
    SB3's ``predict(obs, deterministic=True)``.

    Args:
        run_dir: the run folder.
        run: its run.json, from :func:`~morphcomp.training.run_folder.load_run`.
        which: ``best`` or ``final``.
        portable: the portable copy of the actor (``policy_*.npz``), which every backend writes,
            rather than the backend's own policy. For a fast run they are the same file. For an
            SB3 run the copy runs the same weights in float64 NumPy rather than float32 torch: the
            actions agree to about 1e-6, and a return can move by what a gait's chaos makes of that.
    """
    if which not in POLICY_KINDS:
        raise MorphcompError(f"unknown policy {which!r}: use one of {', '.join(POLICY_KINDS)}")
    if portable:
        return load_portable_policy(Path(run_dir), run, which)
    return trained_on(Path(run_dir), run).load_policy(Path(run_dir), run, which)


def trained_on(run_dir: Path, run: dict[str, Any]) -> TrainingBackend:
    """The backend a run read by :func:`~morphcomp.training.run_folder.load_run` names, or one line."""
    name = run_backend(run)
    if name not in BACKENDS:
        raise MorphcompError(
            f"{Path(run_dir) / RUN_JSON}: unknown backend {name!r} in run.json (expected one of "
            f"{', '.join(BACKENDS)}); it was written by another morphcomp version"
        )
    return BACKENDS[name]


def recorded_episodes(run: dict[str, Any], which: str) -> tuple[int, int]:
    """(first reset seed, count) of the episodes behind the ``which`` policy's recorded return: the
    fitness's for ``best`` (held-out, or the selection's under ``best-eval``), the last
    evaluation's for ``final`` (``final_return``)."""
    return fitness_episodes(run) if which == "best" else selection_episodes(run)


def evaluate_run(
    run_dir: Path,
    *,
    episodes: int | None = None,
    which: str = "best",
    simulator: str | None = None,
    replay_goals: bool = True,
    portable: bool = False,
) -> list[float]:
    """Re-evaluates a saved policy: the returns of deterministic full episodes.

    By default it plays the episodes of the policy's recorded return (:func:`recorded_episodes`):
    in the simulator the run was trained on, the mean of the ``best`` policy's returns equals the
    run's ``fitness`` exactly, and the ``final`` policy's its ``final_return``. In the other
    simulator it is a transfer check.

    Args:
        run_dir: a folder written by :func:`morphcomp.training.train` or the fast backend.
        episodes: the first this many of those episodes' seeds (continued past their count), or
            None for all of them.
        which: ``best`` or ``final``.
        simulator: ``evogym``, ``fast``, or None for the run's own backend.
        replay_goals: see :func:`run_env`.
        portable: play the portable copy of the actor (:func:`load_policy`).
    """
    if episodes is not None:
        if episodes < 1:
            raise MorphcompError(f"episodes must be at least 1, got {episodes}")
        limits.EPISODES.check(episodes, "episodes")
    if simulator is not None:
        get_backend(simulator, what="simulator")
    run = load_run(Path(run_dir))
    first_seed, count = recorded_episodes(run, which)
    episodes = count if episodes is None else episodes
    model = load_policy(Path(run_dir), run, which, portable=portable)
    env = run_env(run, simulator=simulator or trained_on(Path(run_dir), run).name, replay_goals=replay_goals)
    try:
        with one_torch_thread():
            played = evaluate_policy(model, env, episodes=episodes, eval_seed=first_seed)
    except NonFiniteObservation as err:
        raise MorphcompError(f"{run_dir}: re-evaluating the {which} policy failed: {err}") from None
    finally:
        env.close()
    return [episode.total_return for episode in played]


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread (an SB3 policy at batch 1 only loses to thread overhead), if torch is loaded."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
