"""Whole episodes under one jit: a planner acting in the environment until every episode is done."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from palletjax.env import Palletization
from palletjax.geometry import oriented_dims
from palletjax.heuristics import Planner
from palletjax.types import EnvConfig, EnvState, box_size_table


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


def make_visited_states(env: Palletization, planner: Planner, num_steps: int | None = None):
    """-> visit(keys (E, 2)) -> EnvState (E, T, ...): the state before each of T steps of each episode.

    States after an episode ended repeat its last state (`done` set); filter on `done` / `num_placed`.
    """
    num_steps = env.config.num_boxes if num_steps is None else num_steps

    def visit_one(key: jax.Array) -> EnvState:
        reset_key, act_key = jax.random.split(key)
        state, timestep = env.reset(reset_key)

        def body(carry, step_key):
            state, timestep = carry
            action = planner(step_key, timestep.observation)
            next_state, next_timestep = env.step(state, action)
            return (next_state, next_timestep), state

        _, states = jax.lax.scan(body, (state, timestep), jax.random.split(act_key, num_steps))
        return states

    return jax.jit(jax.vmap(visit_one))


def states_at_fill_levels(env: Palletization, planner: Planner, key: jax.Array, num_episodes: int,
                          fill_levels: tuple[int, ...]) -> tuple[EnvState, np.ndarray]:
    """Host helper: for each episode and each fill level n, the live state with n boxes placed.

    Returns (states (M, ...), fill (M,) int numpy). Episodes that ended before
    reaching a level contribute nothing at it.
    """
    states = make_visited_states(env, planner, max(fill_levels) + 1)(jax.random.split(key, num_episodes))
    placed = np.asarray(states.num_placed)  # (E, T)
    done = np.asarray(states.done)
    picks, fills = [], []
    for episode in range(num_episodes):
        for level in fill_levels:
            steps = np.nonzero((placed[episode] == level) & ~done[episode])[0]
            if len(steps):
                picks.append((episode, steps[0]))
                fills.append(level)
    episode_index = np.array([p[0] for p in picks], np.int64)
    step_index = np.array([p[1] for p in picks], np.int64)
    chosen = jax.tree.map(lambda leaf: leaf[episode_index, step_index], states)
    return chosen, np.asarray(fills)


def first_buffer_box(key: jax.Array, states: EnvState, config: EnvConfig) -> tuple[jax.Array, jax.Array]:
    """For batched live states (P, ...): the box in the first filled buffer slot of each, in a uniformly
    random orientation. (Slot 0 is emptied once the queue runs out while later slots still hold boxes;
    a state with every slot empty is done, and its slot 0 box, already placed, is returned.)

    Returns (dims (P, 3) int32 oriented inches, masses (P,) float32 kg): the (state, box) pairs that
    the labelling benchmarks and experiments label.
    """
    rows = jnp.arange(states.buffer_index.shape[0])
    slot = jnp.argmax(states.buffer_valid, axis=1)  # (P,) first filled slot; 0 if none
    queue_index = states.buffer_index[rows, slot]
    sizes = states.queue_sizes[rows, queue_index]
    orientation = jax.random.randint(key, (len(rows),), 0, 6)
    dims = oriented_dims(box_size_table(config)[sizes], orientation)
    return dims, states.queue_masses[rows, queue_index]
