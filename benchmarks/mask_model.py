"""U-Net mask throughput: inference masks per second by batch size, the buffer mask per env step, and
training samples per second.

Three figures, each compiled ahead of time (`.lower().compile()`, timed on its own) and then timed
over `--repeats` calls with `block_until_ready`; the figure is the median:
  * inference: `MaskModel.predict` on B (heightmap, oriented box) pairs -> B masks of (L, W);
  * buffer mask: `MaskModel.buffer_mask` vmapped over E observations -> E x N x 6 masks, the work the
    learned mask adds to every batched environment step (N = --buffer);
  * training: one jitted Adam step on a batch of --train-batch-sizes samples.
Inputs are random heightmaps and boxes of the paper's sizes (the network's cost does not depend on
the values). Parameters are freshly initialised: speed does not depend on training either.
`--extra-inputs` adds planes the geometry derives (`mask_model.EXTRA_INPUTS`), computed inside every
timed call as the environment's mask and training compute them: run it with and without them to
see their cost.

    python benchmarks/mask_model.py                        # the paper grid, the default U-Net, JSON out
    python benchmarks/mask_model.py --batch-sizes 1 8 --env-batch-sizes 1 --train-batch-sizes 8 \\
        --features 8 16 --repeats 2 --out /tmp/mask_model.json   # a CPU smoke run
    python benchmarks/mask_model.py --extra-inputs support slack resting ring_slack wall_slack \\
        --out benchmarks/results/mask_model_planes.json         # the same with tipwall13s1's geometry planes
"""

from __future__ import annotations

import argparse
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
import numpy as np

from palletjax import mask_model
from palletjax.env import Palletization
from palletjax.io import atomic_write_json
from palletjax.types import EnvConfig

DEFAULT_BATCH_SIZES = (1, 8, 64, 512, 2048, 8192)
DEFAULT_ENV_BATCH_SIZES = (1, 64, 1024)
DEFAULT_TRAIN_BATCH_SIZES = (64, 256)
RESULTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def time_compiled(function: Callable, args: tuple, repeats: int, chain: Callable | None = None) -> dict[str, Any]:
    """AOT-compile `function(*args)`, warm it up, and time `repeats` calls.

    chain: maps (args, result) to the next call's args (training feeds its new state back in).
    """
    start = time.perf_counter()
    lowered = jax.jit(function).lower(*args)
    lower_s = time.perf_counter() - start
    start = time.perf_counter()
    compiled = lowered.compile()
    xla_compile_s = time.perf_counter() - start  # XLA's compilation alone, after lowering
    result = jax.block_until_ready(compiled(*args))
    args = chain(args, result) if chain else args
    run_s = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = jax.block_until_ready(compiled(*args))
        run_s.append(time.perf_counter() - start)
        args = chain(args, result) if chain else args
    return {"lower_s": lower_s, "xla_compile_s": xla_compile_s, "run_s": run_s, "median_s": statistics.median(run_s)}


