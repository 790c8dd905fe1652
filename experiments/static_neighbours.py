"""Does the cap on static neighbours (`PhysicsConfig.max_static`) ever leave out a box that holds up
the new box or a free carrier, or a wall the new box touches, keeping a farther box instead?

A scene's static boxes are `max_static` of the boxes within `neighbour_gap` of the new box or a free
carrier (`physics.scene_boxes`). Ranked by the gap to the nearest of those (`static_new_box_first`
False, the old ranking), a box under a free one touches it (gap 0), as does a side wall of any free
box, and ties go by placement index: with more than `max_static` touching, a support, or a wall the
new box touches, can be dropped for a box that touches only a carrier lower down. The default ranking
keeps supports first, then the new box's neighbours. This script counts, for both rankings, on every
cell the labeller simulates for DBL states at the given fill levels, the static candidates, how often
the cap binds, the supports it drops, and the boxes touching the new box it drops. Geometry only: no
MJX, seconds on a CPU.

    python experiments/static_neighbours.py --episodes 16 --fill-levels 15 30 --out static_neighbours.json
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys

import jax
import jax.numpy as jnp
import numpy as np

from palletjax import physics
from palletjax.env import Palletization
from palletjax.heuristics import make_planner
from palletjax.io import atomic_write_json
from palletjax.rollout import first_buffer_box, states_at_fill_levels
from palletjax.types import EnvConfig

TOUCH = 0.5  # in: a box top within this of a box bottom, with the footprints overlapping, holds it up


def cell_counts(state, corner, dims, env_config: EnvConfig, config: physics.PhysicsConfig):
    """For one cell: (static candidates, supports among them, supports the cap drops, non-supports it
    keeps, boxes touching the new box it drops)."""
    boxes = physics.scene_boxes(state, corner, dims, env_config, config)
    num_boxes = env_config.num_boxes
    lo = state.placed_corner.astype(jnp.float32)
    hi = lo + state.placed_dims.astype(jnp.float32)
    kept = jnp.zeros((num_boxes,), bool).at[boxes.static_pick].max(boxes.static_active)
    # The bodies that can fall: the new box and the free carriers (unused slots far away).
    body_lo = jnp.concatenate([corner.astype(jnp.float32)[None], jnp.where(boxes.free_used[:, None],
                                                                            lo[boxes.free_pick], jnp.inf)])
    body_hi = jnp.concatenate([(corner + dims).astype(jnp.float32)[None], jnp.where(boxes.free_used[:, None],
                                                                                     hi[boxes.free_pick], -jnp.inf)])
    overlap = jnp.all(jnp.minimum(hi[None, :, :2], body_hi[:, None, :2])
                      - jnp.maximum(lo[None, :, :2], body_lo[:, None, :2]) > 0, axis=-1)  # (bodies, B)
    touching = jnp.abs(hi[None, :, 2] - body_lo[:, None, 2]) < TOUCH
    support = boxes.static_candidate & jnp.any(overlap & touching, axis=0)
    dropped = boxes.static_candidate & ~kept
    return (boxes.static_candidate.sum(), support.sum(), (support & dropped).sum(),
            (kept & ~support).sum(), (dropped & (boxes.gap_new <= 0)).sum())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=16, help="DBL episodes (N = 5)")
    parser.add_argument("--fill-levels", type=int, nargs="+", default=[15, 30])
    parser.add_argument("--pairs", type=int, default=32, help="(state, box) pairs per fill level")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="JSON report")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.pairs < 1 or min(args.fill_levels) < 1:
        raise SystemExit("--episodes, --pairs and --fill-levels must be >= 1")

    env_config = EnvConfig(buffer_size=5)
    env = Palletization(env_config)
    config = physics.PhysicsConfig()
    rankings = {"default": config, "nearest": dataclasses.replace(config, static_new_box_first=False)}
    labeller = physics.Labeller(env_config, config)  # plans cells only: the ranking does not enter
    key = jax.random.key(args.seed)
    states, fills = states_at_fill_levels(env, make_planner("dbl", env_config), key, args.episodes,
                                          tuple(args.fill_levels))
    counts = {name: jax.jit(jax.vmap(functools.partial(cell_counts, env_config=env_config, config=ranked)))
              for name, ranked in rankings.items()}
    report = {"physics_config": dataclasses.asdict(config), "env_config": dataclasses.asdict(env_config),
              "args": vars(args), "touch_in": TOUCH, "device": jax.devices()[0].device_kind, "levels": {}}
    for level in args.fill_levels:
        index = np.nonzero(fills == level)[0]
        if not len(index):
            print(f"fill {level}: no DBL episode reached it")
            continue
        index = np.resize(index, args.pairs)
        chosen = jax.tree.map(lambda leaf: jnp.asarray(leaf[index]), states)
        dims, _ = first_buffer_box(jax.random.fold_in(key, level), chosen, env_config)
        plan = labeller.plan(chosen, dims)
        pair, x, y = np.nonzero(np.asarray(plan.simulate))
        corners = np.stack([x, y, np.asarray(plan.resting_height)[pair, x, y]], axis=-1).astype(np.int32)
        cells = jax.tree.map(lambda leaf: leaf[pair], chosen)
        row = {"distinct_states": len(set(index.tolist())), "simulated_cells": int(len(pair))}
        for name, count in counts.items():
            candidates, supports, dropped, kept_other, touching_dropped = map(
                np.asarray, count(cells, jnp.asarray(corners), jnp.asarray(dims)[pair]))
            row.setdefault("mean_static_candidates", float(candidates.mean()))
            row.setdefault("cap_binds_fraction", float(np.mean(candidates > config.max_static)))
            row.setdefault("cells_with_a_static_support", int(np.sum(supports > 0)))
            row[name] = {"cells_dropping_a_support": int(np.sum(dropped > 0)),
                         "cells_dropping_a_support_keeping_a_non_support": int(np.sum((dropped > 0) & (kept_other > 0))),
                         "cells_dropping_a_box_the_new_box_touches": int(np.sum(touching_dropped > 0))}
        report["levels"][str(level)] = row
        print(f"fill {level}: {row['simulated_cells']} simulated cells on {row['distinct_states']} states; "
              f"{row['mean_static_candidates']:.1f} static candidates a cell, the cap of {config.max_static} binds "
              f"on {100 * row['cap_binds_fraction']:.0f} %; {row['cells_with_a_static_support']} cells have a "
              f"static support; " + "; ".join(
                  f"{name} ranking: {row[name]['cells_dropping_a_support']} drop a support, "
                  f"{row[name]['cells_dropping_a_box_the_new_box_touches']} a box the new box touches"
                  for name in rankings))
    if args.out:
        atomic_write_json(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
