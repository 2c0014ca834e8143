"""Where a robot substep of the Numba kernel goes, per task: µs per robot substep in total (1 and 2
threads), the contact neighbour lists' skin sweep, and the per-part split.

Run: .venv/bin/python benchmarks/kernel_profile.py [--robots 64] [--steps 10] [--reps 5]
         [--baseline KERNEL_FILE]

``--baseline`` times another version of ``sim/kernel_numba.py`` on the same robots, interleaved with
this one, and prints the ratio; e.g. the kernel before the neighbour lists:
``git show 6cc6c10:src/morphcomp/sim/kernel_numba.py > /tmp/kernel_before.py``.

The robots are random valid 5×5 bodies (``benchmarks/sim_throughput.py``'s), stepped 40 env steps
with seeded random actions first so that they are mid-gait and in contact. The kernel is called
directly (no JAX around it). Times are the best of ``--reps`` repetitions. The per-part split times
the RK4 slope and the strain-limit pass on those same robot states, by themselves in compiled
loops; the rest of a substep (box, neighbour-list and contact-pair search, contact resolution, the
RK4 bookkeeping) is the remainder. Nothing else should run at the same time.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import sys
import time
from pathlib import Path

import numba
import numpy as np
from numba import njit
from sim_throughput import random_valid_bodies  # the same bodies, from the script beside this one

from morphcomp.sim import batched as bt
from morphcomp.sim import constants as c
from morphcomp.sim import kernel_numba as kn
from morphcomp.sim import springs_numba as springs
from morphcomp.sim.padding import padding_for
from morphcomp.sim.tasks import task_world

TASKS = ("Walker-v0", "BidirectionalWalker-v0", "ObstacleTraverser-v1")
SKINS = (1e-4, 0.002, 0.005, 0.01, 0.02, 0.05)


@njit(cache=True, error_model="numpy")
def _incidence(edge_a, edge_b, edge_k, n_p):
    """Every robot's :func:`springs_numba.build_incidence` lists, one row per robot."""
    n_m = edge_a.shape[1]
    out = np.empty((edge_a.shape[0], 3 * n_p + 1 + 2 * n_m), np.int64)
    for i in range(edge_a.shape[0]):
        row = out[i]
        springs.build_incidence(n_p, edge_a[i], edge_b[i], edge_k[i], row[: n_p + 1], row[n_p + 1 : 2 * n_p + 1],
                            row[2 * n_p + 1 : 3 * n_p + 1], row[3 * n_p + 1 :])  # fmt: skip
    return out


@njit(cache=True, error_model="numpy")
def _slope_loop(
    reps, pos, vel, rest, contact, edge_a, edge_b, edge_k, point_mask, springs, incidence, kx, kv
):
    n_p = pos.shape[1]
    for i in range(pos.shape[0]):
        row = incidence[i]
        for _ in range(reps):
            springs.slope(pos[i], vel[i], rest[i], contact[i], edge_a[i], edge_b[i], edge_k[i], point_mask[i],
                      springs[i], row[: n_p + 1], row[n_p + 1 : 2 * n_p + 1], row[3 * n_p + 1 :], kx[i], kv[i])  # fmt: skip


@njit(cache=True, error_model="numpy")
def _strain_loop(reps, pos, edge_a, edge_b, edge_length, edge_k, waves, wave_mask, springs, incidence):
    n_p = pos.shape[1]
    for i in range(pos.shape[0]):
        row = incidence[i]
        work = pos[i].copy()
        for _ in range(reps):
            work[:] = pos[i]
            springs.strain_limits(work, edge_a[i], edge_b[i], edge_length[i], edge_k[i], waves[i], wave_mask[i],
                              springs[i], row[: n_p + 1], row[n_p + 1 : 2 * n_p + 1], row[3 * n_p + 1 :])  # fmt: skip


