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
every IoU here, with the range the labels allow; and where each mask's errors against the denoised
labels fall, by the label's stable count k of K, beside the oracle's expected errors in each bin (an
error at k = 8 of 16 is one the labels' noise alone makes likely; at k = 0 or 16 it is the mask's).
A picture sets heightmap, physics probability, support mask and learned mask
side by side for a few samples.

    python experiments/mask_iou.py --data data/dbl data/hm data/random --run runs/mask0 \\
        --out experiments/results/mask_iou.json --picture experiments/results/mask_iou.png
    # several networks, plain and averaged, on the same samples: the labels, analytic masks and label
    # ceiling are computed once (mask_iou.json, mask_iou_extra.json and their _symmetries.json)
    python experiments/mask_iou.py --data data/dbl --run runs/mask0 runs/mask_extra \\
        --out mask_iou.json mask_iou_extra.json --views plain symmetric
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from palletjax import dataset, geometry, label_noise, mask_model
from palletjax.io import atomic_write_json
from palletjax.types import EnvConfig

MASKS = ("support", "com", "learned")
LABELS = ("denoised", "single_draw")
VIEWS = ("plain", "symmetric")
THRESHOLD = 0.5  # the learned mask: probability >= this
SWEEP = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)  # its operating points, also scored
KNIFE_EDGE = 0.125  # labels with |k / K - 0.5| <= this are the knife edge in the printed error summary


def on_knife_edge(stable_count, draws) -> np.ndarray:
    """bool (of the counts' shape): a label of `stable_count` stable draws of `draws` is on the knife edge."""
    return np.abs(np.asarray(stable_count) / draws - 0.5) <= KNIFE_EDGE + 1e-9


def geometry_config(samples: dataset.Samples, height_limit: int) -> EnvConfig:
    """An EnvConfig for the geometry functions on `samples`: only the grid, H and the footprint bound K
    (the longest box side among them) matter there."""
    length, width = samples.grid
    dims_bound = int(max(samples.box_dims.max(), 1))
    return EnvConfig(pallet_length=length, pallet_width=width, height_limit=height_limit,
                     box_sizes=((dims_bound, 1, 1),), box_counts=(1,))


def placement_planes(samples: dataset.Samples, height_limit: int, batch_size: int = 512,
                     widened: bool = False, masses: mask_model.MassInputs | None = None) -> dict[str, np.ndarray]:
    """(M, L, W) planes of each sample's (heightmap, oriented box) from one `placement_features` pass:
    the support-rule and CoM masks (bool) and the centre's distance inside its support hull
    ("com_slack", float32 in; 0 exactly on its edge); with `widened` (two more boundary passes) also
    inside that hull widened by the footprint's edges flush with a neighbour at the resting height
    ("ring_slack"), its slack with the walls (taller neighbours) on the sides the box would tip
    towards added ("wall_slack"), and the friction its support's edge needs for those walls to hold
    it if they neither move nor grip it ("wall_friction", `geometry.PlacementFeatures.wall_friction`);
    given the samples' `masses` (`mask_model.sample_masses`) also the push of the box on those walls
    over their weight ("wall_push", `geometry.PlacementFeatures.wall_push`), in the same pass."""
    config = geometry_config(samples, height_limit)
    pushed = masses is not None

    def one(heightmap, dims, weights):
        features = geometry.placement_features(heightmap, dims, config, with_ring=widened, with_wall=widened,
                                               with_friction=widened, masses=weights)
        return (geometry.support_rule(features, dims), features.com_inside & features.geometric,
                features.com_slack,
                *((features.ring_slack, features.wall_slack, features.wall_friction) if widened else ()),
                *((features.wall_push,) if pushed else ()))

    planes = jax.jit(jax.vmap(one))
    parts = {"support": [], "com": [], "com_slack": [],
             **({"ring_slack": [], "wall_slack": [], "wall_friction": []} if widened else {}),
             **({"wall_push": []} if pushed else {})}
    for begin in range(0, len(samples), batch_size):
        index = np.minimum(np.arange(begin, begin + batch_size), len(samples) - 1)
        keep = min(batch_size, len(samples) - begin)
        weights = (jnp.asarray(masses.box[index]), jnp.asarray(masses.top[index])) if pushed else None
        for name, plane in zip(parts, planes(jnp.asarray(samples.heightmap[index]), jnp.asarray(samples.box_dims[index]),
                                             weights)):
            parts[name].append(np.asarray(plane)[:keep])
    return {name: np.concatenate(chunks) for name, chunks in parts.items()}


