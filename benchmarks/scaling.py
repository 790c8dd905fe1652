"""Labelling throughput on 1, 2, 4, 8 devices of one machine: simulated cells/s and scaling efficiency.

Weak scaling: each device gets the same batch of rollouts (`--per-device` cells), so n devices label
n times the cells per call; efficiency = rate(n) / (n * rate(1)). States: DBL rollouts (N=5) at 30
boxes placed. Compile (first call) is timed apart from the run (median of `--repeats` calls).

    python benchmarks/scaling.py --out benchmarks/results/scaling.json
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time

import jax
import numpy as np

from palletjax import physics
from palletjax.env import Palletization
from palletjax.heuristics import make_planner
from palletjax.io import atomic_write_json
from palletjax.rollout import first_buffer_box, states_at_fill_levels
from palletjax.types import EnvConfig


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", type=int, nargs="+", default=None, help="device counts (default 1, 2, 4, 8 up to all)")
    parser.add_argument("--per-device", type=int, default=16384, help="cells per device per call")
    parser.add_argument("--fill", type=int, default=30)
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-free", type=int, default=physics.PhysicsConfig.max_free)
    parser.add_argument("--max-static", type=int, default=physics.PhysicsConfig.max_static)
    parser.add_argument("--settle-time", type=float, default=physics.PhysicsConfig.settle_time)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)

    available = len(jax.devices())
    counts = args.devices or [n for n in (1, 2, 4, 8) if n <= available]
    for n in counts:
        if not 1 <= n <= available:
            raise SystemExit(f"--devices values must be in 1..{available}, got {n}")
    env_config = EnvConfig(buffer_size=5)
    env = Palletization(env_config)
    key = jax.random.key(0)
    states, fills = states_at_fill_levels(env, make_planner("dbl", env_config), key, args.episodes, (args.fill,))
    num_pairs = len(fills)
    if num_pairs == 0:
        raise SystemExit(f"no DBL episode reached {args.fill} boxes")
    dims, masses = first_buffer_box(key, states, env_config)
    device = jax.devices()[0]
    rows = []
    for n in counts:
        config = physics.PhysicsConfig(max_free=args.max_free, max_static=args.max_static, settle_time=args.settle_time,
                                       free_tiers=physics.default_tiers(args.max_free),
                                       max_rollouts_per_call=args.per_device * n)
        labeller = physics.Labeller(env_config, config, devices=n)
        plan = labeller.plan(states, dims)
        pair, x, y = np.nonzero(np.asarray(plan.simulate))
        pick = np.resize(np.arange(len(pair)), args.per_device * n)
        batch = (pair[pick], x[pick] * env_config.pallet_width + y[pick])
        start = time.perf_counter()
        labeller.rollout_cells(jax.random.key(1), states, dims, masses, *batch)
        first = time.perf_counter() - start
        times = []
        for repeat in range(args.repeats):
            start = time.perf_counter()
            labeller.rollout_cells(jax.random.key(2 + repeat), states, dims, masses, *batch)
            times.append(time.perf_counter() - start)
        seconds = statistics.median(times)
        rows.append({"devices": n, "cells_per_call": len(pick), "compile_and_first_call_s": first,
                     "seconds": seconds, "simulated_cells_per_s": len(pick) / seconds})
    base = rows[0]["simulated_cells_per_s"] / rows[0]["devices"]
    for row in rows:
        row["efficiency"] = row["simulated_cells_per_s"] / (row["devices"] * base)
        print(f"{device.device_kind} x{row['devices']}: {row['simulated_cells_per_s']:10.0f} simulated cells/s, "
              f"efficiency {100 * row['efficiency']:5.1f} % (compile+first {row['compile_and_first_call_s']:.1f} s)")
    if args.out:
        atomic_write_json(args.out, {"device": device.device_kind, "available_devices": available,
                                     "jax": jax.__version__, "fill": args.fill, "pairs": num_pairs,
                                     "physics_config": dataclasses.asdict(config), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
