"""What the boxes' masses are worth to a mask: cells labelled again at their own masses and at others.

A label is the stability probability of a placement at the sample's own box masses (one draw of
EnvParams' uniform range per box), but the paper's network sees only the heightmap and the box's
dimensions: the best it can learn is the probability averaged over the masses it cannot see. On
`--cells` simulated cells drawn at random from a dataset (cells decided analytically do not depend on
the masses), this labels each cell again three ways, all with K draws:
  * fresh: K new noise draws at the stored masses (the reference every row is scored against);
  * mass-blind: `--mass-sets` S fresh draws of every box's mass (the placed boxes' and the new one's,
    uniform in --mass-range), K / S noise draws each: the probability a mass-blind mask should learn;
and scores against the fresh labels' denoised class (probability >= 0.5):
  * stored: the dataset's own labels (the same masses, other draws): what a mask that knows the
    masses and the true probability would score, less the noise of K draws;
  * mass-blind: the same less what the masses tell;
  * the support and centre-of-mass rules, and each `--run`'s learned mask (plain, and averaged over
    the pallet's symmetries with `--symmetries`).
With the dataset's K equal to --draws, the stored and mass-blind rows carry the same draw noise, so
their gap is what the masses are worth on these cells. Reported over all cells and per source policy:
IoU of the stable class, agreement, false-stable rate, and mean |P - P_fresh| for the probabilities.

    python experiments/mass_blind.py --data experiments/results/mask_h100b/eval_c --cells 3000 \\
        --engine c --run runs/more13 runs/mass13 --symmetries --out experiments/results/mass_blind.json
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # mask_iou, run as a script or loaded by path

import mask_iou  # noqa: E402

from palletjax import cli, dataset, mask_model  # noqa: E402
from palletjax.io import atomic_write_json  # noqa: E402
from palletjax.physics import recorded_configs  # noqa: E402
from palletjax.types import EnvParams  # noqa: E402


def folder_configs(store: dataset.Dataset, draws: int, refuse_judged: bool = True):
    """The one (EnvConfig, PhysicsConfig at K = draws) every shard of `store` records; else SystemExit.

    Fresh masses are the right mass-blind target only where the visited states do not depend on the
    masses: shards whose states a physics judge chose (meta 'stability' "physics") are refused unless
    `refuse_judged` is False (for an experiment that keeps the stored masses)."""
    if not store.shards:
        raise SystemExit(f"--data {store.path} holds no samples")
    try:
        configs = {recorded_configs(entry.get("meta", {}), f"shard {entry['file']} of {store.path}", draws)
                   for entry in store.shards}
    except ValueError as error:
        raise SystemExit(f"--data: {error}") from None
    if len(configs) != 1:
        raise SystemExit(f"--data {store.path}: its shards record {len(configs)} different env / physics configs; "
                         "give a folder collected with one")
    judged = [entry["file"] for entry in store.shards if entry.get("meta", {}).get("stability") == "physics"]
    if judged and refuse_judged:
        raise SystemExit(f"--data {store.path}: shard {judged[0]} visited states under the physics judge, which "
                         "depend on the masses; fresh masses would not be the mass-blind target there")
    return configs.pop()


def checked_store(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dataset.Dataset:
    """The dataset of --data, once it and the --engine flags are checked (parser.error otherwise)."""
    if not os.path.exists(os.path.join(args.data, dataset.INDEX_NAME)):
        parser.error(f"--data {args.data}: not a dataset (no {dataset.INDEX_NAME})")
    try:
        cli._check_engine(args)
    except ValueError as error:
        parser.error(str(error))
    return dataset.Dataset(args.data)


def load_runs(runs: list[str], samples: dataset.Samples, height_limit: int) -> dict[str, tuple]:
    """{name: (model, params)} of each run, checked against the samples before any physics."""
    loaded = {}
    for run in runs:
        try:
            model, params, _ = mask_model.load_trained(run)
        except Exception as error:  # no checkpoint, a damaged one: said before 6 minutes of rollouts
            raise SystemExit(f"--run {run}: no train-mask checkpoint there ({type(error).__name__}: {error})") from None
        mask_iou.check_model_fits(model, samples, height_limit, f"--run {run}")
        loaded[os.path.basename(os.path.normpath(run))] = (model, params)
    if len(loaded) != len(runs):
        raise SystemExit(f"--run: two runs share a folder name ({runs}); the report names each by it")
    return loaded


def choose_cells(samples: dataset.Samples, count: int, seed: int) -> tuple[np.ndarray, ...]:
    """(sample, x, y) of `count` simulated geometric cells drawn without replacement (all if fewer)."""
    where = np.argwhere(samples.simulated & samples.geometric)
    if not len(where):
        raise SystemExit("the samples have no simulated cells")
    picked = np.random.default_rng(seed).choice(len(where), min(count, len(where)), replace=False)
    return tuple(where[np.sort(picked)].T)


def relabel_cells(labeller, key: jax.Array, states, samples: dataset.Samples, cells, masses=None) -> np.ndarray:
    """(C,) stable fraction of each chosen cell over the labeller's draws; `masses` (placed (M, B), box
    (M,)) in place of the stored ones."""
    sample, x, y = cells
    placed, box = (samples.placed_masses, samples.box_mass) if masses is None else masses
    states = states.replace(placed_masses=jnp.asarray(placed, jnp.float32))
    flat = x * samples.grid[1] + y
    return labeller.rollout_cells(key, states, samples.box_dims, np.asarray(box, np.float32), sample, flat).mean(axis=1)


def scores(predicted: np.ndarray, probability: np.ndarray | None, fresh: np.ndarray) -> dict:
    """Denoised-class scores of a boolean mask against the fresh probabilities; mean |dP| if a probability."""
    truth = fresh >= 0.5
    scored = mask_iou.classification(predicted, truth, np.ones(truth.shape, bool))
    result = {"iou": scored["iou"], "agreement": float(np.mean(predicted == truth)),
              "false_stable_rate": scored["false_stable_rate"], "cells": scored["cells"]}
    if probability is not None:
        result["mean_abs_dp"] = float(np.mean(np.abs(probability - fresh)))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="a dataset folder (its shards record the configs)")
    parser.add_argument("--cells", type=int, default=3000, help="simulated cells drawn at random")
    parser.add_argument("--draws", type=int, default=16, help="K of the fresh and the mass-blind labels")
    parser.add_argument("--mass-sets", type=int, default=4, help="S mass draws of the mass-blind labels (divides K)")
    defaults = EnvParams()
    parser.add_argument("--mass-range", type=float, nargs=2, default=(float(defaults.box_mass_min),
                                                                      float(defaults.box_mass_max)),
                        metavar=("MIN", "MAX"), help="kg, the uniform range the masses are drawn from")
    parser.add_argument("--run", nargs="*", default=[], help="train-mask runs to score on the same cells")
    parser.add_argument("--symmetries", action="store_true", help="score the runs averaged over the symmetries too")
    parser.add_argument("--seed", type=int, default=0, help="chooses the cells, the masses and the draws")
    parser.add_argument("--out", required=True, help="JSON")
    cli._add_engine_arguments(parser)
    args = parser.parse_args(argv)
    for name, low in (("cells", 1), ("draws", 1), ("mass_sets", 1)):
        if getattr(args, name) < low:
            parser.error(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(args, name)}")
    if args.draws % args.mass_sets:
        parser.error(f"--mass-sets must divide --draws, got {args.mass_sets} and {args.draws}")
    low, high = args.mass_range
    try:
        EnvParams(box_mass_min=low, box_mass_max=high).validate()
    except ValueError as error:
        parser.error(f"--mass-range: {error}")
    store = checked_store(parser, args)
    env_config, physics_config = folder_configs(store, args.draws)
    samples = store.load()
    runs = load_runs(args.run, samples, env_config.height_limit)
    outside = np.sum((samples.box_mass < low) | (samples.box_mass > high))
    if outside:
        print(f"note: {outside} stored box masses lie outside --mass-range {low} {high} kg: the fresh masses are "
              "drawn from another range than the data's", file=sys.stderr)
    stored_draws = sorted(set(samples.num_draws.tolist()))
    if stored_draws != [args.draws]:
        print(f"note: the stored labels have K = {stored_draws}, the fresh ones {args.draws}: the stored row "
              "carries other draw noise than the mass-blind one", file=sys.stderr)
    cells = choose_cells(samples, args.cells, args.seed)
    sample, x, y = cells
    states = dataset.states_from_samples(samples, env_config)
    key = jax.random.fold_in(jax.random.key(args.seed), 0x3A55)  # draws no collection or relabel repeats
    rng = np.random.default_rng([args.seed, 1])
    started = time.perf_counter()
    labeller = cli._make_labeller(args, env_config, physics_config)
    try:
        fresh = relabel_cells(labeller, jax.random.fold_in(key, 0), states, samples, cells)
        print(f"fresh labels at the stored masses: {len(sample)} cells in {time.perf_counter() - started:.0f} s")
    finally:
        labeller.close()  # C MuJoCo's worker processes; nothing for MJX
    per_set = dataclasses.replace(physics_config, num_draws=args.draws // args.mass_sets)
    labeller = cli._make_labeller(args, env_config, per_set)
    blind = []
    try:
        for index in range(args.mass_sets):
            masses = (rng.uniform(low, high, samples.placed_masses.shape), rng.uniform(low, high, len(samples)))
            blind.append(relabel_cells(labeller, jax.random.fold_in(key, 1 + index), states, samples, cells, masses))
            print(f"mass set {index + 1}/{args.mass_sets}: {time.perf_counter() - started:.0f} s")
    finally:
        labeller.close()  # C MuJoCo's worker processes; nothing for MJX
    blind = np.mean(blind, axis=0)
    seconds = time.perf_counter() - started

    stored = samples.probability[cells]
    rows = {"stored": (stored >= 0.5, stored), "mass_blind": (blind >= 0.5, blind)}
    analytic = mask_iou.analytic_masks(samples, env_config.height_limit)
    rows.update({name: (mask[cells], None) for name, mask in analytic.items()})
    for name, (model, params) in runs.items():
        for symmetric in (False, True) if args.symmetries else (False,):
            learned = mask_iou.learned_probability(model, params, samples, symmetric=symmetric)[cells]
            rows[f"{name}{'_symmetric' if symmetric else ''}"] = (learned >= 0.5, learned)
    groups = {"all": np.ones(len(sample), bool)} | {
        str(source): samples.source[sample] == source for source in sorted(set(samples.source[sample].tolist()))}
    table = {group: {name: scores(mask[chosen], None if p is None else p[chosen], fresh[chosen])
                     for name, (mask, p) in rows.items()} for group, chosen in groups.items()}
    report = {"data": os.path.abspath(args.data), "cells": int(len(sample)), "draws": args.draws,
              "stored_draws": stored_draws, "mass_sets": args.mass_sets, "mass_range": [low, high],
              "seed": args.seed, "engine": args.engine, "device": cli._engine_device(args),
              "rollouts": int(len(sample) * args.draws * 2), "seconds": seconds,
              "runs": [os.path.abspath(run) for run in args.run], "table": table,
              "fresh_stable_fraction": float(np.mean(fresh >= 0.5))}
    atomic_write_json(args.out, report)
    print(f"{len(sample)} simulated cells, K = {args.draws}, scored against fresh labels at the stored masses:")
    print(f"{'':24s} {'IoU':>7s} {'agree':>7s} {'false-st':>9s} {'|dP|':>7s}")
    for name, m in table["all"].items():
        dp = f"{m['mean_abs_dp']:7.4f}" if "mean_abs_dp" in m else f"{'':7s}"
        print(f"{name:24s} {m['iou']:7.4f} {m['agreement']:7.4f} {m['false_stable_rate']:9.4f} {dp}")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
