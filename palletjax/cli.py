"""The `palletjax` console script: one command, one subcommand per job."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time


SEED_RANGE = (0, 2**32 - 1)  # jax.random.key reads a seed modulo 2**32: larger ones would repeat smaller ones
INT32_RANGE = (0, 2**31 - 1)  # stored per sample as int32


def _check_ranges(args: argparse.Namespace, ranges: dict[str, tuple[int, int | None]]) -> None:
    """Raises ValueError naming the first flag outside its inclusive (low, high) range (high None: unbounded)."""
    for name, (low, high) in ranges.items():
        value = getattr(args, name)
        if value < low or (high is not None and value > high):
            allowed = f">= {low}" if high is None else f"in {low}..{high}"
            raise ValueError(f"--{name.replace('_', '-')} must be {allowed}, got {value}")


def _check_folder(flag: str, path: str) -> None:
    """A folder flag (a dataset or run written into): absent, or a folder, not a file (raised before any work)."""
    import os

    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"{flag} {path} exists and is not a folder")


def _check_file(flag: str, path: str | None) -> None:
    """A report flag (a file written at the end): not a folder, and under a folder that is, or can be made,
    writable, so a long run does not fail at its last step."""
    import os

    if path is None:
        return
    if os.path.isdir(path):
        raise ValueError(f"{flag} {path} is a folder: name a file")
    parent = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(parent):  # atomic writes make the missing folders
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent) or not os.access(parent, os.W_OK):
        raise ValueError(f"{flag} {path}: {parent} is not a writable folder")


def _check_engine(args: argparse.Namespace) -> None:
    """--engine's own flags: --workers for C MuJoCo, --devices for MJX (raised before any physics)."""
    if args.workers is not None:
        _check_ranges(args, {"workers": (1, 1024)})
    if args.engine == "mjx" and args.workers is not None:
        raise ValueError("--workers is for --engine c (the C MuJoCo processes); MJX shards over --devices")
    if args.engine == "c" and args.devices is not None:
        raise ValueError("--devices is for --engine mjx; C MuJoCo runs on --workers processes")
    if args.devices is not None:
        import jax

        _check_ranges(args, {"devices": (1, len(jax.devices()))})  # the accelerators visible


def _check_distributed(args: argparse.Namespace) -> None:
    """collect's multi-host flags: only with --distributed, and --num-processes with --process-id in range."""
    given = [f"--{name.replace('_', '-')}" for name in ("coordinator", "num_processes", "process_id")
             if getattr(args, name) is not None]
    if given and not args.distributed:
        raise ValueError(f"{', '.join(given)}: only with --distributed (one process per host)")
    if args.distributed and args.devices is not None:  # counting devices would start JAX before initialize()
        raise ValueError("--devices: not with --distributed, which labels on every device of every host")
    if (args.num_processes is None) != (args.process_id is None):
        raise ValueError("--num-processes and --process-id go together (each host its own id in "
                         "0..num-processes - 1); leave both out under SLURM or Open MPI")
    if args.num_processes is not None:
        _check_ranges(args, {"num_processes": (1, None), "process_id": (0, args.num_processes - 1)})


def _engine_workers(args: argparse.Namespace) -> int:
    """--engine c's processes: --workers, or every CPU core this process may use."""
    from palletjax.physics import usable_cores

    return args.workers or usable_cores()


def _devices(stored: str | None, added: str) -> str:
    """The devices of pooled draws, each named once, joined with ' + '."""
    known = stored.split(" + ") if stored else []
    return " + ".join(known + [added] * (added not in known))


def _pooled(stored: str, added: str) -> str:
    """What labels pooled from draws of `stored` and `added` were made by: 'mjx', 'c', or both joined
    with '+' in a fixed order ('mjx+c'); either side may itself be such a join."""
    parts = set(stored.split("+")) | set(added.split("+"))
    return "+".join(sorted(parts, key=lambda part: (part != "mjx", part)))


def _engine_device(args: argparse.Namespace) -> str:
    """What --engine labels on, in words (recorded with the labels)."""
    if args.engine == "mjx":
        import jax

        return jax.devices()[0].device_kind
    workers = _engine_workers(args)
    return f"cpu: C MuJoCo, {workers} process{'es' if workers > 1 else ''}"


