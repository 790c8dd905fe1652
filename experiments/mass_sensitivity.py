"""Does a network with mass inputs read them? Its prediction at the samples' own masses and at others.

For a `train-mask` run whose `extra_inputs` name MASS_INPUTS, on every sample of `--data`, the
predicted probability with the stored masses against the prediction with, in turn: the box 0.3x
and 3x as heavy (clipped to --mass-range), every placed box at the range's low end, and every mass
drawn afresh from the range. Reported on the geometric and on the simulated cells: mean and max
|dP|, the share of cells whose thresholded mask flips, the mean probability (a lighter box on
heavier ones should read as more stable), and IoU against the denoised labels (P >= 0.5) before and
after. A network that ignored the masses would show no change.

    python experiments/mass_sensitivity.py --data experiments/results/mask_h100b/eval_c --run runs/mass13 \\
        --out experiments/results/mass_sensitivity.json
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # mask_iou, run as a script or loaded by path

import mask_iou  # noqa: E402

from palletjax import dataset, mask_model  # noqa: E402
from palletjax.io import atomic_write_json  # noqa: E402
from palletjax.types import EnvParams  # noqa: E402

BATCH = 64  # samples per forward pass


def variants(masses: mask_model.MassInputs, low: float, high: float, seed: int) -> dict[str, mask_model.MassInputs]:
    """The other masses each sample is predicted at (the floor, top mass 0, stays 0)."""
    rng = np.random.default_rng(seed)
    placed = masses.top > 0
    return {  # the masses changed, the top boxes' support slack (if any) kept
        "box_0.3x": masses._replace(box=np.clip(masses.box * 0.3, low, high)),
        "box_3x": masses._replace(box=np.clip(masses.box * 3.0, low, high)),
        "placed_lightest": masses._replace(top=np.where(placed, low, 0.0).astype(np.float32)),
        "all_redrawn": masses._replace(box=rng.uniform(low, high, masses.box.shape).astype(np.float32),
                                       top=np.where(placed, rng.uniform(low, high, masses.top.shape), 0.0)
                                       .astype(np.float32)),
    }


def compare(own: np.ndarray, other: np.ndarray, truth: np.ndarray, cells: np.ndarray, threshold: float) -> dict:
    def iou(p):
        return mask_iou.classification(p >= threshold, truth, cells)["iou"]

    change = np.abs(other - own)[cells]
    return {"cells": int(cells.sum()), "mean_abs_dp": float(change.mean()), "max_abs_dp": float(change.max()),
            "flipped": float(np.mean((other >= threshold)[cells] != (own >= threshold)[cells])),
            "mean_probability": [float(own[cells].mean()), float(other[cells].mean())], "iou": [iou(own), iou(other)]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", nargs="+", required=True, help="dataset folders (scored whole)")
    parser.add_argument("--run", required=True, help="a train-mask run with mass inputs")
    defaults = EnvParams()
    parser.add_argument("--mass-range", type=float, nargs=2, default=(float(defaults.box_mass_min),
                                                                      float(defaults.box_mass_max)),
                        metavar=("MIN", "MAX"), help="kg, the range the other masses are drawn and clipped to")
    parser.add_argument("--threshold", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0, help="the redrawn masses")
    parser.add_argument("--out", required=True, help="JSON")
    args = parser.parse_args(argv)
    if not 0.0 < args.threshold < 1.0:
        parser.error(f"--threshold must lie in (0, 1), got {args.threshold}")
    if not 0 <= args.seed < 2**32:
        parser.error(f"--seed must be in 0..{2**32 - 1}, got {args.seed}")
    low, high = args.mass_range
    try:
        EnvParams(box_mass_min=low, box_mass_max=high).validate()
    except ValueError as error:
        parser.error(f"--mass-range: {error}")
    if not os.path.isdir(args.run):
        parser.error(f"--run {args.run}: no such folder")
    try:
        samples, _ = dataset.load_folders(args.data)
    except ValueError as error:
        parser.error(f"--data: {error}")
    if samples is None:
        parser.error(f"--data {args.data} holds no samples")
    model, params, _ = mask_model.load_trained(args.run)
    if not any(name in mask_model.MASS_INPUTS for name in model.config.extra_inputs):
        parser.error(f"--run {args.run}: its network reads no masses (extra_inputs {list(model.config.extra_inputs)})")

    masses = mask_model.sample_masses(samples, slack=model.config.uses_slack)
    own = mask_iou.learned_probability(model, params, samples, BATCH, masses=masses)
    truth = samples.probability >= 0.5
    groups = {"geometric": samples.geometric, "simulated": samples.geometric & samples.simulated}
    report = {"data": [os.path.abspath(d) for d in args.data], "run": os.path.abspath(args.run),
              "samples": len(samples), "mass_range": [low, high], "threshold": args.threshold, "seed": args.seed,
              "variants": {}}
    print(f"{len(samples)} samples; prediction at the stored masses against:")
    for name, other_masses in variants(masses, low, high, args.seed).items():
        other = mask_iou.learned_probability(model, params, samples, BATCH, masses=other_masses)
        report["variants"][name] = {group: compare(own, other, truth, cells, args.threshold)
                                    for group, cells in groups.items()}
        m = report["variants"][name]["simulated"]
        print(f"  {name:16s} simulated cells: mean |dP| {m['mean_abs_dp']:.4f}, flipped {m['flipped']:.2%}, "
              f"mean P {m['mean_probability'][0]:.3f} -> {m['mean_probability'][1]:.3f}, "
              f"IoU {m['iou'][0]:.4f} -> {m['iou'][1]:.4f}")
    atomic_write_json(args.out, report)
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