def analytic_masks(samples: dataset.Samples, height_limit: int, batch_size: int = 512) -> dict[str, np.ndarray]:
    """(M, L, W) bool support-rule and CoM masks of each sample's (heightmap, oriented box)."""
    planes = placement_planes(samples, height_limit, batch_size)
    return {"support": planes["support"], "com": planes["com"]}


def check_model_fits(model: mask_model.MaskModel, samples: dataset.Samples, height_limit: int, where: str) -> None:
    """SystemExit naming `where` unless the network is for the samples' pallet (L, W, H: another H
    would normalise the heights wrongly, silently) and its extra planes cover their boxes."""
    config = model.config
    pallet, model_pallet = (*samples.grid, height_limit), (config.pallet_length, config.pallet_width, config.height_limit)
    if pallet != model_pallet:
        raise SystemExit(f"{where}: the model is for the pallet (L, W, H) {model_pallet}, the samples are {pallet}")
    try:
        config.check_boxes(samples.box_dims, "the samples' box_dims")
    except ValueError as error:
        raise SystemExit(f"{where}: {error}") from None


def learned_probability(model: mask_model.MaskModel, params, samples: dataset.Samples, batch_size: int = 512,
                        symmetric: bool = False, masses: mask_model.MassInputs | None = None) -> np.ndarray:
    """(M, L, W) float32 predicted stability probability; `symmetric`: averaged over the pallet's
    symmetries (`mask_model.symmetric_probability`, 8 forward passes on a square pallet). A network
    with mass inputs reads `masses` (host MassInputs of every sample), else the samples' own."""
    model.config.check_boxes(samples.box_dims, "the samples' box_dims")
    predict = mask_model.compiled_predict(model.config)  # compiled once per network config
    if model.config.uses_masses and (masses is None or (model.config.uses_slack and masses.slack is None)):
        masses = mask_model.sample_masses(samples, slack=model.config.uses_slack)
    elif not model.config.uses_masses:
        masses = None

    def predict_all(heightmaps: np.ndarray, boxes: np.ndarray, masses: mask_model.MassInputs | None = None) -> np.ndarray:
        out = []
        for begin in range(0, len(heightmaps), batch_size):
            index = np.minimum(np.arange(begin, begin + batch_size), len(heightmaps) - 1)  # one shape: one trace
            batch_masses = None if masses is None else jax.tree.map(jnp.asarray, masses.rows(index))
            p = predict(params, jnp.asarray(heightmaps[index]), jnp.asarray(boxes[index]), batch_masses)
            out.append(np.asarray(p)[: min(batch_size, len(heightmaps) - begin)])
        return np.concatenate(out)

    if symmetric:
        return mask_model.symmetric_probability(predict_all, samples.heightmap, samples.box_dims, samples.geometric,
                                                masses)
    return predict_all(samples.heightmap, samples.box_dims, masses)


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


class Reference(NamedTuple):
    """What every learned mask is scored against on one sample set, computed once for any number of
    networks and views: the labels, both analytic masks and the label-noise ceiling (the analytic
    masks and the ceiling take most of a scoring run on a CPU). A NamedTuple, not a dataclass: the
    scripts are loaded by path too (the tests), where a dataclass cannot resolve its module."""

    samples: dataset.Samples
    labels: dict[str, np.ndarray]  # LABELS -> (M, L, W) bool
    analytic: dict[str, np.ndarray]  # "support", "com" -> (M, L, W) bool
    group_cells: dict[str, np.ndarray]  # "all" and each source -> (M, L, W) bool: geometric cells of its samples
    ceiling: dict  # group -> `label_noise.label_ceiling` dict (groups with cells, K >= 2)
    split_half: dict | None  # `label_noise.split_half` when every sample has the same K >= 2
    info: dict  # how the samples were chosen, for the report


