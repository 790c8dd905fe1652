"""Baseline planners on hand scenes: DBL, heightmap minimisation and random-feasible."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import SMALL_CONFIG, load_experiment, reference_masks, with_heightmap
from palletjax.env import Palletization, decode_action, encode_action
from palletjax.heuristics import PLANNER_NAMES, make_planner
from palletjax.types import ORIENTATIONS, EnvConfig

# A 6 x 6 pallet, 10 in tall, with one box size: a 2x2x2 cube (every orientation the same).
CUBE_CONFIG = EnvConfig(
    pallet_length=6, pallet_width=6, height_limit=10, box_sizes=((2, 2, 2),), box_counts=(4,), buffer_size=1
)
_CUBE_ENV = Palletization(CUBE_CONFIG)
_cube_observe = jax.jit(_CUBE_ENV.observe)
_CUBE_STATE = _CUBE_ENV.initial_state(jax.random.PRNGKey(0))

_SMALL_ENV = Palletization(SMALL_CONFIG)
_small_observe = jax.jit(_SMALL_ENV.observe)
_SMALL_PLANNERS = {}


def _small_planner(name, mask):
    """A jitted SMALL_CONFIG planner, compiled once per (name, mask) for the whole module."""
    if (name, mask) not in _SMALL_PLANNERS:
        _SMALL_PLANNERS[name, mask] = jax.jit(make_planner(name, SMALL_CONFIG, mask=mask))
    return _SMALL_PLANNERS[name, mask]


PLANNERS = {
    (name, mask): jax.jit(make_planner(name, CUBE_CONFIG, mask=mask))
    for name in ("dbl", "hm", "random")
    for mask in ("geometric", "support")
}


def cube_observation(heightmap):
    return _cube_observe(with_heightmap(_CUBE_STATE, heightmap))


def decoded(flat_action, config=CUBE_CONFIG) -> tuple[int, int, int, int]:
    return tuple(int(v) for v in decode_action(int(flat_action), config))


def checkerboard_with_plateau() -> np.ndarray:
    """Heights 1 on cells with x + y even, 0 on odd, and a flat 2 on x 4..5, y 4..5.

    Every 2 x 2 window of the checkerboard rests at 1 over two 0-cells (a gap of 2 cell-inches), so
    DBL, which looks only at the resting height, takes the lowest x + y there: (0, 0). The plateau
    at (4, 4) is the only window without a gap, so HM (least heightmap sum after placing) takes it.
    """
    cells = np.add.outer(np.arange(6), np.arange(6))
    heightmap = (cells % 2 == 0).astype(np.int32)
    heightmap[4:6, 4:6] = 2
    return heightmap


def test_dbl_on_an_empty_pallet_takes_the_corner_and_the_first_orientation():
    # Two boxes in the buffer, every orientation of both rests at 0 in the corner: the tie goes to
    # the lowest flat index, slot 0, orientation 0, x = y = 0.
    observation = _small_observe(_SMALL_ENV.initial_state(jax.random.PRNGKey(0)))
    assert bool(observation.support_mask[:, :, 0, 0].all())
    for mask in ("geometric", "support"):
        chosen = _small_planner("dbl", mask)(jax.random.PRNGKey(1), observation)
        assert decoded(chosen, SMALL_CONFIG) == (0, 0, 0, 0)
        assert int(chosen) == 0


def test_dbl_prefers_the_deepest_cell_then_the_lowest_x_plus_y():
    heightmap = np.full((6, 6), 3, np.int32)
    heightmap[4:6, 0:2] = 0  # a pit: x + y = 4 but z = 0 beats every z = 3 cell
    observation = cube_observation(heightmap)
    for mask in ("geometric", "support"):
        assert decoded(PLANNERS["dbl", mask](jax.random.PRNGKey(0), observation)) == (0, 0, 4, 0)
    # Raise the pit to the plateau's height: now (0, 0) at z = 3 is the deepest-bottom-left.
    heightmap[4:6, 0:2] = 3
    assert decoded(PLANNERS["dbl", "support"](jax.random.PRNGKey(0), cube_observation(heightmap))) == (0, 0, 0, 0)


def test_dbl_and_hm_on_a_checkerboard_with_a_plateau():
    observation = cube_observation(checkerboard_with_plateau())
    assert decoded(PLANNERS["dbl", "geometric"](jax.random.PRNGKey(0), observation)) == (0, 0, 0, 0)
    assert decoded(PLANNERS["hm", "geometric"](jax.random.PRNGKey(0), observation)) == (0, 0, 4, 4)
    # Under the support rule only the plateau is allowed (2 of 4 cells supported elsewhere).
    support = np.asarray(observation.support_mask)
    expected = np.zeros_like(support)
    expected[0, :, 4, 4] = True
    np.testing.assert_array_equal(support, expected)
    assert decoded(PLANNERS["dbl", "support"](jax.random.PRNGKey(0), observation)) == (0, 0, 4, 4)


def test_hm_minimises_the_heightmap_sum_after_placing():
    heightmap = checkerboard_with_plateau()
    observation = cube_observation(heightmap)
    chosen = decoded(PLANNERS["hm", "geometric"](jax.random.PRNGKey(0), observation))
    # Brute force: the sum after placing, over every in-pallet corner cell, plus x + y tie-breaking.
    costs = {}
    for x in range(5):
        for y in range(5):
            after = heightmap.copy()
            after[x : x + 2, y : y + 2] = heightmap[x : x + 2, y : y + 2].max() + 2
            costs[x, y] = x + y + 100 * int(after.sum())
    best = min(costs, key=costs.get)
    assert best == (4, 4)
    assert chosen[2:] == best
    assert chosen[1] == 0  # all orientations of a cube tie: the lowest index wins


def brute_force_choice(name, observation, mask_name, config) -> int:
    """The planner's definition evaluated action by action in numpy: lowest cost, lowest index."""
    heightmap = np.asarray(observation.heightmap)
    buffer_dims = np.asarray(observation.buffer_dims)
    geometric, support, resting = reference_masks(heightmap, buffer_dims, np.asarray(observation.buffer_valid), config)
    mask = {"geometric": geometric, "support": support}[mask_name]
    best = None
    for slot, orientation, x, y in zip(*np.nonzero(mask)):  # C order = flat-index order
        box_l, box_w, box_h = buffer_dims[slot][list(ORIENTATIONS[orientation])]
        z = resting[slot, orientation, x, y]
        if name == "dbl":
            cost = x + y + 100 * z
        else:
            after = heightmap.copy()
            after[x : x + box_l, y : y + box_w] = z + box_h
            cost = x + y + 100 * int(after.sum())
        if best is None or cost < best[0]:
            best = (cost, int(encode_action(slot, orientation, x, y, config)))
    return best[1]


