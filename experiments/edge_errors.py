"""Where a learned mask's errors are: cells whose box centre lies exactly over an edge of its support.

On the integer grid with integer box sides a box's centre often lies exactly over an edge of its
support hull (`geometry.placement_features`' com_slack == 0), a balance the placement noise decides
(`experiments/settle_time.py`). This splits the errors of each `--run`'s learned mask (plain, and
averaged over the pallet's symmetries) and of the centre-of-mass rule against the denoised labels
(P >= 0.5) by two facts about each feasible cell: on the knife edge or not (the label's stable count
k of K with |k / K - 1/2| <= 1/8, as `mask_iou.py`) and centre on its hull's edge or not; beside the
errors an oracle that knew every cell's probability is expected to make, from the per-count rates
of a `mask_iou.py` report of the same samples (`--oracle-from`, its `errors_by_label_count`, under
the label-noise fit). Each group's errors are also counted as false-stable ones (predicted stable,
physically unstable), as those on cells the labeller decided without simulating, and as those on
cells whose centre is not inside its support hull but is inside that hull widened by the footprint's
edges flush with a neighbour at the resting height (`flush_held`: the noise sets the box partly on
that neighbour; `geometry.placement_features`' ring_slack), or, not inside that one either, held
by wall_slack (`wall_held`: a taller neighbour beside a side the box tips towards, a wall it runs
into); the wall-held cells off the knife edge are split again by the friction the support's edge
needs for the wall to hold the box if the wall neither moves nor grips it (`wall_friction`: the
centre's distance past the edge over the wall's height, `FRICTION_BINS`), and by the push of the
box on those walls over their weight (`wall_push`, `PUSH_BINS`: a light wall slides), with how well
each of the two sorts the stable cells from the unstable ones where the walls decide (a rank AUC over
the wall-held cells off the knife edge whose centre is past an edge: 0 < wall_friction). Samples whose
input the `--exclude-seen` folders hold are dropped, as `mask_iou.py` drops them, so the totals
match its report.

    python experiments/edge_errors.py --data experiments/results/mask_h100b/eval_c --run runs/slack13 \\
        --exclude-seen experiments/results/mask_h100b/train experiments/results/mask_h100b/train_c \\
        --oracle-from experiments/results/mask_h100b/mask_iou_extra_mass_slack_aug_slack13_evalc_cpu.json \\
        --out experiments/results/mask_h100b/edge_errors_slack13_evalc_cpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # mask_iou, settle_time, run as a script or by path

import mask_iou  # noqa: E402
import settle_time  # noqa: E402

from palletjax import dataset, mask_model  # noqa: E402
from palletjax.io import atomic_write_json  # noqa: E402

FRICTION_BINS = (0.0, 1e-6, 0.2, 0.3, 0.5, 1.0, np.inf)  # wall_friction's bins: [lo, hi), the last [1, inf]
PUSH_BINS = (0.0, 1e-6, 0.05, 0.1, 0.2, 0.5, np.inf)  # wall_push's bins, the same way


def rank_auc(score: np.ndarray, positive: np.ndarray) -> float | None:
    """The probability that a positive's score exceeds a negative's (ties count half; None without
    both kinds): the Mann-Whitney statistic from average ranks."""
    score, positive = np.asarray(score, np.float64).ravel(), np.asarray(positive, bool).ravel()
    count, negatives = int(positive.sum()), int((~positive).sum())
    if count == 0 or negatives == 0:
        return None
    values, inverse, ties = np.unique(score, return_inverse=True, return_counts=True)
    average_rank = np.cumsum(ties) - (ties - 1) / 2.0  # 1-based rank of each distinct value
    ranks = average_rank[inverse]
    return float((ranks[positive].sum() - count * (count + 1) / 2.0) / (count * negatives))


def binned(where: np.ndarray, plane: np.ndarray, bins: tuple[float, ...], truth: np.ndarray,
           masks: dict[str, np.ndarray], name: str) -> list[dict]:
    """Per bin [lo, hi) of `plane` (the last closed at inf) over the cells `where`: cells, stable, errors."""
    rows = []
    for low, high in zip(bins[:-1], bins[1:]):
        chosen = where & (plane >= low) & ((plane < high) | (high == np.inf))
        rows.append({f"{name}_from": low, f"{name}_to": None if high == np.inf else high,
                     "cells": int(chosen.sum()), "stable": int((chosen & truth).sum()),
                     "errors": {key: int(((mask != truth) & chosen).sum()) for key, mask in masks.items()}})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", nargs="+", required=True, help="dataset folders of the held-out samples")
    parser.add_argument("--run", nargs="+", required=True, help="`palletjax train-mask` output folders")
    parser.add_argument("--exclude-seen", nargs="*", default=[], metavar="DATA",
                        help="drop samples whose input (heightmap, box) these folders hold")
    parser.add_argument("--oracle-from", required=True,
                        help="a mask_iou.py JSON of the same samples: its per-count oracle error rates")
    parser.add_argument("--out", required=True, help="JSON")
    args = parser.parse_args(argv)
    try:
        samples, _ = dataset.load_folders(args.data)
        seen, _ = dataset.load_folders(args.exclude_seen) if args.exclude_seen else (None, None)
        report = json.load(open(args.oracle_from))
    except (OSError, ValueError) as error:
        parser.error(str(error))
    if samples is None:
        parser.error(f"--data {args.data} holds no samples")
    dropped = 0
    if seen is not None:
        samples, dropped = dataset.without_inputs(samples, set(dataset.model_input_keys(seen)))
    draws = sorted(set(samples.num_draws.tolist()))
    counts = report["errors_by_label_count"]["all"]
    if len(draws) != 1 or {row["draws"] for row in counts} != set(draws):
        parser.error(f"--oracle-from: its counts are of K = {sorted({row['draws'] for row in counts})}, "
                     f"the samples' K = {draws}")
    rate = None  # no oracle where the report has none (mask_iou.py fits the spread only for K > 1)
    if all(row["oracle_errors"] is not None for row in counts):
        rate = np.zeros(draws[0] + 1)
        for row in counts:
            rate[row["stable"]] = row["oracle_errors"] / max(row["cells"], 1)
    else:
        print(f"note: --oracle-from {args.oracle_from} has no oracle errors (labels of K = {draws[0]}); "
              "none are reported", file=sys.stderr)

    height_limit = int(report["height_limit"])
    planes = mask_iou.placement_planes(samples, height_limit, widened=True,  # one geometry pass: CoM mask,
                                       masses=mask_model.sample_masses(samples))  # slacks, friction, push
    cells = samples.geometric
    truth = samples.probability >= 0.5
    stable_count = np.rint(samples.probability * draws[0]).astype(int)
    knife = mask_iou.on_knife_edge(stable_count, draws[0])
    tolerance = settle_time.EDGE_TOLERANCE
    edge = cells & (np.abs(planes["com_slack"]) < tolerance)
    held = {"flush_held": cells & (planes["com_slack"] < tolerance) & (planes["ring_slack"] >= tolerance),
            "wall_held": cells & (planes["ring_slack"] < tolerance) & (planes["wall_slack"] >= tolerance)}
    masks = {"com": planes["com"]}
    for run in args.run:
        model, params, _ = mask_model.load_trained(run)
        mask_iou.check_model_fits(model, samples, height_limit, f"--run {run}")
        name = os.path.basename(os.path.normpath(run))
        for symmetric in (False, True):
            probability = mask_iou.learned_probability(model, params, samples, symmetric=symmetric)
            masks[f"{name}{'_symmetric' if symmetric else ''}"] = probability >= 0.5
    table = {}
    for region, in_region in (("knife_edge", knife), ("elsewhere", ~knife)):
        for part, in_part in (("centre_on_hull_edge", edge), ("the_rest", ~edge)):
            chosen = cells & in_region & in_part
            table[f"{region}/{part}"] = {
                "cells": int(chosen.sum()),
                "oracle_errors": None if rate is None else float(rate[stable_count[chosen]].sum()),
                "errors": {name: int(((mask != truth) & chosen).sum()) for name, mask in masks.items()},
                # of those errors: predicted stable, physically unstable (the dangerous kind), and on
                # cells decided without simulation (the labeller's shortcuts: floor, solid, toppling)
                "false_stable": {name: int((mask & ~truth & chosen).sum()) for name, mask in masks.items()},
                "unsimulated": {name: int(((mask != truth) & chosen & ~samples.simulated).sum())
                                for name, mask in masks.items()},
                **{kind: {"cells": int((chosen & where).sum()),
                          "errors": {name: int(((mask != truth) & chosen & where).sum()) for name, mask in masks.items()},
                          "false_stable": {name: int((mask & ~truth & chosen & where).sum())
                                           for name, mask in masks.items()}}
                   for kind, where in held.items()}}
    wall_held = held["wall_held"] & ~knife
    friction, push = planes["wall_friction"], planes["wall_push"]
    by_friction = binned(wall_held, friction, FRICTION_BINS, truth, masks, "friction")
    by_push = binned(wall_held, push, PUSH_BINS, truth, masks, "push")
    tipping = wall_held & (friction > 1e-6)  # the walls decide: the centre is past an edge of the widened hull
    ranking = [{"friction_below": bound, "cells": int(chosen.sum()), "stable": int((chosen & truth).sum()),
                # lower is steadier for both: the AUC of the negated plane for the stable class
                "auc_wall_friction": rank_auc(-friction[chosen], truth[chosen]),
                "auc_wall_push": rank_auc(-push[chosen], truth[chosen])}
               for bound, chosen in ((0.5, tipping & (friction < 0.5)), (None, tipping))]
    out = {"data": [os.path.abspath(folder) for folder in args.data], "samples": len(samples),
           "excluded_as_seen": dropped, "runs": [os.path.abspath(run) for run in args.run],
           "oracle_from": os.path.abspath(args.oracle_from), "draws": draws[0], "feasible_cells": int(cells.sum()),
           "simulated_cells": int((cells & samples.simulated).sum()),
           "centre_on_hull_edge_cells": int(edge.sum()),
           **{f"{kind}_cells": int(where.sum()) for kind, where in held.items()}, "table": table,
           "wall_held_off_the_knife_edge_by_friction": by_friction,
           "wall_held_off_the_knife_edge_by_push": by_push, "wall_held_tipping_ranking": ranking}
    atomic_write_json(args.out, out)
    print(f"{len(samples)} samples, {int(cells.sum())} feasible cells, {int(edge.sum())} with the centre on the hull's edge")
    for group, row in table.items():
        errors = ", ".join(f"{name} {count} ({row['false_stable'][name]} false-stable)"
                           for name, count in row["errors"].items())
        oracle = "" if row["oracle_errors"] is None else f"oracle {row['oracle_errors']:8.1f}  "
        print(f"{group:32s} cells {row['cells']:7d}  {oracle}{errors}")
        for kind in held:
            print(f"{'  of them ' + kind.replace('_', '-'):32s} cells {row[kind]['cells']:7d}  "
                  + ", ".join(f"{name} {count}" for name, count in row[kind]["errors"].items()))
    print("wall-held cells off the knife edge by wall_friction:")
    for row in by_friction:
        high = "inf" if row["friction_to"] is None else f"{row['friction_to']:g}"
        print(f"  [{row['friction_from']:g}, {high}) cells {row['cells']:5d}  stable {row['stable']:5d}  "
              + ", ".join(f"{name} {count}" for name, count in row["errors"].items()))
    print("wall-held cells off the knife edge by wall_push:")
    for row in by_push:
        high = "inf" if row["push_to"] is None else f"{row['push_to']:g}"
        print(f"  [{row['push_from']:g}, {high}) cells {row['cells']:5d}  stable {row['stable']:5d}  "
              + ", ".join(f"{name} {count}" for name, count in row["errors"].items()))
    for row in ranking:
        within = "" if row["friction_below"] is None else f", wall_friction under {row['friction_below']:g}"
        aucs = ", ".join(f"{name} {row[f'auc_{name}']:.3f}" for name in ("wall_friction", "wall_push")
                         if row[f"auc_{name}"] is not None)
        print(f"where the walls decide{within}: {row['cells']} cells, {row['stable']} stable; rank AUC {aucs or 'n/a'}")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