def _make_labeller(args: argparse.Namespace, env_config, physics_config):
    """The labeller of --engine: MJX on --devices, or C MuJoCo on --workers processes."""
    from palletjax.physics import CLabeller, Labeller

    if args.engine == "mjx":
        return Labeller(env_config, physics_config, devices=args.devices)
    return CLabeller(env_config, physics_config, workers=_engine_workers(args))


def _add_engine_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--engine", choices=["mjx", "c"], default="mjx",
                        help="mjx: MJX on the accelerator (default); c: C MuJoCo on CPU processes, the same "
                             "scenes, draws and statics (physics.CLabeller), for machines without one")
    parser.add_argument("--devices", type=int, default=None,
                        help="--engine mjx: accelerators to shard the labelling over (default: all visible)")
    parser.add_argument("--workers", type=int, default=None,
                        help="--engine c: processes running C MuJoCo (default: every CPU core this process may use)")


def _add_env_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--buffer", type=int, default=1, help="buffer size N, 1..5 (default 1)")
    parser.add_argument("--pallet", type=int, nargs=3, default=(25, 25, 25), metavar=("L", "W", "H"),
                        help="pallet length, width and height limit in inches (default 25 25 25)")
    parser.add_argument("--box-counts", type=int, nargs="+", default=None,
                        help="boxes of each of the 5 paper sizes (default 16 each)")


def _env_config(args: argparse.Namespace):
    from palletjax.types import PAPER_BOX_COUNTS, EnvConfig

    counts = tuple(args.box_counts) if args.box_counts is not None else PAPER_BOX_COUNTS
    length, width, height = args.pallet
    return EnvConfig(pallet_length=length, pallet_width=width, height_limit=height,
                     box_counts=counts, buffer_size=args.buffer)


def evaluate(args: argparse.Namespace) -> int:
    """Run a planner for a number of episodes and report utilisation."""
    _check_ranges(args, {"episodes": (1, None), "batch": (1, None), "seed": SEED_RANGE})
    _check_file("--json", args.json)
    _check_file("--render", args.render)
    config = _env_config(args)  # validates before anything is traced

    import jax
    import numpy as np
    from tqdm import tqdm

    from palletjax.env import Palletization
    from palletjax.heuristics import make_planner
    from palletjax.io import atomic_write_json
    from palletjax.rollout import make_run_episodes

    env = Palletization(config, stability=args.stability)
    planner = make_planner(args.planner, config, mask=args.mask)
    run = make_run_episodes(env, planner)
    keys = jax.random.split(jax.random.key(args.seed), args.episodes)
    utilisation, placed, first_state = [], [], None
    start = time.perf_counter()
    with tqdm(total=args.episodes, desc=f"evaluate {args.planner}", unit="episode") as bar:
        for begin in range(0, args.episodes, args.batch):
            result = run(keys[begin : begin + args.batch])
            utilisation.extend(np.asarray(result.utilisation).tolist())
            placed.extend(np.asarray(result.num_placed).tolist())
            if first_state is None:
                first_state = jax.tree.map(lambda leaf: leaf[0], result.final_state)
            bar.update(len(result.utilisation))
    elapsed = time.perf_counter() - start
    util, boxes = np.asarray(utilisation), np.asarray(placed)
    summary = {
        "utilisation": {"mean": float(util.mean()), "std": float(util.std()), "min": float(util.min()),
                        "max": float(util.max())},
        "boxes_placed": {"mean": float(boxes.mean()), "std": float(boxes.std()), "min": int(boxes.min()),
                         "max": int(boxes.max())},
    }
    print(f"planner={args.planner} N={config.buffer_size} mask={args.mask} stability={args.stability} "
          f"episodes={args.episodes} seed={args.seed}")
    for name, stats in summary.items():
        scale = 100.0 if name == "utilisation" else 1.0
        unit = " %" if name == "utilisation" else ""
        print(f"  {name:13s} mean {scale * stats['mean']:6.2f}{unit}  std {scale * stats['std']:5.2f}  "
              f"min {scale * stats['min']:6.2f}  max {scale * stats['max']:6.2f}")
    if args.json:
        atomic_write_json(args.json, {
            **summary,
            "per_episode": {"utilisation": utilisation, "boxes_placed": placed},
            "planner": args.planner, "mask": args.mask, "stability": args.stability,
            "episodes": args.episodes, "seed": args.seed, "batch": args.batch, "config": dataclasses.asdict(config),
            "params": {name: float(value) for name, value in dataclasses.asdict(env.params).items()},
            "device": jax.devices()[0].device_kind, "seconds": elapsed,
        })
        print(f"  report written to {args.json}")
    if args.render:
        from palletjax.viz import render_pallet

        render_pallet(first_state, config, args.render,
                      title=f"{args.planner}, N={config.buffer_size}, episode 0: "
                            f"{int(first_state.num_placed)} boxes, {100 * utilisation[0]:.1f} %")
        print(f"  episode 0 drawn to {args.render}")
    return 0


