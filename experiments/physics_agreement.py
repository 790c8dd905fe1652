"""How faithful are the MJX labels? Agreement with C MuJoCo simulating every box free.

States: rollouts of the random-feasible, DBL and HM planners (support judge) at several fill levels,
each paired with its first buffered box in a random orientation. Cells: a sample of the cells MJX
simulates, plus a few of each kind it decides without simulating (`skip_floor`, `skip_solid`: stable;
`skip_toppling`: unstable), to check those shortcuts against the reference. `--variant` adds MJX
configurations (more free bodies, no contact cap) scored against the same reference draws. MJX
times (`mjx_seconds`) include compilation, except where a variant changes only fields the rollouts
do not read (the scene selection: `free_neighbours`, `static_new_box_first`, ...), whose MJX
segments are the default's, compiled already; the benchmarks time the warm path.
Every cell gets K noise draws; the C reference replays exactly the draws MJX used, and a second C run
uses fresh draws (the noise floor). Reported:
  (a) MJX vs C on the same draws, per draw, on and off the knife edge (box centre on the support-hull
      boundary, where the noise decides);
  (b) stability probabilities over K draws: mean |P_mjx - P_ref|, and hard-label agreement on the
      cells where the reference is confident (P <= 0.1 or >= 0.9);
  (c) C vs C with different draws: the same figures, the floor any labeller can reach;
  (d) the paper's support rule and the centre-of-mass rule against the reference, single-draw and
      denoised (P >= 0.5 over K draws): IoU of the stable class, precision, recall, false-stable rate;
  (e) with `--local-reference`: C on MJX's own scenes (`physics.local_reference_stability`, the same
      free and fixed boxes and draws), against MJX (the engines' part of (b)) and against the
      all-free reference (the part of (b) that comes from what the local scene fixes or leaves out),
      overall and by group.

    python experiments/physics_agreement.py --out experiments/results/physics_agreement.json
    python experiments/physics_agreement.py --variant free4:max_free=4,free_tiers=1+2 --variant nocap:contacts_per_free_body=0
    python experiments/physics_agreement.py --pool a.json b.json --out pooled.json   # samples of other seeds
    python experiments/physics_agreement.py --seed 7 --episodes 8 --cells 5 --only dbl@30 --variant whole:early_exit=false
        # one group of a sample again (the same cells), under variants, each cell's probabilities in the report

`--pool` adds up reports of disjoint samples (other seeds) into one: (a), (b), (c), the shortcut
cells and the groups by planner and fill level, each weighted by its cells (the per-draw figures by
cells too: every report must have the same K). The masks' scores (d), the variants and the
timings are not pooled (a report keeps rates, not the counts under them). Physics configs may
differ (the early exit on in some samples): the pooled report lists the fields that do, None for a
field a report's version did not have yet (it ran as that field's default then: no early exit).
`REPORT:VARIANT` pools a report's variant in place of its default (the same cells, draws and reference:
a variant changes only MJX's rollouts), so samples that ran a setting as a variant pool with samples
that ran it as their default.
Two reports of the same sample (the same seed, say once with a variant's physics) are refused: the
same arguments, or, for reports from before they were recorded, the same states (pairs and the
fractions of feasible cells of each kind, which the states and boxes alone decide).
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

from palletjax import geometry, physics
from palletjax.env import Palletization
from palletjax.heuristics import make_planner
from palletjax.io import atomic_write_json
from palletjax.rollout import first_buffer_box, states_at_fill_levels
from palletjax.types import EnvConfig

PLANNERS = ("random", "dbl", "hm")  # the planners whose visited states are sampled, in this order


def sample_pairs(seed: int, episodes: int, fill_levels: tuple[int, ...], env_config: EnvConfig):
    """A sample's (state, box) pairs: rollouts of each planner, their states at each fill level, each
    with its first buffered box in a random orientation.

    Returns (states (P, ...), sources [(planner, fill)] * P, dims (P, 3) int32 inches, masses (P,) kg).
    """
    env, key = Palletization(env_config), jax.random.key(seed)
    collected, sources = [], []
    for index, name in enumerate(PLANNERS):
        planner = make_planner(name, env_config)
        states, fills = states_at_fill_levels(env, planner, jax.random.fold_in(key, index), episodes, fill_levels)
        collected.append(states)
        sources += [(name, int(f)) for f in fills]
    states = jax.tree.map(lambda *leaves: jnp.concatenate(leaves), *collected)
    dims, masses = first_buffer_box(jax.random.fold_in(key, 99), states, env_config)
    return states, sources, dims, masses


def draw_keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """The keys of a sample's noise draws: (MJX's, which the reference replays; the fresh C run's)."""
    run_key, fresh_key = jax.random.split(jax.random.fold_in(jax.random.key(seed), 7))
    return run_key, fresh_key


def _reference_task(task):
    return physics.reference_stability(*task)


