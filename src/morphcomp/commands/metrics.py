"""``morphcomp metrics BODY_FILE... [--json]``: the four morphology metrics of each body."""

from __future__ import annotations

import argparse
import json

from morphcomp.bodies.metrics import METRIC_NAMES, SYMMETRY_AXES


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("metrics", help="print the morphology metrics of body files")
    parser.add_argument(
        "bodies",
        nargs="+",
        metavar="BODY",
        help="body file (.json, .npz) or text such as 33333/30303",
    )
    parser.add_argument(
        "--json", action="store_true", help="print JSON (one object, or a list for several bodies)"
    )
    parser.add_argument(
        "--symmetry-axis",
        choices=SYMMETRY_AXES,
        default="vertical",
        help="mirror axis for symmetry",
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from morphcomp.bodies.body import Body
    from morphcomp.bodies.metrics import compute_metrics

    results = []
    for spec in args.bodies:
        body = Body.parse(spec)
        results.append((spec, body, compute_metrics(body, args.symmetry_axis)))
    if args.json:
        objects = [metrics.to_json() for _, _, metrics in results]
        print(json.dumps(objects[0] if len(objects) == 1 else objects, indent=2))
        return 0
    header = f"{'body':<32} " + " ".join(f"{name[:13]:>13}" for name in METRIC_NAMES) + f" {'composite':>10}"
    print(header)
    for spec, _, metrics in results:
        label = spec if len(spec) <= 32 else "…" + spec[-31:]
        cells = " ".join(
            f"{metrics.raw[name]:>6.3f} ({metrics.normalized[name]:.2f})" for name in METRIC_NAMES
        )
        print(f"{label:<32} {cells} {metrics.composite:>10.4f}")
    print("raw (normalised); composite = mean of the normalised values")
    return 0
