"""The fast backend's PPO update against this machine's rates: is it bound by FLOPs or by memory
traffic, how close does it get, and what training rate do the simulator and the update allow?

Everything is measured in one run, on the bodies ``train_throughput.py --fast`` trains (``--lanes``
bodies of the default MAP-Elites archive, evenly spread by composite score, one lane each, one env
per lane), on Walker-v0, for every hidden size of ``--sizes`` and preset of ``--presets``:

1. **Matmul rate.** ``jax.vmap(jnp.dot)`` in float32 at every shape one Adam step of the update
   multiplies (forward ``(batch, in) @ (in, out)``, weight gradient ``(in, batch) @ (batch, out)``,
   input gradient ``(batch, out) @ (out, in)``, each vmapped over the lanes as the vmapped update
   runs it), looped inside one jitted ``fori_loop`` so that no dispatch is timed; and a large
   square ``jnp.dot`` for the machine's peak.
2. **Memory bandwidth.** A jitted in-place ``a + 1`` on a float32 array (read and write once; the
   buffer is donated so that no page is faulted in), and NumPy's copy on one thread and on one
   thread per core, each with a footprint of the update's working set (every lane's parameters,
   gradients and Adam moments: the bandwidth its byte-bound uses, from cache where it fits) and of
   ``--dram-mb`` (default twice the L3 cache, so the figure is the DRAM's). Bytes are counted as
   STREAM does: what is read plus what is written.
3. **FLOPs and bytes of one update** of the whole batch, from the network shapes:

   - FLOPs: every matmul of the loss's forward and backward pass, exactly (2·m·k·n each: the
     forward's, the weight gradients', and the input gradients' except the first layer's, which
     XLA prunes: about 3× the forward), times ``n_epochs · n_steps · n_envs / batch_size`` Adam
     steps per lane; plus 17 FLOPs per parameter per Adam step for the global-norm clip and
     Adam (square, sum, scale; two moment updates, two bias corrections, sqrt, add, divide,
     scale, apply). Bias adds, tanh and the loss's elementwise terms are left out (under 10 %).
   - Bytes: the traffic if each phase streams a lane's state from memory once, which is what the
     vmapped update does, as each op runs over all lanes before the next: per Adam step, the
     forward reads the parameters, the backward reads them again and writes the gradients, the
     clip and Adam read gradients, parameters and both moments and write parameters and moments
     (10 × 4 bytes per parameter); plus the minibatch gathered from the rollout and the hidden
     activations (written forward, read backward). GAE and the rollout's flattening are left out
     (once per update, not per Adam step).

4. **The update alone.** ``ppo_jax``'s own ``learn`` (``make_lane_functions``: GAE, then every
   epoch's minibatches, each a loss gradient, the clip and an Adam step), vmapped and jitted
   as ``make_train`` vmaps it, replayed on one real rollout: the observations, actions,
   log-probabilities, values and rewards that ``ppo_jax``'s ``rollout`` collected with the fresh
   networks, and the epochs' sample orders drawn as ``update`` draws them. Compiled ahead; each
   call feeds the previous call's parameters and Adam state back in. The real ``rollout`` alone is
   timed as well (simulator plus the policy's forward passes).
5. **The simulator alone.** The batched numba simulator stepping every lane with random actions
   in a jitted ``lax.scan`` of one rollout's length, finished episodes reset as the rollout resets
   them.
6. Per preset and size: the update's time, its FLOP-bound time (FLOPs / peak) and byte-bound time (bytes /
   the best bandwidth at its working-set size), which applies (the larger: the roofline) and the
   fraction of it achieved (bound time / measured time); then the "bound" line: the simulator
   alone, the update alone and the training rate their sum allows, 1 / (1/sim + 1/update) env
   steps/s, and the paper-scale study (81 bodies × 3 tasks × 1e6 steps) at that rate.

Every time is the median of ``--repeats`` calls, after a warm-up call. Rates are printed next to
the machine that gave them (CPU model, cores, L3, JAX version); only the ratios carry to another
machine.

    .venv/bin/python benchmarks/ppo_bound.py [--presets sane paper] [--sizes 256,256 64,64] [--lanes 81]
"""

from __future__ import annotations

import argparse
import functools
import itertools
import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from morphcomp.bodies.body import Body
from morphcomp.sim.env import BatchedTask
from morphcomp.training.ppo_config import LEARN_CHUNK, PPOConfig
from morphcomp.training.ppo_jax import lane_keys, make_lane_functions, make_train, over_lanes
from morphcomp.training.presets import resolve_config