def local_reference(run_key, states, dims, masses, pair: np.ndarray, cell: np.ndarray, env_config: EnvConfig,
                    config: physics.PhysicsConfig, params: physics.PhysicsParams, workers: int) -> np.ndarray:
    """(M, K) bool: C on the MJX scenes of (M,) (pair, flat cell) under run_key's draws
    (`physics.drawn_scenes`, `physics.local_reference_stability`), one pool task per cell."""
    if not len(pair):
        return np.zeros((0, config.num_draws), bool)
    scenes = jax.tree.map(np.asarray, physics.drawn_scenes(
        run_key, states, dims, masses, jnp.asarray(pair), jnp.asarray(cell), env_config, config, params))
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        return np.stack(pool.starmap(physics.local_reference_stability,
                                     [(jax.tree.map(lambda leaf: leaf[i], scenes), config) for i in range(len(pair))]))


def classification(predicted: np.ndarray, truth: np.ndarray, weight: np.ndarray | None = None) -> dict:
    """Stable-class IoU, precision, recall and false-stable rate (predicted stable, truly unstable).

    weight: (M,) cells each sampled cell stands for (None: one each); the counts are weighted sums.
    """
    predicted, truth = predicted.astype(bool), truth.astype(bool)
    weight = np.ones(predicted.shape) if weight is None else np.asarray(weight, np.float64)
    tp = float(np.sum(weight * (predicted & truth)))
    fp = float(np.sum(weight * (predicted & ~truth)))
    fn = float(np.sum(weight * (~predicted & truth)))
    return {
        "iou": tp / max(1e-12, tp + fp + fn),
        "precision": tp / max(1e-12, tp + fp),
        "recall": tp / max(1e-12, tp + fn),
        "false_stable_rate": fp / max(1e-12, float(np.sum(weight * ~truth))),
        "cells": int(predicted.size),
    }


def confident(p: np.ndarray) -> np.ndarray:
    """bool: the cells whose stability probability is confident, P <= 0.1 or >= 0.9."""
    return (p <= 0.1) | (p >= 0.9)


def probability_agreement(p_a: np.ndarray, p_b: np.ndarray) -> dict:
    """Mean |dP|, and hard agreement on cells where b is `confident`."""
    confident_b = confident(p_b)
    return {
        "mean_abs_dp": float(np.mean(np.abs(p_a - p_b))),
        "confident_cells": int(confident_b.sum()),
        "confident_agreement": float(np.mean((p_a[confident_b] >= 0.5) == (p_b[confident_b] >= 0.5)))
        if confident_b.any() else None,
    }


def parse_variant(text: str) -> tuple[str, dict]:
    """'name:field=value,field=value' -> (name, PhysicsConfig overrides); each value read by its field's
    type as `physics.parse_physics_settings` reads `--physics`, a tuple's ints joined by '+' (free_tiers=1+2)."""
    name, _, body = text.partition(":")
    fields = [f.name for f in dataclasses.fields(physics.PhysicsConfig)]
    overrides = {}
    for item in filter(None, body.split(",")):
        field, _, value = item.partition("=")
        if field not in fields:
            raise SystemExit(f"--variant {text!r}: {field!r} is not a PhysicsConfig field ({', '.join(fields)})")
        if field == "num_draws":  # not a --physics setting; refused below with the other fixed fields
            overrides[field] = value
            continue
        try:
            overrides.update(physics.parse_physics_settings([f"{field}={value.replace('+', ',')}"]))
        except ValueError as error:
            raise SystemExit(f"--variant {text!r}: cannot read {field}={value!r} ({error})") from None
    if not name or not overrides:
        raise SystemExit(f"--variant {text!r}: expected name:field=value[,field=value]")
    # A variant re-simulates the same cells under the same draws: fields that change which cells are
    # simulated, or how many draws, are not variants of the rollout.
    fixed = [f for f in overrides if f == "num_draws" or f.startswith(("skip_", "decide_"))]
    if fixed:
        raise SystemExit(f"--variant {text!r}: {', '.join(fixed)} cannot vary (the cells and draws are shared)")
    return name, overrides


def _weighted(values: list[float | None], weights: list[int]) -> float | None:
    """The mean of the non-None values, weighted (None when no weight is left)."""
    pairs = [(v, w) for v, w in zip(values, weights) if v is not None and w > 0]
    total = sum(w for _, w in pairs)
    return sum(v * w for v, w in pairs) / total if total else None


def _pool_probability(parts: list[dict], cells: list[int]) -> dict:
    """Pools `probability_agreement` dicts: mean |dP| weighted by cells, confident counts added."""
    counts = [part["confident_cells"] for part in parts]
    agreeing = [round((part["confident_agreement"] or 0.0) * n) for part, n in zip(parts, counts)]
    return {"mean_abs_dp": _weighted([part["mean_abs_dp"] for part in parts], cells),
            "confident_cells": sum(counts), "confident_agreeing": sum(agreeing),
            "confident_agreement": sum(agreeing) / sum(counts) if sum(counts) else None}


