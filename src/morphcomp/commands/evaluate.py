"""``morphcomp evaluate RUN_DIR [--episodes K] [--backend evogym|fast]``: re-evaluate a trained policy.

In the simulator the run was trained on (the default), the mean return is compared with run.json
for bitwise equality. In the other one it is a transfer check: the line says how large a fraction
of the recorded fitness the policy keeps there.
"""

from __future__ import annotations

import argparse
import json

from morphcomp.control.backends import BACKENDS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate", help="re-run a trained policy deterministically (full episodes, every reward)"
    )
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a folder written by morphcomp train")
    parser.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
    parser.add_argument(
        "--which", choices=("best", "final"), default="best", help="policy at the best evaluation or the end"
    )
    parser.add_argument(
        "--backend",
        choices=list(BACKENDS),
        default=None,
        help="the backend whose simulator to evaluate in; default: the one the run was trained on",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from morphcomp.control.evaluation import evaluate_run, trained_on
    from morphcomp.control.run_folder import load_run

    recorded_run = load_run(Path(args.run_dir))
    trained = trained_on(Path(args.run_dir), recorded_run).name
    backend = args.backend or trained
    returns = evaluate_run(Path(args.run_dir), episodes=args.episodes, which=args.which, simulator=backend)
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
