"""The labels' own noise, measured and predicted: two labellings of the same samples against each other.

`--data` is a dataset as collected, `--fresh` the same samples labelled again with independent draws
(`palletjax relabel --data DATA --out FRESH --draws K`); samples are matched by identity (heightmap,
box, placed boxes). Reported on the geometric cells both label:
  * measured: IoU of the stable class and cell agreement between the two denoised labellings
    (probability >= 0.5), and the same on the simulated cells alone;
  * predicted: what `palletjax.label_noise` expects for two independent labellings of these draw
    counts, fitted on each labelling alone, with the range the counts allow; a measured figure
    inside the range says the model of the labels holds;
  * `--pooled` (optional, e.g. the fresh draws pooled with more, `relabel --add`): the ceiling
    against those labels, and the first labelling scored against them as a mask would be.

    python experiments/label_noise.py --data experiments/results/mask_h100/eval \\
        --fresh OUT/eval_fresh16 --pooled OUT/eval_fresh64 --out experiments/results/label_noise.json
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from palletjax import dataset, label_noise
from palletjax.io import atomic_write_json


def matched(first: dataset.Samples, second: dataset.Samples) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i, j) with first[i] and second[j] the same sample (identity hash); raises if none."""
    where = {h: j for j, h in enumerate(dataset.sample_hashes(second).tolist())}
    pairs = [(i, where[h]) for i, h in enumerate(dataset.sample_hashes(first).tolist()) if h in where]
    if not pairs:
        raise SystemExit("the two datasets share no sample")
    i, j = np.asarray(pairs).T
    return i, j


def agreement(a: np.ndarray, b: np.ndarray) -> dict:
    """IoU of the stable class and cell agreement of two boolean labellings of the same cells."""
    both, either = int(np.sum(a & b)), int(np.sum(a | b))
    return {"iou": both / max(either, 1), "agreement": float(np.mean(a == b)), "cells": int(a.size)}


def _flat_draws(samples: dataset.Samples, cells: np.ndarray) -> np.ndarray:
    return np.broadcast_to(samples.num_draws[:, None, None], cells.shape)[cells]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="dataset as collected")
    parser.add_argument("--fresh", required=True, help="the same samples labelled again (independent draws)")
    parser.add_argument("--pooled", default=None, help="the same samples with more draws (optional)")
    parser.add_argument("--out", required=True, help="JSON")
    args = parser.parse_args(argv)

    first, second = (dataset.Dataset(folder).load() for folder in (args.data, args.fresh))
    if first is None or second is None:
        raise SystemExit("--data and --fresh must hold samples")
    i, j = matched(first, second)
    first, second = first.take(i), second.take(j)
    if not np.array_equal(first.geometric, second.geometric):
        raise SystemExit("the matched samples have different geometric masks")
    cells = first.geometric
    simulated = cells & first.simulated & second.simulated
    label_a, label_b = first.probability >= 0.5, second.probability >= 0.5
    measured = {"geometric": agreement(label_a[cells], label_b[cells]),
                "simulated": agreement(label_a[simulated], label_b[simulated])}
    draws = sorted(set(first.num_draws.tolist()) | set(second.num_draws.tolist()))
    fresh_draws = tuple(sorted({int(k) for k in draws}))
    predicted = {name: label_noise.label_ceiling(s.probability[cells], _flat_draws(s, cells), fresh_draws=fresh_draws)
                 for name, s in (("data", first), ("fresh", second))}
    report = {"samples": len(first), "geometric_cells": int(cells.sum()), "simulated_cells": int(simulated.sum()),
              "draws": {"data": sorted(set(first.num_draws.tolist())), "fresh": sorted(set(second.num_draws.tolist()))},
              "measured": measured, "predicted": predicted,
              "data": os.path.abspath(args.data), "fresh": os.path.abspath(args.fresh)}
    print(f"{len(first)} samples matched, {int(cells.sum())} geometric cells ({int(simulated.sum())} simulated), "
          f"K = {report['draws']}")
    m = measured["geometric"]
    print(f"measured, two labellings: IoU {m['iou']:.4f}, agreement {m['agreement']:.4f} "
          f"(simulated cells: IoU {measured['simulated']['iou']:.4f}, agreement {measured['simulated']['agreement']:.4f})")
    for name, result in predicted.items():
        between = result["between_labellings"]
        print(f"predicted from {name}: " + ", ".join(
            f"K = {k}: IoU {v['iou']:.4f} ({v['iou_bounds'][0]:.4f}-{v['iou_bounds'][1]:.4f}), agreement "
            f"{v['agreement']:.4f} ({v['agreement_bounds'][0]:.4f}-{v['agreement_bounds'][1]:.4f})"
            for k, v in between.items())
              + f"; oracle against these labels IoU {result['observed']['iou']:.4f}")
    if args.pooled:
        pooled = dataset.Dataset(args.pooled).load()
        if pooled is None:
            raise SystemExit(f"--pooled {args.pooled} holds no samples")
        i, k = matched(first, pooled)
        pooled = pooled.take(k)
        pooled_cells = first.geometric[i]
        ceiling = label_noise.label_ceiling(pooled.probability[pooled_cells], _flat_draws(pooled, pooled_cells))
        report["pooled"] = {
            "pooled": os.path.abspath(args.pooled), "samples": len(pooled),
            "draws": sorted(set(pooled.num_draws.tolist())), "ceiling": ceiling,
            "data_labels_against_pooled": agreement(label_a[i][pooled_cells], (pooled.probability >= 0.5)[pooled_cells]),
        }
        print(f"pooled labels (K = {report['pooled']['draws']}): oracle ceiling IoU {ceiling['observed']['iou']:.4f}; "
              f"the first labelling scored against them: IoU "
              f"{report['pooled']['data_labels_against_pooled']['iou']:.4f}")
    atomic_write_json(args.out, report)
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
