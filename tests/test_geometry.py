"""Placement geometry and the analytic masks on hand-built scenes, every number computed by hand.

Scenes are heightmaps written directly; the box is the paper's 10x8x6 (size 0) in orientation 0
unless a test says otherwise, so its footprint is 10 cells along x by 8 along y (80 cells) and its
centre is (x + 5, y + 4). Each scene is checked twice: through `placement_features` / `support_rule`
and through the observation masks of `Palletization.observe`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.lib.stride_tricks import sliding_window_view

from conftest import PAPER_CONFIG, reference_masks, with_boxes, with_heightmap
from palletjax import geometry
from palletjax.env import Palletization
from palletjax.types import EnvConfig

BOX = (10, 8, 6)  # paper size 0, orientation 0: (l, w, h) along (x, y, z)


@functools.partial(jax.jit, static_argnums=2)
def _features_and_rule(heightmap, dims, config):
    features = geometry.placement_features(heightmap, dims, config)
    return features, geometry.support_rule(features, dims)


def facts(heightmap, x, y, dims=BOX, config=PAPER_CONFIG) -> dict:
    """Python values of every feature at corner cell (x, y) for oriented `dims`."""
    features, rule = _features_and_rule(jnp.asarray(heightmap, jnp.int32), jnp.asarray(dims, jnp.int32), config)
    return {
        "resting": int(features.resting_height[x, y]),
        "support": int(features.support_count[x, y]),
        "corners": int(features.corner_count[x, y]),
        "com": bool(features.com_inside[x, y]),
        "com_slack": float(features.com_slack[x, y]),
        "geometric": bool(features.geometric[x, y]),
        "rule": bool(rule[x, y]),
    }


_PAPER_ENV = Palletization(PAPER_CONFIG)
_observe_paper = jax.jit(_PAPER_ENV.observe)
_BASE_STATE = with_boxes(_PAPER_ENV.initial_state(jax.random.PRNGKey(0)), [0] * PAPER_CONFIG.num_boxes)


def observed(heightmap):
    """Observation of the paper env with a 10x8x6 box in its one slot on `heightmap`."""
    return _observe_paper(with_heightmap(_BASE_STATE, heightmap))


def mask_values(observation, x, y, orientation=0) -> tuple[bool, bool, bool]:
    """(geometric, support, com) mask entries of slot 0 at (orientation, x, y)."""
    return (
        bool(observation.geometric_mask[0, orientation, x, y]),
        bool(observation.support_mask[0, orientation, x, y]),
        bool(observation.com_mask[0, orientation, x, y]),
    )


def empty() -> np.ndarray:
    return np.zeros((25, 25), np.int32)


# -- orientations and footprints -----------------------------------------------------------------


def test_all_orientations_are_the_six_permutations_in_order():
    oriented = np.asarray(geometry.all_orientations(jnp.array([10, 8, 6])))
    expected = [[10, 8, 6], [10, 6, 8], [8, 10, 6], [8, 6, 10], [6, 10, 8], [6, 8, 10]]
    np.testing.assert_array_equal(oriented, expected)
    for orientation in range(6):
        np.testing.assert_array_equal(
            geometry.oriented_dims(jnp.array([10, 8, 6]), jnp.int32(orientation)), expected[orientation]
        )


def test_footprint_covers_exactly_the_box_cells():
    covered = np.asarray(geometry.footprint(jnp.int32(2), jnp.int32(20), jnp.array([3, 5, 1]), PAPER_CONFIG))
    expected = np.zeros((25, 25), bool)
    expected[2:5, 20:25] = True
    np.testing.assert_array_equal(covered, expected)


def test_resting_height_and_footprint_sum_equal_brute_force():
    heightmap = np.random.default_rng(0).integers(0, 12, (25, 25)).astype(np.int32)
    dims = np.array([6, 4, 4])
    resting = np.asarray(geometry.resting_height(jnp.asarray(heightmap), jnp.asarray(dims), PAPER_CONFIG))
    summed = np.asarray(geometry.footprint_sum(jnp.asarray(heightmap), jnp.asarray(dims), PAPER_CONFIG))
    for x in range(25 - 6 + 1):
        for y in range(25 - 4 + 1):
            assert resting[x, y] == heightmap[x : x + 6, y : y + 4].max()
            assert summed[x, y] == heightmap[x : x + 6, y : y + 4].sum()


def test_resting_height_is_the_max_under_the_footprint():
    heightmap = empty()
    heightmap[3, 4] = 7  # a single tall cell
    heightmap[5:8, 5:8] = 2
    # Corner (0, 0): footprint x 0..9, y 0..7 holds the 7 at (3, 4) -> rests at 7, 1 cell supported.
    assert facts(heightmap, 0, 0)["resting"] == 7
    assert facts(heightmap, 0, 0)["support"] == 1
    # Corner (4, 0): x 4..13 misses (3, 4) but covers the 2s at x 5..7, y 5..7 -> rests at 2, 9 cells.
    assert facts(heightmap, 4, 0)["resting"] == 2
    assert facts(heightmap, 4, 0)["support"] == 9
    # Corner (4, 8): y 8..15 misses both -> floor.
    assert facts(heightmap, 4, 8)["resting"] == 0


# -- full support on the floor -------------------------------------------------------------------


def test_floor_is_fully_supported_and_every_rule_accepts():
    for x, y in [(0, 0), (7, 9), (15, 17)]:
        assert facts(empty(), x, y) == {
            "resting": 0, "support": 80, "corners": 4, "com": True, "com_slack": 4.0, "geometric": True,
            "rule": True,
        }  # fmt: skip
        assert mask_values(observed(empty()), x, y) == (True, True, True)


def test_on_an_empty_pallet_all_three_masks_equal_the_in_pallet_cells():
    observation = observed(empty())
    oriented = [(10, 8, 6), (10, 6, 8), (8, 10, 6), (8, 6, 10), (6, 10, 8), (6, 8, 10)]
    for orientation, (box_l, box_w, _) in enumerate(oriented):
        expected = np.zeros((25, 25), bool)
        expected[: 25 - box_l + 1, : 25 - box_w + 1] = True
        for name in ("geometric_mask", "support_mask", "com_mask"):
            np.testing.assert_array_equal(np.asarray(getattr(observation, name)[0, orientation]), expected, name)
    assert int(observation.geometric_mask[0, 0].sum()) == 16 * 18


# -- overhang off a tower ------------------------------------------------------------------------


def tower_scene() -> np.ndarray:
    """A 10 x 8 tower, 6 in tall, on x 5..14, y 5..12: the box's own footprint, so an x shift of s
    leaves 10 - s rows (8 cells each) on the tower; the tower's +x edge is at x = 15."""
    heightmap = empty()
    heightmap[5:15, 5:13] = 6
    return heightmap