def load_samples(data: list[str], split: str, fraction: float | None, default_height: int, exclude_seen: list[str],
                 max_samples: int | None, seed: int) -> tuple[dataset.Samples, int, int]:
    """The samples to score, their height limit and how many were dropped as seen in training (in
    --exclude-seen, and for the validation split in the training split of the folders pooled)."""
    try:  # one pallet: grid, box count and height limit
        samples, height_limit = dataset.load_folders(data)
    except ValueError as error:
        raise SystemExit(f"--data: {error}") from None
    excluded = 0
    if samples is not None and split == "validation":  # as train-mask does, over the same folders pooled:
        samples, excluded = dataset.held_out_validation(samples, fraction)  # inputs training holds are dropped
    elif samples is not None and split != "all":
        samples = dataset.split(samples, split, fraction)
    if samples is None or len(samples) == 0:
        raise SystemExit(f"no {split} samples in {data}")
    if exclude_seen:
        seen = set()
        for folder in exclude_seen:
            if not os.path.exists(os.path.join(folder, dataset.INDEX_NAME)):
                raise SystemExit(f"--exclude-seen {folder}: not a dataset (no {dataset.INDEX_NAME})")
            other = dataset.Dataset(folder).load()
            seen.update(dataset.model_input_keys(other) if other is not None else ())
        samples, seen_count = dataset.without_inputs(samples, seen)
        excluded += seen_count
        if len(samples) == 0:
            raise SystemExit(f"every sample of {data} is in {exclude_seen}")
    if max_samples is not None and len(samples) > max_samples:
        samples = samples.take(np.random.default_rng(seed).choice(len(samples), max_samples, replace=False))
    return samples, height_limit or default_height, excluded


def errors_by_label_count(probability: np.ndarray, num_draws: np.ndarray, labels: np.ndarray,
                          masks: dict[str, np.ndarray], cells: np.ndarray, ceiling: dict | None) -> list[dict]:
    """Each mask's errors against `labels`, per (K, k) bin of the labels' stable counts.

    probability: (M, L, W) stable fractions k / K; num_draws: (M,) K; labels: (M, L, W) bool, the
    denoised labels (one value per bin, since they are k / K >= 0.5); masks: name -> (M, L, W) bool;
    cells: (M, L, W) bool, the cells scored; ceiling: `label_noise.label_ceiling` of those cells (its
    per-bin oracle errors are added as "oracle_errors"), or None. Rows in (K, k) order.
    """
    draws = np.broadcast_to(num_draws[:, None, None], probability.shape)[cells].astype(np.int64)
    stable = np.round(probability[cells] * draws).astype(np.int64)
    label = labels[cells]
    wrong = {name: mask[cells] != label for name, mask in masks.items()}  # (C,) each
    oracle = {(row["draws"], row["stable"]): row["oracle_errors"] for row in (ceiling or {}).get("observed_by_count", [])}
    rows = []
    for k_draws, k in np.unique(np.stack([draws, stable], axis=-1), axis=0):
        in_bin = (draws == k_draws) & (stable == k)
        rows.append({"draws": int(k_draws), "stable": int(k), "label_stable": bool(label[in_bin][0]),
                     "cells": int(in_bin.sum()), "errors": {name: int(np.sum(w[in_bin])) for name, w in wrong.items()},
                     "oracle_errors": oracle.get((int(k_draws), int(k)))})
    return rows


def knife_edge_summary(rows: list[dict]) -> dict:
    """{"knife_edge" | "elsewhere": {"cells", "errors": per mask, "oracle_errors"}} of `errors_by_label_count`
    rows, the knife edge being the bins with |k / K - 0.5| <= KNIFE_EDGE (oracle_errors None if any bin lacks it)."""
    summary, names = {}, rows[0]["errors"] if rows else ()
    for part in ("knife_edge", "elsewhere"):
        chosen = [row for row in rows
                  if bool(on_knife_edge(row["stable"], row["draws"])) == (part == "knife_edge")]
        oracle = [row["oracle_errors"] for row in chosen]
        summary[part] = {"cells": sum(row["cells"] for row in chosen),
                         "errors": {name: sum(row["errors"][name] for row in chosen) for name in names},
                         "oracle_errors": None if None in oracle else float(sum(oracle))}
    return summary


