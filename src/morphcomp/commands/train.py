"""``morphcomp train --task T --body B --out RUN_DIR [--backend evogym|fast] ...``: train one controller.

The run folder is the same for both backends except that an SB3 run keeps SB3's ``.zip`` policies
beside the portable ``.npz`` ones every run has; ``morphcomp evaluate --backend evogym`` replays a
fast-trained policy in real EvoGym.
"""

from __future__ import annotations

import argparse
import sys

from morphcomp.training.backends import BACKENDS, EVOGYM


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("train", help="train a controller (PPO, SAC or TD3) for a body in a task")
    parser.add_argument("--task", required=True, help="EvoGym task id, e.g. Walker-v0")
    parser.add_argument("--body", required=True, help="body file (.json, .npz) or text such as 33333/30303")
    parser.add_argument("--out", required=True, help="run folder to create (must not exist, or be empty)")
    parser.add_argument("--algo", default="ppo", help="ppo, sac, td3 or ddpg (default ppo)")
    parser.add_argument("--preset", default="paper", help="paper (the paper's table) or sane (default paper)")
    parser.add_argument("--hidden", default="256,256", help="hidden sizes, comma-separated (default 256,256)")
    parser.add_argument(
        "--timesteps", type=float, default=None, help="training budget (default: the preset's 1e6)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of everything (default 0)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a hyperparameter or run setting, e.g. --set batch_size=32 (repeatable)",
    )
    parser.add_argument(
        "--backend",
        choices=list(BACKENDS),
        default=EVOGYM,
        help="; ".join(f"{name}: {backend.summary}" for name, backend in BACKENDS.items())
        + f" (default {EVOGYM})",
    )
    parser.add_argument(
        "--n-envs", type=int, default=1, help="environments per run, fast backend only (default 1, as SB3's)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(run=run)


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``["key=value", ...]`` as a dict of strings; the values are parsed by the preset."""
    from morphcomp.errors import MorphcompError

    overrides: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise MorphcompError(f"--set {item!r}: write KEY=VALUE, e.g. --set batch_size=32")
        overrides[key.strip()] = value.strip()
    return overrides


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from morphcomp import limits
    from morphcomp.bodies.body import Body
    from morphcomp.errors import MorphcompError
    from morphcomp.fileio import check_writable_parent
    from morphcomp.training.backends import BatchRequest, get_backend
    from morphcomp.training.presets import MAX_TIMESTEPS
    from morphcomp.training.run_folder import BatchRun
    from morphcomp.training.spec import parse_hidden

    check_writable_parent(Path(args.out))
    # Before the trainer's imports (JAX, torch): a refused size costs no start-up.
    limits.ENVS.check(args.n_envs, "--n-envs")
    timesteps = None
    if args.timesteps is not None:
        if not float(args.timesteps).is_integer() or args.timesteps < 1:
            raise MorphcompError(f"--timesteps needs a positive whole number, got {args.timesteps:g}")
        if args.timesteps > MAX_TIMESTEPS:
            # The preset refuses it too, but only after importing Stable-Baselines3.
            raise MorphcompError(
                f"--timesteps must be at most {MAX_TIMESTEPS:,} (1e9), got {args.timesteps:g}: "
                "a run that long would not finish; give a smaller budget"
            )
        timesteps = int(args.timesteps)
    common = {
        "task": args.task,
        "algo": args.algo,
        "preset": args.preset,
        "hidden": parse_hidden(args.hidden),
        "timesteps": timesteps,
        "overrides": parse_overrides(args.overrides),
        "progress": not args.no_progress,
    }
    body = Body.parse(args.body)
    run_request = BatchRun(body=body, seed=args.seed, out_dir=Path(args.out))
    (result,) = get_backend(args.backend).train_batch(
        BatchRequest(runs=(run_request,), n_envs=args.n_envs, **common)
    )
    head = f"{result.task} {result.algo}/{result.preset} {result.controller} seed {result.seed}"
    if result.backend != EVOGYM:
        head += f" ({result.backend} backend)"
    fitness = "none" if result.fitness is None else f"{result.fitness:.6g} (at step {result.best_timestep})"
    final = "none" if result.final_return is None else f"{result.final_return:.6g}"
    print(f"{result.status}  {head}: fitness {fitness}, final return {final}")
    print(
        f"  obs {result.obs_dim}, act {result.act_dim}: {result.flops:,} FLOPs (log2 {result.log2_flops:.3f}); "
        f"{result.timesteps:,} steps in {result.wall_time_s:.1f} s ({result.env_steps_per_s:.0f} steps/s); "
        f"{result.unstable_count} unstable training episodes"
    )
    print(f"  wrote {result.run_dir}")
    if result.status != "done":
        print(f"morphcomp train: run failed: {result.error}", file=sys.stderr)
        return 1
    return 0
