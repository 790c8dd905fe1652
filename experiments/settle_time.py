"""What a label means where the box's centre lies exactly over an edge of its support: settle time.

A label says a placement stayed put for `PhysicsConfig.settle_time` of simulated time. Off
the edge of its support a box either rests or falls at once, so a longer settle changes little (the
issue's check, `tests/test_physics.py`). But on the integer grid with integer box sides, a box's
centre often lies exactly over an edge of its support hull (`geometry.placement_features`' com_slack
== 0): a balance the placement noise (xy ~ N(0, 0.05 in)) tips one way or the other, and a box tipped
0.01 in past the edge takes over half a second to turn past `turn_threshold`. There the label may
measure how fast the box falls, not whether it does.

On `--cells` simulated cells drawn at random from each of three strata of a dataset (the centre
inside its support hull, exactly on its edge, outside it), this labels every cell again at each
`--settle-times` with the same K noise draws (one key: the scenes are identical, only the time
differs; every rollout whole-length, as the C reference runs), and reports per stratum and settle time: the mean stability probability, the stable
fraction (P >= 0.5), the share on the knife edge and the histogram of stable counts, and against
the dataset's own settle time the agreement of the hard labels, the cells that turn unstable or
stable, mean |dP|, and the IoU of the stable class; per source policy too; and every cell's
probabilities. The shares of the three strata among all simulated cells say how much of the labels it touches.

    python experiments/settle_time.py --data experiments/results/mask_h100b/eval_c --cells 1000 \\
        --engine c --out experiments/results/settle_time_evalc_cpu.json
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # mass_blind, mask_iou, run as a script or by path

import mass_blind  # noqa: E402
import mask_iou  # noqa: E402

from palletjax import cli, dataset  # noqa: E402
from palletjax.io import atomic_write_json  # noqa: E402
from palletjax.physics import PhysicsConfig  # noqa: E402

EDGE_TOLERANCE = 1e-6  # in: |com_slack| below this is a centre exactly over the hull's edge
STRATA = ("inside", "edge", "outside")


def strata(samples: dataset.Samples, slack: np.ndarray) -> dict[str, np.ndarray]:
    """{stratum: (M, L, W) bool} over the simulated geometric cells."""
    simulated = samples.simulated & samples.geometric
    edge = np.abs(slack) < EDGE_TOLERANCE
    return {"inside": simulated & ~edge & (slack > 0), "edge": simulated & edge, "outside": simulated & ~edge & (slack < 0)}


def choose(where: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """(C, 3) (sample, x, y) of `count` cells of the boolean (M, L, W) `where`, without replacement, sorted."""
    cells = np.argwhere(where)
    return cells[np.sort(rng.choice(len(cells), min(count, len(cells)), replace=False))]


def compare(probability: np.ndarray, reference: np.ndarray, draws: int) -> dict:
    """Scores of one settle time's probabilities (C,) against the reference time's, on the same draws;
    `knife_edge`: the share of cells whose stable count k of K has |k / K - 1/2| <= 1/8 (as `mask_iou`)."""
    stable, truth = probability >= 0.5, reference >= 0.5
    scored = mask_iou.classification(stable, truth, np.ones(truth.shape, bool))
    counts = np.rint(probability * draws).astype(int)
    return {"cells": int(len(probability)), "mean_probability": float(np.mean(probability)),
            "stable_fraction": float(np.mean(stable)), "agreement": float(np.mean(stable == truth)),
            "turned_unstable": int(np.sum(truth & ~stable)), "turned_stable": int(np.sum(~truth & stable)),
            "mean_abs_dp": float(np.mean(np.abs(probability - reference))), "iou": scored["iou"],
            "knife_edge": float(np.mean(mask_iou.on_knife_edge(counts, draws))),
            "stable_counts": np.bincount(counts, minlength=draws + 1).tolist()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="a dataset folder (its shards record the configs)")
    parser.add_argument("--cells", type=int, default=1000, help="simulated cells drawn at random per stratum")
    parser.add_argument("--draws", type=int, default=16, help="K noise draws per cell, the same at every settle time")
    parser.add_argument("--settle-times", type=float, nargs="+", default=(0.5, 1.0, 2.0), metavar="S",
                        help="s of simulated settling; must hold the dataset's own (the reference)")
    parser.add_argument("--seed", type=int, default=0, help="chooses the cells and the draws")
    parser.add_argument("--out", required=True, help="JSON")
    cli._add_engine_arguments(parser)
    args = parser.parse_args(argv)
    for name in ("cells", "draws"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if len(set(args.settle_times)) != len(args.settle_times):
        parser.error(f"--settle-times must be distinct, got {list(args.settle_times)}")
    for settle_time in args.settle_times:
        try:
            PhysicsConfig(settle_time=settle_time)
        except ValueError as error:
            parser.error(f"--settle-times: {error}")
    store = mass_blind.checked_store(parser, args)
    env_config, physics_config = mass_blind.folder_configs(store, args.draws, refuse_judged=False)  # masses kept
    reference_time = physics_config.settle_time
    if reference_time not in args.settle_times:
        parser.error(f"--settle-times must hold the dataset's own settle time, {reference_time} s, "
                     f"the reference every other is compared with; got {list(args.settle_times)}")
    samples = store.load()
    slack = mask_iou.placement_planes(samples, env_config.height_limit)["com_slack"]
    where = strata(samples, slack)
    simulated = int(np.sum(samples.simulated & samples.geometric))
    rng = np.random.default_rng(args.seed)
    chosen = {name: choose(where[name], args.cells, rng) for name in STRATA}
    cells = np.concatenate([chosen[name] for name in STRATA])
    stratum = np.concatenate([np.full(len(chosen[name]), name) for name in STRATA])
    sample, x, y = cells.T
    states = dataset.states_from_samples(samples, env_config)
    key = jax.random.fold_in(jax.random.key(args.seed), 0x5E77)  # draws no collection or relabel repeats
    probabilities, seconds = {}, {}
    for settle_time in sorted(args.settle_times):
        started = time.perf_counter()
        # whole length (as the C reference always runs): a rest rule tuned for one settle time would
        # stop slowly tipping boxes before a longer one let them fall
        config = dataclasses.replace(physics_config, settle_time=settle_time, early_exit=False)
        labeller = cli._make_labeller(args, env_config, config)
        try:
            probabilities[settle_time] = mass_blind.relabel_cells(labeller, key, states, samples, (sample, x, y))
        finally:
            labeller.close()  # C MuJoCo's worker processes; nothing for MJX
        seconds[settle_time] = time.perf_counter() - started
        print(f"settle time {settle_time} s: {len(sample)} cells x {args.draws} draws in {seconds[settle_time]:.0f} s "
              "(compiling the scenes included)")

    reference = probabilities[reference_time]
    sources = sorted(set(samples.source[sample].tolist()))
    groups = {name: stratum == name for name in STRATA}
    groups |= {f"{name}/{source}": (stratum == name) & (samples.source[sample] == source)
               for name in STRATA for source in sources}
    table = {group: {str(settle_time): compare(p[chosen_rows], reference[chosen_rows], args.draws)
                     for settle_time, p in probabilities.items()}
             for group, chosen_rows in groups.items() if chosen_rows.any()}
    stored = {name: float(np.mean(samples.probability[tuple(chosen[name].T)])) for name in STRATA if len(chosen[name])}
    report = {"data": os.path.abspath(args.data), "draws": args.draws, "stored_draws": sorted(set(samples.num_draws.tolist())),
              "settle_times": sorted(args.settle_times), "reference_settle_time": reference_time, "seed": args.seed,
              "engine": args.engine, "device": cli._engine_device(args), "seconds": {str(k): v for k, v in seconds.items()},
              "simulated_cells": simulated,
              "stratum_share": {name: float(np.sum(where[name]) / max(simulated, 1)) for name in STRATA},
              "stored_mean_probability": stored, "table": table,
              "cells": {"stratum": stratum.tolist(), "sample": sample.tolist(), "x": x.tolist(), "y": y.tolist(),
                        "probability": {str(k): np.round(v, 6).tolist() for k, v in probabilities.items()}},
              "physics": dataclasses.asdict(physics_config),  # the dataset's; each run at its settle time, whole length
              }
    atomic_write_json(args.out, report)
    print(f"{simulated} simulated cells; shares: " + ", ".join(f"{n} {report['stratum_share'][n]:.3f}" for n in STRATA))
    print(f"{'stratum':10s} {'settle s':>8s} {'cells':>6s} {'mean P':>7s} {'stable':>7s} {'agree':>7s} "
          f"{'->unst':>6s} {'->st':>5s} {'|dP|':>6s} {'IoU':>6s}")
    for name in STRATA:
        for settle_time, row in table.get(name, {}).items():
            print(f"{name:10s} {settle_time:>8s} {row['cells']:6d} {row['mean_probability']:7.3f} {row['stable_fraction']:7.3f} "
                  f"{row['agreement']:7.3f} {row['turned_unstable']:6d} {row['turned_stable']:5d} "
                  f"{row['mean_abs_dp']:6.3f} {row['iou']:6.3f}")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
