"""The U-Net mask: shapes, traced once, hand-computed loss and metrics, overfitting hand-built scenes,
orbax checkpoints and resuming, and the `train-mask` command.

Networks here are tiny (8-16 channels, an 8 x 8 grid) so each compiles in seconds on the CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import shutil

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from palletjax import checkpoint, dataset, geometry, mask_model
from palletjax.cli import build_parser, main
from palletjax.env import Palletization
from palletjax.mask_model import MaskModel, MaskModelConfig, TrainConfig
from palletjax.types import EnvConfig

from conftest import assert_trees_equal, load_experiment, trees_equal

SCENE_CONFIG = EnvConfig(pallet_length=8, pallet_width=8, height_limit=8, box_sizes=((3, 3, 2), (2, 2, 2), (3, 2, 2)),
                         box_counts=(2, 2, 2))
TINY_MODEL = MaskModelConfig(8, 8, 8, features=(16, 32))
# Non-square, a buffer of 2, footprints at most 3 wide (quick to compile).
BUFFER_CONFIG = EnvConfig(pallet_length=8, pallet_width=7, height_limit=9, box_sizes=((3, 2, 2), (2, 2, 1)),
                          box_counts=(3, 3), buffer_size=2)


def hand_built_scenes(count: int = 8, seed: int = 0) -> dataset.Samples:
    """A 3x3x2 block on a floor; the box stable where the paper's support rule holds (a known pattern)."""
    rng = np.random.default_rng(seed)
    shapes = np.array([[3, 3, 2], [2, 2, 2], [3, 2, 2], [2, 3, 2]], np.int32)
    heightmaps, boxes, probabilities, geometrics = [], [], [], []
    for i in range(count):
        heightmap = np.zeros((8, 8), np.int32)
        x, y = rng.integers(0, 6, 2)
        heightmap[x : x + 3, y : y + 3] = 2
        dims = shapes[i % len(shapes)]
        features = geometry.placement_features(jnp.asarray(heightmap), jnp.asarray(dims), SCENE_CONFIG)
        probabilities.append(np.asarray(geometry.support_rule(features, jnp.asarray(dims)), np.float32))
        heightmaps.append(heightmap), boxes.append(dims), geometrics.append(np.asarray(features.geometric))
    zeros = np.zeros(count)
    boxes_placed = SCENE_CONFIG.num_boxes
    return dataset.make_samples(
        heightmap=np.stack(heightmaps), box_dims=np.stack(boxes), box_mass=zeros + 1.0,
        probability=np.stack(probabilities), num_draws=zeros + 1, geometric=np.stack(geometrics),
        simulated=np.stack(geometrics), source=np.full(count, "hand"), iteration=zeros, seed=zeros + seed,
        episode=np.arange(count), episode_step=zeros, slot=zeros, orientation=zeros,
        placed_corner=np.zeros((count, boxes_placed, 3)), placed_dims=np.zeros((count, boxes_placed, 3)),
        placed_masses=np.zeros((count, boxes_placed)), placed_position=np.zeros((count, boxes_placed, 3)),
        placed_quaternion=np.tile([1.0, 0, 0, 0], (count, boxes_placed, 1)), num_placed=zeros,
    )  # fmt: skip


# -- the network ---------------------------------------------------------------------------------


def test_shapes_on_the_paper_grid_and_the_buffer_mask():
    config = MaskModelConfig.for_env(BUFFER_CONFIG, features=(8, 16, 32))
    assert config.padded_shape == (8, 8) and MaskModelConfig(features=(8, 16, 32)).padded_shape == (28, 28)
    model = MaskModel(config)
    params = model.init(jax.random.PRNGKey(0))
    heightmaps = jnp.zeros((3, 8, 7), jnp.int32)
    boxes = jnp.array([[3, 2, 2], [2, 2, 1], [1, 2, 3]], jnp.int32)
    assert model.inputs(heightmaps, boxes).shape == (3, 8, 8, 4)
    logits = model.logits(params, heightmaps, boxes)
    assert logits.shape == (3, 8, 7) and logits.dtype == jnp.float32
    # Another grid would be cropped or padded silently: refused, eagerly and while tracing.
    with pytest.raises(ValueError, match=r"heightmaps must be \(B, 8, 7\) for this model, got \(3, 10, 10\)"):
        model.predict(params, jnp.zeros((3, 10, 10), jnp.int32), boxes)
    with pytest.raises(ValueError, match=r"boxes must be \(3, 3\)"):
        jax.jit(model.predict)(params, heightmaps, boxes[:2])
    # The environment check: the same pallet, and every box side within the extra planes' bound.
    config.check_env(BUFFER_CONFIG)
    with pytest.raises(ValueError, match=r"env_config: the pallet \(L, W, H\) is \(8, 7, 10\)"):
        config.check_env(dataclasses.replace(BUFFER_CONFIG, height_limit=10))
    narrow = MaskModelConfig(8, 7, 9, features=(8, 16), extra_inputs=("support",), max_footprint=2)
    with pytest.raises(ValueError, match=r"a box side of 3 in exceeds the mask model's max_footprint 2"):
        narrow.check_env(BUFFER_CONFIG)

    env = Palletization(BUFFER_CONFIG)
    _, timestep = jax.jit(env.reset)(jax.random.PRNGKey(1))
    observation = timestep.observation
    mask = jax.jit(model.buffer_mask)(params, observation, 0.0)  # threshold 0: every geometric cell
    assert mask.shape == (2, 6, 8, 7) and mask.dtype == jnp.bool_
    np.testing.assert_array_equal(mask, observation.geometric_mask)
    assert not np.any(jax.jit(model.buffer_mask)(params, observation, 1.01))
    # Orientation o of slot n is the network on that oriented box.
    probability = model.buffer_probability(params, observation)
    oriented = geometry.all_orientations(observation.buffer_dims)
    direct = model.predict(params, observation.heightmap[None], oriented[1, 4][None])[0]
    np.testing.assert_allclose(probability[1, 4], direct, rtol=1e-5, atol=1e-6)


def test_input_planes_are_normalised():
    model = MaskModel(MaskModelConfig(6, 5, 10, features=(8, 8)))
    heightmap = jnp.arange(30, dtype=jnp.int32).reshape(1, 6, 5) % 10
    planes = model.inputs(heightmap, jnp.array([[3, 2, 5]]))
    assert planes.shape == (1, 6, 6, 4)
    np.testing.assert_allclose(planes[0, :6, :5, 0], heightmap[0] / 10)
    np.testing.assert_allclose(planes[0, :, 5, 0], 1.0)  # the padding reads as a wall at H
    np.testing.assert_allclose(planes[0, 2, 3, 1:], [3 / 6, 2 / 5, 5 / 10])


def test_ring_slack_plane_on_a_hand_built_scene():
    # The 2 x 2 tower 3 high in the corner of a 6 x 5 pallet, the 4 x 2 x 1 box on (0, 0): its centre x = 2
    # on the tower's edge (slack 0). A neighbour 3 high on x = 4, y 0..1, flush with the box's far end,
    # widens the hull to the whole footprint [0, 4] x [0, 2]: 1 in from the y sides, 1 / SLACK_SCALE.
    # A wall (4 high) there instead widens wall_slack's hull alone.
    config = MaskModelConfig(6, 5, 10, features=(8, 8), extra_inputs=("slack", "ring_slack", "wall_slack"),
                             max_footprint=4)
    heightmap = np.zeros((3, 6, 5), np.int32)
    heightmap[:, :2, :2] = 3
    heightmap[1, 4, :2] = 3
    heightmap[2, 4, :2] = 4
    planes = np.asarray(MaskModel(config).inputs(jnp.asarray(heightmap), jnp.array([[4, 2, 1]] * 3)))
    one = 1.0 / mask_model.SLACK_SCALE
    np.testing.assert_allclose(planes[0, 0, 0, 4:], [0.0, 0.0, 0.0], atol=1e-6)  # no neighbour: all agree
    np.testing.assert_allclose(planes[1, 0, 0, 4:], [0.0, one, one], atol=1e-6)
    np.testing.assert_allclose(planes[2, 0, 0, 4:], [0.0, 0.0, one], atol=1e-6)
    assert np.all(planes[:, 3:, :, 4:] == 0.0)  # off the pallet


def test_wall_friction_plane_on_a_hand_built_scene():
    # A tower 3 high under x = 0 (y 0..1) of a 6 x 5 pallet; the 4 x 2 x 3 box on (0, 0) rests on it with
    # its centre x = 2 1 in past the tower's edge. A wall on x = 4 (y 0..1), 5 high, holds it 2 in above
    # its base: friction 1/2 of FRICTION_SCALE; 4 high, 1 in above: 1, as no wall (clipped, infinite).
    config = MaskModelConfig(6, 5, 10, features=(8, 8), extra_inputs=("wall_slack", "wall_friction"), max_footprint=4)
    heightmap = np.zeros((3, 6, 5), np.int32)
    heightmap[:, 0, :2] = 3
    heightmap[0, 4, :2] = 5
    heightmap[1, 4, :2] = 4
    planes = np.asarray(MaskModel(config).inputs(jnp.asarray(heightmap), jnp.array([[4, 2, 3]] * 3)))
    scale = mask_model.FRICTION_SCALE
    np.testing.assert_allclose(planes[:, 0, 0, 5], [0.5 / scale, 1.0 / scale, 1.0], atol=1e-6)
    np.testing.assert_allclose(planes[:2, 0, 0, 4], 1.0 / mask_model.SLACK_SCALE, atol=1e-6)  # both walls hold it
    np.testing.assert_allclose(planes[:, 1, 2, 5], 0.0, atol=1e-6)  # on (1, 2), on the floor: centre inside
    assert np.all(planes[:, 3:, :, 4:] == 0.0)  # off the pallet



