"""A few cells of a `physics_agreement.py` sample again, MJX and the C reference both under each of
several physics configurations, on the same noise draws: where MJX and C part, is it MJX's rollout
(the early exit, the free-body cap, the contacts, its solver) or does C itself move with the
settings (a reference not converged at the default timestep and iterations)? C is also run on MJX's
own scenes (`physics.local_reference_stability`: the same free and fixed boxes): where it sides with
MJX, what parts them is what the local scene leaves out; where it sides with the full reference, the
two engines part on one scene. Each cell's row also
says what its default scene holds: free bodies, static candidates, the statics kept, and how far
from the new box the candidates are that the `max_static` cap leaves out.

The sample is rebuilt from the report's arguments (seed, episodes, fill levels, buffer) and its
physics config, so the states, boxes and draws are the report's own; the cells are given by
`--cell PAIR:X,Y`, or taken from an `--only` report's `cells_compared` where MJX and C differ by more
than `--parted` in stability probability. `--variant NAME:FIELD=VALUE,...` (as in
physics_agreement.py) changes the physics of both sides.

    python experiments/agreement_cells.py --report experiments/results/physics_agreement_dbl30_seed7_variants_cpu.json \
        --variant iters32:solver_iterations=32 --variant dt2:timestep=0.002 --out cells.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import physics_agreement  # noqa: E402  (the sample's pairs and draws, the variant parser)

from palletjax import physics  # noqa: E402
from palletjax.io import as_tuples, atomic_write_json  # noqa: E402
from palletjax.types import EnvConfig  # noqa: E402


def parse_cell(text: str) -> tuple[int, int, int]:
    """'PAIR:X,Y' -> (pair, x, y)."""
    try:
        pair, _, rest = text.partition(":")
        x, y = rest.split(",")
        return int(pair), int(x), int(y)
    except ValueError:
        raise SystemExit(f"--cell {text!r}: expected PAIR:X,Y (integers)") from None


def config_of_report(report: dict) -> physics.PhysicsConfig:
    """The report's PhysicsConfig: fields a newer version added take the value the report's version ran
    (`physics.RAN_BEFORE_FIELD`), or else their defaults (fields that changed nothing then)."""
    known = {f.name for f in dataclasses.fields(physics.PhysicsConfig)}
    fields = {name: as_tuples(value) for name, value in report["physics_config"].items() if name in known}
    return physics.PhysicsConfig(**{**physics.RAN_BEFORE_FIELD, **fields})


def scene_statics(state, dims: np.ndarray, x: int, y: int, env_config: EnvConfig,
                  config: physics.PhysicsConfig) -> dict:
    """The default scene of one cell: its free bodies, static candidates, the statics kept and how many
    of those rest on a free box (held fixed in the air), and the gaps (in) from the new box to the
    candidates the `max_static` cap drops (0: one it touches)."""
    dims = jnp.asarray(dims, jnp.int32)
    resting = jnp.max(jax.lax.dynamic_slice(state.heightmap, (x, y), (int(dims[0]), int(dims[1]))))
    corner = jnp.asarray([x, y, resting], jnp.int32)
    boxes = physics.scene_boxes(state, corner, dims, env_config, config)
    gap_new = np.asarray(boxes.gap_new)
    kept = np.zeros(env_config.num_boxes, bool)
    kept[np.asarray(boxes.static_pick)[np.asarray(boxes.static_active)]] = True
    candidate = np.asarray(boxes.static_candidate)
    free = np.zeros(env_config.num_boxes, bool)
    free[np.asarray(boxes.free_pick)[np.asarray(boxes.free_used)]] = True
    carries, _ = physics._carrying(state, env_config)  # carries[i, j]: j carries i
    # On a box the scene frees after the `max_free` cap: not `_free_sets`' on_carried, which looks at
    # every movable carrier before the cap (and only exists with free_neighbours).
    on_free = np.asarray(jnp.any(carries & jnp.asarray(free)[None, :], axis=1)) & ~free
    return {"free_bodies": int(free.sum()) + 1, "static_candidates": int(candidate.sum()),
            "statics_kept": int(kept.sum()), "static_on_a_free_box": int((on_free & kept).sum()),
            "dropped_gaps_to_new_box": sorted(float(g) for g in gap_new[candidate & ~kept])}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--report", required=True, help="a physics_agreement.py report (its sample is rebuilt)")
    parser.add_argument("--cell", action="append", default=[], metavar="PAIR:X,Y")
    parser.add_argument("--parted", type=float, default=0.1,
                        help="without --cell: the report's compared cells with |P_mjx - P_ref| above this")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME:FIELD=VALUE,...")
    parser.add_argument("--workers", type=int, default=os.cpu_count())
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    try:
        with open(args.report) as file:
            report = json.load(file)
        sample = report["args"]
        base = config_of_report(report)
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise SystemExit(f"--report {args.report}: not a physics_agreement.py report with its arguments ({error})") from None
    if args.cell:
        cells = [parse_cell(text) for text in args.cell]
    elif "cells_compared" in report:
        if not 0.0 <= args.parted < 1.0:
            raise SystemExit(f"--parted must be in [0, 1), got {args.parted}")
        cells = [(c["pair"], c["x"], c["y"]) for c in report["cells_compared"]
                 if abs(c["p_mjx"] - c["p_reference"]) > args.parted]
    else:
        raise SystemExit("--report has no cells_compared (not an --only report): name the cells with --cell")
    if not cells:
        raise SystemExit(f"no cells: none of the report's differs by more than --parted {args.parted}")
    configs = {"default": ({}, base)}
    for text in args.variant:
        name, overrides = physics_agreement.parse_variant(text)
        try:
            configs[name] = (overrides, dataclasses.replace(base, **overrides))
        except (TypeError, ValueError) as error:
            raise SystemExit(f"--variant {text!r}: {error}") from None

    env_config = EnvConfig(**{k: as_tuples(v) for k, v in report["env_config"].items()})
    states, sources, dims, masses = physics_agreement.sample_pairs(
        sample["seed"], sample["episodes"], tuple(sample["fill_levels"]), env_config)
    pair = np.asarray([c[0] for c in cells], np.int32)
    x, y = np.asarray([c[1] for c in cells]), np.asarray([c[2] for c in cells])
    if pair.min() < 0 or pair.max() >= len(sources) or x.min() < 0 or y.min() < 0 \
            or x.max() >= env_config.pallet_length or y.max() >= env_config.pallet_width:
        raise SystemExit(f"--cell: pairs must be in 0..{len(sources) - 1}, x in 0..{env_config.pallet_length - 1}, "
                         f"y in 0..{env_config.pallet_width - 1}; got {cells}")
    footprint = np.asarray(dims)[pair, :2]
    off = (x + footprint[:, 0] > env_config.pallet_length) | (y + footprint[:, 1] > env_config.pallet_width)
    if off.any():
        raise SystemExit(f"--cell: the pair's box leaves the pallet at {[cells[i] for i in np.nonzero(off)[0]]} "
                         "(such cells are 0 without simulating)")
    cell = (x * env_config.pallet_width + y).astype(np.int32)
    params = physics.PhysicsParams()
    run_key, _ = physics_agreement.draw_keys(sample["seed"])
    noise = [np.asarray(v) for v in
             jax.vmap(lambda p, c: physics.cell_noise(run_key, p, c, base.num_draws, params))(pair, cell)]
    host_states = jax.tree.map(np.asarray, states.replace(key=jax.random.key_data(states.key)))

    results = {}
    for name, (overrides, config) in configs.items():
        start = time.perf_counter()
        mjx = physics.Labeller(env_config, config, params).rollout_cells(run_key, states, dims, masses, pair, cell)
        mjx_seconds = time.perf_counter() - start
        tasks = [(jax.tree.map(lambda leaf: leaf[p], host_states), np.asarray(dims[p]), float(masses[p]),
                  np.stack([x[pair == p], y[pair == p]], -1), physics.Noise(*(v[pair == p] for v in noise)),
                  env_config, config) for p in np.unique(pair)]
        start = time.perf_counter()
        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            chunks = pool.map(physics_agreement._reference_task, tasks, chunksize=1)
        reference = np.zeros_like(mjx)
        for p, stable in zip(np.unique(pair), chunks):
            reference[pair == p] = stable
        reference_seconds = time.perf_counter() - start
        # C on MJX's own scenes (the same free and fixed boxes, the same draws): the engines alone.
        local = physics_agreement.local_reference(run_key, states, dims, masses, pair, cell, env_config, config,
                                                  params, args.workers)
        results[name] = {"overrides": overrides, "mjx_seconds": mjx_seconds, "reference_seconds": reference_seconds,
                         "mjx": mjx, "reference": reference, "local_reference": local}
        print(f"{name} {overrides}: MJX {mjx_seconds:.0f} s, C {reference_seconds:.0f} s", flush=True)

    default = results["default"]
    rows = []
    for i, (p, cx, cy) in enumerate(cells):
        row = {"pair": int(p), "group": f"{sources[p][0]}@{sources[p][1]}", "x": int(cx), "y": int(cy),
               "box": [int(v) for v in np.asarray(dims[p])],
               "default_scene": scene_statics(jax.tree.map(lambda leaf: leaf[p], states), np.asarray(dims[p]),
                                              int(cx), int(cy), env_config, base)}
        for name, result in results.items():
            row[f"p_mjx_{name}"] = float(result["mjx"][i].mean())
            row[f"p_reference_{name}"] = float(result["reference"][i].mean())
            row[f"p_local_reference_{name}"] = float(result["local_reference"][i].mean())
        rows.append(row)
        print("  " + ", ".join(f"{k} {v}" for k, v in row.items()))
    summary = {name: {
        "overrides": result["overrides"], "mjx_seconds": result["mjx_seconds"],
        "reference_seconds": result["reference_seconds"],
        "mean_abs_dp_mjx_vs_reference": float(np.mean(np.abs(result["mjx"].mean(1) - result["reference"].mean(1)))),
        "mjx_per_draw_vs_default_mjx": float(np.mean(result["mjx"] == default["mjx"])),
        "reference_per_draw_vs_default_reference": float(np.mean(result["reference"] == default["reference"])),
        "mjx_per_draw_vs_default_reference": float(np.mean(result["mjx"] == default["reference"])),
        "mean_abs_dp_mjx_vs_local_reference": float(np.mean(np.abs(result["mjx"].mean(1)
                                                                   - result["local_reference"].mean(1)))),
        "mean_abs_dp_local_vs_reference": float(np.mean(np.abs(result["local_reference"].mean(1)
                                                               - result["reference"].mean(1)))),
        "mjx_per_draw_vs_local_reference": float(np.mean(result["mjx"] == result["local_reference"])),
        "local_per_draw_vs_reference": float(np.mean(result["local_reference"] == result["reference"])),
    } for name, result in results.items()}
    for name, scores in summary.items():
        print(f"{name}: mean |dP| MJX vs C {scores['mean_abs_dp_mjx_vs_reference']:.3f}; per draw, MJX vs default "
              f"MJX {scores['mjx_per_draw_vs_default_mjx']:.3f}, C vs default C "
              f"{scores['reference_per_draw_vs_default_reference']:.3f}, MJX vs default C "
              f"{scores['mjx_per_draw_vs_default_reference']:.3f}; C on MJX's scenes: vs MJX "
              f"{scores['mean_abs_dp_mjx_vs_local_reference']:.3f} ({scores['mjx_per_draw_vs_local_reference']:.3f} "
              f"per draw), vs C {scores['mean_abs_dp_local_vs_reference']:.3f} "
              f"({scores['local_per_draw_vs_reference']:.3f} per draw)")
    if args.out:
        atomic_write_json(args.out, {"report": args.report, "device": jax.devices()[0].device_kind,
                                     "sample": sample, "draws": base.num_draws, "cells": rows, "configs": summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())
