"""The `palletjax` console script: one command, one subcommand per job."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time


def _add_env_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--buffer", type=int, default=1, help="buffer size N, 1..5 (default 1)")
    parser.add_argument("--pallet", type=int, nargs=3, default=(25, 25, 25), metavar=("L", "W", "H"),
                        help="pallet length, width and height limit in inches (default 25 25 25)")
    parser.add_argument("--box-counts", type=int, nargs="+", default=None,
                        help="boxes of each of the 5 paper sizes (default 16 each)")


def _env_config(args: argparse.Namespace):
    from palletjax.types import PAPER_BOX_COUNTS, EnvConfig

    counts = tuple(args.box_counts) if args.box_counts is not None else PAPER_BOX_COUNTS
    length, width, height = args.pallet
    return EnvConfig(pallet_length=length, pallet_width=width, height_limit=height,
                     box_counts=counts, buffer_size=args.buffer)


def evaluate(args: argparse.Namespace) -> int:
    """Run a planner for a number of episodes and report utilisation."""
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.batch < 1:
        raise ValueError(f"--batch must be >= 1, got {args.batch}")
    config = _env_config(args)  # validates before anything is traced

    import jax
    import numpy as np
    from tqdm import tqdm

    from palletjax.env import Palletization
    from palletjax.heuristics import make_planner
    from palletjax.io import atomic_write_json
    from palletjax.rollout import make_run_episodes

    env = Palletization(config, stability=args.stability)
    planner = make_planner(args.planner, config, mask=args.mask)
    run = make_run_episodes(env, planner)
    keys = jax.random.split(jax.random.key(args.seed), args.episodes)
    utilisation, placed, first_state = [], [], None
    start = time.perf_counter()
    with tqdm(total=args.episodes, desc=f"evaluate {args.planner}", unit="episode") as bar:
        for begin in range(0, args.episodes, args.batch):
            result = run(keys[begin : begin + args.batch])
            utilisation.extend(np.asarray(result.utilisation).tolist())
            placed.extend(np.asarray(result.num_placed).tolist())
            if first_state is None:
                first_state = jax.tree.map(lambda leaf: leaf[0], result.final_state)
            bar.update(len(result.utilisation))
    elapsed = time.perf_counter() - start
    util, boxes = np.asarray(utilisation), np.asarray(placed)
    summary = {
        "utilisation": {"mean": float(util.mean()), "std": float(util.std()), "min": float(util.min()),
                        "max": float(util.max())},
        "boxes_placed": {"mean": float(boxes.mean()), "std": float(boxes.std()), "min": int(boxes.min()),
                         "max": int(boxes.max())},
    }
    print(f"planner={args.planner} N={config.buffer_size} mask={args.mask} stability={args.stability} "
          f"episodes={args.episodes} seed={args.seed}")
    for name, stats in summary.items():
        scale = 100.0 if name == "utilisation" else 1.0
        unit = " %" if name == "utilisation" else ""
        print(f"  {name:13s} mean {scale * stats['mean']:6.2f}{unit}  std {scale * stats['std']:5.2f}  "
              f"min {scale * stats['min']:6.2f}  max {scale * stats['max']:6.2f}")
    if args.json:
        atomic_write_json(args.json, {
            **summary,
            "per_episode": {"utilisation": utilisation, "boxes_placed": placed},
            "planner": args.planner, "mask": args.mask, "stability": args.stability,
            "episodes": args.episodes, "seed": args.seed, "config": dataclasses.asdict(config),
            "device": jax.devices()[0].device_kind, "seconds": elapsed,
        })
        print(f"  report written to {args.json}")
    if args.render:
        from palletjax.viz import render_pallet

        render_pallet(first_state, config, args.render,
                      title=f"{args.planner}, N={config.buffer_size}, episode 0: "
                            f"{int(first_state.num_placed)} boxes, {100 * utilisation[0]:.1f} %")
        print(f"  episode 0 drawn to {args.render}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="palletjax", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    evaluate_parser = commands.add_parser("evaluate", help="run a planner and report space utilisation")
    evaluate_parser.add_argument("--planner", choices=("dbl", "hm", "random"), default="dbl")
    evaluate_parser.add_argument("--episodes", type=int, default=20)
    evaluate_parser.add_argument("--seed", type=int, default=0)
    evaluate_parser.add_argument("--mask", choices=("support", "com", "geometric"), default="support",
                                 help="the mask the planner is restricted to (default: the paper's support rule)")
    evaluate_parser.add_argument("--stability", choices=("support", "com"), default="support",
                                 help="the rule that judges each placement (default: support)")
    evaluate_parser.add_argument("--batch", type=int, default=10, help="episodes per compiled call")
    evaluate_parser.add_argument("--json", default=None, help="write the report here")
    evaluate_parser.add_argument("--render", default=None, help="draw episode 0's final pallet to this PNG")
    _add_env_arguments(evaluate_parser)
    evaluate_parser.set_defaults(handler=evaluate)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except ValueError as error:
        print(f"palletjax {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