def make_reference(samples: dataset.Samples, height_limit: int, seed: int, info: dict) -> Reference:
    """Labels (denoised; single-draw from key `seed`), analytic masks and label ceiling of `samples`."""
    draws = sorted(set(samples.num_draws.tolist()))
    if min(draws) < 16:
        print(f"note: labels use K = {draws} draws; denoised labels want K >= 16", file=sys.stderr)
    labels = {
        "denoised": samples.probability >= 0.5,
        "single_draw": np.asarray(jax.random.uniform(jax.random.PRNGKey(seed), samples.probability.shape))
        < samples.probability,
    }
    geometric = samples.geometric
    groups = {"all": np.ones(len(samples), bool)} | {
        str(source): samples.source == source for source in sorted(set(samples.source.tolist()))}
    group_cells = {group: geometric & rows[:, None, None] for group, rows in groups.items()}  # (M, L, W) each
    # What an oracle knowing each cell's true probability can be expected to score against these
    # labels: the expected ceiling of every IoU (`label_noise`).
    draws_per_cell = np.broadcast_to(samples.num_draws[:, None, None], geometric.shape)
    ceiling = {group: label_noise.label_ceiling(samples.probability[cells], draws_per_cell[cells])
               for group, cells in group_cells.items() if cells.any() and min(draws) >= 2}
    # Measured, no prior: two labellings of half the draws each, from the same counts.
    split_half = label_noise.split_half(samples.probability[geometric], draws_per_cell[geometric]) \
        if len(draws) == 1 and min(draws) >= 2 else None
    return Reference(samples=samples, labels=labels, analytic=analytic_masks(samples, height_limit),
                     group_cells=group_cells, ceiling=ceiling, split_half=split_half,
                     info={**info, "samples": len(samples), "geometric_cells": int(geometric.sum()), "num_draws": draws,
                           "height_limit": height_limit})


def score(reference: Reference, run: str, symmetric: bool, threshold: float, sweep_thresholds: Sequence[float],
          out: str, picture: str | None = None, picture_samples: int = 4,
          loaded: tuple[mask_model.MaskModel, Any, dict] | None = None) -> dict:
    """Scores the learned mask of `run` (averaged over the pallet's symmetries if `symmetric`) with
    both analytic masks on `reference`; writes the report to `out` (and a picture), prints a table.
    `loaded`: `mask_model.load_trained(run)` already done (model, params, saved metrics)."""
    model, params, _ = loaded or mask_model.load_trained(run)
    samples, labels, geometric = reference.samples, reference.labels, reference.samples.geometric
    check_model_fits(model, samples, reference.info["height_limit"], run)
    probability_learned = learned_probability(model, params, samples, symmetric=symmetric)
    masks = {**reference.analytic, "learned": (probability_learned >= threshold) & geometric}
    table = {group: {label: {mask: classification(masks[mask], labels[label], cells) for mask in MASKS}
                     for label in LABELS} for group, cells in reference.group_cells.items()}
    # The learned mask's operating points: a higher threshold trades recall for fewer false-stable cells.
    sweep = {f"{value:g}": {label: classification((probability_learned >= value) & geometric, labels[label], geometric)
                            for label in LABELS} for value in sweep_thresholds}
    sweep_by_source = {group: {f"{value:g}": classification((probability_learned >= value) & geometric,
                                                            labels["denoised"], cells)
                               for value in sweep_thresholds}
                       for group, cells in reference.group_cells.items() if group != "all"}
    calibration = mask_model.finalize_metrics(mask_model.metric_counts(
        jnp.asarray(probability_learned), jnp.asarray(samples.probability), jnp.asarray(geometric)))
    by_count = {group: errors_by_label_count(samples.probability, samples.num_draws, labels["denoised"], masks,
                                             cells, reference.ceiling.get(group))
                for group, cells in reference.group_cells.items() if cells.any()}
    knife_edge = {group: knife_edge_summary(rows) for group, rows in by_count.items()}

    info = reference.info
    print(f"{run}{' (symmetry-averaged)' if symmetric else ''}: {info['samples']} {info['split']} samples "
          f"({info['excluded_as_seen']} dropped as seen), {info['geometric_cells']} geometric cells, "
          f"K = {info['num_draws']}")
    print(f"{'labels':12s} {'mask':8s} {'IoU':>7s} {'prec':>7s} {'recall':>7s} {'false-stable':>13s}")
    for label in LABELS:
        for mask in MASKS:
            m = table["all"][label][mask]
            print(f"{label:12s} {mask:8s} {m['iou']:7.4f} {m['precision']:7.4f} {m['recall']:7.4f} "
                  f"{m['false_stable_rate']:13.4f}")
    print(f"learned calibration: ECE {calibration['ece']:.4f}")
    c = reference.ceiling.get("all")
    if c is None:
        print(f"label-noise ceiling: needs K >= 2 draws on every cell, the labels have K = {info['num_draws']}")
    else:
        print(f"label-noise ceiling (an oracle of the true probability) against these labels: IoU "
              f"{c['observed']['iou']:.4f}, false-stable {c['observed']['false_stable_rate']:.4f}; against fresh "
              "labels of " + ", ".join(f"K = {k}: {v['iou']:.4f} ({v['iou_bounds'][0]:.4f}-{v['iou_bounds'][1]:.4f})"
                                       for k, v in c["fresh"].items()))
    split = reference.split_half
    if split is not None:
        print(f"two labellings of {split['half_draws']} draws each (split halves, measured): IoU {split['iou']:.4f}, "
              f"agreement {split['agreement']:.4f}")
    for part, m in knife_edge["all"].items():
        oracle = "" if m["oracle_errors"] is None else f", the oracle's expected {m['oracle_errors']:.0f}"
        print(f"errors against denoised labels, {part.replace('_', ' ')} (|k/K - 0.5| "
              f"{'<=' if part == 'knife_edge' else '>'} {KNIFE_EDGE}), {m['cells']} cells: "
              + ", ".join(f"{name} {count}" for name, count in m["errors"].items()) + oracle)
    for value, scores in sweep.items():
        m = scores["denoised"]
        print(f"learned at threshold {value}: denoised IoU {m['iou']:.4f}, false-stable {m['false_stable_rate']:.4f}")
    report = {
        "table": table, "threshold_sweep": sweep, "threshold_sweep_by_source": sweep_by_source,
        "label_ceiling": reference.ceiling, "label_split_half": split,
        "errors_by_label_count": by_count, "errors_knife_edge": knife_edge,
        "calibration": {k: calibration[k] for k in ("ece", "reliability", "loss")},
        **info, "threshold": threshold, "symmetries": symmetric, "run": os.path.abspath(run),
        "model": model.config.to_json(), "device": jax.devices()[0].device_kind,
        "paper": {"learned_iou": 0.892, "heuristic_iou": 0.766},
    }
    atomic_write_json(out, report)
    print(f"written to {out}")
    if picture:
        draw_picture(picture, samples, samples.probability, masks, masks["learned"], picture_samples)
        print(f"picture written to {picture}")
    return report


