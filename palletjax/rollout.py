"""Whole episodes under one jit: a planner acting in the environment until every episode is done."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from palletjax.env import Palletization
from palletjax.heuristics import Planner
from palletjax.types import EnvState


class EpisodeResult(NamedTuple):
    final_state: EnvState  # batched (E, ...) states at the end of each episode
    utilisation: jax.Array  # (E,) float32, placed volume / V_max
    num_placed: jax.Array  # (E,) int32 boxes placed
    episode_return: jax.Array  # (E,) float32, sum of rewards (equals utilisation for dense reward)


def make_run_episodes(env: Palletization, planner: Planner):
    """-> run(keys (E, 2)) -> EpisodeResult. Every episode lasts at most B steps (one box each)."""
    num_steps = env.config.num_boxes

    def run_one(key: jax.Array) -> tuple[EnvState, jax.Array]:
        reset_key, act_key = jax.random.split(key)
        state, timestep = env.reset(reset_key)

        def body(carry, step_key):
            state, timestep, total = carry
            action = planner(step_key, timestep.observation)
            next_state, next_timestep = env.step(state, action)
            # Once done, `step` is a no-op with reward 0, so a fixed-length scan is exact.
            return (next_state, next_timestep, total + next_timestep.reward), None

        keys = jax.random.split(act_key, num_steps)
        (state, _, total), _ = jax.lax.scan(body, (state, timestep, jnp.float32(0.0)), keys)
        return state, total

    def run(keys: jax.Array) -> EpisodeResult:
        states, returns = jax.vmap(run_one)(keys)
        utilisation = (states.placed_volume / env.config.max_volume).astype(jnp.float32)
        return EpisodeResult(states, utilisation, states.num_placed, returns)

    return jax.jit(run)