TASK = "Walker-v0"
PAPER_SCALE_STEPS = 81 * 3 * 1_000_000
"""The paper-scale study: 81 bodies × 3 tasks × 1e6 env steps."""
_FLOAT32 = 4  # bytes
_ADAM_FLOPS_PER_PARAM = 17  # see the module docstring
_PASSES_PER_ADAM_STEP = 10  # parameter-sized arrays read or written per Adam step (docstring)


# ---- the machine ------------------------------------------------------------------------------


def l3_bytes() -> int | None:
    """The L3 cache's size from sysfs (None where the kernel does not say)."""
    for index in sorted(Path("/sys/devices/system/cpu/cpu0/cache").glob("index*")):
        try:
            if (index / "level").read_text().strip() == "3":
                size = (index / "size").read_text().strip()
                units = {"K": 1024, "M": 1024**2, "G": 1024**3}
                return int(size[:-1]) * units[size[-1]] if size[-1] in units else int(size)
        except OSError:
            continue
    return None


def machine_description() -> str:
    """CPU model (/proc/cpuinfo), cores, L3, JAX and jaxlib versions, XLA_FLAGS: what the rates belong to."""
    model = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import jaxlib

    l3 = l3_bytes()
    cache = f"{l3 / 2**20:.0f} MiB L3" if l3 else "L3 unknown"
    flags = os.environ.get("XLA_FLAGS", "")
    return (
        f"{model}; {os.cpu_count()} cores; {cache}; JAX {jax.__version__} (jaxlib {jaxlib.__version__}, "
        f"{jax.default_backend()}); XLA_FLAGS={flags or '(none)'}"
    )


@functools.cache
def _sorted_elites() -> tuple[Any, ...]:
    """The default MAP-Elites archive's elites, sorted by composite score (run once per process)."""
    from morphcomp.bodies.map_elites import MapElitesConfig, run_map_elites
    from morphcomp.bodies.metrics import compute_metrics
    from morphcomp.studies.driver import StudyBody

    archive = run_map_elites(MapElitesConfig(), progress=False)
    elites = [StudyBody(elite.body, tuple(elite.cell)) for elite in archive.elites]
    return tuple(sorted(elites, key=lambda b: (compute_metrics(b.body).composite, b.cell)))


def archive_bodies(n: int) -> list[Body]:
    """``n`` bodies of the default MAP-Elites archive spread by composite score, as ``--fast`` picks them."""
    from morphcomp.studies.driver import spread_subset

    return [b.body for b in spread_subset(list(_sorted_elites()), n)]


def median_seconds(call: Callable[[], Any], repeats: int) -> float:
    """The median wall time of ``call()`` (which must block until its result is ready), after a warm-up call."""
    call()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


class MatmulShape(NamedTuple):
    """One ``(m, k) @ (k, n)`` product of an Adam step, and how many times a lane runs it per step."""

    m: int
    k: int
    n: int
    count: int

    @property
    def flops(self) -> int:
        return 2 * self.m * self.k * self.n


def batched_dot_gflops(shape: MatmulShape, lanes: int, *, flops_per_call: float, repeats: int) -> float:
    """float32 GFLOP/s of ``jax.vmap(jnp.dot)`` over ``lanes`` at ``shape``, in a jitted loop.

    Each iteration scales the left operand by a loop-dependent factor, so XLA can neither hoist
    the product out of the loop nor drop an iteration; that elementwise pass is counted as time,
    not as FLOPs, so the rate is slightly pessimistic for the smallest shapes.
    """
    iterations = max(1, math.ceil(flops_per_call / (lanes * shape.flops)))
    key_x, key_w = jax.random.split(jax.random.key(0))
    x = jax.random.normal(key_x, (lanes, shape.m, shape.k), jnp.float32)
    w = jax.random.normal(key_w, (lanes, shape.k, shape.n), jnp.float32)
    scales = jnp.ones(iterations, jnp.float32)
    dot = jax.vmap(jnp.dot)

    @jax.jit
    def run(x: jax.Array, w: jax.Array, scales: jax.Array) -> jax.Array:
        start = jnp.zeros((lanes, shape.m, shape.n), jnp.float32)
        return jax.lax.fori_loop(0, iterations, lambda i, _: dot(x * scales[i], w), start)

    seconds = median_seconds(lambda: run(x, w, scales).block_until_ready(), repeats)
    return iterations * lanes * shape.flops / seconds / 1e9


