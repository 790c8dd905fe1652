"""The C labeller's early exit: rollouts/s with and without it, and the labels it changes.

`physics.CLabeller` (C MuJoCo in a process pool, the engine for machines without an accelerator)
stops each rollout by the MJX labeller's rule (`PhysicsConfig.early_exit`). This labels the same
samples of a dataset twice under the same key, so with the same scenes and draws, once with the rule
and once whole length, at this version's default physics (or `--physics` changes of it), and reports
both rates (the second of two calls, so warm: compiled, the pool started), their ratio, and every
cell whose stability probability differs. The samples are the dataset's first `--samples` (a
dataset's shard order is its collection order). JSON out.

    python benchmarks/c_early_exit.py --data experiments/results/mask_h100b/eval_c --samples 40 --draws 4 \
        --out benchmarks/results/c_early_exit_cpu.json
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time

import jax
import numpy as np

from palletjax import dataset, physics
from palletjax.io import atomic_write_json


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="dataset folder whose states are labelled")
    parser.add_argument("--samples", type=int, default=40, help="samples (state, oriented box) labelled")
    parser.add_argument("--draws", type=int, default=4, help="K noise draws per cell")
    parser.add_argument("--workers", type=int, default=None, help="C processes (default: every usable core)")
    parser.add_argument("--physics", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="PhysicsConfig fields to change from this version's defaults")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="JSON report")
    args = parser.parse_args(argv)
    for name, low in (("samples", 1), ("draws", 1), ("workers", 1)):
        if getattr(args, name) is not None and getattr(args, name) < low:
            parser.error(f"--{name} must be >= {low}, got {getattr(args, name)}")
    try:
        overrides = physics.parse_physics_settings(args.physics)
    except ValueError as error:
        parser.error(str(error))

    source = dataset.Dataset(args.data)
    env_config, _ = physics.recorded_configs(source.shards[0].get("meta", {}), f"{args.data}'s first shard")
    samples = source.load()
    samples = samples.take(np.arange(min(args.samples, len(samples))))
    states = dataset.states_from_samples(samples, env_config)
    config = dataclasses.replace(physics.PhysicsConfig(), num_draws=args.draws, **overrides)
    key = jax.random.key(args.seed)
    runs = {}
    for mode, early in (("early_exit", True), ("whole_length", False)):
        with physics.CLabeller(env_config, dataclasses.replace(config, early_exit=early), workers=args.workers) as c:
            # Twice: the first call starts the pool and compiles the plan and scene builders.
            first = c.label(key, states, samples.box_dims, samples.box_mass)
            start = time.perf_counter()
            labels = c.label(key, states, samples.box_dims, samples.box_mass)
            seconds = time.perf_counter() - start
            workers = c.workers
        assert np.array_equal(np.asarray(first.probability), np.asarray(labels.probability))  # same key, same labels
        simulated = np.asarray(labels.simulated)
        rollouts = int(simulated.sum()) * args.draws
        runs[mode] = {"seconds": seconds, "rollouts": rollouts, "rollouts_per_s": rollouts / seconds,
                      "probability": np.asarray(labels.probability), "simulated": simulated}
        print(f"{mode:>12}: {rollouts} rollouts in {seconds:.1f} s, {rollouts / seconds:.0f}/s", flush=True)
    early, whole = runs["early_exit"], runs["whole_length"]
    assert np.array_equal(early["simulated"], whole["simulated"])  # the same plan: only the rollouts differ
    simulated = whole["simulated"]
    differ = np.argwhere(simulated & (early["probability"] != whole["probability"]))
    hard_differ = simulated & ((early["probability"] >= config.hard_threshold)
                               != (whole["probability"] >= config.hard_threshold))
    report = {
        "data": args.data, "samples": len(samples), "draws": args.draws, "workers": workers,
        "physics": dataclasses.asdict(config), "overrides": overrides, "seed": args.seed,
        "device": f"{platform.processor() or platform.machine()}, {workers} C processes",
        "simulated_cells": int(simulated.sum()),
        **{f"{mode}_{name}": runs[mode][name] for mode in runs for name in ("seconds", "rollouts_per_s")},
        "speedup": whole["seconds"] / early["seconds"],
        "cells_with_other_probability": len(differ),
        "cells_with_other_hard_label": int(hard_differ.sum()),
        "differing_cells": [{"sample": int(m), "cell": [int(x), int(y)],
                             "early_exit": float(early["probability"][m, x, y]),
                             "whole_length": float(whole["probability"][m, x, y])} for m, x, y in differ],
    }
    atomic_write_json(args.out, report)
    print(f"speed-up {report['speedup']:.2f}x; {len(differ)} of {report['simulated_cells']} simulated cells "
          f"with another probability ({report['cells_with_other_hard_label']} another hard label) -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