@pytest.mark.parametrize(
    "shift, support, corners, rule, com, slack",
    [
        (0, 80, 4, True, True, 4.0),  # exactly on the tower; the centre is 4 in from the y edges
        (1, 72, 2, False, True, 4.0),  # 90 % but only the 2 corners at x = 6: > 80 % needs 3
        (3, 56, 2, False, True, 2.0),  # 70 %, 2 corners; centre x 13 < 15
        (4, 48, 2, False, True, 1.0),  # 60 %: centre x 14 strictly inside
        (5, 40, 2, False, False, 0.0),  # half off: centre x 15 exactly on the edge counts as outside
        (6, 32, 2, False, False, -1.0),  # centre x 16 past the edge
    ],
)
def test_overhang_off_a_tower(shift, support, corners, rule, com, slack):
    heightmap = tower_scene()
    x, y = 5 + shift, 5
    assert facts(heightmap, x, y) == {
        "resting": 6, "support": support, "corners": corners, "com": com, "com_slack": slack, "geometric": True,
        "rule": rule,
    }  # fmt: skip
    assert mask_values(observed(heightmap), x, y) == (True, rule, com)


def test_centre_on_the_support_boundary_along_y_is_outside():
    heightmap = empty()
    heightmap[5:15, 5:13] = 6  # tower's +y edge at y = 13
    # Box centre y = y0 + 4: y0 = 9 puts it on the edge, y0 = 8 one inch inside.
    assert facts(heightmap, 5, 9)["com"] is False
    assert facts(heightmap, 5, 8)["com"] is True
    # And the -x edge of the tower (x = 5): corner x = 0 puts the centre at 5.
    assert facts(heightmap, 0, 5)["com"] is False
    assert facts(heightmap, 1, 5)["com"] is True


def test_com_margin_moves_the_boundary_inwards():
    config = EnvConfig(com_margin=1.0)
    heightmap = tower_scene()
    # Centre 1 inch inside the edge (shift 4) is not more than 1 inch inside; 2 inches (shift 3) is.
    assert facts(heightmap, 9, 5, config=config)["com"] is False
    assert facts(heightmap, 8, 5, config=config)["com"] is True
    assert facts(heightmap, 9, 5)["com"] is True  # the default margin 0 accepts it


# -- bridges across two towers -------------------------------------------------------------------


def test_bridge_across_two_wide_towers_is_accepted():
    heightmap = empty()
    heightmap[2:6, 3:11] = 4  # tower A: x 2..5, y 3..10
    heightmap[8:12, 3:11] = 4  # tower B: x 8..11; the gap x 6..7 stays at 0
    # Box at (2, 3): footprint x 2..11, y 3..10. Supported 4*8 + 4*8 = 64 cells (80 %), all 4 corners
    # on a tower: > 60 % with 4 corners passes. Centre (7, 7) in the hull [2, 12] x [3, 11].
    assert facts(heightmap, 2, 3) == {
        "resting": 4, "support": 64, "corners": 4, "com": True, "com_slack": 4.0, "geometric": True, "rule": True,
    }  # fmt: skip
    assert mask_values(observed(heightmap), 2, 3) == (True, True, True)


def test_bridge_across_two_narrow_towers_is_exactly_sixty_percent_and_rejected():
    heightmap = empty()
    heightmap[2:5, 3:11] = 4  # 3 wide
    heightmap[9:12, 3:11] = 4  # 3 wide, gap x 5..8
    # 48 of 80 cells = 60 % exactly: the paper's strict '>' rejects even with all 4 corners.
    assert facts(heightmap, 2, 3) == {
        "resting": 4, "support": 48, "corners": 4, "com": True, "com_slack": 4.0, "geometric": True, "rule": False,
    }  # fmt: skip
    assert mask_values(observed(heightmap), 2, 3) == (True, False, True)