def peak_gflops(size: int, repeats: int) -> float:
    """float32 GFLOP/s of one large square ``jnp.dot``: the machine's matmul peak as XLA reaches it."""
    key_a, key_b = jax.random.split(jax.random.key(1))
    a = jax.random.normal(key_a, (size, size), jnp.float32)
    b = jax.random.normal(key_b, (size, size), jnp.float32)
    dot = jax.jit(jnp.dot)
    return 2 * size**3 / median_seconds(lambda: dot(a, b).block_until_ready(), repeats) / 1e9


def bandwidths(n_bytes: int, repeats: int) -> dict[str, float]:
    """GB/s (read + written) of three streaming kernels, each touching ``n_bytes`` of float32 in all.

    The footprint, not the array, is ``n_bytes``: a copy's source and destination are half of it
    each, so that every kernel finds the same share of it in cache as the update does.
    """
    n = max(2, n_bytes // _FLOAT32)
    rates = {}
    # Donated, so that each call writes back into the buffer it read: no fresh pages to fault in.
    add_one = jax.jit(lambda a: a + 1.0, donate_argnums=0)
    state = {"a": jnp.zeros(n, jnp.float32)}

    def jax_add() -> None:
        state["a"] = add_one(state["a"])
        state["a"].block_until_ready()

    rates["jnp a + 1 (in place)"] = 2 * n * _FLOAT32 / median_seconds(jax_add, repeats) / 1e9
    del state["a"]
    half = n // 2
    src = np.ones(half, np.float32)
    dst = np.ones(half, np.float32)  # ones, not zeros: every page is touched before the timing
    moved = 2 * half * _FLOAT32
    rates["numpy copy, 1 thread"] = moved / median_seconds(lambda: np.copyto(dst, src), repeats) / 1e9
    cores = os.cpu_count() or 1
    bounds = np.linspace(0, half, cores + 1).astype(int)
    chunks = [(dst[a:b], src[a:b]) for a, b in itertools.pairwise(bounds)]
    with ThreadPoolExecutor(cores) as pool:  # np.copyto releases the GIL, so the threads overlap

        def threaded() -> None:
            list(pool.map(lambda pair: np.copyto(*pair), chunks))

        rates[f"numpy copy, {cores} threads"] = moved / median_seconds(threaded, repeats) / 1e9
    return rates


# ---- the update's shapes and cost -------------------------------------------------------------


def network_widths(obs: int, act: int, hidden: tuple[int, ...]) -> list[list[int]]:
    """The layer widths of the actor and of the critic, as ``ppo_jax.init_params`` pads them."""
    return [[obs, *hidden, act], [obs, *hidden, 1]]


def adam_step_matmuls(obs: int, act: int, hidden: tuple[int, ...], batch: int) -> list[MatmulShape]:
    """Every matmul of one Adam step of one lane (loss forward and backward), same shapes merged."""
    counts: dict[tuple[int, int, int], int] = {}
    for widths in network_widths(obs, act, hidden):
        for i, (fan_in, fan_out) in enumerate(itertools.pairwise(widths)):
            shapes = [(batch, fan_in, fan_out), (fan_in, batch, fan_out)]  # forward, weight gradient
            if i > 0:  # no gradient flows into the observations
                shapes.append((batch, fan_out, fan_in))
            for shape in shapes:
                counts[shape] = counts.get(shape, 0) + 1
    return [MatmulShape(*shape, count) for shape, count in counts.items()]


@dataclass(frozen=True)
class UpdateCost:
    """The analytic cost of one update of the whole batch (see the module docstring)."""

    adam_steps: int  # per lane
    params: int  # per lane
    matmul_flops: float
    adam_flops: float
    bytes: float
    working_set: int  # bytes: every lane's parameters, gradients and both Adam moments

    @property
    def flops(self) -> float:
        return self.matmul_flops + self.adam_flops


def update_cost(config: PPOConfig, obs: int, act: int, lanes: int) -> UpdateCost:
    """FLOPs and bytes of one update of ``lanes`` lanes at ``config``'s shapes."""
    hidden, batch = config.hidden, config.batch_size
    adam_steps = config.n_epochs * config.rollout_size // batch
    params = act + sum(
        fan_in * fan_out + fan_out
        for widths in network_widths(obs, act, hidden)
        for fan_in, fan_out in itertools.pairwise(widths)
    )
    step_flops = sum(s.count * s.flops for s in adam_step_matmuls(obs, act, hidden, batch))
    minibatch = batch * (obs + act + 3)  # observation, action, old log-prob, advantage, return
    activations = 2 * batch * 2 * sum(hidden)  # two networks' hidden layers, written then read
    step_bytes = _FLOAT32 * (_PASSES_PER_ADAM_STEP * params + minibatch + activations)
    return UpdateCost(
        adam_steps=adam_steps,
        params=params,
        matmul_flops=float(lanes * adam_steps * step_flops),
        adam_flops=float(lanes * adam_steps * _ADAM_FLOPS_PER_PARAM * params),
        bytes=float(lanes * adam_steps * step_bytes),
        working_set=lanes * 4 * params * _FLOAT32,
    )


# ---- the simulator and the update, timed -----------------------------------------------------


def parse_sizes(sizes: list[str]) -> list[tuple[int, ...]]:
    """Hidden sizes from the command line: ``["256,256", "64,64"]`` -> ``[(256, 256), (64, 64)]``."""
    return [tuple(int(h) for h in size.split(",")) for size in sizes]


def ppo_config(preset: str, hidden: tuple[int, ...]) -> PPOConfig:
    """The fast backend's PPO settings for ``preset`` (one env per lane, as ``--fast`` trains)."""
    return PPOConfig.from_train_config(resolve_config("ppo", preset), hidden=hidden, n_envs=1)


def build_sim(bodies: list[Body]) -> BatchedTask:
    """The batched Walker-v0 simulator of ``bodies`` (numba physics on the CPU, float64), one lane each."""
    return BatchedTask.build(TASK, [body.grid for body in bodies])


def simulator_rate(sim: BatchedTask, n_steps: int, repeats: int) -> float:
    """Env steps/s of the simulator alone: every body, random actions, ``n_steps`` steps in one
    jitted scan, finished episodes reset as ``ppo_jax``'s rollout resets them."""
    n = int(sim.params.n_points.shape[0])
    reset, step = jax.vmap(sim.reset), jax.vmap(sim.step)

    def one(state: Any, inputs: tuple[jax.Array, jax.Array]) -> tuple[Any, None]:
        action, key = inputs
        stepped, _, _, done, _ = step(state, action)
        fresh, _ = reset(jax.random.split(key, n), sim.params)
        merged = jax.tree.map(
            lambda a, b: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b), fresh, stepped
        )
        return merged, None

    run = jax.jit(lambda state, actions, keys: jax.lax.scan(one, state, (actions, keys))[0])
    actions = jnp.asarray(np.random.default_rng(0).uniform(0.6, 1.6, (n_steps, n, sim.padding.actuators)))
    keys = jax.random.split(jax.random.key(2), n_steps)
    holder = {"state": reset(jax.random.split(jax.random.key(3), n), sim.params)[0]}

    def call() -> None:
        holder["state"] = run(holder["state"], actions, keys)
        jax.block_until_ready(holder["state"])

    return n_steps * n / median_seconds(call, repeats)


