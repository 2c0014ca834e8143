"""``morphcomp render RUN_DIR --out robot.gif``: a GIF of one episode of a trained policy."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "render", help="render one episode of a trained policy to a GIF (EvoGym's renderer, Xvfb if headless)"
    )
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a folder written by morphcomp train")
    parser.add_argument("--out", required=True, help="GIF file to write")
    parser.add_argument(
        "--which", choices=("best", "final"), default="best", help="policy at the best evaluation or the end"
    )
    parser.add_argument("--every", type=int, default=5, help="one frame every N env steps (default 5)")
    parser.add_argument(
        "--fps",
        type=float,
        default=25.0,
        help="GIF frames per second (default 25; GIF stores whole centiseconds)",
    )
    parser.add_argument("--width", type=int, default=600, help="image width in pixels (default 600)")
    parser.add_argument("--height", type=int, default=300, help="image height in pixels (default 300)")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from morphcomp.evaluation.render import render_gif
    from morphcomp.fileio import check_writable_parent

    check_writable_parent(Path(args.out))
    rendered = render_gif(
        Path(args.run_dir),
        Path(args.out),
        which=args.which,
        every=args.every,
        fps=args.fps,
        width=args.width,
        height=args.height,
    )
    print(
        f"wrote {rendered.path}: {rendered.frames} frames of a {rendered.steps}-step episode "
        f"(return {rendered.total_return:.6g})"
    )
    return 0