def test_wall_push_plane_on_a_hand_built_scene():
    # wall_friction's scene, the box 0.5 kg, the tower's box 3 kg and the wall's 1 kg over its 2 cells
    # beside the box's far side: 5 high, e / z = 1/2, the push 0.5 x 1/2 / 2 kg; 4 high, 1 / 1: twice
    # that; no wall: infinite (clipped to 1). The masses move this plane only.
    config = MaskModelConfig(6, 5, 10, features=(8, 8), extra_inputs=("wall_friction", "wall_push"), max_footprint=4)
    heightmap = np.zeros((3, 6, 5), np.int32)
    top = np.zeros((3, 6, 5), np.float32)
    heightmap[:, 0, :2], top[:, 0, :2] = 3, 3.0
    heightmap[0, 4, :2], heightmap[1, 4, :2], top[:2, 4, :2] = 5, 4, 1.0
    model = MaskModel(config)
    masses = mask_model.MassInputs(jnp.full((3,), 0.5), jnp.asarray(top))
    planes = np.asarray(model.inputs(jnp.asarray(heightmap), jnp.array([[4, 2, 3]] * 3), masses))
    scale = mask_model.PUSH_SCALE
    np.testing.assert_allclose(planes[:, 0, 0, 5], [0.125 / scale, 0.25 / scale, 1.0], atol=1e-6)
    np.testing.assert_allclose(planes[:, 0, 0, 4], [0.5, 1.0, 1.0], atol=1e-6)  # wall_friction, as without masses
    np.testing.assert_allclose(planes[:, 1, 2, 5], 0.0, atol=1e-6)  # on the floor: the centre is inside
    heavier = np.asarray(model.inputs(jnp.asarray(heightmap), jnp.array([[4, 2, 3]] * 3),
                                      mask_model.MassInputs(jnp.full((3,), 1.0), jnp.asarray(top))))
    np.testing.assert_allclose(heavier[:2, 0, 0, 5], [0.25 / scale, 0.5 / scale], atol=1e-6)
    np.testing.assert_array_equal(heavier[..., :5], planes[..., :5])
    with pytest.raises(ValueError, match="read the placed boxes"):
        model.inputs(jnp.asarray(heightmap), jnp.array([[4, 2, 3]] * 3))



def test_rank_auc_counts_the_pairs_a_score_orders():
    rank_auc = load_experiment("edge_errors").rank_auc
    assert rank_auc([1.0, 2.0, 3.0], [False, True, True]) == 1.0
    assert rank_auc([3.0, 2.0, 1.0], [False, True, True]) == 0.0
    assert rank_auc([1.0, 1.0, 2.0, 0.0], [True, False, True, False]) == pytest.approx(0.875)  # a tie is half
    assert rank_auc([1.0, 2.0], [True, True]) is None

def test_extra_input_planes_on_a_hand_built_scene():
    # A 2 x 2 tower 3 high in the corner of a 6 x 5 pallet; a 4 x 2 x 1 box with its corner on (0, 0)
    # rests on the tower (half its base supported, centre at x = 2 on the tower's edge), on (2, 0)
    # on the floor beside it (all of its base supported, centre 1 in inside the hull's nearest edge).
    config = MaskModelConfig(6, 5, 10, features=(8, 8), extra_inputs=("support", "slack", "resting"), max_footprint=4)
    heightmap = np.zeros((1, 6, 5), np.int32)
    heightmap[0, :2, :2] = 3
    planes = np.asarray(MaskModel(config).inputs(jnp.asarray(heightmap), jnp.array([[4, 2, 1]])))
    assert planes.shape == (1, 6, 6, 7)
    np.testing.assert_allclose(planes[0, 0, 0, 4:], [0.5, 0.0, 0.3], atol=1e-6)  # support, slack / 4, resting / H
    np.testing.assert_allclose(planes[0, 2, 0, 4:], [1.0, 1.0 / mask_model.SLACK_SCALE, 0.0], atol=1e-6)
    assert np.all(planes[0, 3:, :, 4:] == 0.0) and np.all(planes[0, :, 5, 4:] == 0.0)  # off the pallet, padding
    np.testing.assert_array_equal(planes[..., :4], MaskModel(dataclasses.replace(config, extra_inputs=())).inputs(
        jnp.asarray(heightmap), jnp.array([[4, 2, 1]])))  # the paper's 4 planes are unchanged
    # Rebuilt from JSON (as checkpoints store it), and bad names refused.
    assert MaskModelConfig.from_json(json.loads(json.dumps(config.to_json()))) == config
    with pytest.raises(ValueError, match="extra_inputs"):
        MaskModelConfig(extra_inputs=("height",))
    with pytest.raises(ValueError, match="max_footprint must be in 1..25"):
        MaskModelConfig(max_footprint=30)
    with pytest.raises(ValueError, match="MaskModelConfig.height_limit must be a positive integer, got True"):
        MaskModelConfig(height_limit=True)
    with pytest.raises(ValueError, match="TrainConfig.seed must be an integer >= 0, got -1"):
        TrainConfig(seed=-1)
    assert MaskModelConfig.for_env(BUFFER_CONFIG).max_footprint == 3
    # A box's height counts (it may be turned onto its side), but never beyond the pallet's longer side.
    tall = EnvConfig(pallet_length=10, pallet_width=10, height_limit=25, box_sizes=((4, 4, 20),), box_counts=(1,))
    assert MaskModelConfig.for_env(tall).max_footprint == 10
    MaskModelConfig.for_env(tall, features=(8, 16), extra_inputs=("support",)).check_env(tall)  # 20 up only
    assert MaskModelConfig(extra_inputs=["support"], features=[8, 16]).extra_inputs == ("support",)  # lists as tuples
    # A footprint longer than K would be truncated in the planes: refused on the host.
    config.check_boxes(np.array([[4, 2, 1], [2, 4, 9]]))
    with pytest.raises(ValueError, match="box_dims: a footprint side of 5 in exceeds the model's max_footprint 4"):
        config.check_boxes(np.array([[4, 2, 1], [5, 2, 1]]))
    dataclasses.replace(config, extra_inputs=()).check_boxes(np.array([[5, 2, 1]]))  # no extra planes: no limit


def test_predict_and_buffer_mask_trace_once_and_are_deterministic():
    model = MaskModel(TINY_MODEL)
    params = model.init(jax.random.PRNGKey(0))
    assert_trees_equal(params, model.init(jax.random.PRNGKey(0)))
    predict = jax.jit(chex.assert_max_traces(model.predict, n=1))
    rng = np.random.default_rng(0)
    first = None
    for _ in range(3):
        heightmaps = jnp.asarray(rng.integers(0, 6, (4, 8, 8)), jnp.int32)
        boxes = jnp.asarray(rng.integers(1, 4, (4, 3)), jnp.int32)
        out = predict(params, heightmaps, boxes)
        first = (heightmaps, boxes, out) if first is None else first
    np.testing.assert_array_equal(predict(params, first[0], first[1]), first[2])
    buffer_mask = jax.jit(chex.assert_max_traces(model.buffer_mask, n=1))
    reset = jax.jit(Palletization(SCENE_CONFIG).reset)
    for seed in range(2):
        _, timestep = reset(jax.random.PRNGKey(seed))
        buffer_mask(params, timestep.observation, 0.5)
        buffer_mask(params, timestep.observation, 0.7)  # a traced threshold: no retrace


@pytest.mark.parametrize("grid", [(8, 8), (8, 7)])
def test_mirrored_samples_carry_the_labels_of_the_mirrored_scene(grid):
    # The analytic rules are exactly symmetric, as the physics is: a sample's labels moved by
    # `mirror_samples` must equal the rules evaluated on the moved scene, for all 8 symmetries.
    config = EnvConfig(pallet_length=grid[0], pallet_width=grid[1], height_limit=8, box_sizes=((3, 2, 2),),
                       box_counts=(1,))
    rules = jax.jit(lambda h, d: (lambda f: (geometry.support_rule(f, d), f.com_inside & f.geometric, f.geometric))(
        geometry.placement_features(h, d, config)))
    rng = np.random.default_rng(grid[1])
    for flip in itertools.product((False, True), repeat=3):
        if flip[2] and grid[0] != grid[1]:
            with pytest.raises(ValueError, match="square pallet"):
                mask_model.mirror_samples(np.zeros((1, *grid)), np.ones((1, 3)), np.zeros((1, *grid)),
                                          np.zeros((1, *grid), bool), np.array([flip]))
            continue
        heightmap = np.zeros(grid, np.int32)
        for _ in range(3):  # flat blocks: cells that pass, fail and overhang the rules
            x, y = rng.integers(0, grid[0] - 2), rng.integers(0, grid[1] - 2)
            heightmap[x : x + rng.integers(2, 4), y : y + rng.integers(2, 4)] = rng.integers(1, 4)
        dims = np.array([3, 2, 2], np.int32)[rng.permutation(3)]
        support, com, geometric = map(np.asarray, rules(jnp.asarray(heightmap), jnp.asarray(dims)))
        assert support.any() and not support[geometric].all() and com[geometric].any()
        moved_h, moved_d, moved_support, moved_geometric = mask_model.mirror_samples(
            heightmap[None], dims[None], support[None].astype(np.float32), geometric[None], np.array([flip]))
        _, _, moved_com, _ = mask_model.mirror_samples(heightmap[None], dims[None], com[None].astype(np.float32),
                                                       geometric[None], np.array([flip]))
        expected = [np.asarray(x) for x in rules(jnp.asarray(moved_h[0]), jnp.asarray(moved_d[0]))]
        np.testing.assert_array_equal(moved_support[0], expected[0], err_msg=f"support rule under {flip}")
        np.testing.assert_array_equal(moved_com[0], expected[1], err_msg=f"CoM rule under {flip}")
        np.testing.assert_array_equal(moved_geometric[0], expected[2], err_msg=f"geometric mask under {flip}")
        if any(flip):
            assert not np.array_equal(moved_h[0], heightmap) or not np.array_equal(moved_d[0], dims)