# -- the case: big box centred on a small tower --------------------------------------------


def test_big_box_centred_on_a_small_tower_support_rejects_com_accepts():
    heightmap = empty()
    heightmap[10:16, 10:16] = 6  # a 6x6x6 box on x 10..15, y 10..15, centre (13, 13)
    # The 10x8 footprint centred on it: corner (13 - 5, 13 - 4) = (8, 9), footprint x 8..17, y 9..16.
    # 36 of 80 cells (45 %) supported, none of the 4 corners; the centre (13, 13) is 3 in inside.
    assert facts(heightmap, 8, 9) == {
        "resting": 6, "support": 36, "corners": 0, "com": True, "com_slack": 3.0, "geometric": True, "rule": False,
    }  # fmt: skip
    assert mask_values(observed(heightmap), 8, 9) == (True, False, True)


# -- each branch of the 60 / 80 / 95 % rule --------------------------------------------------------


def notched_platform(notches) -> np.ndarray:
    """A 10 x 8 platform 4 in tall on x 0..9, y 0..7 with the given (x slice, y slice) cut to 0."""
    heightmap = empty()
    heightmap[0:10, 0:8] = 4
    for cut in notches:
        heightmap[cut] = 0
    return heightmap


@pytest.mark.parametrize(
    "notches, support, corners, rule",
    [
        ([np.s_[8:10, 6:8]], 76, 3, True),  # 95 %, 3 corners: > 80 % with >= 3
        ([np.s_[6:10, 4:8]], 64, 3, False),  # 80 % exactly, 3 corners: neither branch
        ([np.s_[6:10, 6:8]], 72, 3, True),  # 90 %, 3 corners
        ([np.s_[9:10, 7:8], np.s_[0:1, 0:1]], 78, 2, True),  # 97.5 %, 2 corners: > 95 %
        ([np.s_[8:10, 7:8], np.s_[0:2, 0:1]], 76, 2, False),  # 95 % exactly, 2 corners
        ([np.s_[0:1, 3:5]], 78, 4, True),  # an interior edge notch: > 60 % with 4 corners
    ],
)
def test_support_rule_branches(notches, support, corners, rule):
    heightmap = notched_platform(notches)
    got = facts(heightmap, 0, 0)
    assert (got["resting"], got["support"], got["corners"], got["rule"]) == (4, support, corners, rule)
    assert mask_values(observed(heightmap), 0, 0)[1] is rule


# -- the CoM rule uses the convex hull of the supported cells, not their bounding box ---------------

SQUARE_CONFIG = EnvConfig(
    pallet_length=12, pallet_width=12, height_limit=12, box_sizes=((10, 10, 2),), box_counts=(1,)
)


@pytest.mark.parametrize(
    "diagonal, support, corners, com, slack", [(8, 45, 1, False, 0.0), (9, 55, 3, True, 1 / np.sqrt(2))]
)
def test_com_rule_uses_the_hull_of_a_staircase(diagonal, support, corners, com, slack):
    # Supported cells (1 + i, 1 + j) with i + j <= diagonal under a 10x10 box at (1, 1): the hull's
    # diagonal edge is i + j = diagonal + 2 (in box coordinates), the centre (5, 5) has i + j = 10.
    # Both staircases span the whole footprint, so a bounding-box test would accept both.
    heightmap = np.zeros((12, 12), np.int32)
    for i in range(10):
        for j in range(10):
            if i + j <= diagonal:
                heightmap[1 + i, 1 + j] = 3
    got = facts(heightmap, 1, 1, dims=(10, 10, 2), config=SQUARE_CONFIG)
    assert got.pop("com_slack") == pytest.approx(slack, abs=1e-6)  # distance to the diagonal edge
    assert got == {
        "resting": 3, "support": support, "corners": corners, "com": com, "geometric": True, "rule": False,
    }  # fmt: skip


# -- geometric mask ------------------------------------------------------------------------------


def test_geometric_mask_rejects_cells_off_the_pallet():
    observation = observed(empty())
    # Orientation 0 is 10 x 8: x + 10 <= 25 and y + 8 <= 25.
    assert mask_values(observation, 15, 17) == (True, True, True)
    assert mask_values(observation, 16, 0) == (False, False, False)
    assert mask_values(observation, 0, 18) == (False, False, False)
    assert mask_values(observation, 24, 24) == (False, False, False)
    # Orientation 2 is 8 x 10: the limits swap.
    assert mask_values(observation, 17, 15, orientation=2) == (True, True, True)
    assert mask_values(observation, 18, 0, orientation=2) == (False, False, False)
    assert mask_values(observation, 0, 16, orientation=2) == (False, False, False)


def test_geometric_mask_rejects_tops_over_the_height_limit():
    heightmap = empty()
    heightmap[0:10, 0:8] = 19  # 19 + 6 = 25: at the limit, allowed
    heightmap[12:22, 0:8] = 20  # 20 + 6 = 26: over
    heightmap[12, 10] = 20  # one tall cell lifts every footprint that covers it
    assert facts(heightmap, 0, 0)["geometric"] is True
    assert facts(heightmap, 12, 0)["geometric"] is False
    assert facts(heightmap, 3, 10)["geometric"] is False  # footprint x 3..12 covers (12, 10)
    assert facts(heightmap, 2, 10)["geometric"] is True  # x 2..11 does not: rests on the floor
    observation = observed(heightmap)
    assert mask_values(observation, 0, 0) == (True, True, True)
    assert mask_values(observation, 12, 0) == (False, False, False)
    assert mask_values(observation, 3, 10) == (False, False, False)
    # Standing on end (orientation 1: 10 x 6 x 8) on the 19s would reach 27: rejected.
    assert bool(observation.geometric_mask[0, 1, 0, 0]) is False