def _best(fn, reps: int) -> float:
    best = np.inf
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def load_kernel(path: str):
    """Another version of the kernel module, imported from its file."""
    name = Path(path).stem  # registered under its own name, which Numba's on-disk cache records
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def profile(task: str, robots: int, steps: int, reps: int, baseline=None) -> None:
    grids = random_valid_bodies(robots, 123)
    worlds = [task_world(task, g) for g in grids]
    pad = padding_for(worlds)
    stacked = bt.stack([bt.body_params(w, pad) for w in worlds])
    body = {name: np.ascontiguousarray(getattr(stacked, name), dtype) for name, dtype in kn._BODY_FIELDS}
    terrain = kn.host_terrain(bt.terrain_params(worlds[0]))
    rng = np.random.default_rng(0)
    pos = np.asarray(stacked.pos0).copy()
    vel, vel_true = np.zeros_like(pos), np.zeros_like(pos)
    for _ in range(40):
        pos, vel, vel_true, _ = kn.env_step(
            body, terrain, pos, vel, vel_true, rng.uniform(0.6, 1.6, (robots, pad.actuators))
        )
    actions = rng.uniform(0.6, 1.6, (steps, robots, pad.actuators))

    def run(skin: float) -> None:
        p, v, w = pos, vel, vel_true
        for t in range(steps):
            p, v, w, _ = kn.env_step(body, terrain, p, v, w, actions[t], skin=skin)

    def run_baseline() -> None:
        p, v, w = pos, vel, vel_true
        for t in range(steps):
            p, v, w, _ = baseline.env_step(body, terrain, p, v, w, actions[t])

    per_substep = robots * steps * c.SUBSTEPS
    totals, baseline_totals = {}, {}
    for threads in (1, 2):
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        run(kn.DEFAULT_SKIN)
        if baseline is not None:
            run_baseline()
        best, best_baseline = np.inf, np.inf
        for _ in range(reps):  # interleaved, so that both see the same machine
            best = min(best, _best(lambda: run(kn.DEFAULT_SKIN), 1))
            if baseline is not None:
                best_baseline = min(best_baseline, _best(run_baseline, 1))
        totals[threads] = best / per_substep * 1e6
        baseline_totals[threads] = best_baseline / per_substep * 1e6
    numba.set_num_threads(1)
    print(
        f"\n{task}: {robots} robots, {steps} env steps, padded to {pad.points} points / {pad.edges} springs"
    )
    print(
        f"  kernel, 1 thread:  {totals[1]:6.2f} µs per robot substep ({1e6 / (totals[1] * c.SUBSTEPS):7.0f} env-steps/s)"
    )
    print(f"  kernel, 2 threads: {totals[2]:6.2f} µs per robot substep ({1e6 / (totals[2] * c.SUBSTEPS):7.0f} env-steps/s, "
          f"{totals[1] / totals[2]:.2f}× one thread)")  # fmt: skip
    if baseline is not None:
        for threads in (1, 2):
            print(f"  baseline kernel, {threads} thread(s): {baseline_totals[threads]:6.2f} µs per robot substep; "
                  f"this one is {baseline_totals[threads] / totals[threads]:.2f}× as fast")  # fmt: skip
    print("  skin sweep (1 thread; the lists are exact at every skin, only the speed changes):")
    for skin in SKINS:
        print(
            f"    skin {skin:7.4f} m: {_best(lambda s=skin: run(s), reps) / per_substep * 1e6:6.2f} µs per robot substep"
        )

    rest = np.ascontiguousarray(body["edge_length"])
    contact = np.zeros_like(pos)
    spring = np.zeros((robots, 6, pad.edges))
    incidence = _incidence(body["edge_a"], body["edge_b"], body["edge_k"], pad.points)
    kx, kv = np.zeros_like(pos), np.zeros_like(pos)
    inner = 200
    slope_args = (
        pos,
        vel,
        rest,
        contact,
        body["edge_a"],
        body["edge_b"],
        body["edge_k"],
        body["point_mask"],
        spring,
        incidence,
        kx,
        kv,
    )
    strain_args = (pos, body["edge_a"], body["edge_b"], body["edge_length"], body["edge_k"], body["waves"], body["wave_mask"], spring, incidence)  # fmt: skip
    _slope_loop(1, *slope_args)
    _strain_loop(1, *strain_args)
    slope = _best(lambda: _slope_loop(inner, *slope_args), reps) / (robots * inner) * 1e6
    strain = _best(lambda: _strain_loop(inner, *strain_args), reps) / (robots * inner) * 1e6
    rest_of_it = totals[1] - 4 * slope - strain
    print("  per part (1 thread, µs per robot substep):")
    print(f"    RK4 slopes (4 per substep):  {4 * slope:6.2f}")
    print(f"    strain limits:               {strain:6.2f}")
    print(
        f"    everything else:             {rest_of_it:6.2f}  (contact search and resolution, rest lengths, RK4 sums)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=64)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--baseline", help="another kernel_numba.py to time against, interleaved")
    args = parser.parse_args()
    baseline = load_kernel(args.baseline) if args.baseline else None
    bt.enable_x64()
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, Numba {numba.__version__}"
    )
    for task in args.tasks:
        profile(task, args.robots, args.steps, args.reps, baseline)


if __name__ == "__main__":
    main()
