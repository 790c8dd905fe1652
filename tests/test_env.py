"""The environment: heightmaps, termination, volume accounting, buffer, tracing, keys, vmap, bad input.

Hand-computed cases use TINY_CONFIG (6 x 5 pallet, 10 in tall; size 0 is 3x2x1, size 1 a 2x2x2 cube)
with the arrival order fixed by `with_boxes`, and either the paper's support judge or `accept_all`
(which isolates the heightmap arithmetic from the stability rule).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import (
    PAPER_CONFIG,
    SMALL_CONFIG,
    TINY_CONFIG,
    accept_all,
    action,
    assert_trees_equal,
    reference_masks,
    replay_heightmap,
    trees_equal,
    with_boxes,
    with_heightmap,
)
from palletjax import geometry
from palletjax.env import AutoReset, Palletization, decode_action, encode_action, validate_action
from palletjax.heuristics import make_planner
from palletjax.rollout import first_buffer_box, make_run_episodes
from palletjax.types import ORIENTATIONS, EnvConfig, EnvParams

TINY_ENV = Palletization(TINY_CONFIG, stability=accept_all)
TINY_SUPPORT_ENV = Palletization(TINY_CONFIG)  # the paper's support judge
_tiny_step = jax.jit(TINY_ENV.step)
_tiny_support_step = jax.jit(TINY_SUPPORT_ENV.step)

SMALL_ENV = Palletization(SMALL_CONFIG)
SMALL_AUTO = AutoReset(SMALL_ENV)
_small_reset = jax.jit(SMALL_ENV.reset)
_small_step = jax.jit(SMALL_ENV.step)
_SMALL_RUN_RANDOM = make_run_episodes(SMALL_ENV, make_planner("random", SMALL_CONFIG, mask="geometric"))


def tiny_state(sizes=(0, 1, 0, 1), env=TINY_ENV):
    """An empty TINY pallet with the given arrival order (size indices)."""
    return with_boxes(env.initial_state(jax.random.PRNGKey(0)), sizes)


# -- actions -------------------------------------------------------------------------------------


def test_encode_decode_round_trip_over_every_action():
    config = EnvConfig(buffer_size=3)
    flat = jnp.arange(config.num_actions)
    slot, orientation, x, y = decode_action(flat, config)
    np.testing.assert_array_equal(encode_action(slot, orientation, x, y, config), flat)
    # The flat index is C order over (N, 6, L, W).
    expected = np.unravel_index(np.arange(config.num_actions), config.action_shape)
    for got, want in zip((slot, orientation, x, y), expected):
        np.testing.assert_array_equal(got, want)
    assert encode_action(1, 2, 3, 4, config) == ((1 * 6 + 2) * 25 + 3) * 25 + 4 == 5079
    assert decode_action(5079, config) == (1, 2, 3, 4)
    assert encode_action(2, 5, 24, 24, config) == config.num_actions - 1 == 11249


def test_validate_action_names_the_range():
    config = PAPER_CONFIG  # N = 1: 1 x 6 x 25 x 25 = 3750 actions
    validate_action(0, config)
    validate_action(3749, config)
    validate_action(np.int32(12), config)
    for bad in (3750, -1, 10**9):
        with pytest.raises(ValueError, match=r"action must be in 0\.\.3749 \(N=1 x 6 x 25 x 25\)"):
            validate_action(bad, config)
    for bad in (1.5, "3", [1, 2], np.zeros(2, np.int32)):
        with pytest.raises(ValueError, match="action must be an integer scalar"):
            validate_action(bad, config)


# -- heightmaps ----------------------------------------------------------------------------------

AFTER_ONE = np.array(
    [[1, 1, 0, 0, 0],
     [1, 1, 0, 0, 0],
     [1, 1, 0, 0, 0],
     [0, 0, 0, 0, 0],
     [0, 0, 0, 0, 0],
     [0, 0, 0, 0, 0]]
)  # fmt: skip
AFTER_TWO = np.array(
    [[3, 3, 0, 0, 0],
     [3, 3, 0, 0, 0],
     [1, 1, 0, 0, 0],
     [0, 0, 0, 0, 0],
     [0, 0, 0, 0, 0],
     [0, 0, 0, 0, 0]]
)  # fmt: skip
AFTER_THREE = np.array(
    [[3, 3, 0, 0, 0],
     [3, 4, 4, 4, 0],
     [1, 4, 4, 4, 0],
     [0, 0, 0, 0, 0],
     [0, 0, 0, 0, 0],
     [0, 0, 0, 0, 0]]
)  # fmt: skip
AFTER_FOUR = np.array(
    [[3, 3, 0, 0, 0],
     [3, 4, 4, 4, 0],
     [1, 4, 4, 4, 0],
     [0, 0, 0, 0, 0],
     [0, 0, 0, 2, 2],
     [0, 0, 0, 2, 2]]
)  # fmt: skip
# The four placements: (orientation, x, y). 1: the 3x2x1 flat at the corner. 2: the cube on top of
# it (fully supported, rests at 1). 3: the 3x2x1 turned to 2x3x1 (orientation 2) at (1, 1), whose
# footprint x 1..2, y 1..3 holds heights 3, 1, 0, 0, 0, 0: it rests on the max, 3. 4: the cube on
# the floor at (4, 3).
TINY_ACTIONS = [(0, 0, 0), (0, 0, 0), (2, 1, 1), (0, 4, 3)]


def test_heightmap_after_one_placement():
    state, timestep = _tiny_step(tiny_state(), action(TINY_CONFIG, 0, 0, 0, 0))
    np.testing.assert_array_equal(state.heightmap, AFTER_ONE)
    np.testing.assert_array_equal(timestep.observation.heightmap, AFTER_ONE)
    np.testing.assert_array_equal(state.placed_corner[0], [0, 0, 0])
    np.testing.assert_array_equal(state.placed_dims[0], [3, 2, 1])
    np.testing.assert_allclose(state.placed_position[0], [1.5, 1.0, 0.5])
    assert int(state.num_placed) == 1 and int(state.placed_volume) == 6
    assert bool(timestep.placed_ok) and not bool(timestep.done)
    assert float(timestep.reward) == pytest.approx(6 / 300)
    # The cube (size 1) moved into the buffer.
    np.testing.assert_array_equal(timestep.observation.buffer_dims, [[2, 2, 2]])


def test_heightmaps_after_several_placements_including_stacking():
    state = tiny_state()
    rewards = []
    for (orientation, x, y), expected in zip(TINY_ACTIONS, [AFTER_ONE, AFTER_TWO, AFTER_THREE, AFTER_FOUR]):
        state, timestep = _tiny_step(state, action(TINY_CONFIG, 0, orientation, x, y))
        np.testing.assert_array_equal(state.heightmap, expected)
        assert bool(timestep.placed_ok)
        rewards.append(float(timestep.reward))
    np.testing.assert_array_equal(state.placed_corner, [[0, 0, 0], [0, 0, 1], [1, 1, 3], [4, 3, 0]])
    np.testing.assert_array_equal(state.placed_dims, [[3, 2, 1], [2, 2, 2], [2, 3, 1], [2, 2, 2]])
    np.testing.assert_array_equal(state.placed_sizes, [0, 1, 0, 1])
    np.testing.assert_allclose(
        state.placed_position, [[1.5, 1.0, 0.5], [1.0, 1.0, 2.0], [2.0, 2.5, 3.5], [5.0, 4.0, 1.0]]
    )
    np.testing.assert_allclose(rewards, [6 / 300, 8 / 300, 6 / 300, 8 / 300], rtol=1e-6)
    assert int(state.placed_volume) == 28
    assert float(timestep.utilisation) == pytest.approx(28 / 300)
    assert bool(timestep.done) and float(timestep.discount) == 0.0  # all 4 boxes placed
    np.testing.assert_array_equal(replay_heightmap(state.placed_corner, state.placed_dims, TINY_CONFIG), AFTER_FOUR)


def test_stacking_on_a_box_passes_the_support_judge():
    state, first = _tiny_support_step(tiny_state(env=TINY_SUPPORT_ENV), action(TINY_CONFIG, 0, 0, 0, 0))
    state, second = _tiny_support_step(state, action(TINY_CONFIG, 0, 0, 0, 0))
    assert bool(first.placed_ok) and bool(second.placed_ok) and not bool(second.done)
    np.testing.assert_array_equal(state.heightmap, AFTER_TWO)
    np.testing.assert_array_equal(state.placed_corner[1], [0, 0, 1])


# -- termination ---------------------------------------------------------------------------------


def assert_failed_step(before, after, timestep):
    """A rejected action: reward 0, episode over, nothing placed."""
    assert float(timestep.reward) == 0.0
    assert not bool(timestep.placed_ok)
    assert bool(timestep.done) and bool(after.done) and float(timestep.discount) == 0.0
    np.testing.assert_array_equal(after.heightmap, before.heightmap)
    assert int(after.num_placed) == int(before.num_placed)
    assert int(after.placed_volume) == int(before.placed_volume)
    np.testing.assert_array_equal(after.buffer_index, before.buffer_index)
    np.testing.assert_array_equal(after.placed_corner, before.placed_corner)
    assert int(after.step_count) == int(before.step_count) + 1


@pytest.mark.parametrize(
    "bad_action",
    [
        # After the first placement the buffer holds the 2x2x2 cube.
        action(TINY_CONFIG, 0, 0, 5, 0),  # 2 long at x = 5 on a 6-cell pallet
        action(TINY_CONFIG, 0, 0, 0, 4),  # 2 wide at y = 4 on a 5-cell pallet
        action(TINY_CONFIG, 0, 3, 5, 4),  # any orientation of the cube
        jnp.int32(-1),
        jnp.int32(TINY_CONFIG.num_actions),
    ],
)
def test_infeasible_action_ends_the_episode_with_reward_zero(bad_action):
    before, _ = _tiny_step(tiny_state(), action(TINY_CONFIG, 0, 0, 0, 0))
    after, timestep = _tiny_step(before, bad_action)
    assert_failed_step(before, after, timestep)
    # Control: from the same state a feasible action at the far corner goes through.
    _, control = _tiny_step(before, action(TINY_CONFIG, 0, 0, 4, 3))
    assert bool(control.placed_ok) and not bool(control.done)


def test_eager_step_refuses_an_action_out_of_range():
    state = tiny_state()
    for bad in (-1, TINY_CONFIG.num_actions, jnp.int32(TINY_CONFIG.num_actions)):
        with pytest.raises(ValueError, match=rf"action must be in 0\.\.{TINY_CONFIG.num_actions - 1} \(N=1 x 6 x 6 x 5\)"):
            TINY_ENV.step(state, bad)
    with pytest.raises(ValueError, match="action must be an integer scalar"):
        TINY_ENV.step(state, 1.5)
    # In range, the eager step is the jitted one.
    eager, _ = TINY_ENV.step(state, action(TINY_CONFIG, 0, 0, 0, 0))
    jitted, _ = _tiny_step(state, action(TINY_CONFIG, 0, 0, 0, 0))
    np.testing.assert_array_equal(eager.heightmap, jitted.heightmap)


def test_action_over_the_height_limit_ends_the_episode():
    before = with_heightmap(tiny_state(), np.full((6, 5), 9))  # 9 + 1 = 10 fits; 9 + 2 does not
    after, timestep = _tiny_step(before, action(TINY_CONFIG, 0, 1, 0, 0))  # orientation 1: 3x1x2
    assert_failed_step(before, after, timestep)
    after, timestep = _tiny_step(before, action(TINY_CONFIG, 0, 0, 0, 0))  # 3x2x1 lying flat
    assert bool(timestep.placed_ok)


def test_unstable_action_ends_the_episode_under_the_support_judge():
    state = tiny_state(env=TINY_SUPPORT_ENV)
    for orientation, x, y in TINY_ACTIONS[:2]:
        state, _ = _tiny_support_step(state, action(TINY_CONFIG, 0, orientation, x, y))
    # The third placement (1 of 6 cells supported) that accept_all allowed is rejected here.
    after, timestep = _tiny_support_step(state, action(TINY_CONFIG, 0, *TINY_ACTIONS[2]))
    assert_failed_step(state, after, timestep)
    np.testing.assert_array_equal(after.heightmap, AFTER_TWO)


def test_placing_every_box_ends_the_episode():
    config = EnvConfig(pallet_length=4, pallet_width=4, height_limit=4, box_sizes=((2, 2, 2),), box_counts=(2,))
    env = Palletization(config)
    step = jax.jit(env.step)
    state, timestep = jax.jit(env.reset)(jax.random.PRNGKey(0))
    state, timestep = step(state, action(config, 0, 0, 0, 0))
    assert bool(timestep.placed_ok) and not bool(timestep.done)
    # `transition` alone (no masks) already marks the episode over once the count is reached.
    after, reward, placed_ok = jax.jit(env.transition)(state, action(config, 0, 0, 2, 2))
    assert bool(placed_ok) and bool(after.done) and int(after.num_placed) == 2
    assert float(reward) == pytest.approx(8 / 64)
    state, timestep = step(state, action(config, 0, 0, 2, 2))
    assert bool(timestep.done) and int(timestep.num_placed) == 2
    assert float(timestep.utilisation) == pytest.approx(16 / 64)
    assert not bool(timestep.observation.buffer_valid[0])
    assert not bool(timestep.observation.geometric_mask.any())


def test_no_placement_left_ends_the_episode():
    # Two 4x4x4 cubes on a 4x4x4 pallet: the first fills it, the second fits nowhere.
    config = EnvConfig(pallet_length=4, pallet_width=4, height_limit=4, box_sizes=((4, 4, 4),), box_counts=(2,))
    env = Palletization(config)
    state, timestep = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert not bool(timestep.done)
    state, timestep = jax.jit(env.step)(state, action(config, 0, 0, 0, 0))
    assert bool(timestep.placed_ok) and float(timestep.reward) == 1.0
    assert bool(timestep.done) and int(timestep.num_placed) == 1
    assert bool(timestep.observation.buffer_valid[0])  # the second box is there, with nowhere to go


@pytest.mark.parametrize("termination_mask, done", [("geometric", False), ("com", False), ("support", True)])
def test_termination_mask_decides_when_no_placement_is_left(termination_mask, done):
    # A 3 x 1 pallet, 2 in tall. After a 2x1x1 box at x 0..1 the heights are [1, 1, 0]; the 3x1x1
    # box fits only lying along x (resting 1, top 2). That cell has 2 of 3 cells supported (67 %) and
    # 2 of its 4 corner samples (cells 0 and 2, each counted twice): the support rule rejects it, the
    # CoM rule accepts it (centre 1.5 inside [0, 2]), and it is geometric.
    config = EnvConfig(
        pallet_length=3, pallet_width=1, height_limit=2, box_sizes=((2, 1, 1), (3, 1, 1)), box_counts=(1, 1)
    )
    env = Palletization(config, termination_mask=termination_mask)
    state = with_boxes(env.initial_state(jax.random.PRNGKey(0)), [0, 1])
    state, timestep = jax.jit(env.step)(state, action(config, 0, 0, 0, 0))
    assert bool(timestep.placed_ok)
    np.testing.assert_array_equal(state.heightmap, [[1], [1], [0]])
    observation = timestep.observation
    assert int(observation.geometric_mask.sum()) == 2  # orientations 0 and 1 are both 3x1x1
    assert (bool(observation.support_mask.any()), bool(observation.com_mask.any())) == (False, True)
    assert bool(timestep.done) is done


def test_termination_mask_accepts_a_callable():
    env = Palletization(TINY_CONFIG, termination_mask=lambda observation: jnp.zeros_like(observation.com_mask))
    state = tiny_state(env=env)
    _, timestep = jax.jit(env.step)(state, action(TINY_CONFIG, 0, 0, 0, 0))
    assert bool(timestep.placed_ok) and bool(timestep.done)


def test_steps_after_done_are_no_ops():
    state = tiny_state(env=TINY_SUPPORT_ENV)
    state, _ = _tiny_support_step(state, action(TINY_CONFIG, 0, 0, 4, 0))  # infeasible: done
    assert bool(state.done)
    for orientation, x, y in [(0, 0, 0), (0, 3, 3), (2, 0, 0)]:  # all feasible on an empty pallet
        after, timestep = _tiny_support_step(state, action(TINY_CONFIG, 0, orientation, x, y))
        assert float(timestep.reward) == 0.0 and not bool(timestep.placed_ok) and bool(timestep.done)
        # Everything but the PRNG key is unchanged (the key advances on every call).
        assert_trees_equal(after.replace(key=state.key), state)
        state = after


# -- volume accounting and the buffer ------------------------------------------------------------


def test_rewards_sum_to_utilisation_and_placed_volume():
    planner = make_planner("dbl", SMALL_CONFIG)
    result = make_run_episodes(SMALL_ENV, planner)(jax.random.split(jax.random.PRNGKey(0), 8))
    states = result.final_state
    sizes = np.asarray(SMALL_CONFIG.box_sizes)
    for e in range(8):
        count = int(result.num_placed[e])
        dims = np.asarray(states.placed_dims[e])
        volume = int(np.prod(dims[:count], axis=1).sum())
        assert np.all(dims[count:] == 0)
        assert volume == int(states.placed_volume[e])
        # Every placed box's oriented dims are a permutation of its size's dims.
        placed_sizes = np.asarray(states.placed_sizes[e])
        assert np.all(placed_sizes[count:] == -1)
        np.testing.assert_array_equal(np.sort(dims[:count], axis=1), np.sort(sizes[placed_sizes[:count]], axis=1))
        assert float(result.utilisation[e]) == pytest.approx(volume / SMALL_CONFIG.max_volume, rel=1e-6)
    np.testing.assert_allclose(result.episode_return, result.utilisation, rtol=1e-5)
    assert float(result.utilisation.min()) > 0.0


def test_step_rewards_are_box_volume_over_pallet_volume():
    planner = jax.jit(make_planner("hm", SMALL_CONFIG))
    state, timestep = _small_reset(jax.random.PRNGKey(3))
    total = 0.0
    while not bool(timestep.done):
        before = int(state.placed_volume)
        state, timestep = _small_step(state, planner(jax.random.PRNGKey(0), timestep.observation))
        expected = (int(state.placed_volume) - before) / SMALL_CONFIG.max_volume
        assert float(timestep.reward) == pytest.approx(expected, rel=1e-6)
        assert (expected > 0) == bool(timestep.placed_ok)
        total += float(timestep.reward)
    assert total == pytest.approx(float(timestep.utilisation), rel=1e-5)
    assert float(timestep.utilisation) == pytest.approx(int(state.placed_volume) / SMALL_CONFIG.max_volume)


def test_buffer_refills_from_the_queue_in_order():
    config = EnvConfig(
        pallet_length=10, pallet_width=10, height_limit=10,
        box_sizes=((2, 2, 2), (3, 3, 3), (4, 4, 4), (5, 5, 5)), box_counts=(1, 1, 1, 1), buffer_size=2,
    )  # fmt: skip
    env = Palletization(config, stability=accept_all)
    step = jax.jit(env.step)
    state = with_boxes(env.initial_state(jax.random.PRNGKey(0)), [0, 1, 2, 3])  # queue: 2, 3, 4, 5 cubes
    observation = env.observe(state)
    np.testing.assert_array_equal(state.buffer_index, [0, 1])
    np.testing.assert_array_equal(observation.buffer_dims, [[2, 2, 2], [3, 3, 3]])
    assert int(state.next_in_queue) == 2

    expected = [
        # (slot, x, y) -> buffer_index, buffer_valid, buffer cube sides, next_in_queue
        ((1, 0, 0), [0, 2], [True, True], [2, 4], 3),  # the 3-cube leaves; queue[2] fills slot 1
        ((0, 5, 0), [3, 2], [True, True], [5, 4], 4),  # the 2-cube leaves; queue[3] fills slot 0
        ((1, 0, 5), [3, 2], [True, False], [5, 0], 4),  # the 4-cube leaves; the queue is empty
    ]
    for (slot, x, y), index, valid, sides, next_in_queue in expected:
        state, timestep = step(state, action(config, slot, 0, x, y))
        assert bool(timestep.placed_ok) and not bool(timestep.done)
        np.testing.assert_array_equal(state.buffer_index, index)
        np.testing.assert_array_equal(state.buffer_valid, valid)
        np.testing.assert_array_equal(timestep.observation.buffer_dims, [[s, s, s] for s in sides])
        assert int(state.next_in_queue) == next_in_queue
    np.testing.assert_array_equal(state.placed_sizes, [1, 0, 2, -1])

    # The empty slot's masks are all False, the full one's are not.
    observation = timestep.observation
    for name in ("geometric_mask", "support_mask", "com_mask"):
        assert not bool(getattr(observation, name)[1].any()), name
        assert bool(getattr(observation, name)[0].any()), name
    # Acting on the empty slot is infeasible.
    failed, failed_timestep = step(state, action(config, 1, 0, 5, 5))
    assert_failed_step(state, failed, failed_timestep)
    # The last box goes in; both slots are empty and the episode is over.
    state, timestep = step(state, action(config, 0, 0, 5, 5))
    assert bool(timestep.placed_ok) and bool(timestep.done)
    np.testing.assert_array_equal(state.buffer_valid, [False, False])
    np.testing.assert_array_equal(state.placed_sizes, [1, 0, 2, 3])
    assert int(state.placed_volume) == 27 + 8 + 64 + 125
    assert not bool(timestep.observation.geometric_mask.any())


# -- tracing, keys, vmap -------------------------------------------------------------------------


def test_jitted_entry_points_trace_once():
    chex.clear_trace_counter()
    env = Palletization(SMALL_CONFIG)
    auto = AutoReset(env)
    planner = make_planner("dbl", SMALL_CONFIG)

    def reset(key):
        return env.reset(key)

    def step(state, flat_action):
        return env.step(state, flat_action)

    def auto_step(state, flat_action):
        return auto.step(state, flat_action)

    def plan(key, observation):
        return planner(key, observation)

    reset = jax.jit(chex.assert_max_traces(reset, n=1))
    step = jax.jit(chex.assert_max_traces(step, n=1))
    auto_step = jax.jit(chex.assert_max_traces(auto_step, n=1))
    plan = jax.jit(chex.assert_max_traces(plan, n=1))
    for i in range(3):
        state, timestep = reset(jax.random.PRNGKey(i))
        for j in range(3):
            chosen = plan(jax.random.PRNGKey(10 * i + j), timestep.observation)
            state, timestep = step(state, chosen)
            auto_state, _ = auto_step(state, jnp.int32(7 * i + j))
            auto_state, _ = auto_step(auto_state, chosen)

    for i in range(3):
        _SMALL_RUN_RANDOM(jax.random.split(jax.random.PRNGKey(i), 4))
    assert _SMALL_RUN_RANDOM._cache_size() == 1


def test_same_key_same_result():
    first = _small_reset(jax.random.PRNGKey(7))
    assert_trees_equal(first, _small_reset(jax.random.PRNGKey(7)))
    assert_trees_equal(_small_reset(jax.random.key(7)), _small_reset(jax.random.key(7)))

    run = _SMALL_RUN_RANDOM
    keys = jax.random.split(jax.random.PRNGKey(11), 4)
    result = run(keys)
    assert_trees_equal(result, run(keys))
    other = run(jax.random.split(jax.random.PRNGKey(12), 4))
    assert not trees_equal(result.final_state.heightmap, other.final_state.heightmap)


def test_different_keys_give_different_box_orders():
    env = Palletization(PAPER_CONFIG)
    initial = jax.jit(jax.vmap(env.initial_state))
    states = initial(jax.random.split(jax.random.PRNGKey(0), 8))
    orders = np.asarray(states.queue_sizes)  # (8, 80)
    multiset = np.repeat(np.arange(5), 16)
    for e in range(8):
        np.testing.assert_array_equal(np.sort(orders[e]), multiset)  # each a shuffle of the 80 boxes
        for f in range(e):
            assert not np.array_equal(orders[e], orders[f])
    masses = np.asarray(states.queue_masses)
    assert masses.min() >= 1.0 and masses.max() <= 10.0 and len(np.unique(masses)) == masses.size


def test_params_are_traced_and_set_the_mass_range():
    env = Palletization(SMALL_CONFIG)
    params = EnvParams(box_mass_min=jnp.array([1.0, 20.0]), box_mass_max=jnp.array([2.0, 30.0]))
    states = jax.jit(jax.vmap(env.initial_state))(jax.random.split(jax.random.PRNGKey(0), 2), params)
    masses = np.asarray(states.queue_masses)
    assert 1.0 <= masses[0].min() and masses[0].max() <= 2.0
    assert 20.0 <= masses[1].min() and masses[1].max() <= 30.0


def test_vmap_over_1024_environments_with_auto_reset():
    batch = 1024
    config = SMALL_CONFIG
    planner = make_planner("random", config, mask="geometric")  # some placements fail the support judge

    def act(state, observation, key):
        return SMALL_AUTO.step(state, planner(key, observation))

    reset = jax.jit(jax.vmap(SMALL_AUTO.reset))
    step = jax.jit(jax.vmap(act))
    state, timestep = reset(jax.random.split(jax.random.PRNGKey(0), batch))
    length, width, slots = config.pallet_length, config.pallet_width, config.buffer_size
    chex.assert_shape(timestep.observation.heightmap, (batch, length, width))
    chex.assert_shape(timestep.observation.buffer_dims, (batch, slots, 3))
    chex.assert_shape(
        [timestep.observation.geometric_mask, timestep.observation.support_mask, timestep.observation.com_mask],
        (batch, slots, 6, length, width),
    )
    chex.assert_shape([timestep.reward, timestep.done, timestep.discount], (batch,))
    chex.assert_shape(state.queue_sizes, (batch, config.num_boxes))
    assert len({tuple(order) for order in np.asarray(state.queue_sizes)}) > batch // 2

    finished_total = 0
    for t in range(4):
        before = state
        state, timestep = step(state, timestep.observation, jax.random.split(jax.random.PRNGKey(t + 1), batch))
        done = np.asarray(timestep.done)
        placed = np.asarray(timestep.placed_ok)
        finished_total += int(done.sum())
        # Finished episodes restarted: an empty pallet, nothing placed, a fresh full buffer.
        assert np.all(np.asarray(state.num_placed)[done] == 0)
        assert np.all(np.asarray(state.heightmap)[done] == 0)
        assert np.all(np.asarray(state.step_count)[done] == 0)
        assert not np.asarray(state.done).any()
        assert np.all(np.asarray(state.buffer_valid)[done])
        assert np.all(np.asarray(timestep.observation.heightmap)[done] == 0)
        assert np.all(np.asarray(timestep.discount)[done] == 0.0)
        # The new episode's box order is a fresh draw, not the old one.
        changed = np.any(np.asarray(state.queue_sizes) != np.asarray(before.queue_sizes), axis=1)
        if done.any():
            assert changed[done].mean() > 0.9
        np.testing.assert_array_equal(
            np.asarray(timestep.num_placed)[done], np.asarray(before.num_placed)[done] + placed[done]
        )
        # Running episodes went on: one more box each, same queue.
        running = ~done
        np.testing.assert_array_equal(
            np.asarray(state.num_placed)[running], np.asarray(before.num_placed)[running] + 1
        )
        assert np.all(placed[running])
        assert np.all(~changed[running])
        assert np.all(np.asarray(timestep.discount)[running] == 1.0)
        # Rewards are paid for the step that ended an episode too, and only for placed boxes.
        reward = np.asarray(timestep.reward)
        assert np.all((reward > 0) == placed)
        np.testing.assert_array_equal(np.asarray(timestep.num_placed)[running], np.asarray(state.num_placed)[running])
    assert 0 < finished_total


def test_auto_reset_with_typed_keys():
    auto_step = jax.jit(SMALL_AUTO.step)
    state, _ = _small_reset(jax.random.key(0))
    state, timestep = auto_step(state, action(SMALL_CONFIG, 0, 0, SMALL_CONFIG.pallet_length - 1, 0))  # off the pallet
    assert bool(timestep.done) and not bool(timestep.placed_ok)
    assert int(state.num_placed) == 0 and not bool(state.done)
    assert jnp.issubdtype(state.key.dtype, jax.dtypes.prng_key)


# -- property tests ------------------------------------------------------------------------------


def _make_choice_rollout(env: Palletization, mask_name: str):
    """jit(key, choices (B,) int32) -> (final state, per-step trace). Step t takes the
    (choices[t] mod count)-th allowed action of the named mask (the first action if none)."""

    def pick(mask, choice):
        flat = mask.reshape(-1)
        count = jnp.sum(flat, dtype=jnp.int32)
        rank = jnp.cumsum(flat, dtype=jnp.int32) - 1
        target = choice % jnp.maximum(count, 1)
        return jnp.argmax(flat & (rank == target)).astype(jnp.int32)

    def rollout(key, choices):
        state, timestep = env.reset(key)

        def body(carry, choice):
            state, timestep = carry
            observation = timestep.observation
            chosen = pick(getattr(observation, f"{mask_name}_mask"), choice)
            next_state, next_timestep = env.step(state, chosen)
            return (next_state, next_timestep), (observation, chosen, next_timestep.placed_ok, state.done)

        (state, _), trace = jax.lax.scan(body, (state, timestep), choices)
        return state, trace

    return jax.jit(rollout)


_GEOMETRIC_ROLLOUT = _make_choice_rollout(Palletization(SMALL_CONFIG, stability=accept_all), "geometric")
_SUPPORT_ROLLOUT = _make_choice_rollout(SMALL_ENV, "support")
_ROLLOUTS = {"geometric": _GEOMETRIC_ROLLOUT, "support": _SUPPORT_ROLLOUT}

_seeds = st.integers(0, 2**31 - 1)
_choices = st.lists(st.integers(0, 2**31 - 1), min_size=SMALL_CONFIG.num_boxes, max_size=SMALL_CONFIG.num_boxes)
_property_settings = settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,  # the same 25 examples on every run: CI failures reproduce
    database=None,
)


def _placed_boxes(state):
    count = int(state.num_placed)
    return np.asarray(state.placed_corner)[:count], np.asarray(state.placed_dims)[:count]


@pytest.mark.parametrize("mask_name", ["geometric", "support"])
@_property_settings
@given(seed=_seeds, choices=_choices)
def test_heightmap_is_the_max_of_placed_box_tops(mask_name, seed, choices):
    state, trace = _ROLLOUTS[mask_name](jax.random.PRNGKey(seed), jnp.asarray(choices, jnp.int32))
    corners, dims = _placed_boxes(state)
    tops = np.zeros((SMALL_CONFIG.pallet_length, SMALL_CONFIG.pallet_width), np.int64)
    for (x, y, z), (box_l, box_w, box_h) in zip(corners, dims):
        tops[x : x + box_l, y : y + box_w] = np.maximum(tops[x : x + box_l, y : y + box_w], z + box_h)
    np.testing.assert_array_equal(np.asarray(state.heightmap), tops)
    # Replaying in order: each box rested on the max under its footprint.
    np.testing.assert_array_equal(replay_heightmap(corners, dims, SMALL_CONFIG), tops)
    # Every allowed action was accepted by its judge while the episode ran and the mask had one.
    was_done = np.asarray(trace[3])
    had_choice = np.asarray(getattr(trace[0], f"{mask_name}_mask")).reshape(len(choices), -1).any(axis=1)
    placed_ok = np.asarray(trace[2])
    np.testing.assert_array_equal(placed_ok, ~was_done & had_choice)
    assert int(state.num_placed) == int(placed_ok.sum()) >= 1


@pytest.mark.parametrize("mask_name", ["geometric", "support"])
@_property_settings
@given(seed=_seeds, choices=_choices)
def test_masked_actions_stay_inside_the_pallet_and_under_the_height_limit(mask_name, seed, choices):
    config = SMALL_CONFIG
    state, trace = _ROLLOUTS[mask_name](jax.random.PRNGKey(seed), jnp.asarray(choices, jnp.int32))
    observations, _, _, was_done = trace
    limits = np.array([config.pallet_length, config.pallet_width, config.height_limit])
    cells_x = np.arange(config.pallet_length)[None, None, :, None]
    cells_y = np.arange(config.pallet_width)[None, None, None, :]
    for t in range(len(choices)):
        if was_done[t]:
            continue
        heightmap = np.asarray(observations.heightmap[t])
        buffer_dims = np.asarray(observations.buffer_dims[t])
        buffer_valid = np.asarray(observations.buffer_valid[t])
        reference_geometric, reference_support, resting = reference_masks(heightmap, buffer_dims, buffer_valid, config)
        # Oriented dims of every (slot, orientation), broadcast against every corner cell.
        oriented = buffer_dims[:, list(ORIENTATIONS)]  # (N, 6, 3)
        box_l, box_w, box_h = (oriented[..., k][..., None, None] for k in range(3))
        inside = (cells_x + box_l <= limits[0]) & (cells_y + box_w <= limits[1])
        under_limit = (resting >= 0) & (resting + box_h <= limits[2])
        allowed = inside & under_limit & buffer_valid[:, None, None, None]
        for name in ("geometric_mask", "support_mask", "com_mask"):
            mask = np.asarray(getattr(observations, name)[t])
            assert not (mask & ~allowed).any(), f"{name} allows a box off the pallet or over the limit"
        # The masks agree with the brute-force reference exactly.
        np.testing.assert_array_equal(np.asarray(observations.geometric_mask[t]), reference_geometric)
        np.testing.assert_array_equal(np.asarray(observations.support_mask[t]), reference_support)
    corners, dims = _placed_boxes(state)
    assert np.all(corners >= 0) and np.all(corners + dims <= limits)


# -- bad input -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "overrides, field",
    [
        (
            dict(box_sizes=((30, 2, 2),), box_counts=(1,)),
            r"EnvConfig\.box_sizes\[0\]=\(30, 2, 2\) fits the 25x25x25 pallet in no orientation",
        ),
        (dict(box_sizes=((4, 4, 4), (26, 26, 1)), box_counts=(1, 1)), r"EnvConfig\.box_sizes\[1\]"),
        (dict(box_sizes=((0, 4, 4),), box_counts=(1,)), r"EnvConfig\.box_sizes\[0\] dims must be positive integers"),
        (dict(box_sizes=((-1, 4, 4),), box_counts=(1,)), r"EnvConfig\.box_sizes\[0\] dims must be positive integers"),
        (dict(box_sizes=((4.5, 4, 4),), box_counts=(1,)), r"EnvConfig\.box_sizes\[0\] dims must be positive integers"),
        (dict(box_sizes=((4.0, 4, 4),), box_counts=(1,)), r"EnvConfig\.box_sizes\[0\] dims must be positive integers"),
        (dict(box_sizes=((4, 4),), box_counts=(1,)), r"EnvConfig\.box_sizes\[0\] must be \(l, w, h\)"),
        (dict(box_sizes=(), box_counts=()), r"EnvConfig\.box_sizes"),
        (dict(buffer_size=0), r"EnvConfig\.buffer_size must be in 1\.\.5"),
        (dict(buffer_size=6), r"EnvConfig\.buffer_size must be in 1\.\.5"),
        (dict(buffer_size=2.0), r"EnvConfig\.buffer_size"),
        (dict(buffer_size=True), r"EnvConfig\.buffer_size"),
        (dict(buffer_size=3, box_counts=(1, 1, 0, 0, 0)), r"EnvConfig\.buffer_size must be in 1\.\.2 .*box count 2"),
        (dict(box_counts=(16, 16, 16, 16)), r"EnvConfig\.box_counts has 4 entries but box_sizes has 5"),
        (dict(box_counts=(16, -1, 16, 16, 16)), r"EnvConfig\.box_counts\[1\] must be an integer >= 0"),
        (dict(box_counts=(16, 1.5, 16, 16, 16)), r"EnvConfig\.box_counts\[1\]"),
        (dict(box_counts=(0, 0, 0, 0, 0)), r"EnvConfig\.box_counts must sum to at least 1"),
        (dict(pallet_length=0), r"EnvConfig\.pallet_length must be a positive integer"),
        (dict(pallet_width=2.5), r"EnvConfig\.pallet_width must be a positive integer"),
        (dict(height_limit=-3), r"EnvConfig\.height_limit must be a positive integer"),
        (dict(com_margin=-0.5), r"EnvConfig\.com_margin must be in \[0, 2\.0\) inches"),
        # the paper's 6x4x4 (and 4x4x4): on the empty floor the centre is at most 2 in inside the hull
        (dict(com_margin=2.0), r"EnvConfig\.com_margin must be in \[0, 2\.0\).*box_sizes\[3\]=\(6, 4, 4\)"),
        (dict(com_margin=float("nan")), r"EnvConfig\.com_margin must be a finite number"),
        (dict(com_margin="1"), r"EnvConfig\.com_margin must be a finite number"),
        (dict(com_margin=None), r"EnvConfig\.com_margin must be a finite number"),
        (dict(box_sizes="abc", box_counts=(1,)), r"EnvConfig\.box_sizes"),
        (dict(box_counts=16), r"EnvConfig\.box_counts must be a tuple"),
    ],
)
def test_env_config_errors_name_the_field(overrides, field):
    with pytest.raises(ValueError, match=field):
        EnvConfig(**overrides)


def test_env_config_takes_lists_as_tuples_and_stays_hashable():
    config = EnvConfig(box_sizes=[[4, 4, 4], (6, 4, 4)], box_counts=[2, 3], com_margin=1.5)
    assert config.box_sizes == ((4, 4, 4), (6, 4, 4)) and config.box_counts == (2, 3)
    assert hash(config) == hash(EnvConfig(box_sizes=((4, 4, 4), (6, 4, 4)), box_counts=(2, 3), com_margin=1.5))
    arrays = EnvConfig(box_sizes=np.array([[4, 4, 4], [6, 4, 4]]), box_counts=np.array([2, 3]), com_margin=1.5)
    assert arrays == config and isinstance(arrays.box_sizes[0][0], int)


def test_env_config_accepts_a_box_that_fits_only_when_turned():
    config = EnvConfig(pallet_length=8, pallet_width=12, height_limit=4, box_sizes=((10, 2, 3),), box_counts=(1,))
    geometric = jax.jit(geometry.buffer_geometric_mask, static_argnums=3)(
        jnp.zeros((8, 12), jnp.int32), jnp.array([[10, 2, 3]]), jnp.array([True]), config
    )
    # Only the 10 along y and the 3 or 2 up fit: orientation 2 (2x10x3) and 4 (3x10x2).
    assert [bool(geometric[0, o].any()) for o in range(6)] == [False, False, True, False, True, False]
    assert int(geometric[0, 2].sum()) == (8 - 2 + 1) * (12 - 10 + 1)


@pytest.mark.parametrize(
    "params", [EnvParams(box_mass_min=0.0), EnvParams(box_mass_min=-1.0), EnvParams(box_mass_min=5.0, box_mass_max=4.0)]
)
def test_env_params_mass_range(params):
    with pytest.raises(ValueError, match=r"EnvParams\.box_mass_min and box_mass_max must satisfy 0 < min <= max"):
        Palletization(TINY_CONFIG, params=params)
    Palletization(TINY_CONFIG, params=EnvParams(box_mass_min=3.0, box_mass_max=3.0))
    env = Palletization(TINY_CONFIG)
    with pytest.raises(ValueError, match=r"EnvParams\.box_mass_min and box_mass_max"):  # given to reset
        env.reset(jax.random.PRNGKey(0), params)
    with pytest.raises(ValueError, match=r"EnvParams\.box_mass_min and box_mass_max"):
        AutoReset(env).step(tiny_state(env=env), jnp.int32(0), params)


def test_batched_env_params_are_checked_elementwise():
    good = EnvParams(box_mass_min=jnp.array([1.0, 2.0]), box_mass_max=jnp.array([2.0, 2.0]))
    good.validate()
    bad = EnvParams(box_mass_min=jnp.array([1.0, 3.0]), box_mass_max=jnp.array([2.0, 2.0]))
    with pytest.raises(ValueError, match=r"got \[1\.0, 3\.0\], \[2\.0, 2\.0\]"):
        bad.validate()
    env = Palletization(TINY_CONFIG)
    states, _ = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2), good)  # traced: not checked
    masses = np.asarray(states.queue_masses)
    assert np.all(masses[1] == 2.0) and np.all((masses[0] >= 1.0) & (masses[0] <= 2.0))


def test_reset_is_done_when_the_termination_mask_allows_nothing():
    nothing = Palletization(TINY_CONFIG, termination_mask=lambda observation: jnp.zeros_like(observation.geometric_mask))
    state, timestep = nothing.reset(jax.random.PRNGKey(0))
    assert bool(state.done) and bool(timestep.done) and float(timestep.discount) == 0.0
    # A restarted episode too: the step that ends one episode starts the next already done.
    state, timestep = AutoReset(nothing).step(tiny_state(env=nothing), action(TINY_CONFIG, 0, 0, 0, 0))
    assert bool(timestep.done) and bool(state.done) and int(state.num_placed) == 0
    state, timestep = TINY_SUPPORT_ENV.reset(jax.random.PRNGKey(0))
    assert not bool(state.done) and not bool(timestep.done)


# A 6 in tower under a 10x6x2 slab: 60 % of the slab's area and 2 of its corners rest on the tower,
# which the support rule rejects; its centre is 1 in inside the tower's edge, which the com rule accepts.
COM_CONFIG = EnvConfig(pallet_length=12, pallet_width=12, height_limit=12, box_sizes=((6, 6, 6), (10, 6, 2)),
                       box_counts=(1, 1))


@pytest.mark.parametrize("stability, slab_x, stable", [
    ("com", 0, True), ("support", 0, False), ("com", 2, False), ("support", 2, False),
])
def test_the_com_judge_accepts_a_centre_inside_the_support_and_rejects_one_past_it(stability, slab_x, stable):
    env = Palletization(COM_CONFIG, stability=stability, termination_mask="geometric")
    state = with_boxes(env.initial_state(jax.random.PRNGKey(0)), (0, 1))
    state, timestep = env.step(state, action(COM_CONFIG, 0, 0, 0, 0))  # the tower
    assert bool(timestep.placed_ok)
    # the masks the judges follow, for the slab now in slot 0 (orientation 0: 10 along x)
    assert bool(timestep.observation.com_mask[0, 0, slab_x, 0]) == (slab_x == 0)
    assert not bool(timestep.observation.support_mask[0, 0, slab_x, 0])
    # at slab_x = 2 the slab spans x 2..11 on the tower's top (6 in), its centre at x = 7 past the edge at 6
    after, timestep = env.step(state, action(COM_CONFIG, 0, 0, slab_x, 0))
    assert bool(timestep.placed_ok) == stable
    if stable:
        expected = np.asarray(state.heightmap).copy()
        expected[0:10, 0:6] = 8
        np.testing.assert_array_equal(after.heightmap, expected)
        assert float(timestep.reward) == pytest.approx((216 + 120) / 1728 - 216 / 1728)
    else:
        assert_failed_step(state, after, timestep)


def test_palletization_rejects_unknown_stability_and_termination_mask():
    with pytest.raises(ValueError, match=r"stability must be one of \['com', 'support'.*got 'bogus'"):
        Palletization(TINY_CONFIG, stability="bogus")
    with pytest.raises(ValueError, match=r"termination_mask must be one of .*got 'bogus'"):
        Palletization(TINY_CONFIG, termination_mask="bogus")


def test_without_com_mask_observation_has_the_same_other_masks_and_no_com_mask():
    config = EnvConfig(buffer_size=2)
    key = jax.random.key(3)
    _, full = Palletization(config).reset(key)
    _, lean = Palletization(config, with_com_mask=False).reset(key)
    assert lean.observation.com_mask is None
    np.testing.assert_array_equal(lean.observation.support_mask, full.observation.support_mask)
    np.testing.assert_array_equal(lean.observation.geometric_mask, full.observation.geometric_mask)
    with pytest.raises(ValueError, match="with_com_mask=False"):
        Palletization(config, stability="com", with_com_mask=False)
    with pytest.raises(ValueError, match="with_com_mask=False"):
        Palletization(config, termination_mask="com", with_com_mask=False)


def test_first_buffer_box_skips_a_slot_the_empty_queue_left_empty():
    """Once the queue is out, a placed slot stays empty while later slots still hold boxes."""
    config = EnvConfig(pallet_length=8, pallet_width=8, height_limit=8, box_sizes=((2, 2, 2), (3, 3, 3)),
                       box_counts=(1, 1), buffer_size=2)
    env = Palletization(config, stability=accept_all)
    state = with_boxes(env.initial_state(jax.random.PRNGKey(0)), (0, 1))
    after, timestep = env.step(state, action(config, 0, 0, 0, 0))  # the 2 in cube from slot 0
    assert bool(timestep.placed_ok) and not bool(after.done)
    assert np.asarray(after.buffer_valid).tolist() == [False, True]
    batched = jax.tree.map(lambda leaf: leaf[None], after)
    dims, masses = first_buffer_box(jax.random.PRNGKey(1), batched, config)
    assert np.asarray(dims).tolist() == [[3, 3, 3]]  # every orientation of the cube in slot 1
    assert float(masses[0]) == float(after.queue_masses[1])