def test_masks_match_brute_force_on_a_random_stack():
    # A rough but physical heightmap: random boxes dropped in order on x < 16, the floor beyond.
    rng = np.random.default_rng(1)
    heightmap = np.zeros((25, 25), np.int64)
    for _ in range(25):
        box_l, box_w, box_h = rng.integers(2, 9, 3)
        x, y = rng.integers(0, 16 - box_l + 1), rng.integers(0, 25 - box_w + 1)
        heightmap[x : x + box_l, y : y + box_w] = heightmap[x : x + box_l, y : y + box_w].max() + box_h
    heightmap = np.minimum(heightmap, 25)
    observation = observed(heightmap)
    geometric, support, _ = reference_masks(heightmap, np.array([BOX]), np.array([True]), PAPER_CONFIG)
    np.testing.assert_array_equal(np.asarray(observation.geometric_mask), geometric)
    np.testing.assert_array_equal(np.asarray(observation.support_mask), support)
    assert support.any() and (geometric & ~support).any()  # the scene exercises both outcomes
    # The CoM mask is a subset of the geometric mask, and contains every fully supported cell.
    com = np.asarray(observation.com_mask)[0, 0]
    assert not (com & ~geometric[0, 0]).any()
    windows = sliding_window_view(heightmap, BOX[:2])  # (16, 18, 10, 8)
    flat = windows.max(axis=(2, 3)) == windows.min(axis=(2, 3))
    fully_supported = np.zeros((25, 25), bool)
    fully_supported[:16, :18] = flat & geometric[0, 0, :16, :18]
    assert fully_supported.any()
    assert not (fully_supported & ~com).any()


def test_top_masses_name_the_box_each_cell_shows():
    # On a 5 x 3 grid: box 0 (1 kg) on x 0..1, box 1 (2 kg) on x 2..3, box 2 (5 kg) bridging them on
    # x 1..2 of row y = 0, and box 3 (7 kg) covering everything but not yet placed (num_placed = 3).
    corner = jnp.array([[0, 0, 0], [2, 0, 0], [1, 0, 3], [0, 0, 0]])
    dims = jnp.array([[2, 2, 3], [2, 2, 3], [2, 1, 2], [5, 3, 9]])
    masses = jnp.array([1.0, 2.0, 5.0, 7.0])
    top = np.asarray(geometry.top_masses(corner, dims, masses, jnp.int32(3), 5, 3))
    np.testing.assert_array_equal(top, [[1, 1, 0], [5, 1, 0], [5, 2, 0], [2, 2, 0], [0, 0, 0]])
    everything = np.asarray(geometry.top_masses(corner, dims, masses, jnp.int32(4), 5, 3))
    np.testing.assert_array_equal(everything, np.full((5, 3), 7.0))
    np.testing.assert_array_equal(np.asarray(geometry.top_masses(corner, dims, masses, jnp.int32(0), 5, 3)), 0.0)


def test_placed_and_top_slacks_on_a_hand_built_stack():
    # On a 6 x 3 grid: boxes 0 and 1 (2 x 2 x 3) on the floor at x 0..1 and 2..3; box 2 (2 x 1 x 2)
    # bridging them on row y = 0; box 3 (3 x 1 x 1) on row y = 1 with only its first cell, x = 3, on
    # box 1 (x 4..5 over the floor); box 4 covers everything but is not placed (num_placed = 4).
    corner = jnp.array([[0, 0, 0], [2, 0, 0], [1, 0, 3], [3, 1, 3], [0, 0, 0]])
    dims = jnp.array([[2, 2, 3], [2, 2, 3], [2, 1, 2], [3, 1, 1], [6, 3, 9]])
    slacks = np.asarray(geometry.placed_slacks(corner, dims, jnp.int32(4), 6, 3))
    # box 0: centre (1, 1) in the square [0, 2]^2, 1 in from each side; box 2: centre (2, 0.5) in
    # [1, 3] x [0, 1], 0.5 from the y sides; box 3: centre x 4.5 past its support's edge at x 4.
    np.testing.assert_allclose(slacks[:4], [1.0, 1.0, 0.5, -0.5], atol=1e-6)
    assert np.isinf(slacks[4])
    top = np.asarray(geometry.top_slacks(corner, dims, jnp.int32(4), 6, 3, floor=4.0))
    np.testing.assert_allclose(top, [[1.0, 1.0, 4.0], [0.5, 1.0, 4.0], [0.5, 1.0, 4.0],
                                     [1.0, -0.5, 4.0], [4.0, -0.5, 4.0], [4.0, -0.5, 4.0]], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(geometry.top_slacks(corner, dims, jnp.int32(0), 6, 3, floor=4.0)), 4.0)


