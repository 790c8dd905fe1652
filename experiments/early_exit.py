"""Is the labeller's early exit safe? Whole-length rollouts, watched at every check.

The labeller stops a rollout at the first check (every `check_every` s) where a box is past the move
or turn threshold (unstable), or where, from `rest_after` on, every free box is slower than
`rest_speed` and `rest_spin` (stable). This runs the same rollouts for the whole `settle_time`
instead, records at each check what the labeller would have seen, and scores every rule of a grid of
(rest_speed, rest_spin, rest_after) against the whole-length verdict on the same draws: how many
verdicts change, and how many steps the rule saves (the labeller's speed-up, before the cost of
refilling and narrowing the batch).

Cells: those the labeller simulates (the shortcuts decide the rest), sampled per scene size, from
random-feasible, DBL and HM rollouts at the given fill levels, each state paired with its first
buffered box in a random orientation. JSON out.

    python experiments/early_exit.py --fill-levels 10 30 --cells 64 --out experiments/results/early_exit_cpu.json
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from palletjax import physics
from palletjax.env import Palletization
from palletjax.heuristics import make_planner
from palletjax.io import atomic_write_json
from palletjax.rollout import first_buffer_box, states_at_fill_levels
from palletjax.types import EnvConfig

SPEEDS = (0.02, 0.05, 0.1, 0.2, 0.5)  # in/s
SPINS = (0.25, 1.0, 2.0, 5.0)  # deg/s
AFTERS = (0.1, 0.2, 0.3)  # s


def watch(labeller: physics.Labeller, size: int, key, states, dims, masses, pair, cell, draw):
    """(M,) rollouts of scene size `size`, run whole: per check (C,), stable (M, C), fastest centre (M, C)
    in/s and fastest spin (M, C) deg/s over the active free boxes."""
    config = labeller.config
    params = jax.tree.map(jnp.float32, labeller.params)
    put = lambda part: labeller._put(np.asarray(part, np.int32), labeller._cells_sharding)  # noqa: E731
    flight = labeller._fresh[size](key, states, dims, masses, put(pair), put(cell), put(draw), params)
    stable, speed, spin = [], [], []
    for _ in range(-(-config.num_steps // config.segment_steps)):
        flight, checked = labeller._advance[size](flight)
        velocity = np.asarray(flight.qvel).reshape(len(pair), -1, 6)
        active = np.asarray(flight.scene.free_index) > -2
        stable.append(np.asarray(checked.stable))
        speed.append(np.max(np.where(active, np.linalg.norm(velocity[..., :3], axis=-1) / physics.INCH, 0.0), 1))
        spin.append(np.max(np.where(active, np.rad2deg(np.linalg.norm(velocity[..., 3:], axis=-1)), 0.0), 1))
    return np.stack(stable, 1), np.stack(speed, 1), np.stack(spin, 1)


def early_verdict(stable, speed, spin, check_steps, rest_speed, rest_spin, rest_steps):
    """The labeller's rule on watched rollouts: (M,) verdict and (M,) checks run."""
    rest = (speed < rest_speed) & (spin < rest_spin) & (check_steps[None] >= rest_steps)
    stop = ~stable | rest
    stop[:, -1] = True
    first = np.argmax(stop, axis=1)
    return stable[np.arange(len(stable)), first], first + 1


