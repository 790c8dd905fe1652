"""The palletization environment: pure `reset` / `step` / `observe`, jit- and vmap-able.

The `Palletization` object holds only static configuration and the injected stability judge; every
episode fact lives in `EnvState`. An infeasible or unstable action is a flag (reward 0, episode over),
never an exception under jit; only a concrete action index out of range (an eager call's) raises.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from palletjax import geometry
from palletjax.generator import generate_boxes
from palletjax.types import (
    NUM_ORIENTATIONS,
    EnvConfig,
    EnvParams,
    EnvState,
    Observation,
    Placement,
    TimeStep,
    box_size_table,
)


class Judgement(NamedTuple):
    """A stability judge's verdict on the candidate state (the new box added at its nominal pose)."""

    stable: jax.Array  # () bool: every box stayed put
    placed_position: jax.Array  # (B, 3) float32, settled centres to keep (inches)
    placed_quaternion: jax.Array  # (B, 4) float32, settled orientations to keep


class StabilityJudge(Protocol):
    """Decides whether a placement stands. Pure; called inside `step` under jit."""

    def __call__(
        self,
        key: jax.Array,
        candidate: EnvState,
        placement: Placement,
        features: geometry.PlacementFeatures,
    ) -> Judgement: ...


def support_judge(key, candidate, placement, features) -> Judgement:
    """Stable iff the paper's 60/80/95 % support rule accepts the cell; poses stay nominal."""
    del key
    rule = geometry.support_rule(features, placement.dims)
    return Judgement(
        rule[placement.corner[0], placement.corner[1]],
        candidate.placed_position,
        candidate.placed_quaternion,
    )


support_judge.needs_com = False  # reads the support count only


def com_judge(key, candidate, placement, features) -> Judgement:
    """Stable iff the box centre lies inside its support hull (the PCT / GOPT check); poses nominal."""
    del key
    x, y = placement.corner[0], placement.corner[1]
    stable = features.com_inside[x, y] & features.geometric[x, y]
    return Judgement(stable, candidate.placed_position, candidate.placed_quaternion)


ANALYTIC_JUDGES: dict[str, StabilityJudge] = {"support": support_judge, "com": com_judge}
MASK_NAMES = ("geometric", "support", "com")
TerminationMask = str | Callable[[Observation], jax.Array]


def encode_action(slot, orientation, x, y, config: EnvConfig):
    """(slot, orientation, x, y) -> flat index over (N, 6, L, W). Works on ints and arrays."""
    return ((slot * NUM_ORIENTATIONS + orientation) * config.pallet_length + x) * config.pallet_width + y


def decode_action(action, config: EnvConfig):
    """Flat index -> (slot, orientation, x, y); the inverse of `encode_action`."""
    y = action % config.pallet_width
    rest = action // config.pallet_width
    x = rest % config.pallet_length
    rest = rest // config.pallet_length
    return rest // NUM_ORIENTATIONS, rest % NUM_ORIENTATIONS, x, y


def validate_action(action: int, config: EnvConfig) -> None:
    """Eager check for the non-jitted API: raises ValueError naming the range."""
    value = np.asarray(action)
    if value.shape != () or not np.issubdtype(value.dtype, np.integer):
        raise ValueError(f"action must be an integer scalar, got {action!r}")
    if not 0 <= int(value) < config.num_actions:
        raise ValueError(
            f"action must be in 0..{config.num_actions - 1} (N={config.buffer_size} x 6 x "
            f"{config.pallet_length} x {config.pallet_width}), got {int(value)}"
        )