@pytest.mark.parametrize("grid", [(8, 8), (8, 7)])
def test_unmirror_planes_inverts_mirror_samples_and_symmetric_average_keeps_a_symmetric_rule(grid):
    config = EnvConfig(pallet_length=grid[0], pallet_width=grid[1], height_limit=8, box_sizes=((3, 2, 2),),
                       box_counts=(1,))
    rng = np.random.default_rng(7)
    heightmaps = rng.integers(0, 4, (3, *grid)).astype(np.int32)
    boxes = np.array([[3, 2, 2], [2, 3, 1], [1, 2, 3]], np.int32)
    geometric = np.stack([np.asarray(geometry.placement_features(jnp.asarray(h), jnp.asarray(d), config).geometric)
                          for h, d in zip(heightmaps, boxes)])
    planes = np.where(geometric, rng.random((3, *grid)), 0.0).astype(np.float32)  # 0 where infeasible
    flips = mask_model.pallet_symmetries(*grid)
    assert len(flips) == (8 if grid[0] == grid[1] else 4) and not flips[0].any()
    for flip in flips:
        flip = np.broadcast_to(flip, (3, 3))
        _, _, moved, _ = mask_model.mirror_samples(heightmaps, boxes, planes, geometric, flip)
        np.testing.assert_array_equal(mask_model.unmirror_planes(moved, boxes, flip), planes, err_msg=str(flip[0]))
    # The CoM rule is exactly symmetric, so averaging it over the symmetries changes nothing; a
    # predictor that prefers low x is not, and its average is.
    com = jax.jit(jax.vmap(lambda h, d: (lambda f: f.com_inside & f.geometric)(geometry.placement_features(h, d, config))))

    def com_rule(h, d):
        return np.asarray(com(jnp.asarray(h), jnp.asarray(d)), np.float32)

    expected = com_rule(heightmaps, boxes)
    assert 0 < expected[geometric].mean() < 1
    np.testing.assert_array_equal(mask_model.symmetric_probability(com_rule, heightmaps, boxes, geometric), expected)

    def low_x(h, d):
        return np.broadcast_to(np.arange(grid[0], dtype=np.float32)[None, :, None] == 0, h.shape).astype(np.float32)

    averaged = mask_model.symmetric_probability(low_x, heightmaps, boxes, geometric)
    assert not np.array_equal(averaged[geometric], low_x(heightmaps, boxes)[geometric])


def test_mass_input_planes_and_their_refusals():
    config = MaskModelConfig(6, 5, 10, features=(8, 8), extra_inputs=("top_mass", "support", "box_mass"), max_footprint=4)
    assert config.uses_masses and config.geometry_inputs == ("support",) and config.num_inputs == 7
    model = MaskModel(config)
    heightmap = np.zeros((1, 6, 5), np.int32)
    heightmap[0, :2, :2] = 3
    top = np.zeros((1, 6, 5), np.float32)
    top[0, :2, :2] = 4.0  # a 4 kg box makes the tower
    masses = mask_model.MassInputs(jnp.array([2.5]), jnp.asarray(top))
    planes = np.asarray(model.inputs(jnp.asarray(heightmap), jnp.array([[4, 2, 1]]), masses))
    assert planes.shape == (1, 6, 6, 7)
    # the extra planes in extra_inputs' order: top mass, support, box mass
    np.testing.assert_allclose(planes[0, :, :5, 4], top[0] / mask_model.MASS_SCALE)
    assert np.all(planes[0, :, 5, 4] == 0.0)  # padding
    np.testing.assert_allclose(planes[0, 0, 0, 5], 0.5)  # half the base on the tower, as without masses
    np.testing.assert_allclose(planes[0, ..., 6], 2.5 / mask_model.MASS_SCALE)  # broadcast, padding too
    with pytest.raises(ValueError, match="read the placed boxes: pass masses=MassInputs"):
        model.inputs(jnp.asarray(heightmap), jnp.array([[4, 2, 1]]))
    with pytest.raises(ValueError, match=r"masses must be MassInputs\(box \(1,\), top \(1, 6, 5\)\)"):
        model.inputs(jnp.asarray(heightmap), jnp.array([[4, 2, 1]]), mask_model.MassInputs(jnp.array([2.5]), top[:, :5]))
    with pytest.raises(ValueError, match="extra_inputs must be distinct names from .*'box_mass', 'top_mass'"):
        MaskModelConfig(extra_inputs=("mass",))
    assert MaskModelConfig.from_json(json.loads(json.dumps(config.to_json()))) == config
    # Mass planes alone add no footprint bound.
    MaskModelConfig(6, 5, 10, features=(8, 8), extra_inputs=("box_mass",), max_footprint=2).check_boxes(np.array([[5, 4, 1]]))
    with pytest.raises(ValueError, match=r"train_data: a mask model with mass inputs needs the samples' \['box_mass'"):
        mask_model.train(model, mask_model.Batch(heightmap, np.array([[4, 2, 1]]), top, top > 0), None, TrainConfig(),
                         progress=False, log=None)


def test_buffer_masses_come_from_the_state_and_the_buffer_mask_traces_once():
    env = Palletization(SCENE_CONFIG)
    state, timestep = jax.jit(env.reset)(jax.random.PRNGKey(3))
    state, timestep = jax.jit(env.step)(state, jnp.int32(0))  # slot 0, orientation 0, corner (0, 0)
    masses = mask_model.buffer_masses(state)
    np.testing.assert_array_equal(masses.box, state.queue_masses[state.buffer_index])
    placed = np.asarray(state.placed_dims[0])
    expected_top = np.zeros((8, 8), np.float32)
    expected_top[: placed[0], : placed[1]] = state.placed_masses[0]
    assert int(state.num_placed) == 1
    np.testing.assert_array_equal(masses.top, expected_top)
    model = MaskModel(dataclasses.replace(TINY_MODEL, extra_inputs=("box_mass", "top_mass")))
    params = model.init(jax.random.PRNGKey(0))
    buffer_mask = jax.jit(chex.assert_max_traces(model.buffer_probability, n=1))
    first = buffer_mask(params, timestep.observation, masses)
    assert first.shape == timestep.observation.geometric_mask.shape
    heavier = buffer_mask(params, timestep.observation, masses._replace(top=masses.top * 2))
    assert not np.array_equal(first, heavier)  # the masses reach the network
    empty = mask_model.buffer_masses(state.replace(buffer_valid=state.buffer_valid.at[0].set(False)))
    assert float(empty.box[0]) == 0.0 and float(masses.box[0]) > 0.0  # an empty slot holds no mass


def test_top_slack_plane_comes_from_the_placed_boxes_and_is_refused_without_them():
    env = Palletization(SCENE_CONFIG)
    state, timestep = jax.jit(env.reset)(jax.random.PRNGKey(3))
    state, timestep = jax.jit(env.step)(state, jnp.int32(0))  # slot 0, orientation 0, corner (0, 0)
    config = dataclasses.replace(TINY_MODEL, extra_inputs=("top_slack",))
    assert config.uses_masses and config.uses_slack and not config.geometry_inputs
    masses = mask_model.buffer_masses(state, slack=True)
    placed = np.asarray(state.placed_dims[0])
    # one box on the floor: its centre is min(l, w) / 2 inside its footprint; the floor reads SLACK_SCALE
    expected = np.full((8, 8), mask_model.SLACK_SCALE, np.float32)
    expected[: placed[0], : placed[1]] = min(placed[0], placed[1]) / 2
    np.testing.assert_allclose(masses.slack, expected, atol=1e-6)
    assert mask_model.buffer_masses(state).slack is None  # computed only when asked for
    model = MaskModel(config)
    heightmaps = jnp.asarray(state.heightmap)[None]
    box = jnp.array([[2, 2, 1]])
    one = mask_model.MassInputs(masses.box[:1], masses.top[None], masses.slack[None])
    planes = np.asarray(model.inputs(heightmaps, box, one))
    np.testing.assert_allclose(planes[0, :8, :8, 4], np.clip(expected, -4, 4) / mask_model.SLACK_SCALE, atol=1e-6)
    with pytest.raises(ValueError, match=r"reads top_slack: masses.slack must be \(1, 8, 8\) inches.*got None"):
        model.inputs(heightmaps, box, one._replace(slack=None))
    # The dataset path gives the same plane as the state's.
    samples = mask_model.sample_masses(
        argparse.Namespace(heightmap=heightmaps, box_mass=np.array([1.0]), placed_corner=state.placed_corner[None],
                           placed_dims=state.placed_dims[None], placed_masses=state.placed_masses[None],
                           num_placed=state.num_placed[None]), slack=True)
    np.testing.assert_allclose(samples.slack[0], expected, atol=1e-6)
    params = model.init(jax.random.PRNGKey(0))
    buffer_probability = jax.jit(chex.assert_max_traces(model.buffer_probability, n=1))
    first = buffer_probability(params, timestep.observation, masses)
    assert first.shape == timestep.observation.geometric_mask.shape
    assert not np.array_equal(first, buffer_probability(params, timestep.observation,
                                                        masses._replace(slack=masses.slack - 3.0)))


def test_a_mass_aware_network_learns_what_a_mass_blind_one_cannot(tmp_path):
    # The same 8 scenes twice, one copy stable where the support rule holds and the other never:
    # the copies differ only in the box's mass (1 kg and 3 kg), so only a network that reads it can
    # fit both (IoU 1.0); the paper's 4 planes see two labels for one input.
    scenes = hand_built_scenes(8)
    both = dataset.concatenate([scenes, scenes.replace(box_mass=scenes.box_mass * 0 + 3.0,
                                                       probability=np.zeros_like(scenes.probability),
                                                       episode=scenes.episode + 8)])
    config = TrainConfig(epochs=150, batch_size=16, learning_rate=1e-2, patience=30)
    scores = {}
    for name, extra in (("blind", ()), ("aware", ("box_mass",))):
        model = MaskModel(dataclasses.replace(TINY_MODEL, extra_inputs=extra))
        result = mask_model.train(model, both, both, config, checkpoint_dir=str(tmp_path / name), progress=False,
                                  log=None)
        scores[name] = mask_model.evaluate(model, result.params, both)["iou"]
    assert scores["aware"] == 1.0 and scores["blind"] < 0.9, scores
    # experiments/mass_sensitivity.py sees it read the masses: 3x as heavy, the 1 kg copies are the
    # 3 kg ones, whose cells it learnt as unstable (P falls, IoU drops); the blind network is refused.
    data = str(tmp_path / "data")
    dataset.Dataset(data).append(both, SCENE_CONFIG)
    sensitivity = load_experiment("mass_sensitivity")
    out = str(tmp_path / "sensitivity.json")
    assert sensitivity.main(["--data", data, "--run", str(tmp_path / "aware"), "--out", out]) == 0
    heavier = json.load(open(out))["variants"]["box_3x"]["geometric"]
    assert heavier["flipped"] > 0.1 and heavier["mean_probability"][1] < heavier["mean_probability"][0]
    assert heavier["iou"][0] == 1.0 > heavier["iou"][1]
    with pytest.raises(SystemExit):
        sensitivity.main(["--data", data, "--run", str(tmp_path / "blind"), "--out", out])