def pool_reports(reports: list[dict], names: list[str]) -> dict:
    """One report from several of disjoint samples (see the module docstring)."""
    if len(reports) < 2:
        raise ValueError(f"--pool needs two reports or more, got {len(reports)}")
    for name, report in zip(names, reports):
        if report["draws"] != reports[0]["draws"] or report["env_config"] != reports[0]["env_config"]:
            raise ValueError(f"--pool {name}: K = {report['draws']} draws and its env config must be those of "
                             f"{names[0]} (K = {reports[0]['draws']})")
    for name, report in zip(names, reports):
        if report.get("args", {}).get("only"):
            raise ValueError(f"--pool {name}: a report of some groups only (--only) is part of a sample, not one")
    sample_args = ("seed", "episodes", "fill_levels", "buffer", "cells", "shortcut_cells")
    for i, j in ((i, j) for i in range(len(reports)) for j in range(i)):
        a, b = reports[i], reports[j]
        if "args" in a and "args" in b:
            same = all(a["args"].get(name) == b["args"].get(name) for name in sample_args)
        else:
            same = (a["pairs"], a["decided_fraction_of_feasible"]) == (b["pairs"], b["decided_fraction_of_feasible"])
        if same:
            raise ValueError(f"--pool {names[i]} and {names[j]} hold the same sample (the same seed?)")
    simulated = [r["cells"] - r["shortcut_cells_sampled"] for r in reports]
    knife = [round(r["knife_edge_fraction"] * n) for r, n in zip(reports, simulated)]
    ran = [{**physics.RAN_BEFORE_FIELD, **r["physics_config"]} for r in reports]  # old reports: what they ran
    fields = sorted(set().union(*ran))
    differences = {f: [c.get(f) for c in ran] for f in fields if len({json.dumps(c.get(f)) for c in ran}) > 1}
    groups = sorted(set().union(*(r["by_source"] for r in reports)))
    kinds = sorted(set().union(*(r["shortcut_cells"] for r in reports)))
    by_source = {}
    for group in groups:
        parts = [r["by_source"][group] for r in reports if group in r["by_source"]]
        counts = [part["cells"] for part in parts]
        by_source[group] = {"cells": sum(counts),
                            "reference_stable": _weighted([part["reference_stable"] for part in parts], counts),
                            **_pool_probability(parts, counts)}
    shortcut = {}
    for kind in kinds:
        parts = [r["shortcut_cells"][kind] for r in reports if kind in r["shortcut_cells"]]
        counts = [part["cells"] for part in parts]
        shortcut[kind] = {"cells": sum(counts), "label": parts[0]["label"],
                          **{name: _weighted([part[name] for part in parts], counts) for name in (
                              "reference_stable_fraction", "mean_abs_dp", "reference_agrees_all_draws",
                              "mjx_stable_fraction")}}
    return {
        "pooled": names, "samples": len(reports), "draws": reports[0]["draws"],
        "env_config": reports[0]["env_config"], "physics_config_differences": differences,
        "devices": sorted({r["device"] for r in reports}),
        "pairs": sum(r["pairs"] for r in reports), "cells": sum(r["cells"] for r in reports),
        "simulated_cells": sum(simulated), "shortcut_cells_sampled": sum(r["shortcut_cells_sampled"] for r in reports),
        "knife_edge_fraction": sum(knife) / sum(simulated),
        "a_same_draws": {
            "all": _weighted([r["a_same_draws"]["all"] for r in reports], simulated),
            "off_knife_edge": _weighted([r["a_same_draws"]["off_knife_edge"] for r in reports],
                                        [n - k for n, k in zip(simulated, knife)]),
            "on_knife_edge": _weighted([r["a_same_draws"]["on_knife_edge"] for r in reports], knife),
        },
        "b_probability": _pool_probability([r["b_probability"] for r in reports], simulated),
        "b_probability_per_sample": [r["b_probability"]["mean_abs_dp"] for r in reports],
        "c_noise_floor": {"per_draw_agreement": _weighted([r["c_noise_floor"]["per_draw_agreement"] for r in reports],
                                                          simulated),
                          **_pool_probability([r["c_noise_floor"] for r in reports], simulated)},
        "shortcut_cells": shortcut,
        "shortcut_cells_agreeing_every_draw": sum(round((s["reference_agrees_all_draws"] or 0.0) * s["cells"])
                                                  for s in shortcut.values()),
        "by_source": by_source,
    }


def intervals(pooled: dict, confidence: float = 0.95) -> dict:
    """Two-sided `confidence` intervals for the two targets' figures of a pooled report.

    confident_agreement: Clopper-Pearson (exact binomial) over the pooled confident cells, as if
    independent; mean_abs_dp: Student's t over the per-sample means (each sample one observation,
    so cells that share a state, and states that share an episode, are not taken as independent).
    """
    from scipy.stats import beta, t

    b, alpha = pooled["b_probability"], 1.0 - confidence
    k, n = b["confident_agreeing"], b["confident_cells"]
    low = float(beta.ppf(alpha / 2, k, n - k + 1)) if k > 0 else 0.0
    high = float(beta.ppf(1 - alpha / 2, k + 1, n - k)) if k < n else 1.0
    means = np.asarray([v for v in pooled["b_probability_per_sample"] if v is not None], np.float64)
    spread = float(t.ppf(1 - alpha / 2, len(means) - 1) * means.std(ddof=1) / np.sqrt(len(means)))
    return {"confidence": confidence, "confident_agreement": [low, high],
            "mean_abs_dp_over_samples": [float(means.mean()) - spread, float(means.mean()) + spread]}


