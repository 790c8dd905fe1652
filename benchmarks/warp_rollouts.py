"""MJX's two implementations on the labeller's own scenes: MJX-JAX (what `physics.Labeller` runs) against
MJX-Warp (MuJoCo Warp kernels called from JAX, `mjx.put_model(..., impl="warp")`), same draws.

Whole-length rollouts (every one `PhysicsConfig.num_steps` steps, no early exit) of the scenes
`physics.drawn_scenes` builds for cells that need simulating, at one fill level of DBL states, every
scene at the largest free tier (F = max_free free boxes, S = max_static static ones). For each batch
size: rollouts/s of each engine, the verdicts' agreement between them, and on a subset C MuJoCo's
verdicts on the same scenes (`physics.local_reference_stability`). MuJoCo Warp keeps a static geom's
world pose from `make_data` and derives bounds and inverse weights at `put_model` (its set_const), so
the scene's static poses, bounds, subtree masses and inverse weights are set here as C's mj_setConst
sets them (`physics._scene_model`, `physics._settle`). Rollouts that overflowed MuJoCo Warp's contact
or constraint buffers (`PhysicsConfig.contacts_per_free_body` sizes them) are counted.

    python benchmarks/warp_rollouts.py --batches 1024 4096 --jax-batches 1024 --out warp_rollouts.json
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from palletjax import physics
from palletjax.env import Palletization
from palletjax.heuristics import make_planner
from palletjax.io import atomic_write_json
from palletjax.rollout import first_buffer_box, states_at_fill_levels
from palletjax.types import EnvConfig


def whole_rollouts(config: physics.PhysicsConfig, num_free: int, num_static: int, batch: int):
    """A jitted (B,) scenes -> (stable (B,), overflow (B,)) for `config.mjx_impl`: whole-length rollouts
    as the labeller's segments run them (`physics._settle`), every scene of one layout."""
    _, base = physics.scene_model(num_free, num_static, config)

    def run(scenes: physics.Scene):
        template = physics._warp_data(num_free, num_static, config, batch) if config.mjx_impl == "warp" else None

        def one(scene: physics.Scene):
            zeros = jnp.zeros((6 * num_free,))
            qpos, _, _, overflow = physics._settle(physics._scene_model(base, scene), physics._initial_qpos(scene),
                                                   zeros, zeros, config.num_steps, None, template)
            return physics._judge(scene, qpos, config).stable, overflow

        return jax.vmap(one)(scenes)

    return jax.jit(run)


