"""Env-steps/s of EvoGym (one process per core) and of morphcomp.sim on both backends, per task.

Run: .venv/bin/python benchmarks/sim_throughput.py [--sizes 1 64 512 4096] [--steps 5]
     [--backends numba jax] [--tasks Walker-v0 BidirectionalWalker-v0 ObstacleTraverser-v1]

All sides step random valid 5x5 bodies with random actions in float64. EvoGym runs one process per
CPU core, each stepping its own env; morphcomp.sim steps B bodies x E envs in one jitted, vmapped
``BatchedTask.step`` call (B = min(size, 64) distinct bodies), with the physics either in JAX
(``backend="jax"``) or in the compiled Numba kernel called through ``jax.pure_callback``
(``backend="numba"``). Compilation and warm-up steps are excluded. "x EvoGym" is the ratio to
EvoGym's all-core throughput on the same task, measured in the same run just before. For numba, the
last two columns are the kernel called directly on the same states and actions, and the share of
the step spent outside it (the JAX observation, reward and callback round trip).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

import numpy as np


def random_valid_bodies(count: int, seed: int) -> list[np.ndarray]:
    from morphcomp.bodies.body import Body, InvalidBodyError

    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    while len(out) < count:
        grid = np.where(rng.random((5, 5)) < 0.3, 0, rng.integers(1, 5, (5, 5)))
        try:
            out.append(Body.from_grid(grid).grid.astype(np.int64))
        except InvalidBodyError:
            continue
    return out


def _evogym_worker(args: tuple[str, int, int]) -> tuple[int, float]:
    task, seed, steps = args
    import evogym.envs  # noqa: F401
    import gymnasium as gym

    grids = random_valid_bodies(8, seed)
    rng = np.random.default_rng(seed)
    done_steps = 0
    start = time.perf_counter()
    for grid in grids:
        env = gym.make(task, body=grid.astype(float))
        env.reset()
        for _ in range(steps // len(grids)):
            _, _, terminated, truncated, _ = env.step(rng.uniform(0.6, 1.6, env.action_space.shape))
            done_steps += 1
            if terminated or truncated:
                env.reset()
        env.close()
    return done_steps, time.perf_counter() - start


def evogym_throughput(task: str, processes: int, steps: int) -> float:
    """All-process env-steps/s: total steps over the slowest process's wall time."""
    ctx = mp.get_context("spawn")
    with ctx.Pool(processes) as pool:
        results = pool.map(_evogym_worker, [(task, i, steps) for i in range(processes)])
    return sum(n for n, _ in results) / max(t for _, t in results)


def sim_throughput(task: str, size: int, steps: int, backend: str) -> tuple[float, float, float]:
    """(env-steps/s, compile seconds, the kernel's own env-steps/s) of morphcomp.sim on ``backend``
    at B*E = size. The third is the Numba kernel called directly on the same states and actions,
    without the JAX step around it (observation, reward, the callback's round trip); NaN for JAX."""
    import jax
    import jax.numpy as jnp

    from morphcomp.sim.env import BatchedTask

    n_bodies = min(size, 64)
    n_envs = size // n_bodies
    sim = BatchedTask.build(task, random_valid_bodies(n_bodies, 123), backend=backend)
    params = jax.tree.map(lambda x: jnp.repeat(x, n_envs, axis=0), sim.params)
    keys = jax.random.split(jax.random.key(0), size)
    state, _ = jax.jit(jax.vmap(sim.reset))(keys, params)
    step = jax.jit(jax.vmap(sim.step))
    rng = np.random.default_rng(0)
    actions = [jnp.asarray(rng.uniform(0.6, 1.6, (size, sim.padding.actuators))) for _ in range(steps + 1)]
    start = time.perf_counter()
    state, *_ = step(state, actions[0])
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    for t in range(steps):
        state, *_ = step(state, actions[t + 1])
    jax.block_until_ready(state)
    rate = size * steps / (time.perf_counter() - start)
    if backend != "numba":
        return rate, compile_s, float("nan")
    from morphcomp.sim import kernel_numba

    body = {name: np.asarray(getattr(params.body, name)) for name, _ in kernel_numba._BODY_FIELDS}
    terrain = sim.host_terrain
    host = [
        np.array(x) for x in (state.phys.pos, state.phys.vel, state.phys.vel_true)
    ]  # writable, as returned
    kernel_numba.env_step(body, terrain, *host, np.array(actions[0]))  # compiles for these array types
    start = time.perf_counter()
    for t in range(steps):
        *host, _ = kernel_numba.env_step(body, terrain, *host, np.array(actions[t + 1]))
    return rate, compile_s, size * steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 512, 4096], help="B*E values")
    parser.add_argument("--steps", type=int, default=5, help="timed env steps per size and backend")
    parser.add_argument(
        "--backends", nargs="+", default=["numba", "jax"], choices=["numba", "jax"], help="simulator backends"
    )
    parser.add_argument("--evogym-steps", type=int, default=800, help="env steps per EvoGym process")
    parser.add_argument("--processes", type=int, default=os.cpu_count() or 1, help="EvoGym processes")
    parser.add_argument("--tasks", nargs="+", default=["Walker-v0"], help="EvoGym ids (default Walker-v0)")
    args = parser.parse_args()

    from morphcomp.sim import batched

    batched.enable_x64()
    import jax

    print(
        f"machine: {os.cpu_count()} CPU cores, JAX {jax.__version__} on {jax.devices()[0].platform}, float64"
    )
    for task in args.tasks:
        one = evogym_throughput(task, 1, args.evogym_steps)
        base = evogym_throughput(task, args.processes, args.evogym_steps)
        print(f"\nEvoGym {task}, 1 process:            {one:10.0f} env-steps/s")
        print(f"EvoGym {task}, {args.processes} processes (baseline): {base:10.0f} env-steps/s")
        print(f"{'backend':>8} {'B*E':>6} {'env-steps/s':>12} {'compile s':>10} {'x EvoGym':>9} "
              f"{'kernel alone':>13} {'outside kernel':>15}")  # fmt: skip
        for backend in args.backends:
            for size in args.sizes:
                rate, compile_s, kernel_rate = sim_throughput(task, size, args.steps, backend)
                outside = 1 - rate / kernel_rate  # the step's time not spent in the kernel
                print(f"{backend:>8} {size:>6} {rate:>12.0f} {compile_s:>10.1f} {rate / base:>9.2f} "
                      f"{kernel_rate:>13.0f} {outside:>15.0%}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