def as_variant(report: dict, name: str) -> dict:
    """The report with its variant `name`'s MJX results, (a), (b) and the groups' (b), in place of its
    default's; the cells, the draws, the reference, (c) and the shortcut cells' reference figures hold
    for the variant too (it re-simulates the same cells under the same draws). A variant does not run
    MJX on the shortcut cells, so their `mjx_stable_fraction` is dropped (None). Raises KeyError
    without that variant, or where it lacks a field or one of the default's groups."""
    variants = report.get("variants", {})
    if name not in variants:
        raise KeyError(f"variant {name!r} (the report has {sorted(variants) or 'none'})")
    variant = variants[name]
    fields = [field for field in ("overrides", "a_same_draws", "b_probability", "by_source", "mjx_seconds")
              if field not in variant]
    groups = sorted(set(report["by_source"]) - set(variant.get("by_source", {})))
    if fields or groups:
        lacking = ([f"field{'s' if len(fields) > 1 else ''} {', '.join(fields)}"] if fields else []) + (
            [f"results for the group{'s' if len(groups) > 1 else ''} {', '.join(groups)}"] if groups else [])
        raise KeyError(f"{' and '.join(lacking)} in variant {name!r}")
    by_source = {group: {"cells": scores["cells"], "reference_stable": scores["reference_stable"],
                         **variant["by_source"][group]} for group, scores in report["by_source"].items()}
    shortcut = {kind: {**scores, "mjx_stable_fraction": None} for kind, scores in report["shortcut_cells"].items()}
    kept = {key: value for key, value in report.items() if key not in ("variants", "e_local_reference", "d_masks")}
    return {**kept, "physics_config": {**report["physics_config"], **variant["overrides"]}, "shortcut_cells": shortcut,
            "a_same_draws": variant["a_same_draws"], "b_probability": variant["b_probability"],
            "by_source": by_source, "mjx_seconds": variant["mjx_seconds"], "pooled_variant": name}


def pool_main(paths: list[str], out: str | None) -> int:
    """`--pool`: reads the reports (`PATH:VARIANT`: that variant's), pools them, prints a summary, writes
    `out` (if given)."""
    reports = []
    for path in paths:
        file_name, variant = path, None
        if not os.path.exists(path) and ":" in path:
            file_name, _, variant = path.rpartition(":")
        try:
            with open(file_name) as file:
                report = json.load(file)
            reports.append(report if variant is None else as_variant(report, variant))
        except (OSError, ValueError) as error:
            raise SystemExit(f"--pool {path}: {error}") from None
        except KeyError as error:
            raise SystemExit(f"--pool {path}: no {error.args[0]}") from None
    try:
        pooled = pool_reports(reports, paths)
    except KeyError as error:
        raise SystemExit(f"--pool: a report lacks the field {error} (not a physics_agreement.py report?)") from None
    except ValueError as error:
        raise SystemExit(str(error)) from None
    pooled["intervals"] = intervals(pooled)
    b, c = pooled["b_probability"], pooled["c_noise_floor"]
    print(f"{pooled['samples']} samples pooled: {pooled['pairs']} pairs, {pooled['simulated_cells']} simulated cells, "
          f"{pooled['shortcut_cells_sampled']} shortcut cells ({pooled['shortcut_cells_agreeing_every_draw']} agreeing "
          f"on every draw)")
    print(f"(a) same draws {100 * pooled['a_same_draws']['all']:.2f} %; (b) mean |dP| {b['mean_abs_dp']:.4f} "
          f"(per sample {', '.join(f'{v:.4f}' for v in pooled['b_probability_per_sample'])}), confident "
          f"{b['confident_agreeing']} of {b['confident_cells']}; (c) C vs C mean |dP| {c['mean_abs_dp']:.4f}")
    ci = pooled["intervals"]
    print(f"95 % intervals: confident agreement {100 * ci['confident_agreement'][0]:.2f}-"
          f"{100 * ci['confident_agreement'][1]:.2f} % (Clopper-Pearson); mean |dP| over the samples' means "
          f"{ci['mean_abs_dp_over_samples'][0]:.4f}-{ci['mean_abs_dp_over_samples'][1]:.4f} (t)")
    for group, scores in pooled["by_source"].items():
        print(f"  {group:10s} {scores['cells']:4d} cells, mean |dP| {scores['mean_abs_dp']:.4f}, confident "
              f"{scores['confident_agreeing']} of {scores['confident_cells']}")
    if out:
        atomic_write_json(out, pooled)
    return 0