def test_symmetric_average_moves_the_top_masses_with_the_heightmap():
    # With a 1 x 1 box a corner cell is its grid cell, so a predictor that returns the top masses it
    # is given, averaged over the 8 symmetries of the moved inputs moved back, returns them unchanged;
    # one that ignored the move (the unmoved masses each time) would average them into a blur.
    rng = np.random.default_rng(3)
    heightmaps = rng.integers(0, 4, (2, 8, 8)).astype(np.int32)
    boxes = np.array([[1, 1, 1], [1, 1, 2]], np.int32)
    geometric = np.ones((2, 8, 8), bool)
    masses = mask_model.MassInputs(np.array([1.0, 2.0], np.float32), rng.random((2, 8, 8)).astype(np.float32))
    averaged = mask_model.symmetric_probability(lambda h, d, m: m.top, heightmaps, boxes, geometric, masses)
    np.testing.assert_allclose(averaged, masses.top, rtol=1e-6)
    # the top boxes' support slack moves with them
    masses = masses._replace(slack=rng.random((2, 8, 8)).astype(np.float32))
    averaged = mask_model.symmetric_probability(lambda h, d, m: m.slack, heightmaps, boxes, geometric, masses)
    np.testing.assert_allclose(averaged, masses.slack, rtol=1e-6)
    blurred = mask_model.symmetric_probability(lambda h, d, m: masses.top, heightmaps, boxes, geometric, masses)
    assert not np.allclose(blurred, masses.top)


# -- loss and metrics ------------------------------------------------------------------------------


def test_masked_bce_hand_computed():
    logits = jnp.array([[0.0, 0.0, 50.0]])
    target = jnp.array([[1.0, 0.25, 0.0]])
    mask = jnp.array([[True, True, False]])  # the third cell (a huge loss) is off the mask
    np.testing.assert_allclose(mask_model.masked_bce(logits, target, mask), np.log(2.0), rtol=1e-6)
    # Weight 3 on the stable term: cell 0 costs 3 log 2, cell 1 costs (3 * 0.25 + 0.75) log 2.
    np.testing.assert_allclose(mask_model.masked_bce(logits, target, mask, 3.0), (3 + 1.5) / 2 * np.log(2.0), rtol=1e-6)
    np.testing.assert_allclose(
        mask_model.masked_bce(jnp.array([2.0]), jnp.array([1.0]), jnp.array([True])), np.log1p(np.exp(-2.0)), rtol=1e-6)
    assert float(mask_model.masked_bce(logits, target, jnp.zeros_like(mask))) == 0.0


def test_metrics_hand_computed():
    # Cells: TP, TP, FP, FN, TN, TN, and two off the mask (which would all be false-stable).
    predicted = jnp.array([0.95, 0.65, 0.75, 0.25, 0.15, 0.35, 0.9, 0.9])
    target = jnp.array([1.0, 0.5, 0.0, 1.0, 0.0, 0.25, 0.0, 0.0])
    mask = jnp.array([True] * 6 + [False] * 2)
    counts = jax.jit(mask_model.metric_counts)
    metrics = mask_model.finalize_metrics(counts(predicted, target, mask))
    assert metrics["cells"] == 6
    assert metrics["iou"] == pytest.approx(2 / 4)
    assert metrics["precision"] == pytest.approx(2 / 3)
    assert metrics["recall"] == pytest.approx(2 / 3)
    assert metrics["false_stable_rate"] == pytest.approx(1 / 3)  # FP / (FP + TN)
    # Cell 1 (target 0.5, predicted stable) is a tie: without it, TP 1, FP 1, FN 1.
    assert metrics["decided_iou"] == pytest.approx(1 / 3) and metrics["tie_fraction"] == pytest.approx(1 / 6)
    # Bins (mid-bin values, clear of float edges): 0.95 -> 9 (target 1), 0.65 -> 6 (0.5), 0.75 -> 7 (0),
    # 0.25 -> 2 (1), 0.15 -> 1 (0), 0.35 -> 3 (0.25); one cell each, so ECE is the mean gap.
    expected_ece = (0.05 + 0.15 + 0.75 + 0.75 + 0.15 + 0.1) / 6
    assert metrics["ece"] == pytest.approx(expected_ece, abs=1e-6)
    curve = metrics["reliability"]
    assert curve["count"] == [0, 1, 1, 1, 0, 0, 1, 1, 0, 1]
    assert curve["mean_target"][7] == pytest.approx(0.0) and curve["mean_predicted"][0] is None
    # Counts add across batches: two halves give the same metrics as the whole.
    halves = mask_model.add_counts(
        counts(predicted[:4], target[:4], mask[:4]),
        counts(predicted[4:], target[4:], mask[4:]),
    )
    for name in ("ece", "iou", "decided_iou", "tie_fraction"):
        assert mask_model.finalize_metrics(halves)[name] == pytest.approx(metrics[name])
    # A stricter prediction threshold moves predictions only: the labels stay at target >= 0.5.
    strict = mask_model.finalize_metrics(counts(predicted, target, mask, 0.7))
    assert strict["cells"] == 6 and strict["stable_fraction"] == pytest.approx(3 / 6)  # 1.0, 0.5, 1.0
    assert strict["iou"] == pytest.approx(1 / 4) and strict["false_stable_rate"] == pytest.approx(1 / 3)
    assert strict["decided_iou"] == pytest.approx(1 / 3)  # the tie is now a false unstable, left out
    # A tie off the mask is no tie; a target a hair above 0.5 (a pooled mean's rounding) is one, and a
    # hair below is an unstable cell, for IoU and decided_iou alike.
    above, below = np.nextafter(np.float32(0.5), np.float32(1)), np.nextafter(np.float32(0.5), np.float32(0))
    off = mask_model.finalize_metrics(counts(predicted, target.at[6].set(0.5), mask))
    assert off["decided_iou"] == pytest.approx(1 / 3) and off["tie_fraction"] == pytest.approx(1 / 6)
    for value, tie in ((above, True), (below, False)):
        hair = mask_model.finalize_metrics(counts(predicted, target.at[1].set(value), mask))
        assert hair["tie_fraction"] == pytest.approx(1 / 6 if tie else 0.0)
        assert hair["iou"] == pytest.approx(2 / 4 if tie else 1 / 4)  # below: cell 1 is a false stable
        assert hair["decided_iou"] == pytest.approx(1 / 3 if tie else 1 / 4)
    # A perfectly calibrated, perfectly separated prediction.
    perfect = mask_model.finalize_metrics(counts(target, target, mask))
    assert perfect["iou"] == 1.0 and perfect["false_stable_rate"] == 0.0 and perfect["ece"] == pytest.approx(0.0)


# -- training ------------------------------------------------------------------------------------


def test_overfits_hand_built_scenes_to_iou_one_and_stops_early_on_the_best_epoch(tmp_path):
    scenes = hand_built_scenes(8)
    assert 0.2 < scenes.probability[scenes.geometric].mean() < 0.9  # both classes present
    model = MaskModel(TINY_MODEL)
    config = TrainConfig(epochs=150, batch_size=8, learning_rate=1e-2, patience=25)
    run = str(tmp_path / "run")
    result = mask_model.train(model, scenes, scenes, config, checkpoint_dir=run, progress=False, log=None)
    final = mask_model.evaluate(model, result.params, scenes)
    assert final["iou"] == 1.0 and final["false_stable_rate"] == 0.0, result.history[-1]
    assert result.history[0]["validation/iou"] < 1.0
    assert result.step == len(result.history)  # one batch an epoch
    # IoU 1.0 cannot be beaten: training stops `patience` epochs after the first epoch that reached it
    # and returns that epoch's parameters, not the last epoch's (the checkpoint holds both).
    ious = [record["validation/iou"] for record in result.history]
    best = ious.index(1.0) + 1
    assert result.stopped_early and result.best_epoch == best and len(ious) == best + config.patience < config.epochs
    _, state, saved = mask_model.restore_training(run)
    assert saved["best_epoch"] == best
    assert_trees_equal(state["best_params"], result.params)
    assert not trees_equal(state["params"], result.params)


def test_checkpoint_round_trip(tmp_path):
    model = MaskModel(TINY_MODEL)
    params = model.init(jax.random.PRNGKey(1))
    optimizer = optax.adam(1e-3)
    opt_state = optimizer.init(params)
    grads = jax.tree.map(jnp.ones_like, params)
    _, opt_state = optimizer.update(grads, opt_state, params)  # a non-trivial optimiser state
    state = {"params": params, "opt_state": opt_state, "step": 7}
    config = {"model": TINY_MODEL.to_json(), "note": "round trip"}
    checkpoint.save(str(tmp_path), 7, state, config)
    template = {"params": model.init(jax.random.PRNGKey(2)), "opt_state": optimizer.init(params), "step": 0}
    restored, restored_config = checkpoint.restore(str(tmp_path), template)
    assert restored_config == config
    assert jax.tree.structure(restored) == jax.tree.structure(state)
    assert_trees_equal(restored["params"], params)
    assert_trees_equal(restored["opt_state"], opt_state)
    assert int(restored["step"]) == 7
    assert MaskModelConfig.from_json(restored_config["model"]) == TINY_MODEL
    with checkpoint.Checkpointer(str(tmp_path / "empty")) as empty:
        assert empty.latest_step() is None
        with pytest.raises(FileNotFoundError):
            empty.restore(template)
    # Reading a mistyped folder fails by name and creates nothing.
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        mask_model.load_trained(str(tmp_path / "typo"))
    assert not (tmp_path / "typo").exists()


