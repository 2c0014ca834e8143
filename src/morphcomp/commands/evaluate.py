"""``morphcomp evaluate RUN_DIR [--episodes K] [--backend evogym|fast] [--portable] [--energy] [--robustness]``.

Without ``--energy`` or ``--robustness`` it re-evaluates a trained policy: in the simulator the run
was trained on (the default), the mean return is compared with run.json for bitwise equality; in
the other one it is a transfer check, and the line says how large a fraction of the recorded
fitness the policy keeps there. ``--portable`` plays the run's portable ``.npz`` actor (which every
backend writes, and which runs without torch) instead of the backend's own policy file; for an SB3
run that is the same weights in float64 NumPy, so the return can differ from run.json's by what the
gait makes of the last bits of float32 torch (docs/controllers.md "Policy files").

``--energy`` and ``--robustness`` print the run's outcomes of :mod:`morphcomp.evaluation.outcomes`
instead, as a small table each (docs/outcomes.md defines them). ``--episodes`` is then the energy
outcomes' episodes (default: the run's evaluation episodes) and the perturbed episodes per
perturbation (default 10).
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from morphcomp.errors import MorphcompError
from morphcomp.training.backends import BACKENDS

ROBUSTNESS_EPISODES = 10
"""Perturbed episodes per perturbation when ``--robustness`` is given without ``--episodes``."""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate", help="re-run a trained policy deterministically (full episodes, every reward)"
    )
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a folder written by morphcomp train")
    parser.add_argument(
        "--episodes",
        default=None,
        help=f"episodes to run (default: those of the recorded return, so that it is reproduced: the "
        f"fitness's held-out episodes for --which best; --robustness: {ROBUSTNESS_EPISODES} per perturbation)",
    )
    parser.add_argument(
        "--which", choices=("best", "final"), default="best", help="policy at the best evaluation or the end"
    )
    parser.add_argument(
        "--backend",
        choices=list(BACKENDS),
        default=None,
        help="the backend whose simulator to evaluate in; default: the one the run was trained on",
    )
    parser.add_argument(
        "--portable",
        action="store_true",
        help="play the portable .npz actor every run folder holds, not the backend's own policy file",
    )
    parser.add_argument(
        "--energy",
        action="store_true",
        help="print the energy outcomes (effort, work, cost of transport, ...)",
    )
    parser.add_argument(
        "--robustness",
        action="store_true",
        help="print the return under seeded perturbations (noise, push, ...)",
    )
    parser.add_argument("--seed", default=None, help="--robustness: seed of every perturbation (default 0)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(run=run)


def _whole_number(flag: str, text: str | None, *, default: int, minimum: int) -> int:
    """``text`` as an integer of at least ``minimum`` (``default`` when not given), or one line.

    Read here rather than by argparse, whose errors take two lines (usage and message).
    """
    if text is None:
        return default
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or value < minimum:
        raise MorphcompError(f"{flag} needs a whole number of at least {minimum}, got {text!r}")
    return value


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from morphcomp.evaluation.replay import evaluate_run, trained_on
    from morphcomp.training.run_folder import load_run

    if args.portable and (args.energy or args.robustness):
        raise MorphcompError("--portable is for re-evaluating a policy; the outcomes play the backend's own")
    if args.energy or args.robustness:
        return _outcomes(args)
    if args.seed is not None:
        raise MorphcompError("--seed seeds the perturbations of --robustness; add --robustness")
    recorded_run = load_run(Path(args.run_dir))
    trained = trained_on(Path(args.run_dir), recorded_run).name
    backend = args.backend or trained
    episodes = (
        None if args.episodes is None else _whole_number("--episodes", args.episodes, default=1, minimum=1)
    )
    returns = evaluate_run(
        Path(args.run_dir), episodes=episodes, which=args.which, simulator=backend, portable=args.portable
    )
    mean = sum(returns) / len(returns)
    recorded_key = "fitness" if args.which == "best" else "final_return"
    recorded = recorded_run.get(recorded_key)
    # Six digits can hide a difference: say whether the numbers are bitwise equal.
    equal = recorded is not None and mean == recorded
    ratio = transfer_ratio(mean, recorded)
    if args.json:
        data = {"run_dir": args.run_dir, "which": args.which, "returns": returns, "mean_return": mean}
        data[recorded_key] = recorded
        data["equals_run_json"] = equal
        data["backend"] = backend
        data["trained_backend"] = trained
        data["portable"] = args.portable
        data["ratio"] = ratio
        print(json.dumps(data, indent=2))
        return 0
    for k, value in enumerate(returns, start=1):
        print(f"episode {k}: return {value:.6g}")
    print(
        f"mean return {mean:.6g} over {len(returns)} episode(s) of the {args.which} policy; "
        f"run.json {recorded_key} {comparison(mean, recorded, backend=backend, trained=trained)}"
    )
    return 0


def transfer_ratio(mean: float, recorded: float | None) -> float | None:
    """``mean / recorded``, the fraction of the recorded return kept; None unless ``recorded > 0``.

    A fraction kept only reads as one against a positive return.
    """
    return mean / recorded if recorded is not None and recorded > 0 else None


def comparison(mean: float, recorded: float | None, *, backend: str, trained: str) -> str:
    """How the re-evaluated ``mean`` compares with run.json's ``recorded`` value, as printed.

    In the training simulator: bitwise equality or the difference. In the other simulator (a
    transfer check): the fraction kept (:func:`transfer_ratio`), or the difference when run.json's
    value is not positive.
    """
    if recorded is None:
        return "none"
    if backend != trained:
        ratio = transfer_ratio(mean, recorded)
        kept = f"keeps {100 * ratio:.1f}% of it" if ratio is not None else f"differs by {mean - recorded:.3g}"
        return f"{recorded:.6g} (trained on {trained}; evaluated in {backend}: {kept})"
    if mean == recorded:
        return f"{recorded:.6g} (equal exactly)"
    return f"{recorded:.6g} (differs by {mean - recorded:.3g})"


def _outcomes(args: argparse.Namespace) -> int:
    """``--energy`` and/or ``--robustness``: their tables, or one JSON object with both groups."""
    from pathlib import Path

    from morphcomp.evaluation.outcomes import energy_outcomes, robustness_outcomes

    run_dir = Path(args.run_dir)
    data: dict[str, Any] = {"run_dir": args.run_dir, "which": args.which}
    lines: list[str] = []
    if args.seed is not None and not args.robustness:
        raise MorphcompError("--seed seeds the perturbations of --robustness; add --robustness")
    seed = _whole_number("--seed", args.seed, default=0, minimum=0)
    if args.energy:
        episodes = (
            None
            if args.episodes is None
            else _whole_number("--episodes", args.episodes, default=1, minimum=1)
        )
        energy = energy_outcomes(run_dir, which=args.which, episodes=episodes, simulator=args.backend)
        data["energy"] = energy.to_dict()
        lines += _energy_table(energy)
    if args.robustness:
        episodes = _whole_number("--episodes", args.episodes, default=ROBUSTNESS_EPISODES, minimum=1)
        robustness = robustness_outcomes(
            run_dir, episodes=episodes, seed=seed, which=args.which, simulator=args.backend
        )
        data["robustness"] = robustness.to_dict()
        lines += _robustness_table(robustness)
    if args.json:
        # JSON has no NaN: an undefined outcome is null (its reason is in the object beside it).
        print(json.dumps(_nan_to_none(data), indent=2))
    else:
        print("\n".join(lines))
    return 0


def _nan_to_none(data: dict[str, Any]) -> dict[str, Any]:
    return {
        key: _nan_to_none(value)
        if isinstance(value, dict)
        else (None if isinstance(value, float) and math.isnan(value) else value)
        for key, value in data.items()
    }


def _shown(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{value:.6g}"


def _energy_table(energy: Any) -> list[str]:
    """The energy outcomes as printed: one row per outcome, with its unit and any reason."""
    rows = [
        ("effort", _shown(energy.effort), "sum of |a - 1| per episode", ""),
        ("work", _shown(energy.work), "J", energy.work_reason),
        ("mass", _shown(energy.mass), "point masses", ""),
        ("distance", _shown(energy.distance), "m", ""),
        (
            "cost_of_transport",
            _shown(energy.cost_of_transport),
            "work / (m g d)",
            energy.cost_of_transport_reason,
        ),
        ("control_energy", f"{energy.control_energy:,.0f}", f"FLOPs ({energy.flops:,} per step)", ""),
    ]
    head = (
        f"energy of the {energy.policy} policy in {energy.simulator}, mean of {energy.episodes} episode(s) "
        f"of {energy.steps:g} steps (return {energy.mean_return:.6g}):"
    )
    return [
        head,
        *(
            f"  {name:<18} {value:>14}  {unit}{f'  ({why})' if why else ''}"
            for name, value, unit, why in rows
        ),
    ]


def _robustness_table(robustness: Any) -> list[str]:
    """The robustness outcomes as printed: one row per perturbation, its ratio and its raw mean."""
    head = (
        f"robustness of the {robustness.policy} policy in {robustness.simulator}, {robustness.episodes} "
        f"episode(s) per perturbation, seed {robustness.seed}; unperturbed return {robustness.baseline:.6g}:"
    )
    rows = [f"  {'perturbation':<26} {'ratio':>10} {'mean return':>14}"]
    for result in robustness.results:
        why = f"  ({result.reason})" if result.reason else ""
        rows.append(f"  {result.column:<26} {_shown(result.ratio):>10} {_shown(result.mean):>14}{why}")
    return [head, *rows]