class UpdateTiming(NamedTuple):
    """Seconds per call of ``ppo_jax``'s update (learn on a replayed rollout) and rollout, all lanes."""

    learn_s: float
    rollout_s: float
    steps: int  # env steps of one rollout, all lanes

    @property
    def update_rate(self) -> float:
        """Env steps/s the update alone allows."""
        return self.steps / self.learn_s

    @property
    def rollout_rate(self) -> float:
        return self.steps / self.rollout_s


def time_update(
    sim: BatchedTask, config: PPOConfig, repeats: int, learn_chunk: int | None = LEARN_CHUNK
) -> UpdateTiming:
    """Times ``ppo_jax``'s own rollout and learn, over the lanes as ``make_train`` runs them
    (``learn_chunk`` lanes of the update at a time; None: all at once)."""
    lanes = int(sim.params.n_points.shape[0])
    trainer = make_train(config, sim, np.arange(lanes))
    functions = make_lane_functions(config, sim)
    seeds = np.arange(lanes)
    states = trainer.init(trainer.initial_params(seeds), lane_keys(seeds))
    rollout = jax.jit(lambda states: jax.vmap(functions.rollout)(trainer.lanes, states)[:2])
    learn = jax.jit(
        lambda params, opt_state, data, orders: over_lanes(functions.learn, learn_chunk)(
            trainer.lanes, params, opt_state, data, orders
        )[:2]
    )
    rollout = rollout.lower(states).compile()
    after, data = rollout(states)
    # The epochs' sample orders, drawn as ppo_jax's update draws them from each lane's key.
    orders = jax.vmap(
        lambda key: jax.vmap(lambda k: jax.random.permutation(k, config.rollout_size))(
            jax.random.split(jax.random.split(key)[1], config.n_epochs)
        )
    )(after.key)
    learn = learn.lower(states.params, states.opt_state, data, orders).compile()
    holder = {"learn": (states.params, states.opt_state), "rollout": after}

    def learn_call() -> None:
        holder["learn"] = learn(*holder["learn"], data, orders)
        jax.block_until_ready(holder["learn"])

    def rollout_call() -> None:
        holder["rollout"] = rollout(holder["rollout"])[0]
        jax.block_until_ready(holder["rollout"])

    return UpdateTiming(
        learn_s=median_seconds(learn_call, repeats),
        rollout_s=median_seconds(rollout_call, repeats),
        steps=lanes * config.rollout_size,
    )