class Palletization:
    """Online palletization with a buffer of N boxes, 6 orientations and a 1-inch grid."""

    def __init__(
        self,
        config: EnvConfig = EnvConfig(),
        params: EnvParams = EnvParams(),
        stability: str | StabilityJudge = "support",
        termination_mask: TerminationMask = "geometric",
        with_com_mask: bool = True,
    ):
        """Args:
        config: static sizes; validated on construction.
        params: default traced parameters (box masses); `reset` accepts others.
        stability: "support", "com", "physics" (MJX, default PhysicsConfig), or any StabilityJudge
          such as `physics.PhysicsJudge(config, physics_config)`.
        termination_mask: the mask under which "no placement left" ends an episode: one of
          "geometric", "support", "com", or a function Observation -> (N, 6, L, W) bool.
        with_com_mask: put the centre-of-mass mask in observations (about 40 % of a step's cost);
          when False, `Observation.com_mask` is None.
        """
        config.validate()
        params.validate()
        if isinstance(stability, str):
            if stability == "physics":
                # The one import against the data flow: physics builds on this module, so it is
                # imported only when asked for. PhysicsJudge(config, ...) gives control of its settings.
                from palletjax.physics import PhysicsJudge

                stability = PhysicsJudge(config)
            elif stability not in ANALYTIC_JUDGES:
                raise ValueError(
                    f"stability must be one of {sorted(ANALYTIC_JUDGES) + ['physics']} or a StabilityJudge, "
                    f"got {stability!r}"
                )
            else:
                stability = ANALYTIC_JUDGES[stability]
        if isinstance(termination_mask, str) and termination_mask not in MASK_NAMES:
            raise ValueError(f"termination_mask must be one of {MASK_NAMES} or a callable, got {termination_mask!r}")
        self.config = config
        self.params = params
        self.judge = stability
        if not with_com_mask and (termination_mask == "com" or stability is com_judge):
            raise ValueError("with_com_mask=False, but stability or termination_mask asks for the com rule")
        self.termination_mask = termination_mask
        self.with_com_mask = with_com_mask

    # -- episode start -------------------------------------------------------------------------

    def initial_state(self, key: jax.Array, params: EnvParams | None = None) -> EnvState:
        """A fresh episode's state: an empty pallet and the first N boxes in the buffer."""
        config = self.config
        if params is None:
            params = self.params
        else:
            params.validate()  # concrete parameters only; traced ones are the caller's to check
        boxes_key, state_key = jax.random.split(key)
        boxes = generate_boxes(boxes_key, config, params)
        num_boxes, slots = config.num_boxes, config.buffer_size
        return EnvState(
            heightmap=jnp.zeros((config.pallet_length, config.pallet_width), jnp.int32),
            queue_sizes=boxes.sizes,
            queue_masses=boxes.masses,
            next_in_queue=jnp.int32(slots),
            buffer_index=jnp.arange(slots, dtype=jnp.int32),
            buffer_valid=jnp.ones((slots,), bool),
            placed_corner=jnp.zeros((num_boxes, 3), jnp.int32),
            placed_dims=jnp.zeros((num_boxes, 3), jnp.int32),
            placed_masses=jnp.zeros((num_boxes,), jnp.float32),
            placed_sizes=jnp.full((num_boxes,), -1, jnp.int32),
            placed_position=jnp.zeros((num_boxes, 3), jnp.float32),
            placed_quaternion=jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32), (num_boxes, 1)),
            num_placed=jnp.int32(0),
            placed_volume=jnp.int32(0),
            step_count=jnp.int32(0),
            done=jnp.bool_(False),
            key=state_key,
        )

    def reset(self, key: jax.Array, params: EnvParams | None = None) -> tuple[EnvState, TimeStep]:
        """Start an episode. key: (2,) PRNG key. `done` already if the termination mask allows nothing
        on the empty pallet (possible only with a callable mask: every box fits the empty pallet, the
        support rule accepts the floor, and EnvConfig bounds com_margin so the com rule does too)."""
        state = self.initial_state(key, params)
        observation = self.observe(state)
        state = state.replace(done=~self.any_placement_left(state, observation))
        return state, self._timestep(state, observation, jnp.float32(0.0), jnp.bool_(False))

    # -- observation ---------------------------------------------------------------------------

    def buffer_dims(self, state: EnvState) -> jax.Array:
        """(N, 3) int32 dims (as listed) of the boxes in the buffer; 0 for empty slots."""
        dims = box_size_table(self.config)[state.queue_sizes[state.buffer_index]]
        return jnp.where(state.buffer_valid[:, None], dims, 0)

    def observe(self, state: EnvState) -> Observation:
        """Heightmap, buffer and the three analytic masks of a state."""
        buffer_dims = self.buffer_dims(state)
        masks = geometry.buffer_masks(
            state.heightmap, buffer_dims, state.buffer_valid, self.config, self.with_com_mask
        )
        return Observation(
            heightmap=state.heightmap,
            buffer_dims=buffer_dims,
            buffer_valid=state.buffer_valid,
            geometric_mask=masks.geometric,
            support_mask=masks.support,
            com_mask=masks.com,
        )

    def any_placement_left(self, state: EnvState, observation: Observation | None = None) -> jax.Array:
        """() bool: some buffered box has a placement under the termination mask."""
        if self.termination_mask == "geometric" and observation is None:
            mask = geometry.buffer_geometric_mask(
                state.heightmap, self.buffer_dims(state), state.buffer_valid, self.config
            )
        else:
            observation = self.observe(state) if observation is None else observation
            if callable(self.termination_mask):
                mask = self.termination_mask(observation)
            else:
                mask = getattr(observation, f"{self.termination_mask}_mask")
        return jnp.any(mask)

    # -- transition ----------------------------------------------------------------------------

    def transition(self, state: EnvState, action: jax.Array) -> tuple[EnvState, jax.Array, jax.Array]:
        """Apply an action without observing: -> (next state, reward (), placed_ok ()).

        `done` in the returned state covers a failed action and all boxes placed; the
        no-placement-left rule needs masks and is applied by `step`. A concrete action (an eager call,
        or a constant closed over inside jit) that is not an index in 0..num_actions-1 raises
        ValueError; a traced one ends the episode with reward 0.
        """
        config = self.config
        if not isinstance(action, jax.core.Tracer):  # eager call: a bad index is an error, not a failed step
            validate_action(action, config)
        action = jnp.asarray(action, jnp.int32)
        in_range = (action >= 0) & (action < config.num_actions)
        slot, orientation, x, y = decode_action(jnp.clip(action, 0, config.num_actions - 1), config)
        queue_index = state.buffer_index[slot]
        size_index = state.queue_sizes[queue_index]
        dims = geometry.oriented_dims(box_size_table(config)[size_index], orientation)
        # The hull test only where a judge may read it: a judge says `needs_com = False` to skip it.
        needs_com = getattr(self.judge, "needs_com", True)
        features = geometry.placement_features(state.heightmap, dims, config, with_com=needs_com)
        resting = features.resting_height[x, y]
        feasible = in_range & state.buffer_valid[slot] & features.geometric[x, y] & ~state.done
        placement = Placement(slot, orientation, jnp.stack([x, y, resting]), dims)

        index = state.num_placed
        centre = jnp.stack([x, y, resting]).astype(jnp.float32) + dims.astype(jnp.float32) / 2.0
        covered = geometry.footprint(x, y, dims, config)
        volume = dims[0] * dims[1] * dims[2]
        next_index = state.next_in_queue
        has_next = next_index < config.num_boxes
        candidate = state.replace(
            heightmap=jnp.where(covered, resting + dims[2], state.heightmap),
            placed_corner=state.placed_corner.at[index].set(placement.corner),
            placed_dims=state.placed_dims.at[index].set(dims),
            placed_masses=state.placed_masses.at[index].set(state.queue_masses[queue_index]),
            placed_sizes=state.placed_sizes.at[index].set(size_index),
            placed_position=state.placed_position.at[index].set(centre),
            placed_quaternion=state.placed_quaternion.at[index].set(jnp.array([1.0, 0.0, 0.0, 0.0])),
            num_placed=index + 1,
            placed_volume=state.placed_volume + volume,
            buffer_index=state.buffer_index.at[slot].set(jnp.where(has_next, next_index, queue_index)),
            buffer_valid=state.buffer_valid.at[slot].set(has_next),
            next_in_queue=jnp.minimum(next_index + 1, config.num_boxes),
        )
        key, judge_key = jax.random.split(state.key)
        # After the last box, index == B: the scatter is dropped, and done keeps the old state anyway.
        judgement = self.judge(judge_key, candidate, placement, features)
        placed_ok = feasible & judgement.stable
        candidate = candidate.replace(
            placed_position=judgement.placed_position, placed_quaternion=judgement.placed_quaternion
        )
        next_state = jax.tree.map(lambda new, old: jnp.where(placed_ok, new, old), candidate, state)
        next_state = next_state.replace(
            key=key,
            step_count=state.step_count + (~state.done).astype(jnp.int32),
            done=state.done | ~placed_ok | (next_state.num_placed == config.num_boxes),
        )
        reward = jnp.where(placed_ok, volume / config.max_volume, 0.0).astype(jnp.float32)
        return next_state, reward, placed_ok

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, TimeStep]:
        """Place the box the action names. action: () int32 flat index over (N, 6, L, W)."""
        next_state, reward, placed_ok = self.transition(state, action)
        observation = self.observe(next_state)
        done = next_state.done | ~self.any_placement_left(next_state, observation)
        next_state = next_state.replace(done=done)
        return next_state, self._timestep(next_state, observation, reward, placed_ok)

    def _timestep(self, state: EnvState, observation: Observation, reward, placed_ok) -> TimeStep:
        return TimeStep(
            observation=observation,
            reward=reward,
            discount=jnp.where(state.done, 0.0, 1.0).astype(jnp.float32),
            done=state.done,
            utilisation=(state.placed_volume / self.config.max_volume).astype(jnp.float32),
            num_placed=state.num_placed,
            placed_ok=placed_ok,
        )


