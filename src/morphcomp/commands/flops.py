"""``morphcomp flops --task T --body B [--hidden 256,256] [--json]``: control complexity of a controller."""

from __future__ import annotations

import argparse
import json


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "flops", help="print the FLOPs of a controller's actor for a body in a task"
    )
    parser.add_argument("--task", required=True, help="EvoGym task id, e.g. Walker-v0")
    parser.add_argument("--body", required=True, help="body file (.json, .npz) or text such as 33333/30303")
    parser.add_argument("--hidden", default="256,256", help="hidden sizes, comma-separated (default 256,256)")
    parser.add_argument(
        "--algo",
        choices=("ppo", "sac", "td3", "ddpg"),
        default="ppo",
        help="SAC, TD3 and DDPG squash actions with tanh, which flops_detailed counts (default ppo)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from morphcomp.bodies.body import Body
    from morphcomp.training.spec import env_dims, flops, flops_detailed, log2_flops, parse_hidden

    hidden = parse_hidden(args.hidden)
    body = Body.parse(args.body)
    obs_dim, act_dim = env_dims(args.task, body)
    data = {
        "task": args.task,
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "hidden": list(hidden),
        "flops": flops(obs_dim, act_dim, hidden),
        "log2_flops": log2_flops(obs_dim, act_dim, hidden),
        "flops_detailed": flops_detailed(obs_dim, act_dim, hidden, squash_output=args.algo != "ppo"),
    }
    if args.json:
        print(json.dumps(data, indent=2))
        return 0
    widths = " -> ".join(str(w) for w in (obs_dim, *hidden, act_dim))
    print(
        f"{args.task}  body {body.text}  actor {widths}: {data['flops']:,} FLOPs "
        f"(log2 {data['log2_flops']:.3f}); with bias adds and activations {data['flops_detailed']:,}"
    )
    return 0