def _add_planner_arguments(parser: argparse.ArgumentParser, flag: str) -> None:
    """The planner (named by `flag`), the mask it is restricted to and the rule that judges it."""
    parser.add_argument(flag, choices=("dbl", "hm", "random"), default="dbl")
    parser.add_argument("--mask", choices=("support", "com", "geometric"), default="support",
                        help="the mask the planner is restricted to (default: the paper's support rule)")
    parser.add_argument("--stability", choices=("support", "com"), default="support",
                        help="the rule that judges each placement (default: support)")


def _parse_orientations(text: str) -> tuple[int, ...]:
    """'all' or a comma list of orientation indices 0..5."""
    if text == "all":
        return tuple(range(6))
    try:
        values = tuple(sorted({int(part) for part in text.split(",") if part.strip()}))
    except ValueError:
        values = ()
    if not values or any(not 0 <= value <= 5 for value in values):
        raise ValueError(f"--orientations must be 'all' or a comma list of 0..5, got {text!r}")
    return values


def collect(args: argparse.Namespace) -> int:
    """Run a planner, physics-label the buffered boxes of uniformly sampled visited states, append to a dataset."""
    _check_ranges(args, {"states": (1, None), "draws": (1, None), "iteration": INT32_RANGE, "seed": SEED_RANGE,
                         "episodes_per_batch": (1, None), "states_per_episode": (1, None)})
    _check_distributed(args)
    _check_engine(args)
    _check_folder("--out", args.out)
    _check_file("--json", args.json)
    orientations = _parse_orientations(args.orientations)
    config = _env_config(args)

    import jax
    from tqdm import tqdm

    if args.distributed:
        # Several hosts, one process each: SLURM or Open MPI name the coordinator and the processes
        # themselves; elsewhere --coordinator (or JAX_COORDINATOR_ADDRESS), --num-processes and
        # --process-id do. Every process then runs the same collection.
        jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)

    from palletjax import dataset
    from palletjax.env import Palletization
    from palletjax.heuristics import make_planner
    from palletjax.io import atomic_write_json
    from palletjax.physics import PhysicsConfig, c_rule_record, default_tiers

    physics_overrides = {name: getattr(args, name) for name in
                         ("max_free", "max_static", "settle_time", "contacts_per_free_body")
                         if getattr(args, name) is not None}
    if "max_free" in physics_overrides:
        physics_overrides["free_tiers"] = default_tiers(args.max_free)
    if args.carriers_only:
        physics_overrides["free_neighbours"] = False
    physics_config = PhysicsConfig(num_draws=args.draws, **physics_overrides)
    # The CoM mask costs ~40 % of a step: built only when the policy or the judge reads it.
    env = Palletization(config, stability=args.stability, with_com_mask="com" in (args.mask, args.stability))
    planner = make_planner(args.policy, config, mask=args.mask)
    store = dataset.Dataset(args.out)
    # Before any physics: the index and every shard's checksum, and that these samples fit --out.
    stored = store.hashes()
    store.check_fits([config.pallet_length, config.pallet_width], config.num_boxes, config.height_limit)
    current = json.loads(json.dumps(dataclasses.asdict(physics_config)))  # as a shard's meta stores it
    differing = sorted({name for entry in store.shards for name, value in entry.get("meta", {}).get("physics", {}).items()
                        if name != "num_draws" and name in current and current[name] != value})
    if differing:  # allowed (each shard records its own physics), but said: a resumed collection may mix settings
        print(f"note: {args.out} holds shards labelled with other physics settings ({', '.join(differing)}); "
              "these samples are labelled with today's, and each shard records its own", file=sys.stderr)
    labeller, device = _make_labeller(args, config, physics_config), _engine_device(args)
    meta = {"policy": args.policy, "mask": args.mask, "stability": args.stability, "seed": args.seed,
            "iteration": args.iteration, "states": args.states, "orientations": list(orientations),
            "episodes_per_batch": args.episodes_per_batch, "states_per_episode": args.states_per_episode,
            "physics": dataclasses.asdict(physics_config), "env": dataclasses.asdict(config),
            "engine": args.engine, "device": device, **c_rule_record(args.engine, physics_config)}
    start, written = time.perf_counter(), [0]

    def write(batch: int, samples) -> None:  # each labelled batch appended at once: a kill loses only the one in flight
        if jax.process_index() != 0:  # several hosts label together; process 0 alone writes the dataset
            return
        written[0] += store.append(samples, config, {**meta, "batch": batch,
                                                     "seconds_since_start": time.perf_counter() - start})

    try:
        with tqdm(total=args.states, desc=f"collect {args.policy}", unit="state") as bar:
            samples = dataset.collect(
                jax.random.key(args.seed), env, planner, args.states, labeller, source=args.policy,
                iteration=args.iteration, seed=args.seed, orientations=orientations,
                episodes_per_batch=args.episodes_per_batch, states_per_episode=args.states_per_episode,
                progress=bar.update, on_batch=write, stored=stored,
            )
    finally:
        labeller.close()  # C's worker processes
    elapsed = time.perf_counter() - start
    written = written[0]
    meta["seconds"] = elapsed
    if jax.process_index() != 0:
        print(f"process {jax.process_index()}: labelled with the others; process 0 wrote {args.out}")
        return 0
    summary = dataset.summarize(samples)
    rollouts = summary["simulated_cells"] * physics_config.num_draws
    summary.update({"written": written, "dataset_samples": len(store), "seconds": elapsed,
                    "samples_per_second": summary["samples"] / max(elapsed, 1e-9),
                    "rollouts_per_second": rollouts / max(elapsed, 1e-9)})
    print(f"policy={args.policy} N={config.buffer_size} K={physics_config.num_draws} states={args.states} "
          f"seed={args.seed} iteration={args.iteration}")
    print(f"  samples        {summary['samples']} ({written} new, {len(store)} in {args.out})")
    print(f"  stable         {100 * summary['stable_fraction']:.1f} % of {summary['geometric_cells']} geometric cells "
          f"(probability >= 0.5)")
    print(f"  labelling      {summary['samples_per_second']:.1f} samples/s, {summary['rollouts_per_second']:.0f} "
          f"rollouts/s ({summary['simulated_cells']} cells x {physics_config.num_draws} draws in {elapsed:.1f} s, "
          f"{device})")
    if args.json:
        atomic_write_json(args.json, {**summary, **meta})
    return 0