def test_placed_slacks_are_the_com_slack_each_box_was_placed_with():
    # Random boxes dropped at random corners onto a 10 x 10 pallet, each resting at the max height
    # under its footprint: a box's slack is placement_features' com_slack at its corner on the
    # heightmap of the boxes before it.
    config = EnvConfig(pallet_length=10, pallet_width=10, height_limit=60, box_counts=(1,), box_sizes=((5, 5, 5),))
    rng = np.random.default_rng(0)
    heightmap = np.zeros((10, 10), np.int32)
    corners, sizes, expected = [], [], []
    for _ in range(12):
        dims = rng.integers(1, 6, 3)
        x, y = rng.integers(0, 11 - dims[0]), rng.integers(0, 11 - dims[1])
        features = geometry.placement_features(jnp.asarray(heightmap), jnp.asarray(dims, jnp.int32), config)
        z = int(features.resting_height[x, y])
        expected.append(float(features.com_slack[x, y]))
        corners.append((x, y, z))
        sizes.append(dims)
        heightmap[x : x + dims[0], y : y + dims[1]] = z + dims[2]
    slacks = geometry.placed_slacks(jnp.asarray(corners), jnp.asarray(np.array(sizes)), jnp.int32(12), 10, 10)
    np.testing.assert_allclose(np.asarray(slacks), expected, atol=1e-5)
    assert min(expected) < 0 < max(expected)  # the draw holds boxes both inside and past their hull


# -- the hull widened by flush neighbours (`ring_slack`) --------------------------------------------


@functools.partial(jax.jit, static_argnums=2)
def _ring_features(heightmap, dims, config):
    return geometry.placement_features(heightmap, dims, config, with_ring=True, with_wall=True, with_friction=True)


def ring_slack(heightmap, x, y, dims=BOX, config=PAPER_CONFIG) -> tuple[float, float, float]:
    """(com_slack, ring_slack, wall_slack) at corner cell (x, y)."""
    features = _ring_features(jnp.asarray(heightmap, jnp.int32), jnp.asarray(dims, jnp.int32), config)
    return float(features.com_slack[x, y]), float(features.ring_slack[x, y]), float(features.wall_slack[x, y])


@pytest.mark.parametrize(
    "neighbour, com, ring, wall",
    [
        (6, -1.0, 4.0, 4.0),  # flush at 6: the hull is the whole footprint [0, 10] x [0, 8], 4 in from y = 0, 8
        (7, -1.0, -1.0, 4.0),  # a wall 1 in taller: not a support, but a wall
        (5, -1.0, -1.0, -1.0),  # a ledge 1 in lower: a gap
        (None, -1.0, -1.0, -1.0),  # nothing beside the footprint
    ],
)
def test_ring_slack_counts_a_neighbour_at_the_resting_height(neighbour, com, ring, wall):
    # The 10 x 8 box with its corner on (5, 5): footprint x 5..14, y 5..12, centre (10, 9). A tower 6 high
    # under its first 3 columns (y 5..7, support edge at y = 8: the centre 1 in past it); beside the
    # footprint's far side, column y = 13 over x 5..14, a neighbour of the given height.
    heightmap = empty()
    heightmap[5:15, 5:8] = 6
    if neighbour is not None:
        heightmap[5:15, 13:16] = neighbour
    assert ring_slack(heightmap, 5, 5) == pytest.approx((com, ring, wall), abs=1e-6)
    # the ring planes leave com_slack as it was, and without with_ring and with_wall they are None
    assert facts(heightmap, 5, 5)["com_slack"] == pytest.approx(com)
    plain = geometry.placement_features(jnp.asarray(heightmap, jnp.int32), jnp.asarray(BOX, jnp.int32), PAPER_CONFIG)
    assert plain.ring_slack is None and plain.wall_slack is None


def test_ring_slack_takes_a_flush_diagonal_neighbour_as_the_corner_point():
    # The same tower under y 5..7 and one cell at 6 diagonally past the footprint's far corner, (15, 13):
    # the hull of [0, 10] x [0, 3] and the point (10, 8) in footprint coordinates has the edge from (0, 3)
    # to (10, 8), normal (-1, 2) / sqrt 5; the centre (5, 4) is (2 * 3 - (-5 + 8)) / sqrt 5 inside it.
    heightmap = empty()
    heightmap[5:15, 5:8] = 6
    heightmap[15, 13] = 6
    assert ring_slack(heightmap, 5, 5) == pytest.approx((-1.0, 3.0 / np.sqrt(5.0), 3.0 / np.sqrt(5.0)), abs=1e-6)
    heightmap[15, 13] = 0
    heightmap[4, 13] = 6  # the near-x far-y corner instead: (0, 8); edge (10, 3)-(0, 8), normal (1, 2)
    assert ring_slack(heightmap, 5, 5) == pytest.approx((-1.0, *[(10 + 6 - (5 + 8)) / np.sqrt(5.0)] * 2), abs=1e-6)
    heightmap[4, 13] = 9  # a taller corner: a wall touches no side, so it stops nothing
    assert ring_slack(heightmap, 5, 5) == pytest.approx((-1.0, -1.0, -1.0), abs=1e-6)
    # A footprint 1 wide: a 4 x 1 x 3 box on (5, 5) resting on its last cell (x 8) only, centre x = 7 past
    # it by 1 in; a flush cell diagonally at (4, 6) adds the corner (0, 1). The 16-normal polygon of
    # [3, 4] x [0, 1] and (0, 1) holds the centre (2, 0.5) by 1 / sqrt 5, along the normal (-1, -2).
    heightmap = empty()
    heightmap[8, 5] = heightmap[4, 6] = 6
    assert ring_slack(heightmap, 5, 5, dims=(4, 1, 3)) == pytest.approx((-1.0, *[1 / np.sqrt(5.0)] * 2), abs=1e-6)


