"""``morphcomp validate BODY_FILE...``: check that each body is a valid EvoGym robot."""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "validate", help="check body files (connected, has an actuator, codes 0-4)"
    )
    parser.add_argument(
        "bodies",
        nargs="+",
        metavar="BODY",
        help="body file (.json, .npz) or text such as 33333/30303",
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from morphcomp.bodies.body import Body, InvalidBodyError

    failures = 0
    for spec in args.bodies:
        try:
            body = Body.parse(spec)
        except InvalidBodyError as err:
            failures += 1
            print(f"morphcomp validate: error: {err}", file=sys.stderr)
            continue
        height, width = body.shape
        print(
            f"ok  {spec}: {height}x{width}, {body.n_voxels} voxels, {body.n_actuators} actuators, {body.text}"
        )
    return 2 if failures else 0