class AutoReset:
    """Wraps an environment so a finished episode restarts in the same call, for batched training.

    The returned timestep of a finishing step carries the step's reward, `done=True`, and the
    observation of the new episode (the Jumanji / gymnax convention). With the geometric termination
    mask the masks are computed once per step (the done test uses the cheap geometric mask alone);
    another termination mask observes the finished state too, for the done test, before the returned
    state is observed. A restarted episode is `done` at once where `reset`'s would be (a callable
    termination mask that allows nothing on the empty pallet).
    """

    def __init__(self, env: Palletization):
        self.env = env
        self.config = env.config

    def reset(self, key: jax.Array, params: EnvParams | None = None) -> tuple[EnvState, TimeStep]:
        return self.env.reset(key, params)

    def step(
        self, state: EnvState, action: jax.Array, params: EnvParams | None = None
    ) -> tuple[EnvState, TimeStep]:
        """`env.step`, restarting a finished episode with `params` (the env's own if None)."""
        env = self.env
        next_state, reward, placed_ok = env.transition(state, action)
        done = next_state.done | ~env.any_placement_left(next_state)
        finished = next_state.replace(done=done)
        reset_key, key = jax.random.split(next_state.key)
        fresh = env.initial_state(reset_key, params)
        if callable(env.termination_mask):  # as `reset`: the named masks always allow the empty pallet
            fresh = fresh.replace(done=~env.any_placement_left(fresh))
        next_state = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, finished.replace(key=key))
        # The finished episode's reward, done and utilisation, with the next episode's observation.
        return next_state, env._timestep(finished, env.observe(next_state), reward, placed_ok)
