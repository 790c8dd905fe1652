"""Run in a fresh process with 4 host devices: labels on 1 device == labels on 4 (7 cells: uneven)."""

import os
import sys

os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_cpu_enable_async_dispatch", False)

from palletjax import physics  # noqa: E402
from palletjax.env import Judgement, Palletization, encode_action  # noqa: E402
from palletjax.types import EnvConfig  # noqa: E402


def accept(key, candidate, placement, features):
    return Judgement(jnp.bool_(True), candidate.placed_position, candidate.placed_quaternion)


def main() -> int:
    assert len(jax.devices()) == 4, jax.devices()
    config = EnvConfig(pallet_length=16, pallet_width=16, height_limit=16, box_sizes=((6, 6, 6), (10, 8, 6)),
                       box_counts=(1, 1), buffer_size=2)
    env = Palletization(config, stability=accept)
    state, _ = env.reset(jax.random.key(0))
    slot = int(np.nonzero(np.asarray(state.queue_sizes)[np.asarray(state.buffer_index)] == 0)[0][0])
    state, _ = env.step(state, encode_action(slot, 0, 5, 5, config))  # a 6x6x6 tower at (5..11, 5..11)
    states = jax.tree.map(lambda leaf: leaf[None], state)
    dims, masses = jnp.array([[10, 8, 6]]), jnp.array([3.0])
    # Cells across the tower's edge: stable, knife-edge and toppling placements; 7 cells, uneven on 4.
    cells = np.array([[3, 4], [2, 4], [1, 4], [0, 4], [3, 1], [3, 0], [4, 3]])
    pair = np.zeros(len(cells), np.int32)
    flat = cells[:, 0] * config.pallet_width + cells[:, 1]
    physics_config = physics.PhysicsConfig(max_free=2, free_tiers=(1,), max_static=1, settle_time=0.3, num_draws=2)
    results = {}
    for devices in (1, 4):
        labeller = physics.Labeller(config, physics_config, devices=devices)
        results[devices] = labeller.rollout_cells(jax.random.key(5), states, dims, masses, pair, flat)
        print(devices, results[devices].astype(int).tolist(), flush=True)
    assert results[1].any() and not results[1].all(), "the scene should mix stable and unstable cells"
    for devices, stable in results.items():
        np.testing.assert_array_equal(stable, results[1], err_msg=f"{devices} devices differ from 1")
    print("identical")
    return 0


if __name__ == "__main__":
    sys.exit(main())
