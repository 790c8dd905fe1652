"""Classic baseline planners: pure, vmappable `(key, observation) -> action` functions.

All are restricted to a mask of the observation (the paper's support rule by default). Definitions
follow the PCT code (Zhao et al., ICLR 2022):
  DBL (deepest-bottom-left): minimise x + y + 100 z, z the resting height.
  HM (heightmap minimisation, Wang & Hauser): minimise x + y + 100 * sum(heightmap after placing).
  random: uniform over the masked placements.
When the mask is empty, DBL and HM return the best unmasked action and random draws uniformly over
the geometric mask (over every action if that is empty too); the environment rejects a placement its
judge does not accept, which ends the episode.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from palletjax import geometry
from palletjax.types import EnvConfig, Observation

Planner = Callable[[jax.Array, Observation], jax.Array]
PLANNER_NAMES = ("dbl", "hm", "random")
MASK_FIELDS = {"geometric": "geometric_mask", "support": "support_mask", "com": "com_mask"}


def _placement_terms(observation: Observation, config: EnvConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per action, (N, 6, L, W): resting height, footprint height-sum, and the sum after placing."""
    oriented = geometry.all_orientations(observation.buffer_dims).reshape(-1, 3)  # (N*6, 3)
    heightmap = observation.heightmap

    def terms(dims):
        resting = geometry.resting_height(heightmap, dims, config)
        covered = geometry.footprint_sum(heightmap, dims, config)
        after = jnp.sum(heightmap) - covered + dims[0] * dims[1] * (resting + dims[2])
        return resting, covered, after

    resting, covered, after = jax.vmap(terms)(oriented)
    shape = config.action_shape
    return resting.reshape(shape), covered.reshape(shape), after.reshape(shape)


def _cell_coordinates(config: EnvConfig) -> tuple[jax.Array, jax.Array]:
    """x and y of every action's corner cell, broadcastable to (N, 6, L, W)."""
    return (
        jnp.arange(config.pallet_length)[None, None, :, None],
        jnp.arange(config.pallet_width)[None, None, None, :],
    )


def _masked_argmin(cost: jax.Array, mask: jax.Array) -> jax.Array:
    """Flat index of the lowest cost among masked actions (lowest index on ties; any if none)."""
    cost = cost.astype(jnp.float32).reshape(-1)
    mask = mask.reshape(-1)
    masked = jnp.where(mask, cost, jnp.inf)
    return jnp.where(jnp.any(mask), jnp.argmin(masked), jnp.argmin(cost)).astype(jnp.int32)


def make_planner(name: str, config: EnvConfig, mask: str = "support") -> Planner:
    """Returns the named planner ("dbl", "hm", "random") restricted to the named observation mask."""
    if name not in PLANNER_NAMES:
        raise ValueError(f"planner must be one of {PLANNER_NAMES}, got {name!r}")
    if mask not in MASK_FIELDS:
        raise ValueError(f"planner mask must be one of {tuple(MASK_FIELDS)}, got {mask!r}")
    field = MASK_FIELDS[mask]
    cells_x, cells_y = _cell_coordinates(config)

    def allowed_mask(observation: Observation) -> jax.Array:
        chosen = getattr(observation, field)
        if chosen is None:  # raised while tracing, before anything runs
            raise ValueError(f"the planner's mask is {mask!r}, but the observation has no {field}: "
                             "build the environment with with_com_mask=True")
        return chosen

    def dbl(key: jax.Array, observation: Observation) -> jax.Array:
        del key
        resting, _, _ = _placement_terms(observation, config)
        return _masked_argmin(cells_x + cells_y + 100 * resting, allowed_mask(observation))

    def hm(key: jax.Array, observation: Observation) -> jax.Array:
        del key
        _, _, after = _placement_terms(observation, config)
        return _masked_argmin(cells_x + cells_y + 100 * after, allowed_mask(observation))

    def random(key: jax.Array, observation: Observation) -> jax.Array:
        # Uniform over the mask; over the geometric mask if it is empty; over everything if both are.
        # One draw: the r-th allowed action, found by a cumulative count (not a draw per action).
        allowed = allowed_mask(observation).reshape(-1)
        fallback = observation.geometric_mask.reshape(-1)
        choice = jnp.where(jnp.any(allowed), allowed, jnp.where(jnp.any(fallback), fallback, True))
        count = jnp.cumsum(choice.astype(jnp.int32))
        rank = jax.random.randint(key, (), 0, count[-1])
        return jnp.argmax(count > rank).astype(jnp.int32)

    return {"dbl": dbl, "hm": hm, "random": random}[name]