def test_a_model_config_of_an_older_version_matches_the_current_one():
    # Checkpoints written before extra_inputs / max_footprint existed hold neither key; they rebuild,
    # and resume, as the 4-plane model they are.
    payload = {key: value for key, value in TINY_MODEL.to_json().items() if key not in ("extra_inputs", "max_footprint")}
    assert MaskModelConfig.from_json(payload) == TINY_MODEL


def test_training_resumes_from_the_last_checkpoint(tmp_path):
    scenes = hand_built_scenes(6, seed=1)
    train, validation = scenes.take(np.arange(4)), scenes.take(np.arange(4, 6))
    model = MaskModel(TINY_MODEL)
    run = str(tmp_path / "run")
    config = TrainConfig(epochs=3, batch_size=2, learning_rate=3e-3, patience=10)
    # Killed after two epochs (a run with epochs=2 stands in for the kill), then resumed to three.
    first = mask_model.train(model, train, validation, dataclasses.replace(config, epochs=2),
                             checkpoint_dir=run, progress=False, log=None)
    assert first.step == 4 and len(first.history) == 2
    logged = []
    resumed = mask_model.train(model, train, validation, config, checkpoint_dir=run, progress=False, log=logged.append)
    assert "resumed" in logged[0] and "step 4" in logged[0]
    assert resumed.step == 6 and [r["epoch"] for r in resumed.history] == [1, 2, 3]
    assert resumed.history[:2] == first.history
    # The best score so far survives the resume: the kept epoch is the best of all three.
    scores = [mask_model.selection_score(record, config.select_on) for record in resumed.history]
    assert resumed.best_epoch == int(np.argmax(scores)) + 1
    # The same as an uninterrupted run: same shuffles, same optimiser state.
    straight = mask_model.train(model, train, validation, config, progress=False, log=None)
    chex.assert_trees_all_close(resumed.params, straight.params, rtol=1e-5, atol=1e-6)
    loaded_model, loaded_params, saved = mask_model.load_trained(run)
    assert loaded_model.config == TINY_MODEL and saved["epoch"] == 3
    assert_trees_equal(loaded_params, resumed.params)
    # A step's whole state: the network as trained to it, and the best epoch's up to it.
    _, state, saved = mask_model.restore_training(run, step=4)
    assert int(state["step"]) == 4 and saved["epoch"] == 2
    assert_trees_equal(state["best_params"], first.params)
    _, after_one, _ = mask_model.restore_training(run, step=2)  # after epoch 1, the best is the current
    assert_trees_equal(after_one["params"], after_one["best_params"])
    _, latest, _ = mask_model.restore_training(run)
    assert not trees_equal(state["params"], latest["params"])  # epoch 3 trained on from step 4's current network
    assert_trees_equal(latest["best_params"], resumed.params)
    # the current network is the best one exactly when the last epoch was the best
    assert trees_equal(latest["params"], latest["best_params"]) == (resumed.best_epoch == 3)
    # Nothing left to do: a further call neither trains nor changes the step.
    again = mask_model.train(model, train, validation, config, checkpoint_dir=run, progress=False, log=None)
    assert again.step == 6 and len(again.history) == 3
    # Resuming with other settings or other data would not be the run the checkpoint began: refused.
    for changed, data, name in ((dataclasses.replace(config, learning_rate=1e-3), train, "train.learning_rate"),
                                (dataclasses.replace(config, augment=True), train, "train.augment"),
                                (config, scenes.take(np.arange(3)), "samples")):
        with pytest.raises(ValueError, match=f"other settings or data.*{name}"):
            mask_model.train(model, data, validation, changed, checkpoint_dir=run, progress=False, log=None)
    with pytest.raises(ValueError, match="extra.data"):
        mask_model.train(model, train, validation, config, checkpoint_dir=run, progress=False, log=None,
                         extra_config={"data": "/elsewhere"})
    # Another network (its arrays of other shapes) is refused by name, before orbax reads any array.
    wider = MaskModel(dataclasses.replace(TINY_MODEL, extra_inputs=("support",), max_footprint=3))
    with pytest.raises(ValueError, match=r"is for model .*not .*'extra_inputs': \['support'\]"):
        mask_model.train(wider, train, validation, config, checkpoint_dir=run, progress=False, log=None)
    # A checkpoint from before `augment`, `positive_weight`, `lr_schedule` and `select_on` existed
    # (its best score then named "best_iou") resumes as the defaults it had.
    with checkpoint.Checkpointer(run) as checkpointer:
        saved = checkpointer.restore_config()
    assert saved["train"]["augment"] is False
    older = {**saved, "train": {k: v for k, v in saved["train"].items()
                                if k not in ("augment", "positive_weight", "lr_schedule", "select_on")}}
    older.pop("best_score")
    older["best_iou"] = 2.0  # above any IoU: if the resume reads it, no later epoch is kept
    old_run = str(tmp_path / "old")
    template = {"params": resumed.params, "opt_state": optax.adam(3e-3).init(resumed.params),
                "best_params": resumed.params, "step": 0}
    state, _ = checkpoint.restore(run, template)
    checkpoint.save(old_run, 6, state, older)
    # It was trained on validation IoU then: resuming it on today's default rule would be another run.
    with pytest.raises(ValueError, match=r"other settings or data.*'train.select_on': \('iou', 'decided_iou'\)"):
        mask_model.train(model, train, validation, dataclasses.replace(config, epochs=4), checkpoint_dir=old_run,
                         progress=False, log=None)
    longer = mask_model.train(model, train, validation, dataclasses.replace(config, epochs=4, select_on="iou"),
                              checkpoint_dir=old_run, progress=False, log=None)
    assert longer.step == 8 and len(longer.history) == 4
    assert longer.best_epoch == saved["best_epoch"]
    assert checkpoint.Checkpointer(old_run).restore_config()["best_score"] == 2.0
    # Today's checkpoints: the best score so far is read back from "best_score".
    current_run = str(tmp_path / "current")
    checkpoint.save(current_run, 6, state, {**saved, "best_score": 2.0})
    longer = mask_model.train(model, train, validation, dataclasses.replace(config, epochs=4),
                              checkpoint_dir=current_run, progress=False, log=None)
    assert longer.best_epoch == saved["best_epoch"] and len(longer.history) == 4


def test_a_cosine_schedule_decays_the_rate_over_the_epochs_and_resumes_only_with_them(tmp_path):
    # Adam's first update of a scalar is -lr * sign(grad); under the cosine schedule the step
    # sizes fall from lr to LR_FLOOR * lr over epochs * steps_per_epoch steps, and then stay there.
    config = TrainConfig(epochs=2, learning_rate=0.1, lr_schedule="cosine")
    optimizer = mask_model.make_optimizer(config, steps_per_epoch=5)
    state, x, sizes = optimizer.init(jnp.zeros(())), jnp.zeros(()), []
    for _ in range(12):
        updates, state = optimizer.update(jnp.ones(()), state, x)  # a constant gradient: |update| = rate
        sizes.append(float(-updates))
    np.testing.assert_allclose(sizes[0], 0.1, rtol=1e-5)
    np.testing.assert_allclose(sizes[5], 0.1 * (mask_model.LR_FLOOR + (1 - mask_model.LR_FLOOR) * 0.5), rtol=1e-4)
    np.testing.assert_allclose(sizes[10:], 0.1 * mask_model.LR_FLOOR, rtol=1e-4)
    assert all(a > b for a, b in zip(sizes[:10], sizes[1:11]))
    constant = mask_model.make_optimizer(dataclasses.replace(config, lr_schedule="constant"), steps_per_epoch=5)
    assert float(-constant.update(jnp.ones(()), constant.init(jnp.zeros(())), x)[0]) == pytest.approx(0.1, rel=1e-5)
    with pytest.raises(ValueError, match=r"TrainConfig.lr_schedule must be one of \('constant', 'cosine'\), got 'linear'"):
        TrainConfig(lr_schedule="linear")
    with pytest.raises(ValueError, match="cosine schedule needs steps_per_epoch >= 1, got None"):
        mask_model.make_optimizer(config)
    # Training decays over epochs x batches: the same as a hand-run loop under that schedule (a decay
    # over any other length of steps gives other parameters).
    scenes = hand_built_scenes(6, seed=2)
    model, run = MaskModel(TINY_MODEL), str(tmp_path / "cosine")
    cosine = TrainConfig(epochs=3, batch_size=2, learning_rate=3e-2, patience=10, lr_schedule="cosine")
    result = mask_model.train(model, scenes, None, cosine, checkpoint_dir=run, progress=False, log=None)
    assert result.step == 9

    def by_hand(steps_per_epoch):
        optimizer = mask_model.make_optimizer(cosine, steps_per_epoch)
        step = mask_model.make_train_step(model, optimizer)
        params = model.init(jax.random.PRNGKey(cosine.seed))
        state = optimizer.init(params)
        for epoch in range(cosine.epochs):
            for indices in mask_model.epoch_order(cosine.seed, epoch, len(scenes.heightmap), cosine.batch_size):
                params, state, _ = step(params, state, mask_model.make_batch(scenes, indices))
        return params

    chex.assert_trees_all_close(result.params, by_hand(3), rtol=1e-5, atol=1e-6)
    assert any(not np.allclose(a, b, atol=1e-6) for a, b in zip(jax.tree.leaves(result.params),
                                                                 jax.tree.leaves(by_hand(1))))
    # Killed after the second epoch (its checkpoint removed), resumed: the uninterrupted run's parameters.
    checkpointer = checkpoint.Checkpointer(run)
    assert checkpointer.all_steps() == [3, 6, 9]
    checkpointer.close()
    shutil.rmtree(os.path.join(run, "9"))
    logged = []
    resumed = mask_model.train(model, scenes, None, cosine, checkpoint_dir=run, progress=False, log=logged.append)
    assert "step 6" in logged[0] and resumed.step == 9
    chex.assert_trees_all_close(resumed.params, result.params, rtol=1e-5, atol=1e-6)
    # The epochs that set the decay are part of what a resume must match; so is the schedule.
    with pytest.raises(ValueError, match="other settings or data.*train.epochs"):
        mask_model.train(model, scenes, None, dataclasses.replace(cosine, epochs=4), checkpoint_dir=run,
                         progress=False, log=None)
    with pytest.raises(ValueError, match="other settings or data.*train.lr_schedule"):
        mask_model.train(model, scenes, None, dataclasses.replace(cosine, lr_schedule="constant"),
                         checkpoint_dir=run, progress=False, log=None)
    loaded_model, loaded_params, saved = mask_model.load_trained(run)
    assert saved["train"]["lr_schedule"] == "cosine"
    assert_trees_equal(loaded_params, resumed.params)