def summarize(watched: dict, config: physics.PhysicsConfig, check_steps: np.ndarray, fill_levels) -> dict:
    """The report on the rollouts watched so far: every rule of the grid against the whole-length verdict."""
    check_times = config.timestep * check_steps
    stable, speed, spin, size = (np.concatenate(watched[field]) for field in ("stable", "speed", "spin", "size"))
    full = stable[:, -1]
    checks = len(check_times)
    rules = []
    for rest_speed, rest_spin, rest_after in itertools.product(SPEEDS, SPINS, AFTERS):
        rest_steps = dataclasses.replace(config, rest_after=rest_after).rest_steps
        verdict, used = early_verdict(stable, speed, spin, check_steps, rest_speed, rest_spin, rest_steps)
        rules.append({"rest_speed": rest_speed, "rest_spin": rest_spin, "rest_after": rest_after,
                      "changed": int(np.sum(verdict != full)),
                      "stable_made_unstable": int(np.sum(full & ~verdict)),
                      "unstable_made_stable": int(np.sum(~full & verdict)),
                      "mean_checks": float(used.mean()), "step_saving": checks / float(used.mean())})
    default = early_verdict(stable, speed, spin, check_steps, config.rest_speed, config.rest_spin, config.rest_steps)
    # A verdict of unstable that would later turn stable again: what the move/turn exit alone changes.
    unstable_then_stable = int(np.sum(~stable[:, :-1].all(1) & full))
    report = {
        "device": jax.devices()[0].device_kind, "physics_config": dataclasses.asdict(config),
        "fill_levels": list(fill_levels), "rollouts": int(len(full)), "stable_fraction": float(full.mean()),
        "rollouts_by_scene_size": {str(s): int(np.sum(size == s)) for s in config.scene_sizes},
        "check_times_s": check_times.tolist(), "unstable_at_a_check_then_stable_at_the_end": unstable_then_stable,
        "default_rule": {"changed": int(np.sum(default[0] != full)), "mean_checks": float(default[1].mean()),
                         "step_saving": checks / float(default[1].mean())},
        "rules": rules,
    }
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=8, help="episodes per planner")
    parser.add_argument("--fill-levels", type=int, nargs="+", default=[10, 30])
    parser.add_argument("--cells", type=int, default=64, help="cells sampled per scene size")
    parser.add_argument("--draws", type=int, default=2, help="noise draws per cell")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    if min(args.episodes, args.cells, args.draws) < 1:
        raise SystemExit("--episodes, --cells and --draws must be >= 1")

    env_config = EnvConfig(buffer_size=3)
    env = Palletization(env_config)
    config = physics.PhysicsConfig(num_draws=args.draws, max_rollouts_per_call=args.cells * args.draws)
    labeller = physics.Labeller(env_config, config)
    key = jax.random.key(args.seed)
    collected = []
    for index, name in enumerate(("random", "dbl", "hm")):
        states, _ = states_at_fill_levels(env, make_planner(name, env_config), jax.random.fold_in(key, index),
                                          args.episodes, tuple(args.fill_levels))
        collected.append(states)
    states = jax.tree.map(lambda *leaves: jnp.concatenate(leaves), *collected)
    dims, masses = first_buffer_box(jax.random.fold_in(key, 99), states, env_config)
    plan = np.asarray(labeller.plan(states, dims).simulate)  # (P, L, W): the real pairs only
    pair, x, y = np.nonzero(plan)
    cell = (x * env_config.pallet_width + y).astype(np.int32)
    needed = np.asarray(labeller._free_needed(states, dims, jnp.asarray(pair), jnp.asarray(cell)))
    tier = np.searchsorted(np.asarray(config.scene_sizes), np.minimum(needed, config.max_free))
    rng = np.random.default_rng(args.seed)
    segments = -(-config.num_steps // config.segment_steps)
    check_steps = np.minimum(config.segment_steps * np.arange(1, segments + 1), config.num_steps)
    watched = {"stable": [], "speed": [], "spin": [], "size": []}
    start = time.perf_counter()
    for index, size in enumerate(config.scene_sizes):
        rows = np.nonzero(tier == index)[0]
        if not len(rows):
            continue
        rows = rng.choice(rows, size=min(args.cells, len(rows)), replace=False)
        # Every draw of every chosen cell, padded to the batch width by repeats (dropped after).
        item_pair, item_cell = np.repeat(pair[rows], args.draws), np.repeat(cell[rows], args.draws)
        item_draw = np.tile(np.arange(args.draws), len(rows))
        width = args.cells * args.draws
        pad = np.resize(np.arange(len(item_pair)), width)
        stable, speed, spin = watch(labeller, size, jax.random.fold_in(key, 7), states, dims, masses,
                                    item_pair[pad], item_cell[pad], item_draw[pad])
        real = slice(0, len(item_pair))
        for field, value in (("stable", stable), ("speed", speed), ("spin", spin)):
            watched[field].append(value[real])
        watched["size"].append(np.full(len(item_pair), size))
        print(f"scene size {size}: {len(item_pair)} rollouts, {100 * stable[real, -1].mean():.1f} % stable at "
              f"the end ({time.perf_counter() - start:.0f} s so far)", flush=True)
        if args.out:  # after every scene size: a run cut short keeps the rollouts watched so far
            atomic_write_json(args.out, summarize(watched, config, check_steps, args.fill_levels))
    report = summarize(watched, config, check_steps, args.fill_levels)
    rules = report["rules"]
    print(f"{report['rollouts']} rollouts ({100 * report['stable_fraction']:.1f} % stable); unstable at a check, "
          f"stable at the end: {report['unstable_at_a_check_then_stable_at_the_end']}")
    print(f"default rule (speed {config.rest_speed} in/s, spin {config.rest_spin} deg/s, after {config.rest_after} s): "
          f"{report['default_rule']['changed']} verdicts changed, {report['default_rule']['step_saving']:.2f}x fewer steps")
    safe = [rule for rule in rules if rule["changed"] == 0]
    for rule in sorted(safe, key=lambda r: -r["step_saving"])[:5]:
        print(f"  no change: speed {rule['rest_speed']} spin {rule['rest_spin']} after {rule['rest_after']}: "
              f"{rule['step_saving']:.2f}x")
    if args.out:
        atomic_write_json(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
