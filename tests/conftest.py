"""Shared configurations, hand-built scenes and a numpy reference for the CPU test suite.

Configurations are module constants, so every test that uses one hits the same compiled programs.
The numpy reference recomputes resting heights and the geometric and support masks by brute force
over sliding windows: a second implementation, independent of the shifted-view loops in geometry.py.
"""

from __future__ import annotations

import importlib.util
import os
import types

import jax
import jax.numpy as jnp
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from palletjax.env import Judgement, encode_action
from palletjax.types import ORIENTATIONS, EnvConfig, EnvState

# The paper's setting: 25 x 25 x 25 in, the five paper boxes (10x8x6 is size 0), 80 boxes, N = 1.
PAPER_CONFIG = EnvConfig()

# Hand-computed heightmaps: a 6 x 5 pallet, a 3x2x1 box (size 0) and a 2x2x2 cube (size 1), 2 of each.
TINY_CONFIG = EnvConfig(
    pallet_length=6,
    pallet_width=5,
    height_limit=10,
    box_sizes=((3, 2, 1), (2, 2, 2)),
    box_counts=(2, 2),
    buffer_size=1,
)

# Random rollouts and property tests: small enough that brute-force numpy checks are cheap, with a
# buffer of 2 and boxes that can lie on any side (one has a 1-inch side).
SMALL_CONFIG = EnvConfig(
    pallet_length=8,
    pallet_width=7,
    height_limit=9,
    box_sizes=((4, 3, 2), (3, 2, 2), (2, 2, 1), (5, 2, 3)),
    box_counts=(3, 3, 3, 3),
    buffer_size=2,
)


def accept_all(key, candidate, placement, features) -> Judgement:
    """A stability judge that accepts every geometric placement: isolates the heightmap arithmetic."""
    del key, placement, features
    return Judgement(jnp.bool_(True), candidate.placed_position, candidate.placed_quaternion)


def with_boxes(state: EnvState, sizes) -> EnvState:
    """The state with its arrival order replaced by `sizes` (B,) indices into box_sizes."""
    return state.replace(queue_sizes=jnp.asarray(sizes, jnp.int32))


def with_heightmap(state: EnvState, heightmap) -> EnvState:
    """The state with its heightmap replaced by `heightmap` (L, W) inches."""
    return state.replace(heightmap=jnp.asarray(heightmap, jnp.int32))


def action(config: EnvConfig, slot: int, orientation: int, x: int, y: int) -> jax.Array:
    """() int32 flat action for (slot, orientation, x, y)."""
    return jnp.int32(encode_action(slot, orientation, x, y, config))


def load_experiment(name: str, folder: str = "experiments") -> types.ModuleType:
    """The script <folder>/<name>.py (experiments/ or benchmarks/) as a module (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(
        name, os.path.join(os.path.dirname(__file__), "..", folder, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def assert_trees_equal(a, b) -> None:
    """Every leaf of two pytrees is exactly equal (PRNG keys compared by their key data)."""
    leaves_a, tree_a = jax.tree.flatten(a)
    leaves_b, tree_b = jax.tree.flatten(b)
    assert tree_a == tree_b
    for leaf_a, leaf_b in zip(leaves_a, leaves_b):
        if jnp.issubdtype(leaf_a.dtype, jax.dtypes.prng_key):
            leaf_a, leaf_b = jax.random.key_data(leaf_a), jax.random.key_data(leaf_b)
        np.testing.assert_array_equal(np.asarray(leaf_a), np.asarray(leaf_b))


def trees_equal(a, b) -> bool:
    """Whether every leaf of two pytrees is exactly equal."""
    try:
        assert_trees_equal(a, b)
    except AssertionError:
        return False
    return True


def reference_masks(heightmap, buffer_dims, buffer_valid, config: EnvConfig):
    """Brute-force numpy masks: -> (geometric, support, resting) each (N, 6, L, W).

    For every corner cell the footprint window is cut out of the heightmap; resting = its max,
    supported cells equal it, corners are the window's four corner cells, and the 60/80/95 % rule
    is evaluated with exact integer comparisons. Cells whose footprint leaves the pallet stay False.
    """
    heightmap = np.asarray(heightmap)
    buffer_dims = np.asarray(buffer_dims)
    length, width, height = config.pallet_length, config.pallet_width, config.height_limit
    shape = (config.buffer_size, len(ORIENTATIONS), length, width)
    geometric = np.zeros(shape, bool)
    support = np.zeros(shape, bool)
    resting_all = np.full(shape, -1, np.int64)
    for slot in range(config.buffer_size):
        if not buffer_valid[slot]:
            continue
        for orientation, permutation in enumerate(ORIENTATIONS):
            box_l, box_w, box_h = (int(buffer_dims[slot][p]) for p in permutation)
            if box_l > length or box_w > width:
                continue
            windows = sliding_window_view(heightmap, (box_l, box_w))  # (L-l+1, W-w+1, l, w)
            resting = windows.max(axis=(2, 3))
            supported = windows == resting[..., None, None]
            count = supported.sum(axis=(2, 3))
            corners = (
                supported[..., 0, 0].astype(int)
                + supported[..., -1, 0]
                + supported[..., 0, -1]
                + supported[..., -1, -1]
            )
            area = box_l * box_w
            rule = (
                ((100 * count > 60 * area) & (corners == 4))
                | ((100 * count > 80 * area) & (corners >= 3))
                | (100 * count > 95 * area)
            )
            fits = resting + box_h <= height
            nx, ny = resting.shape
            geometric[slot, orientation, :nx, :ny] = fits
            support[slot, orientation, :nx, :ny] = fits & rule
            resting_all[slot, orientation, :nx, :ny] = resting
    return geometric, support, resting_all


def replay_heightmap(corners, dims, config: EnvConfig) -> np.ndarray:
    """(L, W) heightmap from placed boxes, each top written over its footprint in placement order.

    Also asserts each box rests on the max of the heightmap under its footprint.
    """
    heightmap = np.zeros((config.pallet_length, config.pallet_width), np.int64)
    for (x, y, z), (box_l, box_w, box_h) in zip(np.asarray(corners), np.asarray(dims)):
        under = heightmap[x : x + box_l, y : y + box_w]
        assert z == under.max(), f"box at {(x, y)} rests at {z}, max under footprint is {under.max()}"
        heightmap[x : x + box_l, y : y + box_w] = z + box_h
    return heightmap