def prepare(data: list[str], split: str, fraction: float | None, default_height: int, exclude_seen: list[str],
            max_samples: int | None = None, seed: int = 0) -> Reference:
    """`load_samples` then `make_reference`: the reference of one scoring run, reusable for many networks."""
    if fraction is None and split != "all":
        raise ValueError(f"split {split!r} needs the validation fraction the runs were trained with")
    samples, height_limit, excluded = load_samples(data, split, fraction, default_height, exclude_seen, max_samples,
                                                   seed)
    return make_reference(samples, height_limit, seed, {
        "excluded_as_seen": excluded, "split": split, "validation_fraction": None if split == "all" else fraction,
        "data": [os.path.abspath(d) for d in data]})


def symmetries_path(out: str) -> str:
    """Where the symmetry-averaged scores go next to `out`: mask_iou.json -> mask_iou_symmetries.json."""
    stem, extension = os.path.splitext(out)
    return f"{stem}_symmetries{extension or '.json'}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", nargs="+", required=True, help="dataset folders (one per policy, or mixed)")
    parser.add_argument("--run", nargs="+", required=True,
                        help="`palletjax train-mask` output folders, each scored on the same samples")
    parser.add_argument("--split", choices=("validation", "train", "all"), default="validation")
    parser.add_argument("--validation-fraction", type=float, default=None,
                        help="default: the one the runs were trained with")
    parser.add_argument("--threshold", type=float, default=THRESHOLD, help="learned mask: probability >= this")
    parser.add_argument("--sweep", type=float, nargs="*", default=list(SWEEP),
                        help="also score the learned mask at these thresholds (its operating points), all samples")
    parser.add_argument("--views", nargs="+", choices=VIEWS, default=None,
                        help="plain (the default): the network's prediction; symmetric: averaged over the "
                             "pallet's mirror images and transposes, written to <out>_symmetries.json when both "
                             "are asked for (every run's plain scores first)")
    parser.add_argument("--symmetries", action="store_true", help="the same as --views symmetric")
    parser.add_argument("--seed", type=int, default=0, help="key of the single-draw labels")
    parser.add_argument("--exclude-seen", nargs="*", default=[], metavar="DATA",
                        help="drop samples whose heightmap and box one of these datasets holds (the training data)")
    parser.add_argument("--max-samples", type=int, default=None, help="score at most this many samples")
    parser.add_argument("--picture", nargs="+", default=[],
                        help="PNG of a few samples side by side, one per run (of the first view)")
    parser.add_argument("--picture-samples", type=int, default=4)
    parser.add_argument("--out", nargs="+", default=[os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                                  "results", "mask_iou.json")],
                        help="JSON report, one per run")
    args = parser.parse_args(argv)
    if not all(0.0 < value < 1.0 for value in [args.threshold, *args.sweep]):
        raise SystemExit(f"--threshold and --sweep must lie in (0, 1), got {args.threshold} and {args.sweep}")
    if args.max_samples is not None and args.max_samples < 1 or args.picture_samples < 1:
        raise SystemExit(f"--max-samples and --picture-samples must be >= 1, got {args.max_samples} and "
                         f"{args.picture_samples}")
    if len(args.out) != len(args.run) or len(args.picture) not in (0, len(args.run)):
        raise SystemExit(f"--out needs one path per --run ({len(args.run)}), got {len(args.out)}; "
                         f"--picture none or one per run, got {len(args.picture)}")
    if args.validation_fraction is not None and not 0.0 <= args.validation_fraction < 1.0:
        raise SystemExit(f"--validation-fraction must be in [0, 1), got {args.validation_fraction}")
    if not 0 <= args.seed < 2**32:  # jax.random.key reads a seed modulo 2**32
        raise SystemExit(f"--seed must be in 0..{2**32 - 1}, got {args.seed}")
    missing = [run for run in args.run if not os.path.isdir(run)]
    if missing:
        raise SystemExit(f"--run: no such run folder: {' '.join(missing)}")
    folders = [path for path in [*args.out, *args.picture] if os.path.isdir(path)]
    if folders:
        raise SystemExit(f"--out and --picture name files, got folders: {' '.join(folders)}")
    if args.symmetries and args.views is not None:
        raise SystemExit(f"--symmetries is --views symmetric: give one of them, got --views {' '.join(args.views)}")
    asked = ["symmetric"] if args.symmetries else args.views or ["plain"]
    views = [view for view in VIEWS if view in asked]  # plain first: cut short, a run loses the averages first
    outs = [path for view in views for path in (
        [symmetries_path(out) for out in args.out] if view == "symmetric" and len(views) > 1 else args.out)]
    if len(set(map(os.path.abspath, outs))) < len(outs) or len(set(map(os.path.abspath, args.run))) < len(args.run):
        raise SystemExit(f"--run and the reports (--out {' '.join(args.out)}, views {views}: {outs}) must be distinct")

    loaded = [mask_model.load_trained(run) for run in args.run]
    fraction = args.validation_fraction  # which samples a split holds: no matter for --split all
    if fraction is None and args.split != "all":
        fractions = {float(saved.get("extra", {}).get("validation_fraction", 0.1)) for _, _, saved in loaded}
        if len(fractions) > 1:
            raise SystemExit(f"the runs were trained with validation fractions {sorted(fractions)}: "
                             "give --validation-fraction, or score them apart")
        (fraction,) = fractions
    elif args.split != "all":  # on a run's own data another fraction would call some of its training episodes validation
        given = sorted(map(os.path.abspath, args.data))
        for run, (_, _, saved) in zip(args.run, loaded):
            extra = saved.get("extra", {})
            data = extra.get("data")
            trained_on = sorted([data] if isinstance(data, str) else data or [])
            trained = float(extra.get("validation_fraction", 0.1))
            if trained_on == given and trained != fraction:
                raise SystemExit(f"--validation-fraction {fraction}: --run {run} was trained on this --data with "
                                 f"{trained}, so --split {args.split} would not be its split")
    reference = prepare(args.data, args.split, fraction, loaded[0][0].config.height_limit, args.exclude_seen,
                        args.max_samples, args.seed)
    # Every run's plain scores before any averaged ones (8 forward passes a sample).
    jobs = [(view, index) for view in views for index in range(len(args.run))]
    for (view, index), out in zip(jobs, outs):
        score(reference, args.run[index], view == "symmetric", args.threshold, args.sweep, out,
              picture=args.picture[index] if args.picture and view == views[0] else None,
              picture_samples=args.picture_samples, loaded=loaded[index])
    return 0


if __name__ == "__main__":
    sys.exit(main())
