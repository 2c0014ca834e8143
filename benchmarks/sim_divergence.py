"""Divergence over full episodes: morphcomp.sim (numba backend) vs EvoGym, and EvoGym vs itself.

Run: .venv/bin/python benchmarks/sim_divergence.py [--ensemble 8] [--figure docs/img/sim_divergence.png]

For each task (Walker-v0, BidirectionalWalker-v0 with EvoGym's goals after ``random.seed(0)``,
ObstacleTraverser-v1) and each body (full 5x5 actuators, ``random 0`` = ``random_bodies(1, seed=11)
[0]``, hollow rigid, ring with a pinch: the bodies of ``tests/test_sim_episodes.py``), one full episode of the sinusoidal open-loop gait of the parity tests
(``tests/sim_helpers.action_sequence("sinusoid", ..., seed=3)``) runs on real EvoGym 2.0.0, on
``BatchedTask.build(task, bodies, backend="numba")`` (the bodies of a task in one batch), and on
EvoGym again with the first action of step 1 shifted by k * 1e-15 (about 5k ulp) for k = 1..K.

It prints, per (task, body), max |delta| over the robot's points and both coordinates (metres) at
env steps 1, 10, 100, 300, 500, 1000 for (i) fast sim vs EvoGym and (ii) EvoGym vs EvoGym with
k = 1, then the returns: EvoGym's, the fast sim's and its relative error, and the perturbed EvoGym
ensemble's range and largest relative deviation from the unperturbed run. The figure has one panel
per task (log scale, one colour per body; solid: (i), dashed: (ii)).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the parity tests' bodies and gait

from tests.sim_helpers import GAIT_BODIES, TASK_IDS, evogym_gait_episode, fast_gait_episodes

BODIES = GAIT_BODIES
REPORT_STEPS = (1, 10, 100, 300, 500, 1000)
SHIFT = 1e-15
#: Zero differences are drawn at this floor on the log-scale figure.
FLOOR = 1e-17


def divergence(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """max |a - b| over points and coordinates, per env step, over the steps both episodes ran."""
    steps = min(len(a), len(b))
    return np.abs(a[:steps] - b[:steps]).reshape(steps, -1).max(axis=1)


def relative_error(value: float, reference: float) -> float:
    """|value - reference| / |reference| (inf for a zero reference)."""
    return abs(value - reference) / abs(reference) if reference else float("inf")


def _at(curve: np.ndarray, k: int) -> str:
    return f"{curve[k - 1]:.1e}" if k <= len(curve) else "—"


def plot(results: dict, path: Path) -> None:
    """Log-scale divergence over time, one panel per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from morphcomp.plots import save_figure

    fig, axes = plt.subplots(1, len(TASK_IDS), figsize=(15, 4.6), sharey=True)
    colors = dict(zip(BODIES, ("tab:red", "tab:blue", "tab:green", "tab:purple"), strict=True))
    for ax, task in zip(axes, TASK_IDS, strict=True):
        for name in BODIES:
            r = results[task, name]
            for curve, style, label in (
                (r["fast_vs_evogym"], "-", f"{name}: fast sim vs EvoGym"),
                (r["evogym_vs_perturbed"], "--", f"{name}: EvoGym vs EvoGym (action + 1e-15)"),
            ):
                steps = np.arange(1, len(curve) + 1)
                ax.plot(steps, np.maximum(curve, FLOOR), style, color=colors[name], lw=1.2, label=label)
        exact = [name for name in BODIES if not results[task, name]["fast_vs_evogym"].any()]
        if exact:
            ax.text(
                0.02,
                0.03,
                f"fast sim bit-identical to EvoGym all episode: {', '.join(exact)}",
                transform=ax.transAxes,
                fontsize=8,
            )
        ax.set_yscale("log")
        ax.set_ylim(FLOOR / 20, 1.0)
        ax.set_title(task)
        ax.set_xlabel("env step")
        ax.grid(True, which="major", alpha=0.3)
    axes[0].set_ylabel(f"max |Δ point position| (m)\n(0 drawn at {FLOOR:.0e})")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=9, frameon=False)
    fig.suptitle("Sinusoidal gait, full episodes: divergence from EvoGym 2.0.0 over time")
    fig.tight_layout(rect=(0, 0.13, 1, 1))
    save_figure(fig, path)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ensemble", type=int, default=8, help="perturbed EvoGym runs per (task, body), K")
    parser.add_argument(
        "--figure", type=Path, default=Path("docs/img/sim_divergence.png"), help="where the PNG goes"
    )
    parser.add_argument("--tasks", nargs="+", default=list(TASK_IDS), choices=TASK_IDS)
    args = parser.parse_args()

    results: dict = {}
    runs = len(args.tasks) * len(BODIES) * (args.ensemble + 1)
    with tqdm(total=runs, desc="EvoGym episodes", file=sys.stderr) as bar:
        for task in args.tasks:
            grids = list(BODIES.values())
            fast = fast_gait_episodes(task, grids)
            for (name, grid), (fast_pos, fast_return) in zip(BODIES.items(), fast, strict=True):
                ref_pos, ref_return = evogym_gait_episode(task, grid)
                bar.update()
                ensemble, first_perturbed = [], None
                for k in range(1, args.ensemble + 1):
                    pos, ret = evogym_gait_episode(task, grid, shift=k * SHIFT)
                    ensemble.append(ret)
                    if k == 1:
                        first_perturbed = pos
                    bar.update()
                results[task, name] = {
                    "fast_vs_evogym": divergence(fast_pos, ref_pos),
                    "evogym_vs_perturbed": divergence(first_perturbed, ref_pos)
                    if first_perturbed is not None
                    else np.zeros(0),
                    "evogym_return": ref_return,
                    "fast_return": fast_return,
                    "ensemble": np.array(ensemble),
                    "lengths": (len(ref_pos), len(fast_pos)),
                }

    head = " | ".join(f"k={k}" for k in REPORT_STEPS)
    print(f"max |Δ position| (m) at env step k; (i) fast sim vs EvoGym, (ii) EvoGym vs EvoGym + {SHIFT:.0e}")
    print(f"| task | body | comparison | {head} |")
    for (task, name), r in results.items():
        for label, key in (("(i)", "fast_vs_evogym"), ("(ii)", "evogym_vs_perturbed")):
            cells = " | ".join(_at(r[key], k) for k in REPORT_STEPS)
            print(f"| {task} | {name} | {label} | {cells} |")
    print()
    print(
        f"returns; ensemble: EvoGym with the first action + k*{SHIFT:.0e}, k = 1..{args.ensemble}; "
        "rel: relative to EvoGym's unperturbed return"
    )
    print(
        "| task | body | steps EvoGym/fast | EvoGym | fast sim | fast rel | ensemble min | ensemble max "
        "| ensemble max rel |"
    )
    for (task, name), r in results.items():
        ref, ens = r["evogym_return"], r["ensemble"]
        ens_rel = max((relative_error(x, ref) for x in ens), default=float("nan"))
        ens_min = f"{ens.min():.6f}" if ens.size else "—"
        ens_max = f"{ens.max():.6f}" if ens.size else "—"
        print(
            f"| {task} | {name} | {r['lengths'][0]}/{r['lengths'][1]} | {ref:.6f} | {r['fast_return']:.6f} "
            f"| {relative_error(r['fast_return'], ref):.2%} | {ens_min} | {ens_max} | {ens_rel:.2%} |"
        )
    print("\nensemble returns, k = 1..K")
    for (task, name), r in results.items():
        print(f"{task} | {name} | " + " ".join(f"{x:.6f}" for x in r["ensemble"]))
    if set(args.tasks) == set(TASK_IDS):
        plot(results, args.figure)
        print(f"\nfigure: {args.figure}")


if __name__ == "__main__":
    main()