def combined_rate(sim_rate: float, update_rate: float) -> float:
    """The training rate the simulator and the update allow when one waits for the other."""
    return 1.0 / (1.0 / sim_rate + 1.0 / update_rate)


def bound_line(sim_rate: float, update_rate: float) -> str:
    """The "bound" line: simulator alone, update alone, their sum's rate, and the paper-scale study at it."""
    rate = combined_rate(sim_rate, update_rate)
    return (
        f"bound: simulator alone {sim_rate:.0f} env-steps/s + update alone {update_rate:.0f} "
        f"-> {rate:.0f} env-steps/s; paper-scale study (81 x 3 x 1e6 steps) at it {PAPER_SCALE_STEPS / rate / 3600:.1f} h"
    )


# ---- the report --------------------------------------------------------------------------------


def report_preset(
    *,
    sim: BatchedTask,
    preset: str,
    hidden: tuple[int, ...],
    sim_rate: float,
    peak: float,
    bandwidth_cache: dict[int, dict[str, float]],
    args: argparse.Namespace,
) -> None:
    """Prints one preset's roofline, its measured update, and its bound line."""
    config = ppo_config(preset, hidden)
    lanes = int(sim.params.n_points.shape[0])
    obs, act = sim.obs_size, sim.padding.actuators
    cost = update_cost(config, obs, act, lanes)
    shapes = adam_step_matmuls(obs, act, hidden, config.batch_size)
    print(
        f"\npreset {preset}: batch_size {config.batch_size}, n_epochs {config.n_epochs}, n_steps "
        f"{config.n_steps}: {cost.adam_steps} Adam steps per lane per update; {'x'.join(map(str, hidden))}, "
        f"obs {obs}, act {act} (padded): {cost.params:,} parameters per lane"
    )
    print(f"  {'matmul per Adam step (m x k @ k x n)':<40} {'per step':>8} {'GFLOP/s':>9} {'x peak':>7}")
    matmul_s = 0.0
    for shape in shapes:
        rate = batched_dot_gflops(shape, lanes, flops_per_call=args.matmul_flops, repeats=args.repeats)
        matmul_s += cost.adam_steps * lanes * shape.count * shape.flops / (rate * 1e9)
        label = f"vmap {lanes} x ({shape.m} x {shape.k} @ {shape.k} x {shape.n})"
        print(f"  {label:<40} {shape.count:>8} {rate:>9.1f} {rate / peak:>7.2f}")
    if cost.working_set not in bandwidth_cache:
        bandwidth_cache[cost.working_set] = bandwidths(cost.working_set, args.repeats)
    rates = bandwidth_cache[cost.working_set]
    best_name = max(rates, key=rates.__getitem__)
    print(
        f"  bandwidth at the working set ({cost.working_set / 1e6:.1f} MB: every lane's parameters, "
        f"gradients and Adam moments): "
        + "; ".join(f"{name} {rate:.1f} GB/s" for name, rate in rates.items())
    )
    timing = time_update(sim, config, args.repeats)
    for chunk in args.learn_chunks or ():
        swept = time_update(sim, config, args.repeats, learn_chunk=None if chunk == lanes else chunk)
        print(
            f"  update alone in chunks of {chunk} lanes: {swept.learn_s:.3f} s "
            f"({timing.learn_s / swept.learn_s:.2f}x the default chunk of {LEARN_CHUNK})"
        )
    flop_s = cost.flops / (peak * 1e9)
    byte_s = cost.bytes / (rates[best_name] * 1e9)
    bound_name, bound_s = ("FLOPs", flop_s) if flop_s >= byte_s else ("bytes", byte_s)
    print(
        f"  one update of {lanes} lanes: {cost.flops / 1e9:.2f} GFLOP ({cost.matmul_flops / 1e9:.2f} in "
        f"matmuls, {cost.adam_flops / 1e9:.2f} in clip + Adam), {cost.bytes / 1e9:.2f} GB moved"
    )
    print(
        f"  update alone (ppo_jax learn, replayed real rollout): {timing.learn_s:.3f} s = "
        f"{timing.update_rate:.0f} env-steps/s"
    )
    print(
        f"  FLOP-bound {flop_s:.3f} s (at the {peak:.1f} GFLOP/s peak); byte-bound {byte_s:.3f} s "
        f"(at {rates[best_name]:.1f} GB/s, {best_name}); its matmuls at their own shapes' rates "
        f"{matmul_s:.3f} s"
    )
    print(
        f"  bound by {bound_name}: the update runs at {bound_s / timing.learn_s:.2f} of that bound "
        f"({bound_s:.3f} s of {timing.learn_s:.3f} s); the matmuls at their shapes' rates are "
        f"{matmul_s / timing.learn_s:.2f} of it"
    )
    print(
        f"  rollout alone (ppo_jax rollout: simulator + policy forward passes): {timing.rollout_s:.3f} s = "
        f"{timing.rollout_rate:.0f} env-steps/s; simulator alone {sim_rate:.0f} env-steps/s"
    )
    print(f"  {bound_line(sim_rate, timing.update_rate)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--presets", nargs="+", default=["sane", "paper"], help="PPO presets (default sane paper)"
    )
    parser.add_argument(
        "--sizes",
        nargs="+",
        default=["256,256"],
        help="hidden sizes, one comma-separated list each (default 256,256)",
    )
    parser.add_argument("--lanes", type=int, default=81, help="lanes = bodies of the archive (default 81)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per measurement (default 5)")
    parser.add_argument("--peak-size", type=int, default=2048, help="square matmul size for the peak")
    parser.add_argument(
        "--matmul-flops", type=float, default=2e9, help="FLOPs per timed call of a shape's loop (default 2e9)"
    )
    parser.add_argument(
        "--dram-mb",
        type=float,
        default=None,
        help="array size for the DRAM bandwidth (default 2 x L3, >= 256)",
    )
    parser.add_argument(
        "--learn-chunks",
        type=int,
        nargs="+",
        help="also time the update in chunks of these many lanes (the lane count: all at once)",
    )
    parser.add_argument(
        "--sim-steps", type=int, default=128, help="simulator steps per timed call (default 128, a rollout)"
    )
    args = parser.parse_args()

    print(f"machine: {machine_description()}")
    bodies = archive_bodies(args.lanes)
    sim = build_sim(bodies)
    print(
        f"{TASK}: {len(bodies)} lanes (bodies of the default archive, 1 env each); times are medians of {args.repeats}"
    )
    peak = peak_gflops(args.peak_size, args.repeats)
    print(f"float32 matmul peak: jnp.dot {args.peak_size} x {args.peak_size}: {peak:.1f} GFLOP/s")
    dram_bytes = int((args.dram_mb or max(256, 2 * (l3_bytes() or 0) / 2**20)) * 2**20)
    dram = bandwidths(dram_bytes, args.repeats)
    print(
        f"bandwidth at {dram_bytes / 1e6:.0f} MB: "
        + "; ".join(f"{name} {rate:.1f} GB/s" for name, rate in dram.items())
    )
    sim_rate = simulator_rate(sim, args.sim_steps, args.repeats)
    print(f"simulator alone: {sim_rate:.0f} env-steps/s ({len(bodies)} robots, random actions)")
    bandwidth_cache: dict[int, dict[str, float]] = {}
    for hidden, preset in itertools.product(parse_sizes(args.sizes), args.presets):
        report_preset(
            sim=sim,
            preset=preset,
            hidden=hidden,
            sim_rate=sim_rate,
            peak=peak,
            bandwidth_cache=bandwidth_cache,
            args=args,
        )


if __name__ == "__main__":
    main()
