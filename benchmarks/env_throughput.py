"""Environment steps per second under jit + vmap: palletjax against Jumanji's BinPack.

palletjax runs `AutoReset(Palletization(config, with_com_mask=False))` (the CoM mask with
--with-com-mask) with the paper's defaults (buffer 3 unless
--buffer says otherwise); every step computes the full observation, the support-rule mask included,
and the actions are the "random" planner's (uniform over the support mask). The peer is Jumanji's
BinPack under its AutoResetWrapper, with actions uniform over its action mask. Both run `--steps`
batched steps inside one jitted `lax.scan`, compiled ahead of time (`.lower().compile()`, timed on
its own), then timed over `--repeats` calls with `block_until_ready`; the figure is the median of
batch * steps / seconds. Every env step counts one, the ones that end and restart an episode too.

Jumanji is optional (`pip install -e .[bench]`): without it BinPack is reported as skipped, with
the reason, and the palletjax figures are still measured. Offline, `pip install --no-deps` these
wheels: jumanji 1.1.2, dm-env 2.0, dm-tree 0.1.10, esquilax 2.1.0, jax-tqdm 0.4.1 (wants
tqdm >= 4.70.1), gymnasium 1.4.0, farama-notifications 0.0.6; jumanji imports dm-tree (`tree`)
without declaring it.

    python benchmarks/env_throughput.py --batch-sizes 1 16 256 --steps 20
    python -m benchmarks.env_throughput ...   # from the repo root where palletjax is not installed
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import re
import statistics
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import jaxlib

from palletjax.env import AutoReset, Palletization
from palletjax.heuristics import make_planner
from palletjax.io import atomic_write_json
from palletjax.types import EnvConfig

DEFAULT_BATCH_SIZES = (1, 16, 256, 1024, 4096)
BINPACK_ID = "BinPack-v2"  # the id jumanji 1.1.2 registers
RESULTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")

# A rollout takes (state, observation, key) batched over E and returns the same carry plus
# (sum of rewards, episodes finished): scalars that keep every step's work live.
Rollout = Callable[[Any, Any, jax.Array], tuple[Any, Any, jax.Array, jax.Array, jax.Array]]


@dataclasses.dataclass
class Measurement:
    """One environment at one batch size."""

    lower_s: float  # tracing to StableHLO
    compile_s: float  # lower + XLA compile of the whole scan
    reset_s: float  # first call of the jitted batched reset, compile included
    run_s: list[float]  # wall seconds of each timed call
    process_cpu_s: list[float]  # CPU seconds of this process (all threads) in each timed call
    steps_per_s: float  # median over the timed calls of batch * steps / seconds
    episodes_finished: int  # over the timed calls, all envs: a sanity check that resets happen
    mean_reward_per_step: float  # over the timed calls

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# -- the two environments ------------------------------------------------------------------------


def make_palletjax(config: EnvConfig, num_steps: int, with_com_mask: bool = False) -> tuple[Callable, Rollout]:
    """-> (reset(keys (E, 2)) -> (state, observation), rollout) for AutoReset(Palletization)."""
    env = AutoReset(Palletization(config, with_com_mask=with_com_mask))
    planner = make_planner("random", config)  # uniform over observation.support_mask

    def reset(keys):
        state, timestep = jax.vmap(env.reset)(keys)
        return state, timestep.observation

    def rollout(state, observation, key):
        def body(carry, _):
            state, observation, key, total_reward, finished = carry
            key, act_key = jax.random.split(key)
            act_keys = jax.random.split(act_key, observation.heightmap.shape[0])
            action = jax.vmap(planner)(act_keys, observation)
            state, timestep = jax.vmap(env.step)(state, action)
            total_reward += jnp.sum(timestep.reward)
            finished += jnp.sum(timestep.done.astype(jnp.int32))
            return (state, timestep.observation, key, total_reward, finished), None

        init = (state, observation, key, jnp.float32(0.0), jnp.int32(0))
        carry, _ = jax.lax.scan(body, init, None, length=num_steps)
        return carry

    return reset, rollout


def import_binpack(env_id: str):
    """-> (jumanji module, AutoResetWrapper-wrapped env) or raises; kept lazy so jumanji stays optional."""
    import jumanji  # noqa: PLC0415  (optional dependency)
    from jumanji.wrappers import AutoResetWrapper  # noqa: PLC0415

    return jumanji, AutoResetWrapper(jumanji.make(env_id))


def make_binpack(env, num_steps: int) -> tuple[Callable, Rollout]:
    """-> (reset, rollout) for a Jumanji env whose observation has an `action_mask`, as for BinPack."""
    num_values = tuple(int(n) for n in env.action_spec.num_values)  # BinPack: (ems, item)

    def random_action(key, observation):
        # Uniform over the valid (ems, item) pairs; over all pairs if none is valid.
        mask = observation.action_mask.reshape(-1)
        logits = jnp.where(jnp.any(mask), jnp.where(mask, 0.0, -jnp.inf), 0.0)
        flat = jax.random.categorical(key, logits)
        return jnp.stack(jnp.unravel_index(flat, num_values)).astype(jnp.int32)

    def reset(keys):
        state, timestep = jax.vmap(env.reset)(keys)
        return state, timestep.observation

    def rollout(state, observation, key):
        def body(carry, _):
            state, observation, key, total_reward, finished = carry
            key, act_key = jax.random.split(key)
            act_keys = jax.random.split(act_key, observation.action_mask.shape[0])
            action = jax.vmap(random_action)(act_keys, observation)
            state, timestep = jax.vmap(env.step)(state, action)
            total_reward += jnp.sum(timestep.reward)
            finished += jnp.sum(timestep.last().astype(jnp.int32))
            return (state, timestep.observation, key, total_reward, finished), None

        init = (state, observation, key, jnp.float32(0.0), jnp.int32(0))
        carry, _ = jax.lax.scan(body, init, None, length=num_steps)
        return carry

    return reset, rollout


# -- timing --------------------------------------------------------------------------------------


def measure(reset: Callable, rollout: Rollout, batch: int, num_steps: int, repeats: int, seed: int) -> Measurement:
    """Compile the rollout ahead of time, warm it up once, then time `repeats` chained calls."""
    reset_key, run_key = jax.random.split(jax.random.PRNGKey(seed))  # raw (2,) uint32 keys, as both envs take
    reset_keys = jax.random.split(reset_key, batch)  # (E, 2)

    start = time.perf_counter()
    state, observation = jax.block_until_ready(jax.jit(reset)(reset_keys))
    reset_s = time.perf_counter() - start

    start = time.perf_counter()
    lowered = jax.jit(rollout).lower(state, observation, run_key)
    lower_s = time.perf_counter() - start
    compiled = lowered.compile()
    compile_s = time.perf_counter() - start

    # Warm-up call (allocations, thread pools); its carry seeds the timed calls, so these start
    # mid-episode rather than all from an empty pallet.
    state, observation, run_key, _, _ = jax.block_until_ready(compiled(state, observation, run_key))
    run_s, cpu_s, total_reward, finished = [], [], 0.0, 0
    for _ in range(repeats):
        start, cpu_start = time.perf_counter(), time.process_time()
        state, observation, run_key, reward, done = jax.block_until_ready(compiled(state, observation, run_key))
        run_s.append(time.perf_counter() - start)
        cpu_s.append(time.process_time() - cpu_start)
        total_reward += float(reward)
        finished += int(done)
    return Measurement(
        lower_s=lower_s,
        compile_s=compile_s,
        reset_s=reset_s,
        run_s=run_s,
        process_cpu_s=cpu_s,
        steps_per_s=statistics.median(batch * num_steps / seconds for seconds in run_s),
        episodes_finished=finished,
        mean_reward_per_step=total_reward / (batch * num_steps * repeats),
    )


# -- command line --------------------------------------------------------------------------------


def device_kind() -> str:
    return jax.devices()[0].device_kind


def default_out_path(kind: str) -> str:
    slug = re.sub(r"[^a-z0-9]+", "_", kind.lower()).strip("_") or "unknown"
    return os.path.join(RESULTS_DIR, f"env_throughput_{slug}.json")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=list(DEFAULT_BATCH_SIZES))
    parser.add_argument("--steps", type=int, default=100, help="batched env steps per timed call (one lax.scan)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per batch size; the median is reported")
    parser.add_argument("--buffer", type=int, default=3, help="EnvConfig.buffer_size N (1..5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--binpack-id", default=BINPACK_ID, help="Jumanji env id of the peer")
    parser.add_argument("--skip-binpack", action="store_true", help="measure palletjax only")
    parser.add_argument("--with-com-mask", action="store_true",
                        help="also compute the centre-of-mass mask every step (off: the paper's masks only)")
    parser.add_argument("--out", default=None, help="JSON path (default benchmarks/results/env_throughput_<device>.json)")
    args = parser.parse_args(argv)
    for name in ("steps", "repeats"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if any(batch < 1 for batch in args.batch_sizes):
        parser.error(f"--batch-sizes must all be >= 1, got {args.batch_sizes}")
    return args


def format_rate(value: float | None) -> str:
    return "-" if value is None else f"{value:,.0f}"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    try:
        config = EnvConfig(buffer_size=args.buffer)
    except ValueError as error:
        sys.exit(f"--buffer: {error}")
    kind = device_kind()
    out_path = args.out or default_out_path(kind)
    print(f"device: {kind} ({jax.default_backend()}, {jax.device_count()} device(s)), jax {jax.__version__}")
    print(f"config: buffer {config.buffer_size}, {config.pallet_length}x{config.pallet_width}x{config.height_limit}, "
          f"{config.num_boxes} boxes, {config.num_actions} actions; {args.steps} steps x {args.repeats} repeats")

    binpack_status, binpack_env, jumanji_version = "ok", None, None
    if args.skip_binpack:
        binpack_status = "skipped: --skip-binpack"
    else:
        try:
            jumanji, binpack_env = import_binpack(args.binpack_id)
            jumanji_version = getattr(jumanji, "__version__", "unknown")
        except Exception as error:  # noqa: BLE001  any import or construction failure skips the peer, with its reason
            binpack_status = f"skipped: {type(error).__name__}: {error}"
    if binpack_status != "ok":
        print(f"BinPack {binpack_status}")

    palletjax_reset, palletjax_rollout = make_palletjax(config, args.steps, args.with_com_mask)
    if binpack_env is not None:
        binpack_reset, binpack_rollout = make_binpack(binpack_env, args.steps)

    load_at_start = os.getloadavg()  # on a shared CPU host, a load above the core count means contention
    rows = []
    for batch in args.batch_sizes:
        row: dict[str, Any] = {"batch_size": batch}
        pallet = measure(palletjax_reset, palletjax_rollout, batch, args.steps, args.repeats, args.seed)
        row["palletjax"] = pallet.to_json()
        print(f"[{kind}] palletjax batch {batch:>5}: {pallet.steps_per_s:>12,.0f} steps/s "
              f"(compile {pallet.compile_s:.1f} s)", flush=True)
        binpack_rate, row_status = None, binpack_status
        if binpack_env is not None:
            try:
                peer = measure(binpack_reset, binpack_rollout, batch, args.steps, args.repeats, args.seed)
                row["binpack"] = peer.to_json()
                binpack_rate = peer.steps_per_s
                print(f"[{kind}] BinPack   batch {batch:>5}: {peer.steps_per_s:>12,.0f} steps/s "
                      f"(compile {peer.compile_s:.1f} s)", flush=True)
            except Exception as error:  # noqa: BLE001  a peer failure (say, under a newer jax) is reported, not fatal
                row_status = f"failed: {type(error).__name__}: {error}"
                print(f"[{kind}] BinPack   batch {batch:>5}: {row_status}", flush=True)
        row["binpack_status"] = row_status
        row["ratio_palletjax_over_binpack"] = None if binpack_rate is None else pallet.steps_per_s / binpack_rate
        rows.append(row)

    payload = {
        "benchmark": "env_throughput",
        "device_kind": kind,
        "backend": jax.default_backend(),
        "device_count": jax.device_count(),
        "jax_version": jax.__version__,
        "jaxlib_version": jaxlib.__version__,
        "python_version": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "load_average_1_5_15min": {"start": load_at_start, "end": os.getloadavg()},
        "palletjax_config": {
            **dataclasses.asdict(config),
            "num_boxes": config.num_boxes,
            "num_actions": config.num_actions,
            "stability": "support",
            "termination_mask": "geometric",
            "planner": "random over support_mask",
            "wrapper": "palletjax.env.AutoReset",
            "with_com_mask": args.with_com_mask,
        },
        "binpack": {
            "status": binpack_status,
            "env_id": args.binpack_id,
            "jumanji_version": jumanji_version,
            "wrapper": "jumanji.wrappers.AutoResetWrapper",
            "planner": "random over action_mask",
            # The env's own summary (item and EMS counts, reward), object addresses dropped.
            "repr": None if binpack_env is None else re.sub(r" at 0x[0-9a-f]+", "", repr(binpack_env.unwrapped)),
        },
        "steps_per_call": args.steps,
        "repeats": args.repeats,
        "seed": args.seed,
        "steps_per_s": "median over repeats of batch * steps / wall seconds, after AOT compile and one warm-up call",
        "results": rows,
    }
    atomic_write_json(out_path, payload)

    print()
    print(f"{'batch':>6} {'palletjax steps/s':>18} {'BinPack steps/s':>16} {'ratio':>7} {'compile s (pj/bp)':>18}   [{kind}]")
    for row in rows:
        peer = row.get("binpack")
        ratio = row["ratio_palletjax_over_binpack"]
        compile_text = f"{row['palletjax']['compile_s']:.1f}/" + ("-" if peer is None else f"{peer['compile_s']:.1f}")
        print(f"{row['batch_size']:>6} {format_rate(row['palletjax']['steps_per_s']):>18} "
              f"{format_rate(None if peer is None else peer['steps_per_s']):>16} "
              f"{'-' if ratio is None else f'{ratio:.3f}':>7} {compile_text:>18}")
    if binpack_status != "ok":
        print(f"BinPack {binpack_status}")
    print(f"wrote {out_path}")
    return payload


if __name__ == "__main__":
    main()