def test_select_on_keeps_the_epoch_its_own_score_ranks_first():
    scenes = hand_built_scenes(16)
    # Validation: the same scenes with half of the unstable cells made ties (target 0.5), which IoU
    # counts as stable: as the network learns them unstable, IoU falls and decided_iou rises.
    probability = scenes.probability.copy()
    ties = (np.random.default_rng(1).random(probability.shape) < 0.5) & (probability == 0.0) & scenes.geometric
    probability[ties] = 0.5
    validation = dataclasses.replace(scenes, probability=probability)
    model = MaskModel(TINY_MODEL)
    config = TrainConfig(epochs=20, batch_size=8, learning_rate=1e-2, patience=100)
    results = {rule: mask_model.train(model, scenes, validation, dataclasses.replace(config, select_on=rule),
                                      progress=False, log=None) for rule in mask_model.SELECT_ON}
    history = results["iou"].history
    assert 0.1 < history[-1]["validation/tie_fraction"] < 0.2
    for rule, result in results.items():
        # the rule picks an epoch; it does not change the training (all but the timing alike)
        assert all({**mine, "train/samples_per_second": 0} == {**theirs, "train/samples_per_second": 0}
                   for mine, theirs in zip(result.history, history, strict=True))
        scores = [-record["validation/loss"] if rule == "loss" else record[f"validation/{rule}"] for record in history]
        assert result.best_epoch == int(np.argmax(scores)) + 1, (rule, scores)
    # The three rules keep different epochs here, so this test tells them apart.
    assert len({result.best_epoch for result in results.values()}) == 3, {r: v.best_epoch for r, v in results.items()}
    with pytest.raises(ValueError, match=r"TrainConfig.select_on must be one of \('decided_iou', 'iou', 'loss'\), got 'f1'"):
        TrainConfig(select_on="f1")


def test_train_mask_offers_the_rules_and_defaults_of_train_config():
    # cli.py imports mask_model only when a command runs, so it spells the choices out: kept in step here
    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    actions = {action.dest: action for action in commands.choices["train-mask"]._actions}
    for dest, choices in (("select_on", mask_model.SELECT_ON), ("lr_schedule", mask_model.LR_SCHEDULES)):
        assert tuple(actions[dest].choices) == choices and actions[dest].default == getattr(TrainConfig, dest)
    # its help names every extra input plane, under the dict that holds it
    for table in ("EXTRA_INPUTS", "MASS_INPUTS", "STATE_INPUTS"):
        names = ", ".join(getattr(mask_model, table))
        assert f"{table} ({names})" in actions["extra_inputs"].help, (table, names)


def test_without_validation_data_the_best_epoch_goes_by_training_loss_even_above_one():
    scenes = hand_built_scenes(4, seed=3)
    model = MaskModel(TINY_MODEL)
    # A heavy stable-class weight puts the loss above 1 (where a best score started at -1 never moved).
    config = TrainConfig(epochs=1, batch_size=4, learning_rate=3e-3, patience=10, positive_weight=8.0)
    result = mask_model.train(model, scenes, None, config, progress=False, log=None)
    assert result.history[0]["train/loss"] > 1.0
    assert result.best_epoch == 1 and not result.stopped_early
    initial = model.init(jax.random.PRNGKey(config.seed))
    assert not trees_equal(result.params, initial)


def test_make_batch_with_symmetries_applies_mirror_samples():
    scenes = hand_built_scenes(8, seed=5)
    indices = np.arange(8)
    batch = mask_model.make_batch(scenes, indices, symmetries=np.random.default_rng(7))
    flip = np.random.default_rng(7).random((8, 3)) < 0.5  # the draws make_batch takes (square pallet)
    assert flip.any(axis=1).sum() >= 4  # most samples moved
    expected = mask_model.mirror_samples(scenes.heightmap, scenes.box_dims, scenes.probability, scenes.geometric, flip)
    for got, want in zip(batch, expected):
        np.testing.assert_array_equal(np.asarray(got), want)
    plain = mask_model.make_batch(scenes, indices)
    np.testing.assert_array_equal(np.asarray(plain.heightmap), scenes.heightmap)
    assert plain.masses is None
    # With masses: each scene's block becomes a placed 4 kg box, so its top masses lie exactly under
    # the block, and they move with the heightmap under the same symmetries.
    corners = np.stack([np.argwhere(h == 2).min(axis=0) for h in scenes.heightmap])
    placed_corner = np.zeros_like(scenes.placed_corner)
    placed_corner[:, 0, :2] = corners
    placed_dims = np.zeros_like(scenes.placed_dims)
    placed_dims[:, 0] = (3, 3, 2)
    boxed = scenes.replace(placed_corner=placed_corner, placed_dims=placed_dims, num_placed=np.ones(8, np.int32),
                           placed_masses=np.where(np.arange(scenes.max_boxes) == 0, 4.0, 0.0)[None].repeat(8, 0))
    batch = mask_model.make_batch(boxed, indices, symmetries=np.random.default_rng(7), masses=True)
    top = np.asarray(batch.masses.top)
    np.testing.assert_array_equal(top, np.where(np.asarray(batch.heightmap) > 0, 4.0, 0.0))
    np.testing.assert_array_equal(batch.masses.box, scenes.box_mass)
    np.testing.assert_array_equal(top, mask_model.mirror_grid(mask_model.sample_masses(boxed).top, flip))
    assert batch.masses.slack is None
    # The top boxes' support slack moves the same way (a block on the floor: 1.5 in over its top).
    with_slack = mask_model.make_batch(boxed, indices, symmetries=np.random.default_rng(7), masses=True, slack=True)
    slack = np.asarray(with_slack.masses.slack)
    np.testing.assert_allclose(slack, np.where(np.asarray(batch.heightmap) > 0, 1.5, mask_model.SLACK_SCALE), atol=1e-6)
    np.testing.assert_array_equal(slack, mask_model.mirror_grid(mask_model.sample_masses(boxed, slack=True).slack, flip))
    # The planes of every row computed once (a training run's `data_masses`) give the same batch.
    table = mask_model.sample_masses(boxed, slack=True)
    rows = indices[::-1]
    from_table = mask_model.make_batch(boxed, rows, symmetries=np.random.default_rng(3), masses=True, slack=True,
                                       mass_inputs=table)
    computed = mask_model.make_batch(boxed, rows, symmetries=np.random.default_rng(3), masses=True, slack=True)
    for field in ("box", "top", "slack"):
        np.testing.assert_array_equal(getattr(from_table.masses, field), getattr(computed.masses, field))
    with pytest.raises(ValueError, match="a transpose needs a square pallet, got 8 x 7"):
        mask_model.mirror_grid(np.zeros((1, 8, 7)), np.array([[False, False, True]]))