def random_inputs(key: jax.Array, batch: int, config: EnvConfig) -> tuple[jax.Array, jax.Array]:
    """(B, L, W) int32 heightmaps (0..H/2) and (B, 3) int32 oriented paper boxes."""
    height_key, box_key, perm_key = jax.random.split(key, 3)
    heightmaps = jax.random.randint(height_key, (batch, config.pallet_length, config.pallet_width), 0,
                                    config.height_limit // 2 + 1)
    sizes = jnp.asarray(config.box_sizes, jnp.int32)[jax.random.randint(box_key, (batch,), 0, config.num_sizes)]
    order = jax.vmap(lambda k: jax.random.permutation(k, 3))(jax.random.split(perm_key, batch))
    return heightmaps.astype(jnp.int32), jnp.take_along_axis(sizes, order, axis=-1)


def run(args: argparse.Namespace) -> dict[str, Any]:
    config = EnvConfig(pallet_length=args.pallet[0], pallet_width=args.pallet[1], height_limit=args.pallet[2],
                       buffer_size=args.buffer)
    model = mask_model.MaskModel(mask_model.MaskModelConfig.for_env(config, features=tuple(args.features),
                                                                    extra_inputs=tuple(args.extra_inputs)))
    key = jax.random.PRNGKey(args.seed)
    params = model.init(key)
    num_params = int(sum(np.prod(leaf.shape) for leaf in jax.tree.leaves(params)))
    report: dict[str, Any] = {"model": model.config.to_json(), "num_params": num_params, "inference": [],
                              "buffer_mask": [], "train": []}

    for batch in args.batch_sizes:
        heightmaps, boxes = random_inputs(jax.random.fold_in(key, batch), batch, config)
        timing = time_compiled(model.predict, (params, heightmaps, boxes), args.repeats)
        timing.update(batch=batch, masks_per_s=batch / timing["median_s"])
        report["inference"].append(timing)
        print(f"  inference  B={batch:6d}  {timing['masks_per_s']:12.0f} masks/s  "
              f"(lower {timing['lower_s']:.1f} s, compile {timing['xla_compile_s']:.1f} s)", flush=True)

    env = Palletization(config)
    for batch in args.env_batch_sizes:
        _, timestep = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.fold_in(key, batch), batch))
        buffer_mask = jax.vmap(model.buffer_mask, in_axes=(None, 0, None))
        timing = time_compiled(buffer_mask, (params, timestep.observation, 0.5), args.repeats)
        per_env = timing["median_s"] / batch
        timing.update(envs=batch, masks_per_env=config.buffer_size * 6, env_steps_per_s=1.0 / per_env,
                      masks_per_s=batch * config.buffer_size * 6 / timing["median_s"])
        report["buffer_mask"].append(timing)
        print(f"  buffer     E={batch:6d}  {timing['env_steps_per_s']:12.0f} env-steps/s of mask "
              f"(N={config.buffer_size}: {timing['masks_per_s']:.0f} masks/s)", flush=True)

    train_config = mask_model.TrainConfig(batch_size=max(args.train_batch_sizes), learning_rate=1e-3)
    optimizer = mask_model.make_optimizer(train_config)
    step = mask_model.make_train_step(model, optimizer)
    for batch in args.train_batch_sizes:
        heightmaps, boxes = random_inputs(jax.random.fold_in(key, 10_000 + batch), batch, config)
        target = jax.random.uniform(key, heightmaps.shape)
        geometric = jnp.ones(heightmaps.shape, bool)
        data = mask_model.Batch(heightmaps, boxes, target, geometric)
        opt_state = optimizer.init(params)
        timing = time_compiled(step, (params, opt_state, data), args.repeats,
                               chain=lambda a, r: (r[0], r[1], a[2]))
        timing.update(batch=batch, samples_per_s=batch / timing["median_s"])
        report["train"].append(timing)
        print(f"  train      B={batch:6d}  {timing['samples_per_s']:12.0f} samples/s", flush=True)
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=list(DEFAULT_BATCH_SIZES))
    parser.add_argument("--env-batch-sizes", type=int, nargs="+", default=list(DEFAULT_ENV_BATCH_SIZES))
    parser.add_argument("--train-batch-sizes", type=int, nargs="+", default=list(DEFAULT_TRAIN_BATCH_SIZES))
    parser.add_argument("--features", type=int, nargs="+", default=[32, 64, 128])
    parser.add_argument("--pallet", type=int, nargs=3, default=(25, 25, 25), metavar=("L", "W", "H"))
    parser.add_argument("--buffer", type=int, default=3, help="N buffered boxes for the buffer-mask figure")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--extra-inputs", nargs="*", default=[], choices=sorted(mask_model.EXTRA_INPUTS),
                        metavar="NAME", help="geometry planes after the paper's 4 (mask_model.EXTRA_INPUTS: "
                                             + ", ".join(mask_model.EXTRA_INPUTS) + ")")
    parser.add_argument("--out", default=None, help="JSON path (default benchmarks/results/mask_model_<device>.json)")
    args = parser.parse_args(argv)
    for name in ("batch_sizes", "env_batch_sizes", "train_batch_sizes", "features"):
        if min(getattr(args, name)) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must all be >= 1, got {getattr(args, name)}")
    if args.repeats < 1:
        raise SystemExit(f"--repeats must be >= 1, got {args.repeats}")
    kind = jax.devices()[0].device_kind
    print(f"mask model throughput on {kind} ({jax.default_backend()}), features {args.features}", flush=True)
    report = run(args)
    report.update(device=kind, backend=jax.default_backend(), num_devices=jax.device_count(),
                  jax=jax.__version__, jaxlib=jaxlib.__version__, python=platform.python_version(),
                  argv=sys.argv[1:] if argv is None else argv)
    slug = re.sub(r"[^a-z0-9]+", "_", kind.lower()).strip("_") or "unknown"
    out = args.out or os.path.join(RESULTS_DIR, f"mask_model_{slug}.json")
    atomic_write_json(out, report)
    print(f"  written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