def test_wall_slack_counts_a_wall_on_the_side_the_box_tips_to_not_beside_it():
    # The 10 x 8 box on (5, 5) on a tower under its first 3 columns (y 5..7): it tips towards +y. A wall
    # 9 high beside its far side (column y = 13, x 5..14) stops that (wall_slack 4, as flush above); the
    # same wall beside its +x side instead (row x = 15, y 5..12) is parallel to the tipping: -1.
    heightmap = empty()
    heightmap[5:15, 5:8] = 6
    heightmap[5:15, 13] = 9
    assert ring_slack(heightmap, 5, 5) == pytest.approx((-1.0, -1.0, 4.0), abs=1e-6)
    heightmap[5:15, 13] = 0
    heightmap[15, 5:13] = 9
    assert ring_slack(heightmap, 5, 5) == pytest.approx((-1.0, -1.0, -1.0), abs=1e-6)


@pytest.mark.parametrize(
    "wall, friction",
    [
        (((5, 15), 13, 9), 1 / 3),  # the far side's wall 3 in above the resting height: e / z = 1 / 3
        (((5, 15), 13, 8), 1 / 2),  # 2 in above it
        (((5, 15), 13, 20), 1 / 6),  # taller than the box: it presses at most at its top, 6 in up
        (((5, 7), 13, 9), 1 / 3),  # a stretch of wall: its height counts (wall_slack says how far it spans)
        (((5, 15), 13, 6), 0.0),  # flush: the widened hull holds the centre, nothing tips
        ((15, (5, 13), 9), np.inf),  # beside the +x side, parallel to the tipping: no wall faces it
        (None, np.inf),  # nothing beside the footprint
    ],
)
def test_wall_friction_is_the_centre_past_the_edge_over_the_height_of_the_wall_it_tips_into(wall, friction):
    # The 10 x 8 x 6 box on (5, 5) on a tower 6 high under its first 3 columns (y 5..7): its centre y = 9 is
    # 1 in past the tower's edge (y = 8), the least slack along +y; along every other normal it is inside.
    heightmap = empty()
    heightmap[5:15, 5:8] = 6
    if wall is not None:
        rows, columns, height = wall
        rows, columns = (slice(*rows) if isinstance(rows, tuple) else rows,
                         slice(*columns) if isinstance(columns, tuple) else columns)
        heightmap[rows, columns] = height
    features = _ring_features(jnp.asarray(heightmap, jnp.int32), jnp.asarray(BOX, jnp.int32), PAPER_CONFIG)
    assert float(features.wall_friction[5, 5]) == pytest.approx(friction, abs=1e-6)
    assert _reference_wall_friction(heightmap, BOX, 5, 5) == pytest.approx(friction, abs=1e-6)
    plain = geometry.placement_features(jnp.asarray(heightmap, jnp.int32), jnp.asarray(BOX, jnp.int32),
                                        PAPER_CONFIG, with_ring=True, with_wall=True)
    assert plain.wall_friction is None


def _reference_ring_slack(heightmap: np.ndarray, dims, x: int, y: int, walls: bool) -> float:
    """NumPy: the least over the 16 normals u of the centre's slack along u past the supported unit
    cells' corners, the flush stretches of the footprint's boundary and its flush diagonal corners, and
    with `walls` the stretches of the sides facing u (outward normal . u > 0) beside a taller cell."""
    return min(slack for slack, _ in _reference_slacks(heightmap, dims, x, y, walls))


def _reference_slacks(heightmap: np.ndarray, dims, x: int, y: int, walls: bool) -> list[tuple[float, float]]:
    """Per normal u of `geometry.HULL_DIRECTIONS`: (the slack `_reference_ring_slack` takes the least
    of, the height above the resting height, up to the box's top, of the tallest cell beside a side
    facing u; 0 for none)."""
    length, width = int(dims[0]), int(dims[1])
    size_x, size_y = heightmap.shape
    rest = heightmap[x : x + length, y : y + width].max()
    points = [(i + di, j + dj) for i, j in np.argwhere(heightmap[x : x + length, y : y + width] == rest)
              for di in (0, 1) for dj in (0, 1)]

    def height(cx, cy):
        return heightmap[cx, cy] if 0 <= cx < size_x and 0 <= cy < size_y else -1

    taller = {"x0": [], "xl": [], "y0": [], "yw": []}  # the wall stretches of each side
    for j in range(width):
        for side, cx, px in (("x0", x - 1, 0), ("xl", x + length, length)):
            points += [(px, j), (px, j + 1)] if height(cx, y + j) == rest else []
            taller[side] += [(px, j), (px, j + 1)] if height(cx, y + j) > rest else []
    for i in range(length):
        for side, cy, py in (("y0", y - 1, 0), ("yw", y + width, width)):
            points += [(i, py), (i + 1, py)] if height(x + i, cy) == rest else []
            taller[side] += [(i, py), (i + 1, py)] if height(x + i, cy) > rest else []
    for cx, cy, px, py in ((x - 1, y - 1, 0, 0), (x - 1, y + width, 0, width),
                           (x + length, y - 1, length, 0), (x + length, y + width, length, width)):
        points += [(px, py)] if height(cx, cy) == rest else []
    beside = {"x0": [height(x - 1, y + j) for j in range(width)], "xl": [height(x + length, y + j) for j in range(width)],
              "y0": [height(x + i, y - 1) for i in range(length)], "yw": [height(x + i, y + width) for i in range(length)]}
    slacks = []
    for a, b in geometry.HULL_DIRECTIONS:
        facing = [side for side, faces in (("x0", a < 0), ("xl", a > 0), ("y0", b < 0), ("yw", b > 0)) if faces]
        chosen = points + ([p for side in facing for p in taller[side]] if walls else [])
        reach = max(a * px + b * py for px, py in chosen)
        wall = max(min(max(max(beside[side]) - rest, 0), int(dims[2])) for side in facing)
        slacks.append((float((reach - (a * length / 2 + b * width / 2)) / np.hypot(a, b)), float(wall)))
    return slacks


