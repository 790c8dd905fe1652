"""Box sequences: key -> the episode's boxes in arrival order, with their masses."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from palletjax.types import EnvConfig, EnvParams


class BoxSequence(NamedTuple):
    sizes: jax.Array  # (B,) int32, index into config.box_sizes, in arrival order
    masses: jax.Array  # (B,) float32, kg


def generate_boxes(key: jax.Array, config: EnvConfig, params: EnvParams) -> BoxSequence:
    """Shuffle the configured multiset of boxes and draw each box's mass uniformly in the params' range."""
    order_key, mass_key = jax.random.split(key)
    multiset = np.repeat(np.arange(config.num_sizes, dtype=np.int32), config.box_counts)  # (B,)
    sizes = jax.random.permutation(order_key, jnp.asarray(multiset))
    masses = jax.random.uniform(
        mass_key, (config.num_boxes,), jnp.float32, params.box_mass_min, params.box_mass_max
    )
    return BoxSequence(sizes=sizes, masses=masses)