@pytest.mark.parametrize("name", ["dbl", "hm"])
@pytest.mark.parametrize("mask_name", ["geometric", "support"])
def test_dbl_and_hm_match_their_definitions_on_random_stacks(name, mask_name):
    planner = _small_planner(name, mask_name)
    rng = np.random.default_rng(2)
    for scene in range(4):
        heightmap = np.zeros((8, 7), np.int64)
        for _ in range(3 + 2 * scene):  # boxes dropped in order: a physical, uneven surface
            box_l, box_w, box_h = rng.integers(1, 4, 3)
            x, y = rng.integers(0, 8 - box_l + 1), rng.integers(0, 7 - box_w + 1)
            heightmap[x : x + box_l, y : y + box_w] = heightmap[x : x + box_l, y : y + box_w].max() + box_h
        state = _SMALL_ENV.initial_state(jax.random.PRNGKey(scene))
        observation = _small_observe(with_heightmap(state, np.minimum(heightmap, 9)))
        assert int(planner(jax.random.PRNGKey(0), observation)) == brute_force_choice(
            name, observation, mask_name, SMALL_CONFIG
        )


def test_random_planner_only_picks_masked_actions():
    observation = cube_observation(checkerboard_with_plateau())
    planner = jax.vmap(PLANNERS["random", "support"], in_axes=(0, None))
    chosen = np.asarray(planner(jax.random.split(jax.random.PRNGKey(0), 2000), observation))
    mask = np.asarray(observation.support_mask).reshape(-1)
    assert mask.sum() == 6  # the plateau, in the cube's 6 (identical) orientations
    assert mask[chosen].all()
    assert set(chosen.tolist()) == set(np.nonzero(mask)[0].tolist())  # and every one of them is drawn


