"""Labelled placements per second: the batched MJX labeller against a pool of C MuJoCo processes.

States come from DBL rollouts (N=5, support judge) at 10, 30 and 50 boxes placed; each state is paired
with its first buffered box in a random orientation. A labelled placement is one cell at K = 1 (a cell
at K = 8 counts once, and its 8 rollouts are reported too). Three rates are given: all L x W cells,
the geometrically feasible cells (both counting those decided without simulating, see
`physics.plan_cells`), and simulated cells only. The C reference labels a sample of the simulated
cells with every box free (what the closest public work runs, on every feasible cell), one process
per core, timed with warm workers; the ratios are MJX simulated cells/s over C's, and `label()`'s
feasible cells/s end to end over C's. The labeller stops each rollout once its verdict is settled
(`PhysicsConfig.early_exit`) and streams the rest through the freed batch slots; the C pool runs every
rollout its whole settle time, as the reference does, and `--compare-whole-length` times MJX that way
too. Each timed call runs `--batches` chunks of rollouts (a stream, not one batch). Compile time is
measured apart (first call) from run time (second call). The JSON is rewritten after every row,
so a run cut short keeps what it measured; the C pool runs first and K > 1 last, so one cut short by
a cold compilation (MuJoCo Warp's kernels take minutes) keeps the pool and the K = 1 rows.

    python benchmarks/labeling_throughput.py --out benchmarks/results/labeling.json
    # cheaper rollouts, timed (MJX and the C pool alike run the changed physics; a change of the
    # settings the rollouts read needs the agreement measured again: physics_agreement.py --variant)
    python benchmarks/labeling_throughput.py --fill-levels 30 --physics timestep=0.008 check_every=0.104 rest_after=0.312
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from palletjax import geometry, physics
from palletjax.env import Palletization
from palletjax.heuristics import make_planner
from palletjax.io import atomic_write_json
from palletjax.rollout import first_buffer_box, states_at_fill_levels
from palletjax.types import EnvConfig


def pairs_for_level(env, states, fills, level, num_pairs, key):
    """(P, ...) states at `level` boxes placed and (P, 3) oriented dims, (P,) masses."""
    index = np.nonzero(fills == level)[0]
    if len(index) == 0:
        return None
    index = np.resize(index, num_pairs)  # repeat states if fewer than asked (reported)
    chosen = jax.tree.map(lambda leaf: jnp.asarray(leaf[index]), states)
    dims, masses = first_buffer_box(key, chosen, env.config)
    return chosen, dims, masses, len(set(index.tolist()))


def _reference_task(task):
    state, dims, mass, cells, noise, env_config, config = task
    return physics.reference_stability(state, dims, mass, cells, noise, env_config, config)


def _warm(barrier) -> int:
    """Returns once every worker of the pool has started one: each has imported jax, mujoco and
    palletjax before the timed map begins."""
    barrier.wait()
    return os.getpid()


def reference_rate(chosen, dims, masses, plan, env_config, config, params, workers, cells_per_pair, key):
    """C MuJoCo cells/s with `workers` warm processes on a sample of simulated cells (K = 1)."""
    tasks = []
    simulate = np.asarray(plan.simulate)
    rng = np.random.default_rng(0)
    host_states = jax.tree.map(np.asarray, chosen.replace(key=jax.random.key_data(chosen.key)))
    for p in range(simulate.shape[0]):
        xs, ys = np.nonzero(simulate[p])
        if len(xs) == 0:
            continue
        pick = rng.choice(len(xs), size=min(cells_per_pair, len(xs)), replace=False)
        cells = np.stack([xs[pick], ys[pick]], axis=-1)
        flat = cells[:, 0] * env_config.pallet_width + cells[:, 1]
        noise = jax.vmap(lambda c: physics.cell_noise(key, p, c, 1, params))(jnp.asarray(flat))
        state = jax.tree.map(lambda leaf: leaf[p], host_states)
        tasks.append((state, np.asarray(dims[p]), float(masses[p]), cells, tuple(np.asarray(v) for v in noise),
                      env_config, config))
    context = multiprocessing.get_context("spawn")
    with context.Manager() as manager, context.Pool(workers) as pool:
        barrier = manager.Barrier(workers)  # a worker waits in it until all have arrived: one task each
        assert len(set(pool.map(_warm, [barrier] * workers, chunksize=1))) == workers
        start = time.perf_counter()
        results = pool.map(_reference_task, tasks, chunksize=1)
        seconds = time.perf_counter() - start
    count = sum(len(r) for r in results)
    return {"cells": count, "seconds": seconds, "cells_per_s": count / seconds, "workers": workers}


def _memory(device, report) -> None:
    """Peak device memory so far, into the report (None where the backend keeps no statistics)."""
    try:
        stats = device.memory_stats() or {}
        report["peak_bytes_in_use"] = stats.get("peak_bytes_in_use")
    except Exception as error:  # memory_stats is not implemented on every backend
        report["peak_bytes_in_use"] = f"unavailable: {error}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fill-levels", type=int, nargs="+", default=[10, 30, 50])
    parser.add_argument("--pairs", type=int, default=128, help="(state, box) pairs per fill level")
    parser.add_argument("--episodes", type=int, default=64, help="DBL episodes to draw states from")
    parser.add_argument("--chunks", type=int, nargs="+", default=[8192, 65536],
                        help="rollouts per MJX call (the batch size)")
    parser.add_argument("--draws", type=int, nargs="+", default=[1, 8], help="K values (K>1 at the largest chunk)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--reference-cells", type=int, default=6, help="C reference cells per pair")
    parser.add_argument("--max-free", type=int, default=physics.PhysicsConfig.max_free)
    parser.add_argument("--max-static", type=int, default=physics.PhysicsConfig.max_static)
    parser.add_argument("--settle-time", type=float, default=physics.PhysicsConfig.settle_time)
    parser.add_argument("--contacts-per-free-body", type=int, default=physics.PhysicsConfig.contacts_per_free_body,
                        help="MJX max_contact_points per free box (0: all contacts)")
    parser.add_argument("--carriers-only", action="store_true",
                        help="PhysicsConfig.free_neighbours off: only the carriers free (the default before 2026-12-17)")
    parser.add_argument("--batches", type=int, default=2, help="rollouts per timed call, in batches of a chunk")
    parser.add_argument("--compare-whole-length", action="store_true",
                        help="also time K = 1 at the largest chunk with early_exit off (every rollout its whole settle time)")
    parser.add_argument("--skip-reference", action="store_true", help="no C MuJoCo pool")
    parser.add_argument("--compare-unparked", action="store_true",
                        help="MuJoCo Warp: also time label() end to end with Labeller.park_idle_slots off "
                             "(idle slots simulated on, as before 2026-12-22)")
    parser.add_argument("--physics", nargs="+", default=[], metavar="FIELD=VALUE",
                        help="other PhysicsConfig fields for every row (not those the flags above or the rows "
                             "set: num_draws, max_rollouts_per_call, early_exit, max_free, max_static, "
                             "settle_time, contacts_per_free_body, free_neighbours)")
    parser.add_argument("--out", default=None, help="JSON, rewritten after every row")
    args = parser.parse_args(argv)
    if args.batches < 1 or args.pairs < 1 or min(args.chunks) < 1 or min(args.draws) < 1 or args.episodes < 1:
        raise SystemExit("--batches, --pairs, --chunks, --draws and --episodes must be >= 1")
    if not args.skip_reference and (args.workers < 1 or args.reference_cells < 1):  # no silent skip
        raise SystemExit(f"--workers and --reference-cells must be >= 1 for the C pool, got {args.workers} and "
                         f"{args.reference_cells}; --skip-reference leaves the pool out")
    env_config = EnvConfig(buffer_size=5)
    outside = [level for level in args.fill_levels if not 0 <= level < env_config.num_boxes]
    if outside:
        raise SystemExit(f"--fill-levels must be in 0..{env_config.num_boxes - 1} (boxes placed), got {outside}")
    try:
        overrides = physics.parse_physics_settings(args.physics)
    except ValueError as error:
        raise SystemExit(f"--physics: {error}")
    if args.compare_unparked and overrides.get("mjx_impl") != "warp":
        raise SystemExit("--compare-unparked needs --physics mjx_impl=warp (only MuJoCo Warp parks idle slots)")
    own_flags = {"max_rollouts_per_call": "--chunks", "early_exit": "the rows (--compare-whole-length)",
                 "max_free": "--max-free", "max_static": "--max-static", "settle_time": "--settle-time",
                 "contacts_per_free_body": "--contacts-per-free-body", "free_neighbours": "--carriers-only"}
    taken = sorted(set(overrides) & set(own_flags))
    if taken:  # one way to set each field, so a flag and an override cannot silently disagree
        raise SystemExit(f"--physics {taken}: set by " + ", ".join(own_flags[name] for name in taken))
    try:  # every config the rows run, before the rollouts that draw the states
        base = dataclasses.replace(physics.PhysicsConfig(
            max_free=args.max_free, max_static=args.max_static, settle_time=args.settle_time,
            free_tiers=physics.default_tiers(args.max_free), contacts_per_free_body=args.contacts_per_free_body,
            free_neighbours=not args.carriers_only), **overrides)
        for draws in args.draws:
            for chunk in args.chunks:
                dataclasses.replace(base, num_draws=draws, max_rollouts_per_call=chunk)
    except ValueError as error:
        raise SystemExit(f"--draws / --chunks / --max-free / --max-static / --settle-time / "
                         f"--contacts-per-free-body / --physics: {error}")
    if args.out is not None and os.path.isdir(args.out):
        raise SystemExit(f"--out {args.out} is a folder: name a file")

    device = jax.devices()[0]
    env = Palletization(env_config)
    planner = make_planner("dbl", env_config)
    key = jax.random.key(0)
    states, fills = states_at_fill_levels(env, planner, key, args.episodes, tuple(args.fill_levels))
    params = physics.PhysicsParams()
    rows = []
    report = {"device": device.device_kind, "platform": device.platform, "jax": jax.__version__,
              "physics_config": dataclasses.asdict(base), "physics_overrides": overrides,
              "env_config": dataclasses.asdict(env_config),
              "rows": rows, "reference": {}}
    labellers = {}

    def rollout_row(level, chunk, draws, early_exit, chosen, dims, masses, total_cells, feasible_cells, distinct):
        """Times `--batches` x `chunk` rollouts of the pairs' simulated cells; appends the row."""
        config = dataclasses.replace(base, num_draws=draws, max_rollouts_per_call=chunk, early_exit=early_exit)
        labeller = labellers.setdefault(config, physics.Labeller(env_config, config, params))
        plan = labeller.plan(chosen, dims)
        pair, x, y = np.nonzero(np.asarray(plan.simulate))
        simulated = len(pair)
        if simulated == 0:
            rows.append({"fill": level, "chunk": chunk, "draws": draws, "skipped": "no cell needs simulating"})
            return
        # `--batches` x `chunk` rollouts per timed call (cells repeated if too few, a random sample if
        # too many), split over the scene sizes by the cells' carriers; each size streams its share
        # through a batch of at most `chunk` slots.
        cells_per_call = max(1, args.batches * chunk // draws)
        rng = np.random.default_rng((level, chunk, draws))  # early exit and whole length: the same cells
        pick = (rng.permutation(simulated)[:cells_per_call] if simulated >= cells_per_call
                else np.resize(np.arange(simulated), cells_per_call))
        batch = (pair[pick], x[pick] * env_config.pallet_width + y[pick])
        # The first call with the timed call's own key: with the early exit, which tail widths a call
        # narrows to depends on the draws, so another key could leave one to compile inside the timed call.
        start = time.perf_counter()
        labeller.rollout_cells(jax.random.key(2), chosen, dims, masses, *batch)
        first = time.perf_counter() - start
        start = time.perf_counter()
        stable = labeller.rollout_cells(jax.random.key(2), chosen, dims, masses, *batch)
        seconds = time.perf_counter() - start
        rollouts_per_s = cells_per_call * draws / seconds
        simulated_per_s = cells_per_call / seconds
        row = {"fill": level, "chunk": chunk, "draws": draws, "early_exit": early_exit, "pairs": args.pairs,
               "distinct_states": distinct, "cells": total_cells, "simulated_cells": simulated,
               # The first call compiles what no earlier row did (rows of one width share the MJX
               # segments), so this is not comparable across rows.
               "rollouts_timed": cells_per_call * draws, "compile_and_first_call_s": first,
               "seconds": seconds, "rollouts_per_s": rollouts_per_s,
               "simulated_cells_per_s": simulated_per_s,
               # All L x W cells of the pairs take `simulated` simulated cells at this rate.
               "cells_per_s": total_cells * simulated_per_s / max(1, simulated),
               "feasible_cells": feasible_cells,
               "feasible_cells_per_s": feasible_cells * simulated_per_s / max(1, simulated),
               "simulated_fraction_of_feasible": simulated / max(1, feasible_cells),
               "stable_fraction_simulated": float(np.mean(stable))}
        rows.append(row)
        if args.out:  # after every row: a run cut short by a time limit keeps what it measured
            atomic_write_json(args.out, report)
        print(f"fill {level:2d} batch {chunk:6d} K={draws} {'early exit' if early_exit else 'whole length'}: "
              f"{row['cells_per_s']:10.0f} cells/s {row['feasible_cells_per_s']:9.0f} feasible/s "
              f"{simulated_per_s:9.0f} simulated/s {rollouts_per_s:9.0f} rollouts/s "
              f"(compile+first {first:.1f} s; {simulated} of {total_cells} cells need simulating)", flush=True)

    for level in args.fill_levels:
        found = pairs_for_level(env, states, fills, level, args.pairs, jax.random.fold_in(key, level))
        if found is None:
            print(f"fill {level}: no DBL state reached it in {args.episodes} episodes", flush=True)
            report["rows"].append({"fill": level, "skipped": "no state with this many boxes"})
            continue
        chosen, dims, masses, distinct = found
        total_cells = args.pairs * env_config.pallet_length * env_config.pallet_width
        feasible = np.asarray(jax.vmap(
            lambda h, d: geometry.geometric_feasible(geometry.resting_height(h, d, env_config), d, env_config)
        )(chosen.heightmap, dims))
        feasible_cells = int(feasible.sum())
        # The order keeps what a run cut short by a time limit (a cold compile) has measured: the C
        # pool first (it needs only the plan), then K = 1 early exit at each chunk, the same cells
        # whole length, `label()` end to end, and K > 1 last; the JSON after each.
        config = dataclasses.replace(base, num_draws=1, max_rollouts_per_call=max(args.chunks), early_exit=True)
        labeller = labellers.setdefault(config, physics.Labeller(env_config, config, params))
        ref = None
        if not args.skip_reference:
            ref = reference_rate(chosen, dims, masses, labeller.plan(chosen, dims), env_config, base, params,
                                 args.workers, args.reference_cells, jax.random.key(3))
            report["reference"][str(level)] = ref
            if args.out:
                atomic_write_json(args.out, report)
            print(f"fill {level:2d} C MuJoCo pool ({args.workers} processes, all boxes free): "
                  f"{ref['cells_per_s']:.0f} cells/s", flush=True)
        k1 = [(chunk, 1, True) for chunk in args.chunks] * (1 in args.draws)
        k1 += [(max(args.chunks), 1, False)] * args.compare_whole_length
        later = [(max(args.chunks), draws, True) for draws in args.draws if draws != 1]
        for chunk, draws, early_exit in k1:
            rollout_row(level, chunk, draws, early_exit, chosen, dims, masses, total_cells, feasible_cells, distinct)
        # End to end at the largest batch, K = 1: plan, compaction, rollouts, scatter.
        labeller.label(jax.random.key(4), chosen, dims, masses)  # the timed call's key: all compiled
        start = time.perf_counter()
        labels = labeller.label(jax.random.key(4), chosen, dims, masses)
        jax.block_until_ready(labels.probability)
        seconds = time.perf_counter() - start
        end_to_end = {"fill": level, "end_to_end": True, "draws": 1, "chunk": max(args.chunks),
                      "cells": total_cells, "seconds": seconds, "cells_per_s": total_cells / seconds,
                      "feasible_cells": feasible_cells, "feasible_cells_per_s": feasible_cells / seconds}
        rows.append(end_to_end)
        print(f"fill {level:2d} end to end label(): {end_to_end['cells_per_s']:10.0f} cells/s "
              f"{end_to_end['feasible_cells_per_s']:9.0f} feasible/s", flush=True)
        if args.compare_unparked:  # the same call with idle slots simulated on (warm: the same programs)
            labeller.park_idle_slots = False
            try:
                start = time.perf_counter()
                unparked = labeller.label(jax.random.key(4), chosen, dims, masses)
                jax.block_until_ready(unparked.probability)
                seconds = time.perf_counter() - start
            finally:
                labeller.park_idle_slots = True
            same = bool(np.array_equal(np.asarray(unparked.probability), np.asarray(labels.probability)))
            rows.append({**end_to_end, "parked": False, "seconds": seconds, "cells_per_s": total_cells / seconds,
                         "feasible_cells_per_s": feasible_cells / seconds, "same_labels_as_parked": same})
            end_to_end["parked"] = True
            end_to_end["speedup_over_unparked"] = seconds / end_to_end["seconds"]
            print(f"fill {level:2d} end to end, idle slots simulated on: {total_cells / seconds:10.0f} cells/s "
                  f"(parked {end_to_end['speedup_over_unparked']:.2f}x; the same labels: {same})", flush=True)
        whole = [r for r in rows if r.get("fill") == level and r.get("early_exit") is False]
        exit_rows = [r for r in rows if r.get("fill") == level and r.get("early_exit") and r.get("draws") == 1
                     and r.get("chunk") == max(args.chunks)]
        if whole and exit_rows:
            report.setdefault("early_exit_speedup", {})[str(level)] = (
                exit_rows[0]["rollouts_per_s"] / whole[0]["rollouts_per_s"])
        if ref is not None:
            best = max((r["simulated_cells_per_s"] for r in rows if r.get("fill") == level and r.get("draws") == 1
                        and r.get("early_exit") and "simulated_cells_per_s" in r), default=float("nan"))
            ref["mjx_best_simulated_cells_per_s"] = best
            ref["speedup"] = best / ref["cells_per_s"]
            # The pool runs every rollout its whole settle time: MJX the same way, cell for cell.
            whole_best = max((r["simulated_cells_per_s"] for r in whole), default=float("nan"))
            ref["mjx_whole_length_simulated_cells_per_s"] = whole_best
            ref["speedup_whole_length"] = whole_best / ref["cells_per_s"]
            # The pool labels every feasible cell by simulating it (no shortcuts): end to end against that.
            ref["end_to_end_feasible_speedup"] = end_to_end["feasible_cells_per_s"] / ref["cells_per_s"]
            print(f"fill {level:2d} MJX simulated cells / C = {ref['speedup']:.1f}x; "
                  f"label() feasible cells / C = {ref['end_to_end_feasible_speedup']:.1f}x", flush=True)
        if args.out:
            atomic_write_json(args.out, report)
        for chunk, draws, early_exit in later:
            rollout_row(level, chunk, draws, early_exit, chosen, dims, masses, total_cells, feasible_cells, distinct)
        _memory(device, report)
        if args.out:
            atomic_write_json(args.out, report)
    _memory(device, report)
    print(f"device {device.device_kind}; peak memory {report['peak_bytes_in_use']}")
    if args.out:
        atomic_write_json(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
