"""Space utilisation of the baseline planners in the paper's setting, N = 1, 3, 5 (the paper's Table I
protocol: 20 test episodes). Support judge; every planner restricted to the support-rule mask.

    python experiments/baselines.py --out experiments/results/baselines.json
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import numpy as np

from palletjax.env import Palletization
from palletjax.heuristics import PLANNER_NAMES, make_planner
from palletjax.io import atomic_write_json
from palletjax.rollout import make_run_episodes
from palletjax.types import EnvConfig


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--buffers", type=int, nargs="+", default=[1, 3, 5])
    parser.add_argument("--planners", nargs="+", default=list(PLANNER_NAMES), choices=PLANNER_NAMES)
    parser.add_argument("--stability", default="support", choices=("support", "com"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if not 0 <= args.seed < 2**32:  # a key reads a seed modulo 2**32
        parser.error(f"--seed must be in 0..{2**32 - 1}, got {args.seed}")
    for buffer in args.buffers:  # every setting checked before the first planner compiles
        try:
            EnvConfig(buffer_size=buffer)
        except ValueError as error:
            parser.error(f"--buffers: {error}")
    device = jax.devices()[0].device_kind
    rows = []
    for planner_name in args.planners:
        for buffer in args.buffers:
            config = EnvConfig(buffer_size=buffer)
            env = Palletization(config, stability=args.stability)
            run = make_run_episodes(env, make_planner(planner_name, config))
            start = time.perf_counter()
            result = run(jax.random.split(jax.random.key(args.seed), args.episodes))
            utilisation = np.asarray(result.utilisation)
            seconds = time.perf_counter() - start
            rows.append({"planner": planner_name, "buffer": buffer, "mean": float(utilisation.mean()),
                         "std": float(utilisation.std()), "min": float(utilisation.min()),
                         "max": float(utilisation.max()), "boxes": float(np.asarray(result.num_placed).mean()),
                         "seconds": seconds})
            print(f"{planner_name:6s} N={buffer}: {100 * utilisation.mean():5.1f} +- {100 * utilisation.std():4.1f} % "
                  f"({rows[-1]['boxes']:.1f} boxes, {seconds:.1f} s)", flush=True)
    print("\n| planner | N = 1 | N = 3 | N = 5 |\n| --- | --- | --- | --- |")
    for planner_name in args.planners:
        cells = [f"{100 * r['mean']:.1f} ± {100 * r['std']:.1f} %" for r in rows if r["planner"] == planner_name]
        print(f"| {planner_name} | " + " | ".join(cells) + " |")
    if args.out:
        atomic_write_json(args.out, {"device": device, "episodes": args.episodes, "seed": args.seed,
                                     "stability": args.stability, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