def test_random_planner_on_a_rough_scene_stays_in_the_geometric_mask():
    heightmap = np.random.default_rng(0).integers(0, 10, (6, 6)).astype(np.int32)
    observation = cube_observation(heightmap)
    mask = np.asarray(observation.geometric_mask).reshape(-1)
    assert 0 < mask.sum() < mask.size
    planner = jax.vmap(PLANNERS["random", "geometric"], in_axes=(0, None))
    chosen = np.asarray(planner(jax.random.split(jax.random.PRNGKey(1), 500), observation))
    assert mask[chosen].all()
    assert len(set(chosen.tolist())) > 1


def test_planners_fall_back_when_the_mask_is_empty():
    # Every support placement is gone (checkerboard, no plateau), geometric ones remain.
    heightmap = checkerboard_with_plateau()
    heightmap[4:6, 4:6] = [[1, 0], [0, 1]]
    observation = cube_observation(heightmap)
    assert not bool(observation.support_mask.any())
    chosen = PLANNERS["random", "support"](jax.random.PRNGKey(0), observation)
    assert bool(observation.geometric_mask.reshape(-1)[chosen])  # random falls back to the geometric mask
    assert decoded(PLANNERS["dbl", "support"](jax.random.PRNGKey(0), observation)) == (0, 0, 0, 0)


@pytest.mark.parametrize("name", ["dbl", "hm", "random"])
def test_planners_are_vmappable(name):
    planner = make_planner(name, SMALL_CONFIG)
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    states = jax.vmap(_SMALL_ENV.initial_state)(keys)
    # A different scene in each: rows x <= e raised to 1 + e % 3, the floor beyond.
    heightmaps = np.zeros((6, 8, 7), np.int32)
    for e in range(6):
        heightmaps[e, : e + 1, :] = 1 + e % 3
    observations = jax.jit(jax.vmap(_SMALL_ENV.observe))(states.replace(heightmap=jnp.asarray(heightmaps)))
    batched = np.asarray(jax.jit(jax.vmap(planner))(keys, observations))
    single = _small_planner(name, "support")
    for e in range(6):
        one = jax.tree.map(lambda leaf: leaf[e], observations)
        assert batched[e] == int(single(keys[e], one))
        assert bool(one.support_mask.reshape(-1)[batched[e]])
    if name != "random":
        assert len(set(batched.tolist())) > 1  # the scenes differ, and so do the choices


def test_make_planner_rejects_bad_names():
    with pytest.raises(ValueError, match=r"planner must be one of \('dbl', 'hm', 'random'\), got 'greedy'"):
        make_planner("greedy", CUBE_CONFIG)
    with pytest.raises(ValueError, match=r"planner mask must be one of .*got 'physics'"):
        make_planner("dbl", CUBE_CONFIG, mask="physics")


def test_a_com_planner_on_observations_without_the_com_mask_says_so():
    config = EnvConfig()
    env = Palletization(config, with_com_mask=False)
    _, timestep = env.reset(jax.random.PRNGKey(0))
    for name in PLANNER_NAMES:
        with pytest.raises(ValueError, match=r"planner's mask is 'com'.*with_com_mask=True"):
            jax.jit(make_planner(name, config, mask="com"))(jax.random.PRNGKey(1), timestep.observation)


@pytest.mark.parametrize("argv, message", [
    (["--episodes", "0"], "--episodes must be >= 1"),
    (["--buffers", "3", "9"], "--buffers: EnvConfig.buffer_size must be in 1..5"),
    (["--planners", "greedy"], "invalid choice: 'greedy'"),
    (["--seed", str(2**32)], "--seed must be in 0..4294967295"),
])
def test_baselines_script_refuses_bad_flags_before_any_episode(argv, message, tmp_path, capsys):
    script = load_experiment("baselines")
    with pytest.raises(SystemExit):
        script.main([*argv, "--out", str(tmp_path / "baselines.json")])
    assert message in capsys.readouterr().err
    assert not (tmp_path / "baselines.json").exists()
