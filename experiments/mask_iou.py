"""The paper's central measurement: IoU of the stable class for the analytic masks and the learned one.

On the held-out (validation, split by episode) samples of one or more datasets written by
`palletjax collect` (one per policy: random-feasible, DBL, HM, later PPO), three masks are scored on
the same geometric cells:
  * support: the paper's 60/80/95 % support rule (its HeuristicsMask);
  * com: the centre of mass strictly inside the support hull (the PCT / GOPT check);
  * learned: the U-Net of a `palletjax train-mask` run, probability >= --threshold (`--symmetries`: its
    prediction averaged over the pallet's 8 symmetries, test-time augmentation);
against two kinds of labels:
  * denoised: stability probability >= 0.5 over the dataset's K draws (K >= 16 intended);
  * single-draw: one Bernoulli(probability) draw per cell, standing in for the paper's one physics
    draw (exact in distribution as K grows; a fixed key makes it repeatable).
Reported per mask, label kind and source policy (and over all): IoU, precision, recall, false-stable
rate (FP / (FP + TN)); for the learned probability, its calibration (ECE, reliability curve) against
the soft probability; the label-noise ceiling (`palletjax.label_noise`): what a mask that knew every
cell's true probability can be expected to score against these labels, the expected ceiling of
every IoU here, with the range the labels allow. A picture sets heightmap, physics probability, support mask and learned mask
side by side for a few samples.

    python experiments/mask_iou.py --data data/dbl data/hm data/random --run runs/mask0 \\
        --out experiments/results/mask_iou.json --picture experiments/results/mask_iou.png
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from palletjax import dataset, geometry, label_noise, mask_model
from palletjax.io import atomic_write_json
from palletjax.types import EnvConfig

MASKS = ("support", "com", "learned")
LABELS = ("denoised", "single_draw")


def analytic_masks(samples: dataset.Samples, height_limit: int, batch_size: int = 512) -> dict[str, np.ndarray]:
    """(M, L, W) bool support-rule and CoM masks of each sample's (heightmap, oriented box)."""
    length, width = samples.grid
    dims_bound = int(max(samples.box_dims.max(), 1))
    # Only the grid, H and the footprint bound K matter to the geometry functions.
    config = EnvConfig(pallet_length=length, pallet_width=width, height_limit=height_limit,
                       box_sizes=((dims_bound, 1, 1),), box_counts=(1,))

    def one(heightmap, dims):
        features = geometry.placement_features(heightmap, dims, config)
        return geometry.support_rule(features, dims), features.com_inside & features.geometric

    masks = jax.jit(jax.vmap(one))
    support, com = [], []
    for begin in range(0, len(samples), batch_size):
        index = np.minimum(np.arange(begin, begin + batch_size), len(samples) - 1)
        s, c = masks(jnp.asarray(samples.heightmap[index]), jnp.asarray(samples.box_dims[index]))
        keep = min(batch_size, len(samples) - begin)
        support.append(np.asarray(s)[:keep]), com.append(np.asarray(c)[:keep])
    return {"support": np.concatenate(support), "com": np.concatenate(com)}


