"""Placement geometry on the heightmap: resting heights, support and the analytic masks.

Every function here works on one heightmap and one oriented box with *traced* dims, so one compiled
program serves every box in the buffer. Footprint-wide reductions are loops over the static bound
K = max box dimension, each step a shifted view of the padded heightmap masked by the traced dims:
static shapes, no gathers, and XLA fuses the chain into a few kernels.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from palletjax.types import EnvConfig, orientation_table

# Edge normals (a, b) of the polygon that stands in for the convex hull of the supported cells: all
# primitive integer directions with |a|, |b| <= 2. The polygon circumscribes the hull, and equals it
# whenever every hull edge has one of these slopes (axis-aligned, 45 degrees, 1:2 and 2:1).
HULL_DIRECTIONS: tuple[tuple[int, int], ...] = (
    (1, 0), (0, 1), (-1, 0), (0, -1),
    (1, 1), (1, -1), (-1, 1), (-1, -1),
    (1, 2), (2, 1), (-1, 2), (2, -1), (1, -2), (-2, 1), (-1, -2), (-2, -1),
)  # fmt: skip


def hull_edge_slack(reach: jax.Array, a: int, b: int, centre_x: jax.Array, centre_y: jax.Array) -> jax.Array:
    """Inches the centre lies inside the hull polygon's edge with normal (a, b) (`HULL_DIRECTIONS`),
    given reach = the max over supported unit cells of a x + b y at their centres: a cell's farthest
    corner along (a, b) is (|a| + |b|) / 2 past its centre. Negative outside; -inf with no support."""
    return (reach + 0.5 * (abs(a) + abs(b)) - (a * centre_x + b * centre_y)) / float(np.hypot(a, b))


_PAST_TOLERANCE = 1e-6  # in: a centre less than this past a hull edge is on it (the slacks are exact to ~1e-7)


class PlacementFeatures(NamedTuple):
    """Per-corner-cell facts for one oriented box; every field is (L, W)."""

    resting_height: jax.Array  # int32, inches: max of the heightmap under the footprint
    support_count: jax.Array  # int32, footprint cells whose height equals the resting height
    corner_count: jax.Array  # int32, 0..4 bottom corners supported
    footprint_sum: jax.Array  # int32, sum of heights under the footprint (inch * cells)
    com_inside: jax.Array | None  # bool, box centre strictly inside the support hull by the margin
    com_slack: jax.Array | None  # float32, inches: distance of the centre inside the hull (< 0 outside, 0 on its edge)
    geometric: jax.Array  # bool, inside the pallet and under the height limit
    # float32, inches: the centre's distance inside the hull of the supported cells and of the stretches
    # of the footprint's boundary where a neighbour stands at exactly the resting height (`with_ring`)
    ring_slack: jax.Array | None = None
    # float32, inches (`with_wall`): the least over the hull normals u of the centre's slack along u past
    # the supported cells, the flush stretches and the stretches of the footprint's sides facing u (outward
    # normal . u > 0) where a taller neighbour stands: a box tipping along u, away from its support, runs
    # its far side into such a wall; a wall beside it (a side parallel to u) does not stop it
    wall_slack: jax.Array | None = None
    # float32, a friction coefficient (`with_friction`): the most, over the hull normals u along which the
    # centre lies past the widened hull's edge (ring_slack's hull) by e_u in, of e_u / z_u, z_u the height
    # above the resting height, clipped to [0, h], of the tallest neighbour beside a side facing u. A box
    # tipping along u presses its far side into that wall at height z_u with the force that balances its
    # weight's moment about the support edge, m g e_u / z_u: e_u / z_u is the friction the support edge
    # needs to hold it there if the wall neither moves nor grips the box (a light wall slides first;
    # tests/test_physics.py); 0 where the centre is inside along every u, inf where it is past along
    # some u that no wall faces
    wall_friction: jax.Array | None = None
    # float32, per contact cell (given `masses`): the most, over the same normals u, of
    # m e_u / (z_u M_u), M_u kg the masses of the boxes topping the taller neighbours beside the sides facing
    # u summed over those cells: the push m g e_u / z_u of the tipping box (m kg) on those walls over their
    # weight, each wall box counted once per cell it touches the footprint along (a long contact holds
    # more). A wall slides when the push passes its floor's friction times its weight, so a light wall
    # gives way where wall_friction says a fixed one holds (tests/test_physics.py). 0 and inf as wall_friction.
    wall_push: jax.Array | None = None


def oriented_dims(dims: jax.Array, orientation: jax.Array) -> jax.Array:
    """(..., 3) dims as listed -> (..., 3) dims along (x, y, z) for orientation index 0..5."""
    permutation = jnp.asarray(orientation_table())[orientation]  # (..., 3)
    return jnp.take_along_axis(dims, permutation, axis=-1)


def all_orientations(dims: jax.Array) -> jax.Array:
    """(..., 3) dims -> (..., 6, 3): the box in each of the 6 orientations."""
    return dims[..., orientation_table()]


def placement_features(
    heightmap: jax.Array, dims: jax.Array, config: EnvConfig, with_com: bool = True, with_ring: bool = False,
    with_wall: bool = False, with_friction: bool = False, masses: tuple[jax.Array, jax.Array] | None = None,
) -> PlacementFeatures:
    """Facts about placing a box of oriented `dims` (3,) int32 with its corner on every cell.

    Args:
      heightmap: (L, W) int32, inches.
      dims: (3,) int32 oriented (l, w, h), inches; traced.
      config: static sizes (L, W, H, K, com_margin).
      with_com: compute the centre-of-mass hull test (most of the cost); if False,
        `com_inside` and `com_slack` are None.
      with_ring: compute `ring_slack` too (about as much again); else it is None.
      with_wall: compute `wall_slack` too (as much again); else it is None.
      with_friction: compute `wall_friction` too (both boundary passes, the flush and the walls' one,
        if `with_ring` and `with_wall` have not paid for them); else it is None.
      masses: (box (), top (L, W)) float32 kg: the box's mass and that of the placed box topping each cell
        (`top_masses`); given, `wall_push` is computed too (with wall_friction's passes); else it is None.
    Returns:
      PlacementFeatures of (L, W) arrays; values where the box leaves the pallet are meaningless
      and masked out by `geometric`.
    """
    size_x, size_y = config.pallet_length, config.pallet_width
    k = config.max_footprint
    length, width = dims[0], dims[1]
    padded = _pad(heightmap, config)  # (L+K-1, W+K-1)

    # Separable, 2K shifted views instead of K^2: along y, each row's max over the footprint width,
    # how many cells reach it and where the first and last of them are; then along x, the resting
    # height is the max of the row maxima, and a row holds supported cells iff its max reaches it.
    row_max = jnp.full((size_x + k - 1, size_y), -1, jnp.int32)
    row_count = jnp.zeros((size_x + k - 1, size_y), jnp.int32)
    row_first = jnp.full((size_x + k - 1, size_y), k, jnp.int32)
    row_last = jnp.full((size_x + k - 1, size_y), -1, jnp.int32)
    for j in range(k):
        heights = padded[:, j : j + size_y]
        higher = (j < width) & (heights > row_max)
        level = (j < width) & (heights == row_max)
        row_count = jnp.where(higher, 1, jnp.where(level, row_count + 1, row_count))
        row_first = jnp.where(higher, j, row_first)
        row_last = jnp.where(higher | level, j, row_last)
        row_max = jnp.where(higher, heights, row_max)
    resting = jnp.zeros((size_x, size_y), jnp.int32)
    for i in range(k):
        resting = jnp.where(i < length, jnp.maximum(resting, row_max[i : i + size_x]), resting)
    support_count = jnp.zeros((size_x, size_y), jnp.int32)
    row_supported = []  # per footprint row i: (L, W) bool, some cell of the row is at the resting height
    for i in range(k):
        supported = (i < length) & (row_max[i : i + size_x] == resting)
        support_count += jnp.where(supported, row_count[i : i + size_x], 0)
        row_supported.append(supported)

    corner_count = jnp.zeros((size_x, size_y), jnp.int32)
    for corner_x in (0, length - 1):
        for corner_y in (0, width - 1):
            corner = jax.lax.dynamic_slice(padded, (corner_x, corner_y), (size_x, size_y))
            corner_count += (corner == resting).astype(jnp.int32)

    # Centre (l/2, w/2) inside the hull of the supported unit cells, tested against each edge normal
    # u: the slack max over supported cells of u . (cell centre) + (|a| + |b|) / 2 - u . centre,
    # over |u|, is the centre's distance inside the polygon's edge with normal u; the least over u
    # must exceed the margin.
    centre_x = length.astype(jnp.float32) / 2.0
    centre_y = width.astype(jnp.float32) / 2.0
    com_slack = jnp.full((size_x, size_y), jnp.inf, jnp.float32)
    ring_slack = jnp.full((size_x, size_y), jnp.inf, jnp.float32)
    wall_slack = jnp.full((size_x, size_y), jnp.inf, jnp.float32)
    wall_friction = jnp.zeros((size_x, size_y), jnp.float32)
    wall_push = jnp.zeros((size_x, size_y), jnp.float32)
    with_push = masses is not None
    tipping = with_friction or with_push  # the per-normal walls' heights
    widened = with_ring or with_wall or tipping
    flush = _boundary_contacts(heightmap, dims, resting, config, walls=False) if widened else None
    walls = (_boundary_contacts(heightmap, dims, resting, config, walls=True,
                                top_mass=masses[1] if with_push else None) if with_wall or tipping else None)
    if tipping:  # per side x = 0, x = l, y = 0, y = w: the tallest neighbour's height over the box's base, in [0, h]
        contact = [jnp.clip(tallest - resting, 0, dims[2]).astype(jnp.float32) for tallest in walls.tallest]
    for a, b in HULL_DIRECTIONS if with_com or widened else ():
        reach = jnp.full((size_x, size_y), -jnp.inf, jnp.float32)
        for i in range(k):
            first, last = row_first[i : i + size_x], row_last[i : i + size_x]
            best_column = jnp.maximum(b * (first + 0.5), b * (last + 0.5))
            value = a * (i + 0.5) + best_column
            reach = jnp.where(row_supported[i], jnp.maximum(reach, value), reach)
        com_slack = jnp.minimum(com_slack, hull_edge_slack(reach, a, b, centre_x, centre_y))
        if widened:
            ring_reach = jnp.maximum(reach, _contact_reach(flush, a, b, length, width))
            slack_u = hull_edge_slack(ring_reach, a, b, centre_x, centre_y)
            ring_slack = jnp.minimum(ring_slack, slack_u)
        if tipping:
            facing = (a < 0, a > 0, b < 0, b > 0)  # (a, b) != 0: some side faces it
            height_u = functools.reduce(jnp.maximum, [side for side, faces in zip(contact, facing) if faces])
            past = jnp.maximum(-slack_u, 0.0)  # e_u, in; 0 where the centre is inside along u
            tips = past > _PAST_TOLERANCE
            ratio = jnp.where(tips, past / jnp.where(height_u > 0, height_u, 1.0), 0.0)
            unheld = tips & (height_u <= 0)
            wall_friction = jnp.maximum(wall_friction, jnp.where(unheld, jnp.inf, ratio))
        if with_push:  # a taller neighbour is a placed box, so M_u > 0 wherever height_u > 0
            load_u = functools.reduce(jnp.add, [side for side, faces in zip(walls.load, facing) if faces])
            push = masses[0] * ratio / jnp.where(load_u > 0, load_u, 1.0)
            wall_push = jnp.maximum(wall_push, jnp.where(unheld, jnp.inf, push))
        if with_wall:
            wall_reach = jnp.maximum(ring_reach, _contact_reach(walls, a, b, length, width, facing=True))
            wall_slack = jnp.minimum(wall_slack, hull_edge_slack(wall_reach, a, b, centre_x, centre_y))
    com_inside = com_slack > config.com_margin + 1e-6 if with_com else None

    geometric = geometric_feasible(resting, dims, config)
    summed = footprint_sum(heightmap, dims, config)
    return PlacementFeatures(resting, support_count, corner_count, summed, com_inside,
                             com_slack if with_com else None, geometric, ring_slack if with_ring else None,
                             wall_slack if with_wall else None, wall_friction if with_friction else None,
                             wall_push if with_push else None)


class _Contacts(NamedTuple):
    """Where a neighbour outside the footprint stands at the resting height (or, for walls, above it),
    per corner cell (L, W) int32: on each side, the first and last footprint column (x sides) or
    row (y sides) whose outside neighbour does (K and -1 where none does); the 4 diagonal ones (bool)."""

    near_x: tuple[jax.Array, jax.Array]  # side x = 0 (row x - 1): first, last column j in [0, w)
    far_x: tuple[jax.Array, jax.Array]  # side x = l (row x + l)
    near_y: tuple[jax.Array, jax.Array]  # side y = 0 (column y - 1): first, last row i in [0, l)
    far_y: tuple[jax.Array, jax.Array]  # side y = w (column y + w)
    corners: tuple[jax.Array, jax.Array, jax.Array, jax.Array]  # at (0, 0), (0, w), (l, 0), (l, w)
    # per side (near_x, far_x, near_y, far_y): the tallest outside neighbour's height, in (-1: off the pallet)
    tallest: tuple[jax.Array, jax.Array, jax.Array, jax.Array]
    # per side, given `top_mass`: the touching neighbours' top masses summed, kg (float32); else None
    load: tuple[jax.Array, jax.Array, jax.Array, jax.Array] | None = None


def _boundary_contacts(heightmap: jax.Array, dims: jax.Array, resting: jax.Array, config: EnvConfig,
                       walls: bool, top_mass: jax.Array | None = None) -> _Contacts:
    """The footprint's flush neighbours (`_Contacts`) for oriented dims (3,) resting at `resting` (L, W),
    or with `walls` its taller ones; with `top_mass` (L, W) kg also their top masses summed per side.

    A neighbour at exactly the resting height touches the box's edge: a placement shifted or turned by
    the noise rests on it in part. A taller one is a wall: the box's far side, tipping away from its
    support, runs into it. Lower ones are gaps. About 8K shifted views of the heightmap padded with -1
    (below every resting height) on every side.
    """
    size_x, size_y = config.pallet_length, config.pallet_width
    k = config.max_footprint
    length, width = dims[0], dims[1]

    def lines(padded: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """Rows x - 1 and x + l (L, W+K+1), columns y - 1 and y + w (L+K+1, W) of a grid padded by (1, K)."""
        near_row, near_column = padded[:size_x], padded[:, :size_y]
        far_row, far_column = padded[1 : 1 + size_x], padded[:, 1 : 1 + size_y]
        for t in range(1, k + 1):  # row x + l and column y + w: traced offsets, so a select over the bound
            far_row = jnp.where(t == length, padded[1 + t : 1 + t + size_x], far_row)
            far_column = jnp.where(t == width, padded[:, 1 + t : 1 + t + size_y], far_column)
        return near_row, far_row, near_column, far_column

    heights = lines(jnp.pad(heightmap.astype(jnp.int32), ((1, k), (1, k)), constant_values=-1))  # cell (x, y) at [1+x, 1+y]
    masses = (None,) * 4 if top_mass is None else lines(jnp.pad(top_mass.astype(jnp.float32), ((1, k), (1, k))))

    def touches(view: jax.Array) -> jax.Array:
        return (view > resting) if walls else (view == resting)

    def side(line: jax.Array, mass_line: jax.Array | None, along_x: bool, extent: jax.Array):
        first = jnp.full((size_x, size_y), k, jnp.int32)
        last = jnp.full((size_x, size_y), -1, jnp.int32)
        tallest = jnp.full((size_x, size_y), -1, jnp.int32)
        load = None if mass_line is None else jnp.zeros((size_x, size_y), jnp.float32)
        for t in range(k):
            def shift(grid: jax.Array) -> jax.Array:  # the neighbours of footprint row or column t
                return grid[1 + t : 1 + t + size_x] if along_x else grid[:, 1 + t : 1 + t + size_y]

            view = shift(line)
            touching = (t < extent) & touches(view)
            first = jnp.where(touching & (first == k), t, first)
            last = jnp.where(touching, t, last)
            tallest = jnp.where(t < extent, jnp.maximum(tallest, view), tallest)
            if load is not None:
                load = load + jnp.where(touching, shift(mass_line), 0.0)
        return (first, last), tallest, load

    def corner(line: jax.Array, offset: jax.Array) -> jax.Array:  # the row's cell at column y + offset, 1..K
        view = line[:, 2 : 2 + size_y]
        for t in range(2, k + 1):
            view = jnp.where(t == offset, line[:, 1 + t : 1 + t + size_y], view)
        return touches(view)

    near_row, far_row, near_column, far_column = heights
    (near_x, near_x_top, near_x_load), (far_x, far_x_top, far_x_load) = (
        side(near_row, masses[0], False, width), side(far_row, masses[1], False, width))
    (near_y, near_y_top, near_y_load), (far_y, far_y_top, far_y_load) = (
        side(near_column, masses[2], True, length), side(far_column, masses[3], True, length))
    return _Contacts(
        near_x=near_x, far_x=far_x, near_y=near_y, far_y=far_y,
        corners=(touches(near_row[:, :size_y]), corner(near_row, width),
                 touches(far_row[:, :size_y]), corner(far_row, width)),
        tallest=(near_x_top, far_x_top, near_y_top, far_y_top),
        load=None if top_mass is None else (near_x_load, far_x_load, near_y_load, far_y_load),
    )


def _contact_reach(contacts: _Contacts, a: int, b: int, length: jax.Array, width: jax.Array,
                   facing: bool = False) -> jax.Array:
    """(L, W) float32: the max of a x + b y over the touching stretches of the footprint's boundary and
    its touching corners, less (|a| + |b|) / 2: the reach `hull_edge_slack` takes (its unit cells'
    convention). `facing`: only the stretches of the sides whose outward normal has a positive part
    along (a, b), and no corners."""
    half_a, half_b = 0.5 * abs(a), 0.5 * abs(b)
    l, w = length.astype(jnp.float32), width.astype(jnp.float32)

    def stretch(span: tuple[jax.Array, jax.Array], coefficient: int) -> jax.Array:
        # max over the touching unit stretches [t, t+1] of coefficient * y (or x): at the far end of the
        # last one (coefficient > 0) or the near end of the first one
        first, last = span
        end = (last + 1) if coefficient > 0 else first
        return jnp.where(last >= 0, coefficient * end.astype(jnp.float32), -jnp.inf)

    sides = [  # (outward normal . (a, b) > 0, value)
        (a < 0, stretch(contacts.near_x, b) - half_a - half_b),  # x = 0, y over the stretch
        (a > 0, a * l + stretch(contacts.far_x, b) - half_a - half_b),
        (b < 0, stretch(contacts.near_y, a) - half_a - half_b),  # y = 0, x over the stretch
        (b > 0, b * w + stretch(contacts.far_y, a) - half_a - half_b),
    ]
    values = [value for faces, value in sides if faces or not facing]
    for touches, (px, py) in zip(contacts.corners if not facing else (), ((0.0, 0.0), (0.0, w), (l, 0.0), (l, w))):
        values.append(jnp.where(touches, a * px + b * py - half_a - half_b, -jnp.inf))
    return functools.reduce(jnp.maximum, values)  # (a, b) != 0: some side faces it


def _pad(heightmap: jax.Array, config: EnvConfig) -> jax.Array:
    """(L, W) -> (L+K-1, W+K-1) int32, zero beyond the pallet so every footprint view is in bounds."""
    k = config.max_footprint
    return jnp.pad(heightmap.astype(jnp.int32), ((0, k - 1), (0, k - 1)))


def resting_height(heightmap: jax.Array, dims: jax.Array, config: EnvConfig) -> jax.Array:
    """(L, W) int32: max height under the footprint of oriented dims (3,), for every corner cell.

    Separable: a max along y over the footprint width, then along x over its length: 2K shifted views.
    """
    size_x, size_y = config.pallet_length, config.pallet_width
    k = config.max_footprint
    padded = _pad(heightmap, config)
    row_max = jnp.zeros((size_x + k - 1, size_y), jnp.int32)
    for j in range(k):
        row_max = jnp.where(j < dims[1], jnp.maximum(row_max, padded[:, j : j + size_y]), row_max)
    resting = jnp.zeros((size_x, size_y), jnp.int32)
    for i in range(k):
        resting = jnp.where(i < dims[0], jnp.maximum(resting, row_max[i : i + size_x]), resting)
    return resting


def footprint_min(heightmap: jax.Array, dims: jax.Array, config: EnvConfig) -> jax.Array:
    """(L, W) int32: min height under the footprint of oriented dims (3,); equals the resting
    height exactly where the whole base is supported."""
    size_x, size_y = config.pallet_length, config.pallet_width
    k = config.max_footprint
    padded = _pad(heightmap, config)
    big = jnp.iinfo(jnp.int32).max
    row_min = jnp.full((size_x + k - 1, size_y), big, jnp.int32)
    for j in range(k):
        row_min = jnp.where(j < dims[1], jnp.minimum(row_min, padded[:, j : j + size_y]), row_min)
    lowest = jnp.full((size_x, size_y), big, jnp.int32)
    for i in range(k):
        lowest = jnp.where(i < dims[0], jnp.minimum(lowest, row_min[i : i + size_x]), lowest)
    return lowest


def footprint_sum(heightmap: jax.Array, dims: jax.Array, config: EnvConfig) -> jax.Array:
    """(L, W) int32: sum of heights under the footprint of oriented dims (3,), for every corner cell."""
    size_x, size_y = config.pallet_length, config.pallet_width
    k = config.max_footprint
    padded = _pad(heightmap, config)
    row_sum = jnp.zeros((size_x + k - 1, size_y), jnp.int32)
    for j in range(k):
        row_sum += jnp.where(j < dims[1], padded[:, j : j + size_y], 0)
    total = jnp.zeros((size_x, size_y), jnp.int32)
    for i in range(k):
        total += jnp.where(i < dims[0], row_sum[i : i + size_x], 0)
    return total


def geometric_feasible(resting: jax.Array, dims: jax.Array, config: EnvConfig) -> jax.Array:
    """(L, W) bool: the box lies inside the pallet and its top under the height limit."""
    cells_x = jnp.arange(config.pallet_length)[:, None]
    cells_y = jnp.arange(config.pallet_width)[None, :]
    return (
        (cells_x + dims[0] <= config.pallet_length)
        & (cells_y + dims[1] <= config.pallet_width)
        & (resting + dims[2] <= config.height_limit)
    )


def buffer_geometric_mask(
    heightmap: jax.Array, buffer_dims: jax.Array, buffer_valid: jax.Array, config: EnvConfig
) -> jax.Array:
    """(N, 6, L, W) bool geometric mask alone: far cheaper than `buffer_masks`."""
    oriented = all_orientations(buffer_dims).reshape(-1, 3)  # (N*6, 3)
    geometric = jax.vmap(
        lambda d: geometric_feasible(resting_height(heightmap, d, config), d, config)
    )(oriented)
    shape = (config.buffer_size, 6, config.pallet_length, config.pallet_width)
    return geometric.reshape(shape) & buffer_valid[:, None, None, None]


def support_rule(features: PlacementFeatures, dims: jax.Array) -> jax.Array:
    """The paper's HeuristicsMask (after Zhao et al. 2021), (L, W) bool, geometric cells only.

    Feasible if > 60 % of the base is supported with all 4 corners, > 80 % with at least 3, or > 95 %.
    Integer arithmetic, so a ratio exactly at a threshold fails it, as the paper's strict '>' says.
    """
    area = dims[0] * dims[1]
    percent = 100 * features.support_count
    rule = (
        ((percent > 60 * area) & (features.corner_count == 4))
        | ((percent > 80 * area) & (features.corner_count >= 3))
        | (percent > 95 * area)
    )
    return rule & features.geometric


class BufferMasks(NamedTuple):
    """Masks and resting heights for every (slot, orientation, x, y); each (N, 6, L, W)."""

    geometric: jax.Array  # bool
    support: jax.Array  # bool
    com: jax.Array | None  # bool; None unless asked for
    resting_height: jax.Array  # int32, inches
    footprint_sum: jax.Array  # int32


def buffer_masks(
    heightmap: jax.Array, buffer_dims: jax.Array, buffer_valid: jax.Array, config: EnvConfig, with_com: bool = True
) -> BufferMasks:
    """All masks for the buffer: heightmap (L, W), buffer_dims (N, 3), buffer_valid (N,)."""
    oriented = all_orientations(buffer_dims)  # (N, 6, 3)
    flat = oriented.reshape(-1, 3)
    features = jax.vmap(lambda d: placement_features(heightmap, d, config, with_com))(flat)
    support = jax.vmap(support_rule)(features, flat)
    shape = (config.buffer_size, 6, config.pallet_length, config.pallet_width)
    valid = buffer_valid[:, None, None, None]
    geometric = features.geometric.reshape(shape) & valid
    return BufferMasks(
        geometric=geometric,
        support=support.reshape(shape) & valid,
        com=(features.com_inside & features.geometric).reshape(shape) & valid if with_com else None,
        resting_height=features.resting_height.reshape(shape),
        footprint_sum=features.footprint_sum.reshape(shape),
    )


def footprint(corner_x: jax.Array, corner_y: jax.Array, dims: jax.Array, config: EnvConfig) -> jax.Array:
    """(L, W) bool cells covered by a box of oriented dims (3,) with its corner at (x, y)."""
    cells_x = jnp.arange(config.pallet_length)[:, None]
    cells_y = jnp.arange(config.pallet_width)[None, :]
    return (
        (cells_x >= corner_x)
        & (cells_x < corner_x + dims[0])
        & (cells_y >= corner_y)
        & (cells_y < corner_y + dims[1])
    )


def top_masses(
    placed_corner: jax.Array, placed_dims: jax.Array, placed_masses: jax.Array, num_placed: jax.Array,
    length: int, width: int,
) -> jax.Array:
    """(L, W) float32 kg: the mass of the placed box whose top each cell shows, 0 on the bare floor.

    Args:
      placed_corner, placed_dims: (B, 3) int32 front-left-bottom cell and oriented dims of each placed
        box (EnvState's, nominal); placed_masses: (B,) float32 kg; num_placed: () int32, boxes in use.
      length, width: the grid (static).
    """
    top = _top_index(placed_corner, placed_dims, num_placed, length, width)
    return jnp.where(top >= 0, jnp.asarray(placed_masses, jnp.float32)[jnp.maximum(top, 0)], 0.0)


def _top_index(placed_corner: jax.Array, placed_dims: jax.Array, num_placed: jax.Array,
               length: int, width: int) -> jax.Array:
    """(L, W) int32: the index of the placed box whose top each cell shows, -1 on the bare floor.
    A box placed later over a cell rests at or above every earlier box there, so the cell's top is
    the last box in placement order whose footprint covers it."""
    cells_x = jnp.arange(length)[None, :, None]
    cells_y = jnp.arange(width)[None, None, :]
    x, y = placed_corner[:, 0, None, None], placed_corner[:, 1, None, None]
    l, w = placed_dims[:, 0, None, None], placed_dims[:, 1, None, None]
    order = jnp.arange(placed_corner.shape[0])[:, None, None]
    covers = (cells_x >= x) & (cells_x < x + l) & (cells_y >= y) & (cells_y < y + w) & (order < num_placed)
    return jnp.max(jnp.where(covers, order, -1), axis=0)


def placed_slacks(placed_corner: jax.Array, placed_dims: jax.Array, num_placed: jax.Array,
                  length: int, width: int) -> jax.Array:
    """(B,) float32 inches: how far each placed box's centre was inside the hull of the cells it
    rested on when it was placed (`placement_features`' com_slack at its corner); +inf past num_placed.

    Args as `top_masses`. The heightmap before box i is rebuilt from boxes 0..i-1 at their nominal
    poses (a scan in placement order), and box i rested on the footprint cells at its corner's z.
    """
    cells_x = jnp.arange(length)[:, None] + 0.5  # cell centres, in
    cells_y = jnp.arange(width)[None, :] + 0.5

    def place(heightmap, box):
        corner, dims, index = box
        cover = footprint(corner[0], corner[1], dims, _grid_config(length, width))
        supported = cover & (heightmap == corner[2])  # (L, W) the cells it rested on
        centre_x = corner[0] + dims[0].astype(jnp.float32) / 2.0
        centre_y = corner[1] + dims[1].astype(jnp.float32) / 2.0
        slack = jnp.inf
        for a, b in HULL_DIRECTIONS:  # the same circumscribing polygon as placement_features
            reach = jnp.max(jnp.where(supported, a * cells_x + b * cells_y, -jnp.inf))
            slack = jnp.minimum(slack, hull_edge_slack(reach, a, b, centre_x, centre_y))
        in_use = index < num_placed
        heightmap = jnp.where(cover & in_use, corner[2] + dims[2], heightmap)
        return heightmap, jnp.where(in_use, slack, jnp.inf).astype(jnp.float32)

    boxes = (placed_corner.astype(jnp.int32), placed_dims.astype(jnp.int32), jnp.arange(placed_corner.shape[0]))
    _, slacks = jax.lax.scan(place, jnp.zeros((length, width), jnp.int32), boxes)
    return slacks


def top_slacks(placed_corner: jax.Array, placed_dims: jax.Array, num_placed: jax.Array,
               length: int, width: int, floor: float) -> jax.Array:
    """(L, W) float32 inches: `placed_slacks` of the placed box whose top each cell shows, `floor`
    on the bare floor. Args as `top_masses`. A box that rested near its hull's edge shows a small
    value over its whole top, which no heightmap shows: the support under a box is hidden by it."""
    slacks = placed_slacks(placed_corner, placed_dims, num_placed, length, width)
    top = _top_index(placed_corner, placed_dims, num_placed, length, width)
    return jnp.where(top >= 0, slacks[jnp.maximum(top, 0)], jnp.float32(floor))


def _grid_config(length: int, width: int) -> EnvConfig:
    """The smallest EnvConfig with this grid: all `footprint` reads."""
    return EnvConfig(pallet_length=length, pallet_width=width, box_counts=(1,), box_sizes=((1, 1, 1),))