def _reference_wall_friction(heightmap: np.ndarray, dims, x: int, y: int) -> float:
    """NumPy: the most over the normals u along which the centre is past the flush-widened hull (by
    e_u > 0) of e_u / (the wall's height along u), inf where no wall faces u; 0 where it is past none."""
    ratios = [-slack / wall if wall > 0 else np.inf
              for slack, wall in _reference_slacks(heightmap, dims, x, y, False) if slack < -1e-6]
    return float(max(ratios, default=0.0))


def test_ring_slack_equals_brute_force_on_random_stacks_of_equal_heights():
    # Boxes all 3 high dropped at random: many neighbours share a resting height, on every side and at
    # the pallet's edges (where nothing is flush); footprints with sides 1 and the bound K = 10 among them.
    rng = np.random.default_rng(0)
    widened = walled = 0
    for footprint in ((1, 1), (1, 10), (10, 1), (9, 10), (6, 5), (3, 7)):
        heightmap = np.zeros((25, 25), np.int64)
        for _ in range(30):
            box_l, box_w = rng.integers(2, 9, 2)
            x, y = rng.integers(0, 26 - box_l), rng.integers(0, 26 - box_w)
            heightmap[x : x + box_l, y : y + box_w] = heightmap[x : x + box_l, y : y + box_w].max() + 3
        dims = np.array([*footprint, 3])
        features = _ring_features(jnp.asarray(heightmap, jnp.int32), jnp.asarray(dims, jnp.int32), PAPER_CONFIG)
        ring, com = np.asarray(features.ring_slack), np.asarray(features.com_slack)
        wall = np.asarray(features.wall_slack)
        for x in range(26 - dims[0]):
            for y in range(26 - dims[1]):
                assert ring[x, y] == pytest.approx(_reference_ring_slack(heightmap, dims, x, y, False), abs=1e-5)
                assert wall[x, y] == pytest.approx(_reference_ring_slack(heightmap, dims, x, y, True), abs=1e-5)
                assert wall[x, y] >= ring[x, y] - 1e-6 and ring[x, y] >= com[x, y] - 1e-6  # nested hulls
                widened += ring[x, y] > com[x, y] + 1e-6
                walled += wall[x, y] > ring[x, y] + 1e-6
    assert widened > 50 and walled > 50  # the draw exercises flush and taller neighbours


def _random_stack(rng: np.random.Generator) -> np.ndarray:
    """(25, 25) int64: 30 boxes with footprints of 2..8 cells a side and heights 1-7 dropped at random."""
    heightmap = np.zeros((25, 25), np.int64)
    for _ in range(30):
        box_l, box_w = rng.integers(2, 9, 2)
        x, y = rng.integers(0, 26 - box_l), rng.integers(0, 26 - box_w)
        heightmap[x : x + box_l, y : y + box_w] = heightmap[x : x + box_l, y : y + box_w].max() + rng.integers(1, 8)
    return heightmap


def test_wall_friction_equals_brute_force_on_random_stacks():
    # Boxes 1-7 high dropped at random: walls of every height, lower and taller than the box (which
    # clips them), on several sides at once, and centres past their hull along several normals.
    rng = np.random.default_rng(1)
    finite = held = 0
    for footprint, height in (((1, 1), 2), ((1, 10), 4), ((10, 1), 3), ((9, 10), 5), ((6, 5), 2), ((3, 7), 6)):
        heightmap = _random_stack(rng)
        dims = np.array([*footprint, height])
        features = _ring_features(jnp.asarray(heightmap, jnp.int32), jnp.asarray(dims, jnp.int32), PAPER_CONFIG)
        friction = np.asarray(features.wall_friction)
        for x in range(26 - dims[0]):
            for y in range(26 - dims[1]):
                expected = _reference_wall_friction(heightmap, dims, x, y)
                assert friction[x, y] == pytest.approx(expected, abs=1e-5), (footprint, x, y)
                finite += 0 < expected < np.inf
                held += expected == 0
    assert finite > 25 and held > 50  # walls hold some tipping boxes (38 here), and some centres are inside