def relabel(args: argparse.Namespace) -> int:
    """Label a dataset's samples again from their stored states, with fresh draws; resumable shard by shard."""
    _check_ranges(args, {"draws": (1, None), "pairs_per_call": (1, None), "seed": SEED_RANGE})
    import os

    _check_engine(args)
    if os.path.abspath(args.data) == os.path.abspath(args.out):
        raise ValueError("--out must be another folder than --data (a relabelled sample has the same identity)")
    if not os.path.isdir(args.data):
        raise ValueError(f"--data {args.data} is not a folder (a dataset written by `collect`)")
    _check_folder("--out", args.out)
    _check_file("--json", args.json)

    import jax
    from tqdm import tqdm

    from palletjax import dataset
    from palletjax.io import atomic_write_json
    from palletjax.physics import (c_rule_record, parse_physics_settings, recorded_configs, recorded_engine,
                                   relabel_history)

    overrides = json.loads(json.dumps(parse_physics_settings(args.physics)))  # as a record stores it: lists
    if overrides and args.add:
        raise ValueError("--physics changes the physics, and --add pools with the stored draws, which ran "
                         "the recorded physics: replace them instead (leave out --add)")

    source = dataset.Dataset(args.data)
    if not source.shards:
        raise ValueError(f"--data {args.data} holds no samples")
    # Every shard checked before any physics runs: checksums, recorded configs.
    labellers = {}

    def labeller_for(env_config, physics_config):  # one labeller (and its compiled programs) per config
        if (env_config, physics_config) not in labellers:
            labellers[env_config, physics_config] = _make_labeller(args, env_config, physics_config)
        return labellers[env_config, physics_config]

    target = dataset.Dataset(args.out)  # first: a wrong --out is refused before any planning
    done = target.hashes()  # checks the output's shards; a rerun skips the shards already written
    wanted = {"from": os.path.abspath(args.data), "draws": args.draws, "add": args.add, "seed": args.seed,
              "pairs_per_call": args.pairs_per_call, "engine": args.engine, "physics": overrides}
    for entry in target.shards:
        # records before engines: MJX; before --physics: none changed
        last = {"engine": "mjx", "physics": {}, **(relabel_history(entry.get("meta", {})) or [{}])[-1]}
        if {name: last.get(name) for name in wanted} != wanted:
            raise ValueError(f"--out {args.out} holds shard {entry['file']} relabelled with "
                             f"{ {name: last.get(name) for name in wanted} }, not {wanted}: use another --out")
    tasks = []
    for number, entry in enumerate(source.shards):
        meta = entry.get("meta", {})
        env_config, physics_config = recorded_configs(meta, f"shard {entry['file']} of {args.data}", args.draws,
                                                      overrides)
        arrays = source.read_shard(entry)
        if set(arrays["sample_hash"].tolist()) <= done:
            continue  # written by an earlier run of the same command
        if args.add:  # pooling needs the cells the stored labels simulated: planned before any physics
            samples = dataset.make_samples(**{name: arrays[name] for name in dataset.FIELDS})
            dataset.check_planned_cells(labeller_for(env_config, physics_config), samples, env_config, entry["file"])
        tasks.append((number, entry, meta, env_config, physics_config))  # arrays read again below: no hoard
    key = dataset.relabel_key(args.seed)
    device = _engine_device(args)
    start, written, rollouts, summary = time.perf_counter(), 0, 0, []
    try:
        with tqdm(total=len(source), desc="relabel", unit="sample") as bar:
            bar.update(len(source) - sum(int(entry["num_samples"]) for _, entry, *_ in tasks))  # done before
            for number, entry, meta, env_config, physics_config in tasks:
                arrays = source.read_shard(entry)
                labeller = labeller_for(env_config, physics_config)
                samples = dataset.make_samples(**{name: arrays[name] for name in dataset.FIELDS})
                # The shard's checksum keys its draws too: relabelling a relabelled shard with the same
                # seed draws afresh, so pooled draws never repeat.
                shard_key = jax.random.fold_in(jax.random.fold_in(key, number), int(entry["sha256"][:8], 16))
                relabelled = dataset.relabel(shard_key, samples, labeller, env_config, add=args.add,
                                             pairs_per_call=args.pairs_per_call, progress=bar.update,
                                             cells_checked=args.add)  # checked above, before any physics
                rollouts += int(relabelled.simulated.sum()) * args.draws  # --physics may plan other cells
                info = {**wanted, "shard": entry["file"], "draws_total": sorted(set(relabelled.num_draws.tolist())),
                        "device": device}
                made_by = ({"engine": _pooled(recorded_engine(meta), args.engine),
                            "device": _devices(meta.get("device"), device)}
                           if args.add else {"engine": args.engine, "device": device})
                # What C draws ran (physics.recorded_configs): pooled ones ran the recorded physics, as the stored.
                c_rule = c_rule_record(made_by["engine"], physics_config)
                written += target.append(relabelled, env_config, {
                    **{name: value for name, value in meta.items() if name != "c_early_exit"},
                    "physics": dataclasses.asdict(physics_config), **made_by, **c_rule,
                    "relabel": [*relabel_history(meta), info]})
                summary.append(dataset.summarize(relabelled))
    finally:
        for labeller in labellers.values():
            labeller.close()  # C's worker processes
    elapsed = time.perf_counter() - start
    draws = sorted(set(target.load().num_draws.tolist())) if len(target) else []
    print(f"relabel {args.data} -> {args.out}: {written} samples written ({len(target)} in {args.out}), "
          f"K = {draws}, {rollouts} rollouts in {elapsed:.1f} s ({rollouts / max(elapsed, 1e-9):.0f}/s, "
          f"{device})")
    if args.json:
        atomic_write_json(args.json, {"written": written, "samples": len(target), "draws": draws, "rollouts": rollouts,
                                      "seconds": elapsed, "add": args.add, "seed": args.seed, "engine": args.engine,
                                      "physics": overrides, "device": device, "shards": summary})
    return 0


