"""What further statics shortcuts could take off the simulated cells, read from labelled data.

The labeller simulates every cell its shortcuts (`physics.plan_cells`) do not decide. This sorts a
dataset's simulated cells by the statics that kept them in simulation (`physics.cell_conditions`)
and reports, per kind, how many there are and what their stored probabilities of stability say:
a shortcut for a kind is worth its share of the simulated cells, and it is faithful only where the
stored probabilities are all 1 (or all 0) to within their draws.

    python experiments/shortcut_headroom.py --data experiments/results/mask_h100b/eval_c_settle1_k32 \\
        --out experiments/results/shortcut_headroom_evalc_settle1_k32_cpu.json

Kinds (the centre's margin d is `decide_margin` plus the carriers' pose offsets, as in plan_cells),
one per cell, whatever shortcuts the data's physics had on:
  inside_wall_floor   the centre's square of half-size d inside the supported hull, on the floor,
                      a taller box in the ring (skip_floor wants none: a turned box pushes into it)
  inside_wall_boxes   the same on boxes (skip_solid wants no wall either)
  floor_clear         the centre's square inside, on the floor, no wall (skip_floor's cells, if off)
  inside_nonsolid     the centre's square inside, no wall, but a carrier is not solid (skip_solid
                      wants every carrier solid: only a simulation sees a carrier give way)
  inside_solid        the centre's square inside, no wall, every carrier solid (skip_solid's, if off)
  outside_held        the centre more than d outside the hull and the reach polygon, but a wall in
                      the ring or something within the drop may catch it (skip_toppling wants neither)
  outside_clear       the centre outside, nothing to catch it (skip_toppling's cells, if off)
  edge                the rest: the centre within d of the hull's edge, where the noise decides
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from palletjax import dataset, physics
from palletjax.io import atomic_write_json

KINDS = ("inside_wall_floor", "inside_wall_boxes", "floor_clear", "inside_nonsolid", "inside_solid", "outside_held",
         "outside_clear", "edge")
FILL_EDGES = (10, 25)  # boxes placed: 0-10, 11-25, 26 and more


def kinds_of(c: physics.CellConditions) -> dict[str, np.ndarray]:
    """(..., L, W) bool per kind (KINDS): every cell is of exactly one. `c` needs the toppling statics
    (`cell_conditions` with skip_toppling on)."""
    up = c.resting_height > 0
    inside, wall = c.square_inside, ~c.no_wall
    falls = ~inside & c.outside & up
    held = wall | ~c.clear_below
    kinds = {
        "inside_wall_floor": inside & wall & ~up,
        "inside_wall_boxes": inside & wall & up,
        "floor_clear": inside & ~wall & ~up,
        "inside_nonsolid": inside & ~wall & up & ~c.on_solid,
        "inside_solid": inside & ~wall & up & c.on_solid,
        "outside_held": falls & held,
        "outside_clear": falls & ~held,
        "edge": ~inside & ~falls,
    }
    assert tuple(kinds) == KINDS
    return kinds


def probability_summary(p: np.ndarray, draws: np.ndarray) -> dict:
    """Stored stable fractions of some cells: what a shortcut's 1 or 0 would be compared with."""
    if not p.size:
        return {"cells": 0}
    return {"cells": int(p.size), "mean": float(p.mean()), "all_draws_stable": float(np.mean(p == 1.0)),
            "all_draws_unstable": float(np.mean(p == 0.0)), "below_half": float(np.mean(p < 0.5)),
            "min": float(p.min()), "max": float(p.max()), "draws": sorted(set(draws.tolist()))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", nargs="+", required=True, help="dataset folders (their shards record the configs)")
    parser.add_argument("--batch", type=int, default=32, help="samples per compiled call")
    parser.add_argument("--out", required=True, help="JSON")
    args = parser.parse_args(argv)
    if args.batch < 1:
        parser.error(f"--batch must be >= 1, got {args.batch}")
    if os.path.isdir(args.out):
        parser.error(f"--out {args.out} is a folder: name a file")
    try:
        samples, _ = dataset.load_folders(args.data)
    except ValueError as error:
        parser.error(f"--data: {error}")
    if samples is None:
        parser.error(f"--data {' '.join(args.data)} holds no samples")
    folder = next(folder for folder in args.data if dataset.Dataset(folder).shards)
    env_config, config = physics.recorded_configs(dataset.Dataset(folder).shards[0].get("meta", {}),
                                                  f"{folder}'s first shard")
    states = dataset.states_from_samples(samples, env_config)
    statics = dataclasses.replace(config, skip_toppling=True)  # the toppling statics, whether the plan used them

    @jax.jit
    @jax.vmap
    def conditions_and_plan(state, dims):  # the statics once; the plan of the data's own physics from them
        c = physics.cell_conditions(state, dims, env_config, statics)
        return c, physics.plan_from_conditions(c, config).simulate

    parts, planned = [], []
    for begin in range(0, len(samples), args.batch):
        batch = jax.tree.map(lambda leaf: leaf[begin : begin + args.batch], states)
        c, simulate = conditions_and_plan(batch, jnp.asarray(samples.box_dims[begin : begin + args.batch]))
        parts.append(jax.tree.map(np.asarray, c))
        planned.append(np.asarray(simulate))
    c = physics.CellConditions(*(np.concatenate(leaves) for leaves in zip(*parts)))
    simulated = samples.simulated & samples.geometric
    replanned = np.concatenate(planned)
    if not np.array_equal(replanned, samples.simulated):  # the stored labels must be of this plan
        raise SystemExit(f"the plan of today's code with {folder}'s first recorded physics differs from the stored "
                         f"one on {int((replanned != samples.simulated).sum())} cells: relabel the data, or give "
                         "folders labelled with one physics")
    kinds = {name: mask & simulated for name, mask in kinds_of(c).items()}
    draws = np.broadcast_to(samples.num_draws[:, None, None], simulated.shape)
    placed = np.broadcast_to(samples.num_placed[:, None, None], simulated.shape)
    report = {"data": [os.path.abspath(folder) for folder in args.data], "samples": len(samples),
              "simulated_cells": int(simulated.sum()), "feasible_cells": int(samples.geometric.sum()),
              "device": jax.devices()[0].device_kind, "kinds": {}, "by_fill": {}}
    for name, mask in kinds.items():
        report["kinds"][name] = {**probability_summary(samples.probability[mask], draws[mask]),
                                 "share_of_simulated": float(mask.sum() / max(simulated.sum(), 1))}
    tops = [-1, *FILL_EDGES, env_config.num_boxes - 1]  # each level's last box count, after the one before it
    for low, high in ((below + 1, top) for below, top in zip(tops, tops[1:])):
        level = (placed >= low) & (placed <= high)
        report["by_fill"][f"{low}-{high}"] = {
            "simulated_cells": int((simulated & level).sum()),
            **{name: int((mask & level).sum()) for name, mask in kinds.items()}}
    print(f"{len(samples)} samples, {report['simulated_cells']} simulated cells of {report['feasible_cells']} feasible")
    for name, row in report["kinds"].items():
        print(f"  {name:18s} {row['cells']:6d} ({100 * row['share_of_simulated']:4.1f} %)"
              + (f"  P mean {row['mean']:.3f}, all draws stable {100 * row['all_draws_stable']:.1f} %, "
                 f"below 0.5 {100 * row['below_half']:.1f} %, min {row['min']:.3f}" if row["cells"] else ""))
    atomic_write_json(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