@pytest.mark.parametrize(
    "wall, push",
    [
        (((5, 15), 13, 9), 4.0 * (1 / 3) / (10 * 2.0)),  # 10 wall cells of 2 kg along the far side, e / z = 1/3
        (((5, 7), 13, 9), 4.0 * (1 / 3) / (2 * 2.0)),  # a stretch of 2 cells: a fifth of the weight pushed as hard
        (((5, 15), 13, 20), 4.0 * (1 / 6) / (10 * 2.0)),  # taller than the box: it presses at its top, 6 in up
        (((5, 15), 13, 6), 0.0),  # flush: the widened hull holds the centre, nothing tips
        ((15, (5, 13), 9), np.inf),  # beside the +x side, parallel to the tipping: no wall faces it
        (None, np.inf),  # nothing beside the footprint
    ],
)
def test_wall_push_is_the_tipping_push_over_the_weight_of_the_wall_it_tips_into(wall, push):
    # wall_friction's scene: the 10 x 8 x 6 box (4 kg) on (5, 5), its centre 1 in past its tower's edge
    # along +y; the wall cells' top boxes weigh 2 kg, the tower's 3 kg (beside no side facing +y).
    heightmap, top = empty(), np.zeros((25, 25), np.float32)
    heightmap[5:15, 5:8], top[5:15, 5:8] = 6, 3.0
    if wall is not None:
        rows, columns, height = wall
        rows, columns = (slice(*rows) if isinstance(rows, tuple) else rows,
                         slice(*columns) if isinstance(columns, tuple) else columns)
        heightmap[rows, columns], top[rows, columns] = height, 2.0
    features = geometry.placement_features(jnp.asarray(heightmap), jnp.asarray(BOX, jnp.int32), PAPER_CONFIG,
                                           with_friction=True, masses=(jnp.float32(4.0), jnp.asarray(top)))
    assert float(features.wall_push[5, 5]) == pytest.approx(push, rel=1e-5, abs=1e-7)
    assert _reference_wall_push(heightmap, top, 4.0, BOX, 5, 5) == pytest.approx(push, rel=1e-5, abs=1e-7)
    # the masses change nothing else, and without them there is no push
    plain = _ring_features(jnp.asarray(heightmap), jnp.asarray(BOX, jnp.int32), PAPER_CONFIG)
    assert plain.wall_push is None
    np.testing.assert_array_equal(np.asarray(features.wall_friction), np.asarray(plain.wall_friction))


def _reference_wall_push(heightmap: np.ndarray, top: np.ndarray, mass: float, dims, x: int, y: int) -> float:
    """NumPy: the most over the normals u along which the centre is past the flush-widened hull (by
    e_u > 0) of mass e_u / (z_u M_u), z_u the wall's height along u (`_reference_slacks`) and M_u the
    top masses of the taller cells beside the sides facing u summed; inf where no wall faces u."""
    length, width = int(dims[0]), int(dims[1])
    size_x, size_y = heightmap.shape
    rest = heightmap[x : x + length, y : y + width].max()
    beside = {"x0": [(x - 1, y + j) for j in range(width)], "xl": [(x + length, y + j) for j in range(width)],
              "y0": [(x + i, y - 1) for i in range(length)], "yw": [(x + i, y + width) for i in range(length)]}
    load = {side: sum(float(top[c]) for c in cells if 0 <= c[0] < size_x and 0 <= c[1] < size_y and heightmap[c] > rest)
            for side, cells in beside.items()}
    pushes = []
    for (a, b), (slack, wall) in zip(geometry.HULL_DIRECTIONS, _reference_slacks(heightmap, dims, x, y, False)):
        if slack < -1e-6:
            facing = [side for side, faces in (("x0", a < 0), ("xl", a > 0), ("y0", b < 0), ("yw", b > 0)) if faces]
            pushes.append(mass * -slack / (wall * sum(load[side] for side in facing)) if wall > 0 else np.inf)
    return float(max(pushes, default=0.0))


def test_wall_push_equals_brute_force_on_random_stacks():
    # wall_friction's random stacks, each cell's top mass drawn at random (the function reads any map)
    rng = np.random.default_rng(2)
    finite = 0
    for footprint, height in (((1, 1), 2), ((1, 10), 4), ((10, 1), 3), ((9, 10), 5), ((6, 5), 2), ((3, 7), 6)):
        heightmap = _random_stack(rng)
        top = np.where(heightmap > 0, rng.uniform(1.0, 10.0, heightmap.shape), 0.0).astype(np.float32)
        dims, mass = np.array([*footprint, height]), float(rng.uniform(1.0, 10.0))
        push = np.asarray(geometry.placement_features(jnp.asarray(heightmap, jnp.int32), jnp.asarray(dims, jnp.int32),
                                                      PAPER_CONFIG, masses=(jnp.float32(mass), jnp.asarray(top))).wall_push)
        for x in range(26 - dims[0]):
            for y in range(26 - dims[1]):
                expected = _reference_wall_push(heightmap, top, mass, dims, x, y)
                assert push[x, y] == pytest.approx(expected, rel=1e-4, abs=1e-6), (footprint, x, y)
                finite += 0 < expected < np.inf
    assert finite > 25