def train_mask(args: argparse.Namespace) -> int:
    """Train the U-Net mask on a dataset's train split, early-stopping on validation IoU without ties (or
    --select-on); resumes from --out."""
    _check_ranges(args, {"epochs": (1, None), "batch_size": (1, None), "patience": (1, None), "seed": SEED_RANGE})
    if not 0 < args.lr < float("inf"):
        raise ValueError(f"--lr must be finite and > 0, got {args.lr}")
    if not 0 < args.positive_weight < float("inf"):
        raise ValueError(f"--positive-weight must be finite and > 0, got {args.positive_weight}")
    if not 0.0 <= args.validation_fraction < 1.0:
        raise ValueError(f"--validation-fraction must be in [0, 1), got {args.validation_fraction}")
    _check_folder("--out", args.out)

    import os

    from palletjax import dataset, mask_model
    from palletjax.io import atomic_write_json

    try:  # the network's flags, checked before the data is read (the grid and H come from the data)
        mask_model.MaskModelConfig(features=tuple(args.features), extra_inputs=tuple(args.extra_inputs))
    except ValueError as error:
        raise ValueError(f"--features / --extra-inputs: {error}") from None
    train_config = mask_model.TrainConfig(epochs=args.epochs, batch_size=args.batch_size, learning_rate=args.lr,
                                          patience=args.patience, positive_weight=args.positive_weight,
                                          seed=args.seed, augment=args.augment, lr_schedule=args.lr_schedule,
                                          select_on=args.select_on)

    try:  # several folders: their samples pooled
        samples, height_limit = dataset.load_folders(args.data)
    except ValueError as error:
        raise ValueError(f"--data: {error}") from None
    if samples is None:
        raise ValueError(f"--data {' '.join(args.data)} holds no samples")
    train_samples = dataset.split(samples, "train", args.validation_fraction)
    # validation keeps only inputs the training split lacks, so early stopping is not flattered
    validation_samples, shared = dataset.held_out_validation(samples, args.validation_fraction)
    length, width = samples.grid
    model_config = mask_model.MaskModelConfig(length, width, height_limit or args.height_limit,
                                              features=tuple(args.features), extra_inputs=tuple(args.extra_inputs),
                                              # K for the extra planes: the data's longest box side, so the
                                              # model can mask every orientation of its boxes
                                              max_footprint=min(int(samples.box_dims.max()), max(length, width))
                                              if args.extra_inputs else None)
    print(f"data={' '.join(args.data)}: {len(train_samples)} train / {len(validation_samples)} validation samples "
          f"(split by episode; {shared} validation samples whose input training holds dropped), "
          f"grid {length}x{width}, H={model_config.height_limit}")
    if not len(validation_samples):
        print("  warning: no validation samples: early stopping and the best epoch go by training loss")
    model = mask_model.MaskModel(model_config)
    folders = [os.path.abspath(folder) for folder in args.data]
    result = mask_model.train(model, train_samples, validation_samples, train_config, checkpoint_dir=args.out,
                              # one folder as a path, as runs before several were allowed recorded it
                              extra_config={"data": folders[0] if len(folders) == 1 else folders,
                                            "validation_fraction": args.validation_fraction})
    report = {"best_epoch": result.best_epoch, "step": result.step, "stopped_early": result.stopped_early,
              "history": result.history, "model": model_config.to_json(),
              "train": dataclasses.asdict(train_config)}
    if len(validation_samples):
        report["validation"] = mask_model.evaluate(model, result.params, validation_samples, args.batch_size)
        metrics = report["validation"]
        print(f"  best epoch {result.best_epoch}: validation IoU {metrics['iou']:.4f} (without ties "
              f"{metrics['decided_iou']:.4f}), precision "
              f"{metrics['precision']:.4f}, recall {metrics['recall']:.4f}, false-stable "
              f"{metrics['false_stable_rate']:.4f}, ECE {metrics['ece']:.4f}")
    atomic_write_json(os.path.join(args.out, "metrics.json"), report)
    print(f"  checkpoints and metrics.json in {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="palletjax", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    evaluate_parser = commands.add_parser("evaluate", help="run a planner and report space utilisation")
    _add_planner_arguments(evaluate_parser, "--planner")
    evaluate_parser.add_argument("--episodes", type=int, default=20)
    evaluate_parser.add_argument("--seed", type=int, default=0)
    evaluate_parser.add_argument("--batch", type=int, default=10, help="episodes per compiled call")
    evaluate_parser.add_argument("--json", default=None, help="write the report here")
    evaluate_parser.add_argument("--render", default=None, help="draw episode 0's final pallet to this PNG")
    _add_env_arguments(evaluate_parser)
    evaluate_parser.set_defaults(handler=evaluate)

    collect_parser = commands.add_parser("collect", help="physics-label visited states of a planner into a dataset")
    _add_planner_arguments(collect_parser, "--policy")
    collect_parser.add_argument("--states", type=int, default=2000, help="visited states to label")
    collect_parser.add_argument("--out", required=True, help="dataset folder (created or appended to)")
    collect_parser.add_argument("--draws", type=int, default=16, help="K noise draws per cell (default 16)")
    collect_parser.add_argument("--seed", type=int, default=0)
    collect_parser.add_argument("--iteration", type=int, default=0, help="outer-loop iteration, stored per sample")
    collect_parser.add_argument("--orientations", default="all", help="'all' or a comma list of 0..5")
    # Physics settings default to PhysicsConfig's (read there, so the two cannot drift apart).
    collect_parser.add_argument("--max-free", type=int, default=None, help="boxes simulated free (physics)")
    collect_parser.add_argument("--max-static", type=int, default=None, help="static neighbour boxes (physics)")
    collect_parser.add_argument("--settle-time", type=float, default=None,
                                help="seconds of settling (physics; default: PhysicsConfig.settle_time)")
    collect_parser.add_argument("--contacts-per-free-body", type=int, default=None,
                                help="MJX contacts kept per free box, the deepest first (0: all; physics)")
    collect_parser.add_argument("--carriers-only", action="store_true",
                                help="free only the new box and its carriers, not the boxes on them or beside it "
                                     "(PhysicsConfig.free_neighbours off: labels as before 2026-12-17; physics)")
    collect_parser.add_argument("--episodes-per-batch", type=int, default=32, help="episodes per compiled rollout")
    collect_parser.add_argument("--states-per-episode", type=int, default=4,
                                help="states drawn per episode of a batch, on average")
    collect_parser.add_argument("--json", default=None, help="write the summary here")
    _add_engine_arguments(collect_parser)
    collect_parser.add_argument("--distributed", action="store_true",
                                help="call jax.distributed.initialize() first: one process per host")
    collect_parser.add_argument("--coordinator", default=None,
                                help="with --distributed: process 0's HOST:PORT (default: the cluster's, "
                                     "or JAX_COORDINATOR_ADDRESS)")
    collect_parser.add_argument("--num-processes", type=int, default=None,
                                help="with --distributed: how many processes (hosts) run the collection")
    collect_parser.add_argument("--process-id", type=int, default=None,
                                help="with --distributed: this process's id, 0..num-processes - 1")
    _add_env_arguments(collect_parser)
    collect_parser.set_defaults(handler=collect)

    relabel_parser = commands.add_parser(
        "relabel", help="physics-label a dataset's samples again with fresh draws (replacing or pooled with the stored)")
    relabel_parser.add_argument("--data", required=True, help="dataset folder to read")
    relabel_parser.add_argument("--out", required=True, help="dataset folder to write (resumed shard by shard)")
    relabel_parser.add_argument("--draws", type=int, default=16, help="fresh noise draws per cell (default 16)")
    relabel_parser.add_argument("--add", action="store_true",
                                help="pool the fresh draws with the stored ones (K + draws) instead of replacing them")
    relabel_parser.add_argument("--seed", type=int, default=0, help="key of the fresh draws (never collect's)")
    relabel_parser.add_argument("--pairs-per-call", type=int, default=256, help="samples per labeller call")
    relabel_parser.add_argument("--physics", nargs="+", default=[], metavar="FIELD=VALUE",
                                help="PhysicsConfig fields to change from each shard's recorded physics, e.g. "
                                     "settle_time=1.0 rest_after=0.3 rest_speed=0.02 rest_spin=0.25 (the "
                                     "defaults since 2026-12-21); the output records them (not with --add)")
    _add_engine_arguments(relabel_parser)
    relabel_parser.add_argument("--json", default=None, help="write the summary here")
    relabel_parser.set_defaults(handler=relabel)

    train_mask_parser = commands.add_parser("train-mask", help="train the U-Net stability mask on a dataset")
    train_mask_parser.add_argument("--data", required=True, nargs="+",
                                   help="dataset folders written by `collect` (several: their samples pooled, "
                                        "as DAgger aggregates its iterations' datasets)")
    train_mask_parser.add_argument("--out", required=True, help="run folder: checkpoints, metrics.json; resumed")
    train_mask_parser.add_argument("--epochs", type=int, default=30)
    train_mask_parser.add_argument("--batch-size", type=int, default=64)
    train_mask_parser.add_argument("--lr", type=float, default=1e-3)
    train_mask_parser.add_argument("--lr-schedule", choices=["constant", "cosine"], default="constant",
                                   help="cosine: decay the rate to 1 %% of --lr over --epochs (a resume needs the same --epochs)")
    train_mask_parser.add_argument("--patience", type=int, default=5, help="epochs without a better --select-on score")
    train_mask_parser.add_argument("--select-on", choices=["decided_iou", "iou", "loss"], default="decided_iou",
                                   help="what keeps an epoch and stops early: decided_iou (default: validation IoU "
                                        "without ties, the cells whose label is exactly 0.5, which IoU counts as "
                                        "stable), iou (with them), or loss (validation BCE, unweighted)")
    train_mask_parser.add_argument("--positive-weight", type=float, default=1.0, help="BCE weight of the stable class")
    train_mask_parser.add_argument("--features", type=int, nargs="+", default=[32, 64, 128],
                                   help="U-Net channels per level (default 32 64 128)")
    train_mask_parser.add_argument("--extra-inputs", nargs="*", default=[], metavar="NAME",
                                   help="input planes after the paper's 4: names from palletjax.mask_model.EXTRA_INPUTS "
                                        "(support, slack, resting, ring_slack, wall_slack, wall_friction), MASS_INPUTS (box_mass, top_mass, wall_push) "
                                        "and STATE_INPUTS (top_slack)")
    train_mask_parser.add_argument("--augment", action="store_true",
                                   help="train on random mirror images and transposes of the samples (exact symmetries)")
    train_mask_parser.add_argument("--validation-fraction", type=float, default=0.1,
                                   help="share of episodes held out (default 0.1)")
    train_mask_parser.add_argument("--height-limit", type=int, default=25,
                                   help="H, used only if the dataset does not record it")
    train_mask_parser.add_argument("--seed", type=int, default=0)
    train_mask_parser.set_defaults(handler=train_mask)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except (ValueError, FileNotFoundError) as error:  # bad input, named: no traceback
        print(f"palletjax {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