def learned_probability(model: mask_model.MaskModel, params, samples: dataset.Samples, batch_size: int = 512,
                        symmetric: bool = False) -> np.ndarray:
    """(M, L, W) float32 predicted stability probability; `symmetric`: averaged over the pallet's
    symmetries (`mask_model.symmetric_probability`, 8 forward passes on a square pallet)."""
    model.config.check_boxes(samples.box_dims, "the samples' box_dims")
    predict = jax.jit(model.predict)

    def predict_all(heightmaps: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        out = []
        for begin in range(0, len(heightmaps), batch_size):
            index = np.minimum(np.arange(begin, begin + batch_size), len(heightmaps) - 1)  # one shape: one trace
            p = predict(params, jnp.asarray(heightmaps[index]), jnp.asarray(boxes[index]))
            out.append(np.asarray(p)[: min(batch_size, len(heightmaps) - begin)])
        return np.concatenate(out)

    if symmetric:
        return mask_model.symmetric_probability(predict_all, samples.heightmap, samples.box_dims, samples.geometric)
    return predict_all(samples.heightmap, samples.box_dims)


def classification(predicted: np.ndarray, truth: np.ndarray, cells: np.ndarray) -> dict:
    """Stable-class IoU, precision, recall, false-stable rate over `cells`."""
    counts = mask_model.metric_counts(jnp.asarray(predicted[cells], jnp.float32),
                                      jnp.asarray(truth[cells], jnp.float32), jnp.ones(int(cells.sum()), bool))
    metrics = mask_model.finalize_metrics(counts)
    return {name: metrics[name] for name in ("iou", "precision", "recall", "false_stable_rate", "cells",
                                             "stable_fraction")}


def draw_picture(path: str, samples, probability, masks, learned, count: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    count = min(count, len(samples))
    figure, axes = plt.subplots(count, 4, figsize=(10, 2.5 * count), squeeze=False)
    titles = ("heightmap", "physics P(stable)", "support mask", "learned mask")
    for row in range(count):
        geometric = samples.geometric[row]
        panels = (samples.heightmap[row], np.where(geometric, probability[row], np.nan),
                  np.where(geometric, masks["support"][row], np.nan), np.where(geometric, learned[row], np.nan))
        for column, (panel, title) in enumerate(zip(panels, titles)):
            axis = axes[row, column]
            axis.imshow(panel.T, origin="lower", vmin=0, vmax=None if column == 0 else 1, cmap="viridis")
            axis.set_xticks([]), axis.set_yticks([])
            if row == 0:
                axis.set_title(title, fontsize=9)
        axes[row, 0].set_ylabel(f"{samples.source[row]} box {tuple(int(v) for v in samples.box_dims[row])}",
                                fontsize=8)
    figure.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", nargs="+", required=True, help="dataset folders (one per policy, or mixed)")
    parser.add_argument("--run", required=True, help="a `palletjax train-mask` output folder")
    parser.add_argument("--split", choices=("validation", "train", "all"), default="validation")
    parser.add_argument("--validation-fraction", type=float, default=None,
                        help="default: the one the run was trained with")
    parser.add_argument("--threshold", type=float, default=0.5, help="learned mask: probability >= this")
    parser.add_argument("--sweep", type=float, nargs="*", default=[0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9],
                        help="also score the learned mask at these thresholds (its operating points), all samples")
    parser.add_argument("--symmetries", action="store_true",
                        help="learned mask: average its prediction over the pallet's mirror images and transposes")
    parser.add_argument("--seed", type=int, default=0, help="key of the single-draw labels")
    parser.add_argument("--exclude-seen", nargs="*", default=[], metavar="DATA",
                        help="drop samples whose heightmap and box one of these datasets holds (the training data)")
    parser.add_argument("--max-samples", type=int, default=None, help="score at most this many samples")
    parser.add_argument("--picture", default=None, help="PNG of a few samples side by side")
    parser.add_argument("--picture-samples", type=int, default=4)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                                      "mask_iou.json"))
    args = parser.parse_args(argv)
    if not all(0.0 < value < 1.0 for value in [args.threshold, *args.sweep]):
        raise SystemExit(f"--threshold and --sweep must lie in (0, 1), got {args.threshold} and {args.sweep}")

    model, params, saved = mask_model.load_trained(args.run)
    fraction = args.validation_fraction
    if fraction is None:
        fraction = float(saved.get("extra", {}).get("validation_fraction", 0.1))
    parts, heights = [], set()
    for folder in args.data:
        store = dataset.Dataset(folder)
        samples = store.load()
        if samples is None:
            continue
        heights.add(store.height_limit or model.config.height_limit)
        parts.append(samples if args.split == "all" else dataset.split(samples, args.split, fraction))
    samples = dataset.concatenate(parts) if parts else None
    if samples is None or len(samples) == 0:
        raise SystemExit(f"no {args.split} samples in {args.data}")
    if len(heights) != 1:
        raise SystemExit(f"the datasets have different height limits {sorted(heights)}")
    excluded = 0
    if args.exclude_seen:
        seen = set()
        for folder in args.exclude_seen:
            if not os.path.exists(os.path.join(folder, dataset.INDEX_NAME)):
                raise SystemExit(f"--exclude-seen {folder}: not a dataset (no {dataset.INDEX_NAME})")
            other = dataset.Dataset(folder).load()
            seen.update(dataset.model_input_keys(other) if other is not None else ())
        samples, excluded = dataset.without_inputs(samples, seen)
        if len(samples) == 0:
            raise SystemExit(f"every sample of {args.data} is in {args.exclude_seen}")
    if args.max_samples is not None and len(samples) > args.max_samples:
        samples = samples.take(np.random.default_rng(args.seed).choice(len(samples), args.max_samples, replace=False))
    (height_limit,) = heights
    draws = sorted(set(samples.num_draws.tolist()))
    if min(draws) < 16:
        print(f"note: labels use K = {draws} draws; denoised labels want K >= 16", file=sys.stderr)

    masks = analytic_masks(samples, height_limit)
    probability_learned = learned_probability(model, params, samples, symmetric=args.symmetries)
    masks["learned"] = (probability_learned >= args.threshold) & samples.geometric
    labels = {
        "denoised": samples.probability >= 0.5,
        "single_draw": np.asarray(jax.random.uniform(jax.random.PRNGKey(args.seed), samples.probability.shape))
        < samples.probability,
    }
    geometric = samples.geometric
    groups = {"all": np.ones(len(samples), bool)} | {
        str(source): samples.source == source for source in sorted(set(samples.source.tolist()))}
    group_cells = {group: geometric & rows[:, None, None] for group, rows in groups.items()}  # (M, L, W) each
    table = {group: {label: {mask: classification(masks[mask], labels[label], cells) for mask in MASKS}
                     for label in LABELS} for group, cells in group_cells.items()}
    # The learned mask's operating points: a higher threshold trades recall for fewer false-stable cells.
    sweep = {f"{value:g}": {label: classification((probability_learned >= value) & geometric, labels[label], geometric)
                            for label in LABELS} for value in args.sweep}
    sweep_by_source = {group: {f"{value:g}": classification((probability_learned >= value) & geometric,
                                                            labels["denoised"], cells)
                               for value in args.sweep} for group, cells in group_cells.items() if group != "all"}
    # What an oracle knowing each cell's true probability can be expected to score against these
    # labels: the expected ceiling of every IoU above (`label_noise`).
    draws_per_cell = np.broadcast_to(samples.num_draws[:, None, None], geometric.shape)
    ceiling = {group: label_noise.label_ceiling(samples.probability[cells], draws_per_cell[cells])
               for group, cells in group_cells.items() if cells.any() and min(draws) >= 2}
    # Measured, no prior: two labellings of half the draws each, from the same counts.
    split = label_noise.split_half(samples.probability[geometric], draws_per_cell[geometric]) \
        if len(draws) == 1 and min(draws) >= 2 else None
    calibration = mask_model.finalize_metrics(mask_model.metric_counts(
        jnp.asarray(probability_learned), jnp.asarray(samples.probability), jnp.asarray(geometric)))

    print(f"{len(samples)} {args.split} samples ({excluded} dropped as seen), {int(geometric.sum())} geometric cells, "
          f"K = {draws}")
    print(f"{'labels':12s} {'mask':8s} {'IoU':>7s} {'prec':>7s} {'recall':>7s} {'false-stable':>13s}")
    for label in LABELS:
        for mask in MASKS:
            m = table["all"][label][mask]
            print(f"{label:12s} {mask:8s} {m['iou']:7.4f} {m['precision']:7.4f} {m['recall']:7.4f} "
                  f"{m['false_stable_rate']:13.4f}")
    print(f"learned calibration: ECE {calibration['ece']:.4f}")
    c = ceiling.get("all")
    if c is None:
        print(f"label-noise ceiling: needs K >= 2 draws on every cell, the labels have K = {draws}")
    else:
        print(f"label-noise ceiling (an oracle of the true probability) against these labels: IoU "
              f"{c['observed']['iou']:.4f}, false-stable {c['observed']['false_stable_rate']:.4f}; against fresh "
              "labels of " + ", ".join(f"K = {k}: {v['iou']:.4f} ({v['iou_bounds'][0]:.4f}-{v['iou_bounds'][1]:.4f})"
                                       for k, v in c["fresh"].items()))
    if split is not None:
        print(f"two labellings of {split['half_draws']} draws each (split halves, measured): IoU {split['iou']:.4f}, "
              f"agreement {split['agreement']:.4f}")
    for value, scores in sweep.items():
        m = scores["denoised"]
        print(f"learned at threshold {value}: denoised IoU {m['iou']:.4f}, false-stable {m['false_stable_rate']:.4f}")
    report = {
        "table": table, "threshold_sweep": sweep, "threshold_sweep_by_source": sweep_by_source,
        "label_ceiling": ceiling, "label_split_half": split, "calibration": {k: calibration[k] for k in ("ece", "reliability", "loss")},
        "samples": len(samples), "excluded_as_seen": excluded, "geometric_cells": int(geometric.sum()), "num_draws": draws,
        "split": args.split, "validation_fraction": fraction, "threshold": args.threshold,
        "symmetries": args.symmetries, "data": [os.path.abspath(d) for d in args.data], "run": os.path.abspath(args.run),
        "model": model.config.to_json(), "device": jax.devices()[0].device_kind,
        "paper": {"learned_iou": 0.892, "heuristic_iou": 0.766},
    }
    atomic_write_json(args.out, report)
    print(f"written to {args.out}")
    if args.picture:
        draw_picture(args.picture, samples, samples.probability, masks, masks["learned"], args.picture_samples)
        print(f"picture written to {args.picture}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