def check_arguments(args: argparse.Namespace) -> None:
    """Every flag of a sampling run in range, and the configs built, before any rollout or compilation."""
    num_boxes = EnvConfig().num_boxes
    for name, low, high in (("episodes", 1, None), ("cells", 1, None), ("shortcut_cells", 0, None),
                            ("workers", 1, None), ("seed", 0, 2**32 - 1)):  # a key reads a seed modulo 2**32
        value = getattr(args, name)
        if value < low or (high is not None and value > high):
            allowed = f">= {low}" if high is None else f"in {low}..{high}"
            raise SystemExit(f"--{name.replace('_', '-')} must be {allowed}, got {value}")
    outside = [level for level in args.fill_levels if not 0 <= level < num_boxes]
    if outside:  # a state with every box placed has no box left to label
        raise SystemExit(f"--fill-levels must be in 0..{num_boxes - 1} (boxes placed), got {outside}")
    for text in args.only or []:
        planner, _, level = text.partition("@")
        if planner not in PLANNERS or not level.isdigit() or int(level) not in args.fill_levels:
            raise SystemExit(f"--only {text!r}: PLANNER@FILL with a planner of {list(PLANNERS)} and a level of "
                             f"--fill-levels {args.fill_levels}")
    try:
        EnvConfig(buffer_size=args.buffer)
        physics.PhysicsConfig(max_free=args.max_free, max_static=args.max_static, num_draws=args.draws,
                              free_tiers=physics.default_tiers(args.max_free))
    except ValueError as error:
        raise SystemExit(f"--buffer / --max-free / --max-static / --draws: {error}") from None
    if args.out is not None and os.path.isdir(args.out):
        raise SystemExit(f"--out {args.out} is a folder: name a file")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=32, help="episodes per planner")
    parser.add_argument("--fill-levels", type=int, nargs="+", default=[5, 15, 30])
    parser.add_argument("--buffer", type=int, default=3)
    parser.add_argument("--cells", type=int, default=12, help="simulated cells sampled per pair")
    parser.add_argument("--shortcut-cells", type=int, default=2,
                        help="cells decided without simulating sampled per pair and kind (floor, solid, toppling)")
    parser.add_argument("--draws", type=int, default=16, help="K noise draws per cell")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--max-free", type=int, default=physics.PhysicsConfig.max_free)
    parser.add_argument("--max-static", type=int, default=physics.PhysicsConfig.max_static)
    parser.add_argument("--variant", action="append", default=[], metavar="NAME:FIELD=VALUE,...",
                        help="an extra MJX configuration scored against the same reference draws (repeatable)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", nargs="+", default=None, metavar="PLANNER@FILL",
                        help="simulate only the sampled cells of these groups (dbl@30, ...): the same cells as the "
                             "whole sample, each one's probabilities in the report; not for --pool")
    parser.add_argument("--local-reference", action="store_true",
                        help="(e): C on MJX's own scenes too (the same free and fixed boxes, the same draws), "
                             "to split MJX vs the reference into the engines' part and the local scene's")
    parser.add_argument("--out", default=None)
    parser.add_argument("--pool", nargs="+", default=None, metavar="REPORT[:VARIANT]",
                        help="pool these reports (disjoint samples; with :VARIANT, that variant's results) into "
                             "--out; runs no physics")
    args = parser.parse_args(argv)
    if args.pool is not None:
        given = [name for name, value in vars(args).items() if name not in ("pool", "out")
                 and value != parser.get_default(name)]
        if given:
            raise SystemExit(f"--pool runs no physics: drop {', '.join('--' + n.replace('_', '-') for n in given)}")
        return pool_main(args.pool, args.out)
    check_arguments(args)
    config = physics.PhysicsConfig(max_free=args.max_free, max_static=args.max_static, num_draws=args.draws,
                                   free_tiers=physics.default_tiers(args.max_free),
                                   skip_floor=True)
    variant_configs = {}  # the base config with each variant's overrides, checked before any physics runs
    for text in args.variant:
        name, overrides = parse_variant(text)
        try:
            variant_configs[name] = (overrides, dataclasses.replace(config, **overrides))
        except (TypeError, ValueError) as error:
            raise SystemExit(f"--variant {text!r}: {error}") from None

    device = jax.devices()[0]
    env_config = EnvConfig(buffer_size=args.buffer)
    params = physics.PhysicsParams()
    states, sources, dims, masses = sample_pairs(args.seed, args.episodes, tuple(args.fill_levels), env_config)
    num_pairs = len(sources)
    labeller = physics.Labeller(env_config, config, params)
    plan = labeller.plan(states, dims)
    features = jax.jit(jax.vmap(lambda h, d: geometry.placement_features(h, d, env_config)))(states.heightmap, dims)
    support = np.asarray(jax.vmap(geometry.support_rule)(features, dims))
    com = np.asarray(features.com_inside & features.geometric)
    slack = np.asarray(features.com_slack)

    # Sample cells: simulated ones, and each kind decided without simulating.
    rng = np.random.default_rng(args.seed)
    simulate = np.asarray(plan.simulate)
    feasible = np.asarray(features.geometric)
    decided = np.asarray(plan.decided)
    on_floor = np.asarray(plan.resting_height == 0)
    kinds = {  # (P, L, W) bool per kind; "simulated" first
        "simulated": simulate,
        "floor": feasible & ~simulate & (decided > 0) & on_floor,
        "solid": feasible & ~simulate & (decided > 0) & ~on_floor,
        "toppling": feasible & ~simulate & (decided == 0),
    }
    pair_list, cell_list, kind_list, weight_list = [], [], [], []
    for p in range(num_pairs):
        for kind, mask in kinds.items():
            xs, ys = np.nonzero(mask[p])
            count = args.cells if kind == "simulated" else args.shortcut_cells
            pick = rng.choice(len(xs), size=min(count, len(xs)), replace=False) if len(xs) else []
            for i in pick:
                pair_list.append(p)
                cell_list.append(xs[i] * env_config.pallet_width + ys[i])
                kind_list.append(kind)
                weight_list.append(len(xs) / len(pick))  # the pair's cells of this kind each sampled cell stands for
    pair = np.asarray(pair_list, np.int32)
    weight = np.asarray(weight_list, np.float64)
    cell = np.asarray(cell_list, np.int32)
    kind = np.asarray(kind_list)
    if args.only:  # the same sample, cut down to these groups after sampling (the cells kept are those
        # the whole run simulates), for a closer look at one group under `--variant`s
        groups = np.asarray([f"{sources[p][0]}@{sources[p][1]}" for p in pair], dtype=object)
        keep = np.isin(groups, args.only)
        if not keep.any():
            raise SystemExit(f"--only {' '.join(args.only)}: no sampled cell is in these groups "
                             f"(there are {', '.join(sorted(set(groups)))})")
        pair, weight, cell, kind = pair[keep], weight[keep], cell[keep], kind[keep]
    is_shortcut = kind != "simulated"
    x, y = cell // env_config.pallet_width, cell % env_config.pallet_width
    decided_fraction = {name: float(mask.sum() / max(1, feasible.sum())) for name, mask in kinds.items()}
    print(f"{num_pairs} (state, box) pairs, {len(pair)} cells ({is_shortcut.sum()} decided without simulating), "
          f"K={args.draws}; of all feasible cells: " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in decided_fraction.items()),
          flush=True)

    # MJX on every sampled cell (shortcut cells too, to check the shortcuts against MJX as well).
    run_key, fresh_key = draw_keys(args.seed)
    start = time.perf_counter()
    mjx_stable = labeller.rollout_cells(run_key, states, dims, masses, pair, cell)  # (M, K)
    mjx_seconds = time.perf_counter() - start
    variants = {}
    for name, (overrides, variant_config) in variant_configs.items():
        variant_labeller = physics.Labeller(env_config, variant_config, params)
        start = time.perf_counter()
        stable = variant_labeller.rollout_cells(run_key, states, dims, masses, pair, cell)
        variants[name] = (overrides, stable, time.perf_counter() - start)

    # C reference, same draws and fresh draws, one task per pair.
    host_states = jax.tree.map(np.asarray, states.replace(key=jax.random.key_data(states.key)))
    draws_same = jax.vmap(lambda p, c: physics.cell_noise(run_key, p, c, args.draws, params))(pair, cell)
    draws_fresh = jax.vmap(lambda p, c: physics.cell_noise(fresh_key, p, c, args.draws, params))(pair, cell)
    tasks = []
    for noise in (draws_same, draws_fresh):
        noise = [np.asarray(v) for v in noise]
        for p in np.unique(pair):
            rows = np.nonzero(pair == p)[0]
            state = jax.tree.map(lambda leaf: leaf[p], host_states)
            tasks.append((state, np.asarray(dims[p]), float(masses[p]), np.stack([x[rows], y[rows]], -1),
                          physics.Noise(*(v[rows] for v in noise)), env_config, config))
    start = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        results = pool.map(_reference_task, tasks, chunksize=1)
    reference_seconds = time.perf_counter() - start
    half = len(tasks) // 2
    ref_same = np.zeros_like(mjx_stable)
    ref_fresh = np.zeros_like(mjx_stable)
    for target, chunk in ((ref_same, results[:half]), (ref_fresh, results[half:])):
        for p, stable in zip(np.unique(pair), chunk):
            target[pair == p] = stable

    knife = np.abs(slack[pair, x, y]) < 1e-4
    sim = ~is_shortcut
    local_same, local_seconds = None, None
    if args.local_reference:  # (e) C on the simulated cells' MJX scenes, one task per cell (K rollouts)
        rows = np.nonzero(sim)[0]
        start = time.perf_counter()
        local_same = np.zeros_like(mjx_stable)
        local_same[rows] = local_reference(run_key, states, dims, masses, pair[rows], cell[rows], env_config,
                                           config, params, args.workers)
        local_seconds = time.perf_counter() - start
    p_mjx, p_ref, p_fresh = mjx_stable.mean(1), ref_same.mean(1), ref_fresh.mean(1)
    report = {
        "device": device.device_kind, "jax": jax.__version__, "physics_config": dataclasses.asdict(config),
        "env_config": dataclasses.asdict(env_config), "args": vars(args), "pairs": num_pairs, "cells": int(len(pair)),
        "shortcut_cells_sampled": int(is_shortcut.sum()), "draws": args.draws, "mjx_seconds": mjx_seconds,
        "reference_seconds": reference_seconds, "reference_workers": args.workers,
        "knife_edge_fraction": float(knife[sim].mean()),
        "a_same_draws": {
            "all": float(np.mean(mjx_stable[sim] == ref_same[sim])),
            "off_knife_edge": float(np.mean(mjx_stable[sim & ~knife] == ref_same[sim & ~knife])),
            "on_knife_edge": float(np.mean(mjx_stable[sim & knife] == ref_same[sim & knife])) if (sim & knife).any() else None,
        },
        "b_probability": probability_agreement(p_mjx[sim], p_ref[sim]),
        "c_noise_floor": {
            "per_draw_agreement": float(np.mean(ref_fresh[sim] == ref_same[sim])),
            **probability_agreement(p_fresh[sim], p_ref[sim]),
        },
        "decided_fraction_of_feasible": decided_fraction,
        "shortcut_cells": {  # label 1 (floor, solid) or 0 (toppling) without simulating
            name: {"cells": int(rows.sum()), "label": 0.0 if name == "toppling" else 1.0,
                   "reference_stable_fraction": float(p_ref[rows].mean()) if rows.any() else None,
                   "mean_abs_dp": float(np.mean(np.abs(p_ref[rows] - (0.0 if name == "toppling" else 1.0))))
                   if rows.any() else None,
                   "reference_agrees_all_draws": float(np.mean(ref_same[rows].all(1) if name != "toppling"
                                                               else ~ref_same[rows].any(1))) if rows.any() else None,
                   "mjx_stable_fraction": float(p_mjx[rows].mean()) if rows.any() else None}
            for name, rows in ((k, kind == k) for k in ("floor", "solid", "toppling"))
        },
        "variants": {},
        "d_masks": {},
        "by_source": {},
    }
    if local_same is not None:
        p_local = local_same.mean(1)
        report["e_local_reference"] = {
            "seconds": local_seconds,
            "mjx_vs_local": {"per_draw_agreement": float(np.mean(mjx_stable[sim] == local_same[sim])),
                             **probability_agreement(p_mjx[sim], p_local[sim])},
            "local_vs_reference": {"per_draw_agreement": float(np.mean(local_same[sim] == ref_same[sim])),
                                   **probability_agreement(p_local[sim], p_ref[sim])},
        }
    # (d): all sampled cells; 'labeller' is what Labeller.label returns (shortcut cells 1). The cells
    # are a stratified sample (per pair, `--cells` simulated and `--shortcut-cells` of each shortcut
    # kind): "vs_denoised" counts each sampled cell once, "vs_denoised_weighted" weights it by the
    # pair's cells of its kind it stands for, which scores the masks on every feasible cell.
    truth_denoised = p_ref >= 0.5
    truth_single = ref_same[:, 0]
    # MJX's draw 0 has the noise of the reference's draw 0, one of the draws the denoised truth is
    # made of: as a stand-in for a single-draw label it is scored against the other K - 1 (the fresh
    # C draw shares none). The MJX and labeller K-draw rows share all K draws with the truth on
    # purpose: they measure MJX against C on the same noise, not a label against fresh noise.
    truth_other_draws = ref_same[:, 1:].mean(1) >= 0.5 if args.draws > 1 else truth_denoised
    for name, predicted in (("support_rule", support[pair, x, y]), ("com_rule", com[pair, x, y]),
                            ("labeller_denoised", np.where(is_shortcut, decided[pair, x, y] >= 0.5, p_mjx >= 0.5)),
                            ("mjx_denoised", p_mjx >= 0.5), ("mjx_single_draw", mjx_stable[:, 0]),
                            ("reference_fresh_single_draw", ref_fresh[:, 0])):
        truth = truth_other_draws if name == "mjx_single_draw" else truth_denoised
        report["d_masks"][name] = {"vs_denoised": classification(predicted, truth),
                                   "vs_denoised_weighted": classification(predicted, truth, weight),
                                   "vs_single_draw": classification(predicted, truth_single)}
    report["d_masks_truth"] = {"mjx_single_draw": "reference draws 1..K-1 (draw 0 shares its noise)",
                               "others": "reference draws 0..K-1"}
    for name, (overrides, stable, seconds) in variants.items():
        p_variant = stable.mean(1)
        report["variants"][name] = {
            "overrides": overrides, "mjx_seconds": seconds,
            "a_same_draws": {
                "all": float(np.mean(stable[sim] == ref_same[sim])),
                "off_knife_edge": float(np.mean(stable[sim & ~knife] == ref_same[sim & ~knife])),
                "on_knife_edge": float(np.mean(stable[sim & knife] == ref_same[sim & knife])) if (sim & knife).any() else None,
            },
            "b_probability": probability_agreement(p_variant[sim], p_ref[sim]),
            "vs_default_mjx_per_draw": float(np.mean(stable[sim] == mjx_stable[sim])),
            "vs_default_mjx_per_draw_all_cells": float(np.mean(stable == mjx_stable)),
            "rollouts_compared": int(stable.size),
        }
    source_name = np.asarray([sources[p][0] for p in pair])
    source_fill = np.asarray([sources[p][1] for p in pair])
    for name in PLANNERS:
        for level in args.fill_levels:
            rows = sim & (source_name == name) & (source_fill == level)
            if rows.any():
                group = f"{name}@{level}"
                report["by_source"][group] = {
                    "cells": int(rows.sum()), "reference_stable": float(p_ref[rows].mean()),
                    **probability_agreement(p_mjx[rows], p_ref[rows])}
                if local_same is not None:  # (e) by group: the engines' part, the local scene's part
                    report["by_source"][group]["mean_abs_dp_mjx_vs_local"] = float(
                        np.mean(np.abs(p_mjx[rows] - local_same[rows].mean(1))))
                    report["by_source"][group]["mean_abs_dp_local_vs_reference"] = float(
                        np.mean(np.abs(local_same[rows].mean(1) - p_ref[rows])))
                for variant, (_, stable, _) in variants.items():
                    report["variants"][variant].setdefault("by_source", {})[group] = probability_agreement(
                        stable[rows].mean(1), p_ref[rows])
    print(f"device {device.device_kind}: MJX {mjx_seconds:.1f} s, C reference ({args.workers} workers) "
          f"{reference_seconds:.1f} s")
    print(f"(a) same draws: {100 * report['a_same_draws']['all']:.2f} % agree; off knife edge "
          f"{100 * report['a_same_draws']['off_knife_edge']:.2f} %; on it "
          f"{report['a_same_draws']['on_knife_edge']}")
    print(f"(b) mean |dP| {report['b_probability']['mean_abs_dp']:.4f}; confident-cell agreement "
          f"{report['b_probability']['confident_agreement']}")
    print(f"(c) C vs C fresh draws: per draw {100 * report['c_noise_floor']['per_draw_agreement']:.2f} %, "
          f"mean |dP| {report['c_noise_floor']['mean_abs_dp']:.4f}")
    for name, scores in report["d_masks"].items():
        d, w = scores["vs_denoised"], scores["vs_denoised_weighted"]
        print(f"(d) {name:28s} IoU {d['iou']:.3f} precision {d['precision']:.3f} recall {d['recall']:.3f} "
              f"false-stable {d['false_stable_rate']:.3f}; weighted to every feasible cell: IoU {w['iou']:.3f} "
              f"false-stable {w['false_stable_rate']:.3f}")
    for name, shortcut_report in report["shortcut_cells"].items():
        print(f"shortcut {name}: {shortcut_report}")
    if local_same is not None:
        e = report["e_local_reference"]
        print(f"(e) C on MJX's scenes ({e['seconds']:.0f} s): vs MJX mean |dP| {e['mjx_vs_local']['mean_abs_dp']:.4f} "
              f"({100 * e['mjx_vs_local']['per_draw_agreement']:.2f} % of draws), vs the all-free reference "
              f"{e['local_vs_reference']['mean_abs_dp']:.4f} ({100 * e['local_vs_reference']['per_draw_agreement']:.2f} %)")
    for name, variant in report["variants"].items():
        print(f"variant {name} {variant['overrides']}: MJX {variant['mjx_seconds']:.1f} s (default "
              f"{mjx_seconds:.1f} s); same draws off knife edge {100 * variant['a_same_draws']['off_knife_edge']:.2f} %, "
              f"on it {variant['a_same_draws']['on_knife_edge']}; mean |dP| {variant['b_probability']['mean_abs_dp']:.4f}; "
              f"confident {variant['b_probability']['confident_agreement']}")
    def cell_record(i: int) -> dict:  # one sampled cell's probabilities, for a look at where MJX and C part
        return {"pair": int(pair[i]), "group": f"{sources[pair[i]][0]}@{sources[pair[i]][1]}", "x": int(x[i]),
                "y": int(y[i]), "kind": str(kind[i]), "box": [int(v) for v in np.asarray(dims[pair[i]])],
                "com_slack": float(slack[pair[i], x[i], y[i]]), "p_reference": float(p_ref[i]),
                "p_reference_fresh": float(p_fresh[i]), "p_mjx": float(p_mjx[i]),
                **({} if local_same is None else {"p_local_reference": float(local_same[i].mean())}),
                **{f"p_{name}": float(stable[i].mean()) for name, (_, stable, _) in variants.items()}}

    # (b)'s misses, whatever the sample's size: the simulated cells where the reference is confident and
    # MJX's probability is on the other side of 1/2 (`probability_agreement`)
    missed = sim & confident(p_ref) & ((p_mjx >= 0.5) != (p_ref >= 0.5))
    report["confident_misses"] = [cell_record(i) for i in np.nonzero(missed)[0]]
    for miss in report["confident_misses"]:
        print(f"  confident miss: {miss}")
    if args.only:  # few cells: each one's probabilities
        report["cells_compared"] = [cell_record(i) for i in range(len(pair))]
        parted = [c for c in report["cells_compared"] if abs(c["p_mjx"] - c["p_reference"]) > 0.1]
        for c in parted:
            print(f"  |dP| > 0.1: {c}")
    if args.out:
        atomic_write_json(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