def test_train_mask_command_trains_and_resumes(tmp_path, capsys):
    scenes = hand_built_scenes(8, seed=2)
    scenes = scenes.replace(episode=np.arange(8) * 7)  # spread the episodes over both splits
    data, run = str(tmp_path / "data"), str(tmp_path / "run")
    dataset.Dataset(data).append(scenes, SCENE_CONFIG)
    # The network, learning rate and batch size of the resume test: its compiled steps are reused.
    argv = ["train-mask", "--data", data, "--out", run, "--epochs", "1", "--batch-size", "2", "--features", "16", "32",
            "--lr", "3e-3", "--validation-fraction", "0.3"]
    assert main(argv) == 0
    report = json.load(open(os.path.join(run, "metrics.json")))
    assert report["step"] >= 1 and len(report["history"]) == 1 and report["model"]["height_limit"] == 8
    assert main([*argv[:5], "--epochs", "2", *argv[7:]]) == 0
    out = capsys.readouterr().out
    assert "resumed" in out
    assert len(json.load(open(os.path.join(run, "metrics.json")))["history"]) == 2
    assert main(["train-mask", "--data", data, "--out", run, "--lr", "0"]) == 2
    assert main([*argv[:4], str(tmp_path / "other"), "--extra-inputs", "height"]) == 2
    assert ("extra_inputs must be distinct names from ['resting', 'ring_slack', 'slack', 'support', 'wall_friction', 'wall_slack', 'box_mass', "
            "'top_mass', 'wall_push', "
            "'top_slack']") in capsys.readouterr().err
    extra_run = str(tmp_path / "run_extra")
    assert main([*argv[:4], extra_run, *argv[5:], "--extra-inputs", "support", "slack", "--augment",
                 "--lr-schedule", "cosine", "--select-on", "iou"]) == 0
    saved = json.load(open(os.path.join(extra_run, "metrics.json")))["model"]
    assert saved["extra_inputs"] == ["support", "slack"] and saved["max_footprint"] == 3
    saved_train = json.load(open(os.path.join(extra_run, "metrics.json")))["train"]
    assert saved_train["augment"] is True and saved_train["lr_schedule"] == "cosine"
    assert saved_train["select_on"] == "iou"

    # The measurement script runs on the result: every mask against both label kinds, JSON out.
    mask_iou = load_experiment("mask_iou")
    out, out_extra = str(tmp_path / "mask_iou.json"), str(tmp_path / "mask_iou_extra.json")
    # Both networks, plain and averaged, on one reference (labels, analytic masks, ceiling).
    assert mask_iou.main(["--data", data, "--run", run, extra_run, "--split", "all", "--out", out, out_extra,
                          "--views", "symmetric", "plain"]) == 0
    reports = {path: json.load(open(path)) for path in (out, out_extra, str(tmp_path / "mask_iou_symmetries.json"),
                                                         str(tmp_path / "mask_iou_extra_symmetries.json"))}
    assert [r["symmetries"] for r in reports.values()] == [False, False, True, True]
    written = [os.stat(path).st_mtime_ns for path in reports]  # plain first, whatever order --views gives
    assert max(written[:2]) <= min(written[2:])
    assert [r["model"]["extra_inputs"] for r in reports.values()] == [[], ["support", "slack"]] * 2
    for report in reports.values():  # the analytic masks' scores and the ceiling are the same reference's
        for mask in ("support", "com"):
            assert report["table"]["all"]["denoised"][mask] == reports[out]["table"]["all"]["denoised"][mask]
        assert report["label_ceiling"] == reports[out]["label_ceiling"] and report["samples"] == len(scenes)
    # A learned mask that differs from the plain one: the average is the network's, not a copy.
    assert reports[out]["calibration"] != reports[str(tmp_path / "mask_iou_symmetries.json")]["calibration"]
    for bad, message in ((["--out", out], "--out needs one path per --run"),
                         (["--out", out, out_extra, "--symmetries", "--views", "plain"], "--symmetries is"),
                         (["--out", out, out], "must be distinct"),
                         (["--out", out, out_extra, "--max-samples", "0"], "--max-samples and --picture-samples"),
                         (["--out", out, out_extra, "--validation-fraction", "1.5"], "--validation-fraction must be"),
                         (["--out", str(tmp_path), out_extra], "--out and --picture name files, got folders")):
        with pytest.raises(SystemExit, match=message):
            mask_iou.main(["--data", data, "--run", run, extra_run, "--split", "all", *bad])
    with pytest.raises(SystemExit, match="--run: no such run folder"):
        mask_iou.main(["--data", data, "--run", str(tmp_path / "missing"), "--out", out])
    # trained at 0.3: another fraction would call some training episodes validation
    with pytest.raises(SystemExit, match=r"was trained on this --data with 0.3"):
        mask_iou.main(["--data", data, "--run", run, "--validation-fraction", "0.1", "--out", out])
    table = reports[out]["table"]["all"]
    assert set(table) == {"denoised", "single_draw"} and set(table["denoised"]) == {"support", "com", "learned"}
    # The labels are the support rule itself: the support mask scores exactly 1 against them.
    assert table["denoised"]["support"]["iou"] == 1.0 and table["denoised"]["support"]["false_stable_rate"] == 0.0
    rows = reports[out]["errors_by_label_count"]["all"]  # so no bin holds an error of it
    assert all(row["errors"]["support"] == 0 for row in rows) and sum(row["cells"] for row in rows) == table[
        "denoised"]["support"]["cells"]

    # Where the errors are (experiments/edge_errors.py): its four groups split the same cells and the
    # same errors mask_iou.py counts, and its oracle is mask_iou's per-count rates summed.
    edge_errors = load_experiment("edge_errors")
    split = str(tmp_path / "edge.json")
    # The same samples with every other feasible cell marked as decided without simulation (the
    # scenes simulate all of theirs): the errors and labels are unchanged, the unsimulated split is not 0.
    half = scenes.simulated & (np.indices(scenes.simulated.shape[1:]).sum(axis=0) % 2 == 0)
    half_data = str(tmp_path / "half_simulated")
    dataset.Dataset(half_data).append(scenes.replace(simulated=half), SCENE_CONFIG)
    assert edge_errors.main(["--data", half_data, "--run", run, "--oracle-from", out, "--out", split]) == 0
    groups = json.load(open(split))["table"].values()
    assert sum(group["cells"] for group in groups) == table["denoised"]["support"]["cells"]
    for name, mask in (("run", "learned"), ("com", "com")):
        assert sum(group["errors"][name] for group in groups) == sum(row["errors"][mask] for row in rows)
    # K = 1 labels: mask_iou fits no spread, so neither reports an oracle
    assert all(row["oracle_errors"] is None for row in rows) and all(g["oracle_errors"] is None for g in groups)
    assert all(set(group["errors"]) == {"com", "run", "run_symmetric"} for group in groups)
    # the false-stable errors are mask_iou's false-stable rate times the unstable cells
    for name, mask in (("run", "learned"), ("com", "com")):
        scored = table["denoised"][mask]
        unstable = scored["cells"] * (1.0 - scored["stable_fraction"])
        assert sum(group["false_stable"][name] for group in groups) == round(scored["false_stable_rate"] * unstable)
    # the CoM rule's errors on the unmarked cells, counted here from its own plane
    com = mask_iou.placement_planes(scenes, 8)["com"]
    expected = int(((com != (scenes.probability >= 0.5)) & scenes.geometric & ~half).sum())
    assert expected > 0 and sum(group["unsimulated"]["com"] for group in groups) == expected
    assert all(0 <= group[part][name] <= group["errors"][name]
               for group in groups for part in ("false_stable", "unsimulated") for name in group["errors"])
    # Flush-held cells (not inside the support hull, inside the one widened by flush neighbours) and
    # wall-held ones (by taller neighbours): these scenes have none, so two scenes that have. Blocks
    # 2 high on x 0..2, y 0..2 and y 5..7: the 2 x 3 box on (0, 2) rests on the first by one column
    # (centre 0.5 in past it), its far side flush with the second; in the second scene that one is 3 high.
    flush = scenes.take([3, 3])
    assert flush.box_dims[0].tolist() == [2, 3, 2]
    heightmap = np.zeros((2, 8, 8), np.int32)
    heightmap[:, :3, :3] = heightmap[:, :3, 5:] = 2
    heightmap[1, :3, 5:] = 3
    features = [geometry.placement_features(jnp.asarray(h), jnp.asarray(flush.box_dims[0]), SCENE_CONFIG)
                for h in heightmap]
    geometric = np.stack([np.asarray(f.geometric) for f in features])
    flush = flush.replace(heightmap=heightmap, geometric=geometric, simulated=geometric, episode=np.arange(2),
                          probability=np.stack([np.asarray(geometry.support_rule(f, jnp.asarray(flush.box_dims[0])),
                                                           np.float32) for f in features]))
    flush_data, flush_out = str(tmp_path / "flush"), str(tmp_path / "flush_edge.json")
    dataset.Dataset(flush_data).append(flush, SCENE_CONFIG)
    assert edge_errors.main(["--data", flush_data, "--run", run, "--oracle-from", out, "--out", flush_out]) == 0
    report = json.load(open(flush_out))
    planes = mask_iou.placement_planes(flush, 8, widened=True)
    flush_groups = report["table"].values()
    for kind, held in (("flush_held", geometric & (planes["com_slack"] < 1e-6) & (planes["ring_slack"] >= 1e-6)),
                       ("wall_held", geometric & (planes["ring_slack"] < 1e-6) & (planes["wall_slack"] >= 1e-6))):
        assert held[0 if kind == "flush_held" else 1, 0, 2] and report[f"{kind}_cells"] == int(held.sum())
        assert sum(group[kind]["cells"] for group in flush_groups) == int(held.sum())
        assert sum(group[kind]["errors"]["com"] for group in flush_groups) == int(
            ((planes["com"] != (flush.probability >= 0.5)) & held).sum())
        assert all(0 <= group[kind]["false_stable"][name] <= group[kind]["errors"][name] <= group["errors"][name]
                   for group in [*groups, *flush_groups] for name in group["errors"])
        assert all(group[kind]["cells"] == 0 for group in groups)
    # Labels of one draw: nothing is on the knife edge, so the friction bins split every wall-held cell;
    # the wall 1 in above the box's base holds its centre 0.5 in past the edge at friction 1/2.
    bins = report["wall_held_off_the_knife_edge_by_friction"]
    assert sum(row["cells"] for row in bins) == report["wall_held_cells"] > 0
    assert planes["wall_friction"][1, 0, 2] == pytest.approx(0.5)
    assert next(row for row in bins if row["friction_from"] == 0.5)["cells"] >= 1
    assert sum(row["errors"]["com"] for row in bins) == sum(group["wall_held"]["errors"]["com"] for group in flush_groups)
    # the same cells by wall_push: these scenes place no boxes (no top masses to weigh the wall), so the
    # push is the box's 1 kg times e / z; and the ranking covers the wall-held cells the walls decide
    pushes = report["wall_held_off_the_knife_edge_by_push"]
    assert sum(row["cells"] for row in pushes) == report["wall_held_cells"]
    pushed = mask_iou.placement_planes(flush, 8, widened=True, masses=mask_model.sample_masses(flush))
    assert pushed["wall_push"][1, 0, 2] == pytest.approx(0.5)
    assert all(np.array_equal(pushed[name], plane) for name, plane in planes.items())  # the rest as without
    assert next(row for row in pushes if row["push_from"] == 0.5)["cells"] >= 1
    ranking = report["wall_held_tipping_ranking"]
    assert ranking[1]["cells"] == sum(row["cells"] for row in bins if row["friction_from"] > 0) >= 1

    # Samples of another pallet height would be normalised wrongly: refused, naming both pallets.
    taller = str(tmp_path / "taller")
    dataset.Dataset(taller).append(scenes, dataclasses.replace(SCENE_CONFIG, height_limit=9))
    with pytest.raises(SystemExit, match=r"model is for the pallet \(L, W, H\) \(8, 8, 8\), the samples are \(8, 8, 9\)"):
        mask_iou.main(["--data", taller, "--run", run, "--split", "all", "--out", str(tmp_path / "taller.json")])
    # The validation split is scored as train-mask validates: without inputs its training split holds.
    held = dataset.is_validation(scenes, 0.3)
    assert held.any() and (~held).any()
    # a training input (heightmap and box) in a validation episode, a heavier box: another sample
    copy = scenes.take(np.nonzero(~held)[0][:1])
    copy = copy.replace(episode=scenes.episode[np.nonzero(held)[0][:1]], box_mass=copy.box_mass + 1.0)
    shared = str(tmp_path / "shared")
    dataset.Dataset(shared).append(dataset.concatenate([scenes, copy]), SCENE_CONFIG)
    samples, height, excluded = mask_iou.load_samples([shared], "validation", 0.3, 8, [], None, 0)
    assert excluded == 1 and len(samples) == held.sum() and height == 8
    # The same over two folders, the training input in one and its copy in the other's validation
    # episode: pooled, as train-mask pools --data, the copy is not held out either.
    copy_only = str(tmp_path / "copy_only")
    dataset.Dataset(copy_only).append(copy, SCENE_CONFIG)
    samples, height, excluded = mask_iou.load_samples([data, copy_only], "validation", 0.3, 8, [], None, 0)
    assert excluded == 1 and len(samples) == held.sum() and height == 8