def timed(function, scenes, repeats: int):
    """(outputs, first call s, best later call s)."""
    start = time.perf_counter()
    out = jax.block_until_ready(function(scenes))
    first = time.perf_counter() - start
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(function(scenes))
        best = min(best, time.perf_counter() - start)
    return jax.tree.map(np.asarray, out), first, best


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fill-level", type=int, default=30, help="boxes placed")
    parser.add_argument("--episodes", type=int, default=32, help="DBL episodes to draw states from")
    parser.add_argument("--batches", type=int, nargs="+", default=[1024, 4096, 16384], help="MJX-Warp batch sizes")
    parser.add_argument("--jax-batches", type=int, nargs="*", default=[4096], help="MJX-JAX batch sizes")
    parser.add_argument("--reference", type=int, default=256, help="rollouts C MuJoCo checks (one process)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--physics", nargs="+", default=[], metavar="FIELD=VALUE", help="other PhysicsConfig fields")
    parser.add_argument("--out", default=None, help="JSON, rewritten after every row")
    args = parser.parse_args(argv)
    batches = sorted(set(args.batches) | set(args.jax_batches))
    if min(batches) < 1 or args.episodes < 1 or args.repeats < 1 or args.reference < 0:
        raise SystemExit("--batches, --jax-batches, --episodes and --repeats must be >= 1, --reference >= 0")
    env_config = EnvConfig(buffer_size=5)
    if not 0 <= args.fill_level < env_config.num_boxes:
        raise SystemExit(f"--fill-level must be in 0..{env_config.num_boxes - 1}, got {args.fill_level}")
    try:
        overrides = physics.parse_physics_settings(args.physics)
        if "mjx_impl" in overrides:
            raise ValueError("mjx_impl is set by the rows (both engines run)")
        config = dataclasses.replace(physics.PhysicsConfig(num_draws=1, early_exit=False), **overrides)
        engines = {"jax": config, "warp": dataclasses.replace(config, mjx_impl="warp")}
    except ValueError as error:
        raise SystemExit(f"--physics: {error}")
    num_free, num_static = config.max_free, config.max_static

    device = jax.devices()[0]
    env = Palletization(env_config)
    key = jax.random.key(0)
    states, fills = states_at_fill_levels(env, make_planner("dbl", env_config), key, args.episodes, (args.fill_level,))
    if len(fills) == 0:
        raise SystemExit(f"no DBL episode of {args.episodes} reached {args.fill_level} boxes placed")
    dims, masses = first_buffer_box(jax.random.fold_in(key, 1), states, env_config)
    plan = jax.vmap(lambda s, d: physics.plan_cells(s, d, env_config, config))(states, dims)
    pair, cell = np.nonzero(np.asarray(plan.simulate).reshape(len(fills), -1))
    need = max(batches)
    pick = np.random.default_rng(0).choice(len(pair), need, replace=len(pair) < need)
    scenes = physics.drawn_scenes(jax.random.fold_in(key, 2), states, dims, masses, jnp.asarray(pair[pick]),
                                  jnp.asarray(cell[pick]), env_config, config)
    scenes = jax.tree.map(lambda leaf: leaf.reshape(-1, *leaf.shape[2:]), scenes)  # K = 1: (need, ...)
    rows = []
    report = {"device": device.device_kind, "platform": device.platform, "jax": jax.__version__,
              "mujoco": mujoco.__version__, "fill_level": args.fill_level, "states": len(fills),
              "cells_needing_simulation": len(pair), "distinct_cells_used": len(set(pick.tolist())),
              "free": num_free, "static": num_static, "steps": config.num_steps,
              "physics_config": dataclasses.asdict(config), "rows": rows}
    print(f"{device.device_kind}: {len(fills)} states at {args.fill_level} boxes, {len(pair)} cells to simulate; "
          f"F={num_free} S={num_static}, {config.num_steps} steps a rollout", flush=True)

    def save():
        if args.out:
            atomic_write_json(args.out, report)

    verdicts = {}
    for batch in batches:
        part = jax.tree.map(lambda leaf: leaf[:batch], scenes)
        for engine in ("warp", "jax"):
            if batch not in (args.batches if engine == "warp" else args.jax_batches):
                continue
            (stable, overflow), first, best = timed(whole_rollouts(engines[engine], num_free, num_static, batch),
                                                    part, args.repeats)
            verdicts[(engine, batch)] = stable
            row = {"engine": engine, "batch": batch, "first_call_s": first, "best_s": best,
                   "rollouts_per_s": batch / best, "stable_fraction": float(stable.mean()),
                   "overflowed": int(overflow.sum())}
            other = next((r for r in rows if r["batch"] == batch and r["engine"] == "warp"), None)
            if engine == "jax" and other is not None:
                row["warp_speedup"] = other["rollouts_per_s"] / row["rollouts_per_s"]
                row["agreement_with_warp"] = float(np.mean(stable == verdicts[("warp", batch)]))
            rows.append(row)
            save()
            print(f"{engine:5s} B={batch:6d}: {row['rollouts_per_s']:9.0f} rollouts/s (first call {first:.0f} s), "
                  f"{row['overflowed']} overflowed" + (f", warp {row['warp_speedup']:.1f}x, verdicts agree "
                                                      f"{row['agreement_with_warp']:.4f}" if "warp_speedup" in row else ""),
                  flush=True)
    if args.reference:
        count = min(args.reference, need)
        start = time.perf_counter()
        reference = physics.local_reference_stability(
            jax.tree.map(lambda leaf: np.asarray(leaf[:count]), scenes), config)
        seconds = time.perf_counter() - start
        report["reference"] = {"rollouts": count, "seconds": seconds, "stable_fraction": float(reference.mean()),
                               "agreement": {f"{engine}_{batch}": float(np.mean(v[:count] == reference))
                                             for (engine, batch), v in verdicts.items() if len(v) >= count}}
        save()
        print(f"C MuJoCo, {count} rollouts in {seconds:.0f} s: agreement {report['reference']['agreement']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