def test_mask_iou_places_each_error_in_its_labels_count_bin():
    mask_iou = load_experiment("mask_iou")
    probability = np.array([[[0.0, 0.5], [0.75, 1.0]], [[0.5, 0.25], [0.0, 0.0]]], np.float32)  # K = 4, 2 samples
    masks = {"support": np.array([[[True, False], [True, False]], [[True, True], [False, False]]]),
             "com": probability >= 0.5, "learned": np.zeros((2, 2, 2), bool)}
    cells = np.ones((2, 2, 2), bool)
    cells[1, 1, 1] = False  # not scored
    ceiling = {"observed_by_count": [{"draws": 4, "stable": 2, "cells": 2, "oracle_errors": 0.75}]}
    rows = mask_iou.errors_by_label_count(probability, np.array([4, 4]), probability >= 0.5, masks, cells, ceiling)
    assert [(r["stable"], r["cells"], r["label_stable"]) for r in rows] == [
        (0, 2, False), (1, 1, False), (2, 2, True), (3, 1, True), (4, 1, True)]
    assert [r["errors"]["support"] for r in rows] == [1, 1, 1, 0, 1]
    assert [r["errors"]["com"] for r in rows] == [0] * 5  # the labels themselves
    assert [r["errors"]["learned"] for r in rows] == [0, 0, 2, 1, 1]  # every stable label missed
    assert [r["oracle_errors"] for r in rows] == [None, None, 0.75, None, None]
    summary = mask_iou.knife_edge_summary(rows)  # K = 4: only k = 2 is within 0.125 of a half
    assert summary["knife_edge"] == {"cells": 2, "errors": {"support": 1, "com": 0, "learned": 2}, "oracle_errors": 0.75}
    assert summary["elsewhere"]["cells"] == 5 and summary["elsewhere"]["errors"]["support"] == 3
    assert summary["elsewhere"]["oracle_errors"] is None  # a bin without the oracle's figure


def test_train_mask_pools_several_data_folders(tmp_path, capsys):
    """`--data A B`: the two folders' samples are one training set (as DAgger pools its iterations'
    datasets): the same split, network and metrics as the one folder holding both; the folders are
    recorded, and resuming with one of them only is refused."""
    scenes = hand_built_scenes(8, seed=2).replace(episode=np.arange(8) * 7)
    first, second, both = str(tmp_path / "first"), str(tmp_path / "second"), str(tmp_path / "both")
    dataset.Dataset(first).append(scenes.take(np.arange(5)), SCENE_CONFIG)
    dataset.Dataset(second).append(scenes.take(np.arange(5, 8)), SCENE_CONFIG)
    dataset.Dataset(both).append(scenes, SCENE_CONFIG)
    # The network, learning rate and batch size of the train-mask test: its compiled steps are reused.
    common = ["--epochs", "1", "--batch-size", "2", "--features", "16", "32", "--lr", "3e-3",
              "--validation-fraction", "0.3"]
    pooled_run, single_run = str(tmp_path / "pooled"), str(tmp_path / "single")
    assert main(["train-mask", "--data", first, second, "--out", pooled_run, *common]) == 0
    assert main(["train-mask", "--data", both, "--out", single_run, *common]) == 0
    pooled, single = (json.load(open(os.path.join(run, "metrics.json"))) for run in (pooled_run, single_run))
    for report in (pooled, single):
        for record in report["history"]:
            record.pop("train/samples_per_second")  # a timing
    assert pooled["history"] == single["history"] and pooled["validation"] == single["validation"]
    assert checkpoint.Checkpointer(pooled_run).restore_config()["extra"]["data"] == [
        os.path.abspath(first), os.path.abspath(second)]
    assert checkpoint.Checkpointer(single_run).restore_config()["extra"]["data"] == os.path.abspath(both)
    capsys.readouterr()  # the same samples in another order of folders is other data to a resume: refused
    assert main(["train-mask", "--data", second, first, "--out", pooled_run, *common]) == 2
    error = capsys.readouterr().err
    assert "trained with other settings or data" in error and "data" in error.split("saved, now: ")[1]
    assert main(["train-mask", "--data", first, str(tmp_path / "typo"), "--out", str(tmp_path / "r"), *common]) == 2
    assert "--data: not a dataset" in capsys.readouterr().err


def test_mask_pipeline_trains_and_scores_data_labelled_elsewhere(tmp_path):
    """`--collect` with no split: both runs (4 planes, and extra planes) train on OUT/train and are
    scored on OUT/eval, minus the held-out samples whose heightmap and box the training data holds."""
    train, held_out = hand_built_scenes(8, seed=3), hand_built_scenes(6, seed=4)
    held_out = dataset.concatenate([held_out, train.take(np.arange(2))])  # two inputs seen in training
    held_out = held_out.replace(episode=np.arange(len(held_out)) + 100)
    seen = sum(any(np.array_equal(h, t) and np.array_equal(b, d) for t, d in zip(train.heightmap, train.box_dims))
               for h, b in zip(held_out.heightmap, held_out.box_dims))
    assert seen >= 2
    out = tmp_path / "pipeline"
    dataset.Dataset(str(out / "train")).append(train.replace(episode=np.arange(8) * 7), SCENE_CONFIG)
    dataset.Dataset(str(out / "eval")).append(held_out, SCENE_CONFIG)
    pipeline = load_experiment("mask_pipeline")
    # The network, learning rate and batch size of the train-mask test: its compiled steps are reused.
    assert pipeline.main(["--out", str(out), "--collect", "--epochs", "1", "--batch-size", "2", "--lr", "3e-3",
                          "--features", "16", "32", "--extra-inputs", "support", "slack", "--select-on", "loss"]) == 0
    assert json.load(open(out / "run" / "metrics.json"))["train"]["select_on"] == "loss"  # passed to train-mask
    for name, extra in (("mask_iou", []), ("mask_iou_extra", ["support", "slack"])):
        for symmetries in (False, True):
            report = json.load(open(out / (name + ("_symmetries" if symmetries else "") + ".json")))
            assert report["excluded_as_seen"] == seen and report["samples"] == len(held_out) - seen
            assert report["model"]["extra_inputs"] == extra and report["symmetries"] == symmetries
    assert json.load(open(out / "pipeline-train-mask.json"))["collections"] == []



@pytest.mark.timeout(600)
def test_mask_pipeline_collects_with_c_mujoco(tmp_path):
    """`--engine c`: both splits labelled by C MuJoCo on one worker process, each shard and the
    summary saying so; held-out samples are other episodes than training's, with K = --eval-draws.
    A deadline already passed stops each split after its first round of two, the held-out split too."""
    pipeline = load_experiment("mask_pipeline")
    out = tmp_path / "pipeline"
    assert pipeline.main(["--out", str(out), "--collect", "train", "eval", "--skip-train", "--train-states", "2",
                          "--eval-states", "2", "--round-states", "1", "--deadline", "0.001", "--train-draws", "1",
                          "--eval-draws", "2", "--orientations", "0", "--max-free", "1", "--max-static", "1",
                          "--engine", "c", "--workers", "1"]) == 0
    summary = json.load(open(out / "pipeline-train-eval.json"))
    assert summary["stopped_at_deadline"] == {"train": 1, "eval": 1}
    assert summary["engine"] == "c" and summary["device"] == "cpu: C MuJoCo, 1 process"
    assert [(row["split"], row["policy"]) for row in summary["collections"]] == [
        (split, policy) for split in ("train", "eval") for policy in pipeline.POLICIES]
    for split, draws in (("train", 1), ("eval", 2)):
        store = dataset.Dataset(str(out / split))
        assert {shard["meta"]["engine"] for shard in store.shards} == {"c"}
        samples = store.load()
        assert np.all(samples.num_draws == draws) and not np.any(samples.probability[~samples.geometric])
    assert sum(row["simulated_cells"] for row in summary["collections"]) > 0  # physics did run
    train, held_out = dataset.Dataset(str(out / "train")).load(), dataset.Dataset(str(out / "eval")).load()
    assert not set(zip(train.source.tolist(), train.seed.tolist())) & set(zip(held_out.source.tolist(),
                                                                                held_out.seed.tolist()))


def test_mask_pipeline_refuses_workers_for_mjx(tmp_path):
    pipeline = load_experiment("mask_pipeline")
    with pytest.raises(SystemExit, match="--workers is for --engine c"):
        pipeline.main(["--out", str(tmp_path), "--engine", "mjx", "--workers", "2"])
    assert not os.path.exists(tmp_path / "train")  # refused before any labelling
