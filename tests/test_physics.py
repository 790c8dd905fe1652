"""Physics stability labels: hand scenes settled in MJX and in C MuJoCo, labels, and the physics judge.

Scenes are built by placing boxes with the environment and a judge that accepts everything, on a
16 x 16 x 18 in pallet with two box sizes: a 6x6x6 cube (size 0, the "tower") and a 10x8x6 brick
(size 1), both in orientation 0 (dims along x, y, z as listed). Box centres are then integers and
support edges lie on cell edges, so a centre is on an axis-aligned edge of its support (the knife
edge, decided by the noise) or at least 1 in from it; cells within 0.5 in of the support hull's
boundary are excluded wherever labels are compared.

MJX on the CPU is slow to compile (tens of seconds per distinct program), so every MJX program here
is built once per module: the labeller (0.4 s settle, K = 2 draws), a cell-level rollout function at
twice that settle time (hand scenes and the settle-time check) and the environment's physics step.
JAX on the CPU has been seen to deadlock in MJX batches: asynchronous dispatch is off, batches stay
at most 64 rollouts, and every test carries a timeout.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from palletjax import geometry, physics
from palletjax import io as palletjax_io
from palletjax.env import Judgement, Palletization, encode_action
from palletjax.physics import Labeller, Noise, PhysicsConfig, PhysicsJudge, PhysicsParams
from palletjax.types import EnvConfig

from conftest import load_experiment

jax.config.update("jax_cpu_enable_async_dispatch", False)

# The thread method: a deadlocked XLA call never returns to Python, where a signal handler would run.
pytestmark = pytest.mark.timeout(300, method="thread")

CUBE, BRICK = 0, 1  # size indices
CUBE_DIMS = np.array([6, 6, 6])
BRICK_DIMS = np.array([10, 8, 6])
ENV = EnvConfig(
    pallet_length=16,
    pallet_width=16,
    height_limit=18,
    box_sizes=((6, 6, 6), (10, 8, 6)),
    box_counts=(4, 4),
    buffer_size=1,
)
# Small local scenes, floor cells simulated too: a brick grid has at most 7 x 9 = 63 cells to
# simulate, so with K = 2 its rollouts stream through one batch width of 64 slots (one compiled shape).
# The shortcuts are off here, so the hand scenes go through MJX; they have tests of their own.
CONFIG = PhysicsConfig(
    max_free=3, max_static=2, settle_time=0.4, num_draws=2, skip_floor=False, skip_solid=False,
    skip_toppling=False, max_rollouts_per_call=64,
    free_tiers=(),  # one scene size: one compile per labeller (the tiers have a test of their own)
    # the early exit's rest speed and time of the 0.5 s default (rest_spin today's): at 0.4 s of settling
    # (four checks) a rest verdict from 0.2 s leaves two checks before the end, which the streaming tests need
    rest_after=0.2, rest_speed=0.05,
)
SHORTCUTS = dataclasses.replace(CONFIG, skip_floor=True, skip_solid=True, skip_toppling=True)
LONG_CONFIG = dataclasses.replace(CONFIG, settle_time=2 * CONFIG.settle_time)
NOISY = PhysicsParams()  # the paper's 0.05 in, 5 deg
QUIET = PhysicsParams(noise_xy_std=0.0, noise_yaw_std=0.0)
KEY = jax.random.PRNGKey(7)
TOWER_MASS, BRICK_MASS = 2.0, 3.0  # kg
KNIFE_EDGE = 0.5  # in: a centre closer than this to the edge of its support hull is on the knife edge


# -- scene building ------------------------------------------------------------------------------


def accept_all(key, candidate, placement, features) -> Judgement:
    """A permissive judge: every geometric placement stands at its nominal pose."""
    del key, placement, features
    return Judgement(jnp.bool_(True), candidate.placed_position, candidate.placed_quaternion)


_BUILDER = Palletization(ENV, stability=accept_all)
_builder_step = jax.jit(_BUILDER.step)


def queue_state(env: Palletization, sizes, masses):
    """A fresh state whose boxes arrive in the order `sizes` with `masses` (kg); the rest are cubes."""
    padding = ENV.num_boxes - len(sizes)
    state = env.initial_state(jax.random.PRNGKey(0))
    return state.replace(
        queue_sizes=jnp.asarray(list(sizes) + [CUBE] * padding, jnp.int32),
        queue_masses=jnp.asarray(list(masses) + [1.0] * padding, jnp.float32),
    )


def action(x: int, y: int, orientation: int = 0) -> jax.Array:
    """Slot 0, corner (x, y)."""
    return jnp.int32(encode_action(0, orientation, x, y, ENV))


def build(*boxes):
    """A state with boxes (size, x, y, mass kg[, orientation]) placed in order at their nominal poses."""
    state = queue_state(_BUILDER, [b[0] for b in boxes], [b[3] for b in boxes])
    for size, x, y, _, *orientation in boxes:
        slot_size = int(state.queue_sizes[state.buffer_index[0]])
        assert slot_size == size
        state, timestep = _builder_step(state, action(x, y, *orientation))
        assert bool(timestep.placed_ok), f"could not place size {size} at {(x, y)}"
    return state


def tower_scene():
    """A cube tower on cells 5..11 x 5..11 (centre (8, 8), top at 6 in)."""
    return build((CUBE, 5, 5, TOWER_MASS))


def bridge_scene():
    """Two cube towers on x 1..7 and 9..15 (a 2 in gap), y 4..10."""
    return build((CUBE, 1, 4, TOWER_MASS), (CUBE, 9, 4, TOWER_MASS))


def step_scene():
    """A cube tower beside a brick lying on the floor, both 6 in tall: a flat but L-shaped support."""
    return build((CUBE, 2, 2, TOWER_MASS), (BRICK, 6, 8, BRICK_MASS))


def stack(states):
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *states)


# -- reference geometry --------------------------------------------------------------------------


def support_distance(heightmap, dims, cell) -> float:
    """Signed distance (in) of the box centre from the convex hull of its supported cells; < 0 inside.

    Supported cells are the footprint cells at the resting height (the max under the footprint).
    """
    heightmap = np.asarray(heightmap)
    x, y = cell
    length, width = int(dims[0]), int(dims[1])
    window = heightmap[x : x + length, y : y + width]
    rows, columns = np.nonzero(window == window.max())
    corners = np.concatenate([np.stack([rows + a, columns + b], -1) for a in (0, 1) for b in (0, 1)])
    hull = ConvexHull(corners)
    centre = np.array([length / 2.0, width / 2.0])
    return float(np.max(hull.equations[:, :2] @ centre + hull.equations[:, 2]))


def knife_edge(heightmap, dims, cells) -> np.ndarray:
    """(M,) bool: the cells whose box centre lies within KNIFE_EDGE of its support boundary."""
    return np.array([abs(support_distance(heightmap, dims, cell)) < KNIFE_EDGE for cell in cells])


def feasible_cells(dims) -> np.ndarray:
    """(L, W) bool: corner cells whose footprint lies on the pallet (the height limit not counted)."""
    cells_x = np.arange(ENV.pallet_length)[:, None]
    cells_y = np.arange(ENV.pallet_width)[None, :]
    return (cells_x + dims[0] <= ENV.pallet_length) & (cells_y + dims[1] <= ENV.pallet_width)


def zero_noise(num_cells: int, num_draws: int = CONFIG.num_draws) -> Noise:
    """(M, K) draws with the noise switched off."""
    noise = Noise(*(np.asarray(part) for part in physics.draw_noise(KEY, QUIET, (num_cells, num_draws))))
    assert not any(np.any(part) for part in noise)
    return noise


def labeller_noise(key, pair: int, cells, params=NOISY) -> Noise:
    """(M, K) draws the labeller uses for pair `pair` and cells (M, 2)."""
    flat = jnp.asarray([int(x) * ENV.pallet_width + int(y) for x, y in cells], jnp.int32)
    draws = jax.vmap(lambda cell: physics.cell_noise(key, jnp.int32(pair), cell, CONFIG.num_draws, params))(flat)
    return Noise(*(np.asarray(part) for part in draws))


# -- MJX and C rollouts on chosen cells ------------------------------------------------------------

ROLLOUT_BATCH = 8  # cells per call: 8 x K = 16 rollouts


@functools.partial(jax.jit, static_argnames="config")
def _cell_stable(states, dims, masses, cells, dx, dy, yaw, config):
    """(M,) scenes, (M, K) draws -> (M, K) bool MJX verdicts (the labeller's path, draws given)."""

    def one(state, box, mass, cell, dx, dy, yaw):
        resting = geometry.resting_height(state.heightmap, box, ENV)[cell[0], cell[1]]
        corner = jnp.stack([cell[0], cell[1], resting])

        def draw(dx, dy, yaw):
            scene = physics.local_scene(state, corner, box, mass, Noise(dx, dy, yaw), ENV, config)
            return physics.simulate(scene, config).stable

        return jax.vmap(draw)(dx, dy, yaw)

    return jax.vmap(one)(states, dims, masses, cells, dx, dy, yaw)


def mjx_stable(state, dims, mass, cells, noise: Noise, config=LONG_CONFIG) -> np.ndarray:
    """(M, K) bool: MJX verdicts of the box dims (3,) at cells (M, 2) under draws (M, K)."""
    cells = np.asarray(cells, np.int32).reshape(-1, 2)
    count = len(cells)
    padded = -(-count // ROLLOUT_BATCH) * ROLLOUT_BATCH
    index = np.minimum(np.arange(padded), count - 1)  # pad by repeating the last cell
    noise = [np.asarray(part, np.float32).reshape(count, -1)[index] for part in noise]
    results = []
    for begin in range(0, padded, ROLLOUT_BATCH):
        chunk = slice(begin, begin + ROLLOUT_BATCH)
        results.append(
            _cell_stable(
                stack([state] * ROLLOUT_BATCH),
                jnp.asarray(np.tile(dims, (ROLLOUT_BATCH, 1)), jnp.int32),
                jnp.full((ROLLOUT_BATCH,), mass, jnp.float32),
                jnp.asarray(cells[index[chunk]]),
                *(jnp.asarray(part[chunk]) for part in noise),
                config=config,
            )
        )
    return np.concatenate([np.asarray(r) for r in results])[:count]


def c_stable(state, dims, mass, cells, noise: Noise, config=LONG_CONFIG) -> np.ndarray:
    """(M, K) bool: C MuJoCo verdicts with every box free."""
    cells = np.asarray(cells).reshape(-1, 2)
    return physics.reference_stability(state, np.asarray(dims), mass, cells, noise, ENV, config)


def quiet_verdicts(state, dims, mass, cell) -> tuple[bool, bool]:
    """(MJX, C) verdicts of one zero-noise placement; both draws must agree with each other."""
    noise = zero_noise(1)
    in_mjx, in_c = mjx_stable(state, dims, mass, [cell], noise)[0], c_stable(state, dims, mass, [cell], noise)[0]
    assert in_mjx[0] == in_mjx[1] and in_c[0] == in_c[1], "identical zero-noise draws disagree"
    return bool(in_mjx[0]), bool(in_c[0])


# -- fixtures --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def labeller() -> Labeller:
    return Labeller(ENV, CONFIG, NOISY)


def label_one(labeller, key, state, dims=BRICK_DIMS, mass=BRICK_MASS):
    return labeller.label(key, stack([state]), jnp.asarray([dims]), jnp.asarray([mass]))


@pytest.fixture(scope="module")
def tower():
    return tower_scene()


@pytest.fixture(scope="module")
def tower_labels(labeller, tower):
    return label_one(labeller, KEY, tower)


# -- the model cache -------------------------------------------------------------------------------


def test_scene_model_built_under_a_trace_serves_later_traces():
    # A layout first met inside jit (the labeller, the physics judge) must not cache tracers.
    config = dataclasses.replace(CONFIG, settle_time=0.05)  # a layout no other test builds
    physics.scene_model.cache_clear()

    def total_mass(x):
        return physics.scene_model(2, 1, config)[1].body_mass.sum() + x

    jax.make_jaxpr(total_mass)(1.0)
    _, model = physics.scene_model(2, 1, config)
    assert not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(model))
    assert float(jax.jit(total_mass)(jnp.ones(2))[0]) == pytest.approx(3.0)  # world 0 + two 1 kg boxes + 1


# -- hand scenes: MJX and C agree, the support rule does not ---------------------------------------


def test_box_on_the_floor_is_stable(labeller):
    empty = build()
    labels = label_one(labeller, KEY, empty)
    feasible = feasible_cells(BRICK_DIMS)
    assert feasible.sum() == 63
    # skip_floor=False: every feasible cell was simulated, and every one stood.
    np.testing.assert_array_equal(np.asarray(labels.simulated[0]), feasible)
    np.testing.assert_array_equal(np.asarray(labels.probability[0]), feasible.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(labels.hard[0]), feasible)
    cells = np.array([[0, 0], [3, 4], [6, 8]])
    noise = labeller_noise(KEY, 0, cells)
    assert c_stable(empty, BRICK_DIMS, BRICK_MASS, cells, noise, CONFIG).all()


def counting_segments(labeller: Labeller, size: int) -> list:
    """Wraps the labeller's MJX segment of scene size `size`: the list grows by one per call."""
    calls, advance = [], labeller._advance[size]
    labeller._advance[size] = lambda flight: calls.append(1) or advance(flight)
    return calls


def test_rollouts_at_rest_stop_at_rest_after():
    """126 floor rollouts (63 cells, K = 2) in a batch of 64: each stops at the first check from
    rest_after on (0.2 s, the second of four), so the two batches take 2 + 2 segments, not 4 + 4."""
    labeller = Labeller(ENV, CONFIG, NOISY)
    calls = counting_segments(labeller, CONFIG.max_free)
    labels = label_one(labeller, KEY, build())
    assert np.asarray(labels.probability[0]).sum() == 63
    checks_to_rest = round(CONFIG.rest_after / CONFIG.check_every)
    assert checks_to_rest == 2 and CONFIG.num_steps // CONFIG.segment_steps == 4
    assert len(calls) == 2 * checks_to_rest


def test_a_narrow_batch_streams_the_rollouts_to_the_same_labels(tower, tower_labels):
    """The tower's rollouts through 16 slots instead of 64: finished ones leave early, waiting ones take
    their slots mid-batch, the last few move to a batch of 4, and every verdict is the one the wide
    batch gave."""
    narrow = Labeller(ENV, dataclasses.replace(CONFIG, max_rollouts_per_call=16), NOISY)
    narrow.min_narrow_width = 4  # on a GPU the tail narrows to 256 slots at the least
    calls = counting_segments(narrow, CONFIG.max_free)
    refills, merge = [], narrow._merge
    narrow._merge = lambda flight, fresh, refill: refills.append(int(np.sum(refill))) or merge(flight, fresh, refill)
    narrowed, take = [], narrow._take
    narrow._take = lambda flight, index: narrowed.append(len(index)) or take(flight, index)
    labels = label_one(narrow, KEY, tower)
    assert any(0 < count < 16 for count in refills), refills  # some slots refilled while others ran on
    assert narrowed == [4], narrowed
    np.testing.assert_array_equal(np.asarray(labels.probability), np.asarray(tower_labels.probability))
    rollouts = int(np.asarray(labels.simulated).sum()) * CONFIG.num_draws
    whole_length = -(-rollouts // 16) * (CONFIG.num_steps // CONFIG.segment_steps)
    assert rollouts > 64 and len(calls) < 0.75 * whole_length, (len(calls), whole_length)


def test_a_rollout_in_segments_ends_where_one_whole_rollout_does(tower):
    """Segments carry position, velocity and the solver's warm start: four segments (the last one cut
    short at the settle time) end where `simulate` (the judge's single scan) does, toppling boxes too."""
    config = dataclasses.replace(CONFIG, settle_time=0.3, check_every=0.08)  # 75 steps: 20 + 20 + 20 + 15
    assert (config.num_steps, config.segment_steps) == (75, 20)
    cells = np.array([[0, 0], [6, 8], [3, 4], [2, 2]])  # centre past the tower's edge (2), inside it (2)
    noise = labeller_noise(KEY, 0, cells)
    scenes = []
    for (x, y), dx, dy, yaw in zip(cells, noise.dx[:, 0], noise.dy[:, 0], noise.yaw[:, 0]):
        resting = geometry.resting_height(tower.heightmap, jnp.asarray(BRICK_DIMS), ENV)[x, y]
        corner = jnp.asarray([x, y, resting])
        scenes.append(physics.local_scene(tower, corner, jnp.asarray(BRICK_DIMS), jnp.float32(BRICK_MASS),
                                          Noise(dx, dy, yaw), ENV, config))
    scenes = stack(scenes)
    whole = jax.jit(jax.vmap(lambda scene: physics.simulate(scene, config)))(scenes)
    zeros = jnp.zeros((len(cells), 6 * config.max_free))
    flight = physics.Flight(scenes, jax.vmap(physics._initial_qpos)(scenes), zeros, zeros,
                            jnp.zeros(len(cells), jnp.int32))
    advance = jax.jit(functools.partial(physics._advance, config=config))
    for _ in range(4):
        flight, checked = advance(flight)
    assert np.all(np.asarray(flight.steps) == 75) and np.all(np.asarray(checked.finished))
    position = np.asarray(flight.qpos).reshape(len(cells), -1, 7)[..., :3] / physics.INCH
    np.testing.assert_allclose(position, np.asarray(whole.position), atol=1e-3)
    np.testing.assert_array_equal(np.asarray(checked.stable), np.asarray(whole.stable))
    assert np.asarray(whole.stable).any() and not np.asarray(whole.stable).all()


def test_segment_and_rest_steps_round_to_whole_steps():
    assert (PhysicsConfig(settle_time=0.25).num_steps, PhysicsConfig(settle_time=0.25).segment_steps) == (62, 25)
    assert PhysicsConfig(timestep=0.005, rest_after=0.2).rest_steps == 40  # 0.2 / 0.005 in float is 39.99...
    assert PhysicsConfig(early_exit=False).segment_steps == PhysicsConfig().num_steps
    assert PhysicsConfig(check_every=5.0).segment_steps == PhysicsConfig().num_steps


def test_brick_centred_on_a_narrow_tower_is_stable_though_the_support_rule_rejects_it(tower):
    cell = (3, 4)  # brick on x 3..13, y 4..12: centre (8, 8), the tower's centre; 36 of 80 cells supported
    features = geometry.placement_features(tower.heightmap, jnp.asarray(BRICK_DIMS), ENV)
    assert int(features.resting_height[cell]) == 6
    assert int(features.support_count[cell]) == 36
    assert not bool(geometry.support_rule(features, jnp.asarray(BRICK_DIMS))[cell])
    assert quiet_verdicts(tower, BRICK_DIMS, BRICK_MASS, cell) == (True, True)


def test_brick_centred_past_the_tower_edge_falls(tower):
    cell = (8, 4)  # centre x = 13, 2 in past the tower edge at 11
    assert support_distance(tower.heightmap, BRICK_DIMS, cell) == pytest.approx(2.0)
    assert quiet_verdicts(tower, BRICK_DIMS, BRICK_MASS, cell) == (False, False)


def test_brick_bridging_two_towers_is_stable():
    bridge = bridge_scene()
    cell = (3, 3)  # brick on x 3..13 (4 in on each tower, centre 8 over the gap), y 3..11
    corner = jnp.asarray([cell[0], cell[1], 6])
    scene = physics.local_scene(
        bridge, corner, jnp.asarray(BRICK_DIMS), jnp.float32(BRICK_MASS), Noise(0.0, 0.0, 0.0), ENV, CONFIG
    )
    assert sorted(np.asarray(scene.free_index).tolist()) == [-1, 0, 1]  # the new box and both towers
    assert quiet_verdicts(bridge, BRICK_DIMS, BRICK_MASS, cell) == (True, True)


def test_heavy_box_on_the_overhang_of_a_balanced_light_box_topples_it():
    # Tower on x 2..8; a 0.5 kg brick on x 2..12 (centre 7: 1 in inside the tower edge at 8) stands.
    balanced = build((CUBE, 2, 3, TOWER_MASS), (BRICK, 2, 2, 0.5))
    overhang, over_tower = (6, 3), (2, 3)  # cube centre x = 9 (past the tower edge) or 5 (over it)
    corner = jnp.asarray([overhang[0], overhang[1], 12])
    scene = physics.local_scene(
        balanced, corner, jnp.asarray(CUBE_DIMS), jnp.float32(10.0), Noise(0.0, 0.0, 0.0), ENV, CONFIG
    )
    free = np.asarray(scene.free_index).tolist()
    assert 1 in free, f"the light brick (index 1) must be free, free_index={free}"
    assert np.asarray(scene.free_mass)[free.index(1)] == pytest.approx(0.5)
    # The cube lies fully on the brick: the heightmap rule sees nothing wrong.
    features = geometry.placement_features(balanced.heightmap, jnp.asarray(CUBE_DIMS), ENV)
    assert bool(geometry.support_rule(features, jnp.asarray(CUBE_DIMS))[overhang])
    # 10 kg on the overhang: the combined centre (x = 8.9) leaves the tower and the brick tips.
    assert quiet_verdicts(balanced, CUBE_DIMS, 10.0, overhang) == (False, False)
    # Controls: the same 10 kg over the tower, or 0.1 kg on the overhang (combined x = 7.3), stand.
    assert quiet_verdicts(balanced, CUBE_DIMS, 10.0, over_tower) == (True, True)
    assert quiet_verdicts(balanced, CUBE_DIMS, 0.1, overhang) == (True, True)


def test_a_box_past_its_support_flush_with_a_neighbour_stands_only_where_the_noise_sets_it_on_it():
    # Cube towers on x 0..5 and 10..15 (y 5..10); a cube on (4, 5) rests on the first by 2 in, its centre
    # x = 7 is 1 in past that tower's edge (x = 6), and its far side x = 10 is flush with the second tower.
    # Shifted 0.1 in towards it (the noise's 2 sigma), it rests on the second tower's edge too: it stands;
    # shifted away, it tips off the first. The support hull says it falls; the hull widened by the flush
    # neighbour (`ring_slack`, a mask input plane) is the whole footprint: the noise decides.
    flush = build((CUBE, 0, 5, TOWER_MASS), (CUBE, 10, 5, TOWER_MASS))
    cell = (4, 5)
    features = geometry.placement_features(flush.heightmap, jnp.asarray(CUBE_DIMS), ENV, with_ring=True)
    assert int(features.resting_height[cell]) == 6
    assert float(features.com_slack[cell]) == pytest.approx(-1.0)
    assert float(features.ring_slack[cell]) == pytest.approx(3.0)
    noise = Noise(np.array([[0.1, -0.1]]), np.zeros((1, 2)), np.zeros((1, 2)))
    np.testing.assert_array_equal(c_stable(flush, CUBE_DIMS, BRICK_MASS, [cell], noise), [[True, False]])
    np.testing.assert_array_equal(mjx_stable(flush, CUBE_DIMS, BRICK_MASS, [cell], noise), [[True, False]])


def test_a_box_past_its_support_tipping_into_a_wall_stands():
    # The same cube 1 in past its tower's edge, its far side x = 10 now against a wall 12 high (two cubes
    # stacked on x 10..15): turning about the tower's edge, its far side's top moves into the wall within
    # a degree, so it stands shifted towards the wall or 0.1 in away from it. Without the wall it falls.
    # `wall_slack` counts the wall (the side the box tips to faces it); `ring_slack` does not.
    walled = build((CUBE, 0, 5, TOWER_MASS), (CUBE, 10, 5, TOWER_MASS), (CUBE, 10, 5, TOWER_MASS))
    alone = build((CUBE, 0, 5, TOWER_MASS))
    cell = (4, 5)
    features = geometry.placement_features(walled.heightmap, jnp.asarray(CUBE_DIMS), ENV, with_ring=True, with_wall=True)
    assert int(walled.heightmap[10, 5]) == 12 and int(features.resting_height[cell]) == 6
    assert (float(features.com_slack[cell]), float(features.ring_slack[cell])) == pytest.approx((-1.0, -1.0))
    assert float(features.wall_slack[cell]) == pytest.approx(3.0)
    noise = Noise(np.array([[0.0, -0.1]]), np.zeros((1, 2)), np.zeros((1, 2)))
    np.testing.assert_array_equal(c_stable(walled, CUBE_DIMS, BRICK_MASS, [cell], noise), [[True, True]])
    np.testing.assert_array_equal(mjx_stable(walled, CUBE_DIMS, BRICK_MASS, [cell], noise), [[True, True]])
    np.testing.assert_array_equal(c_stable(alone, CUBE_DIMS, BRICK_MASS, [cell], noise), [[False, False]])


def test_a_wall_holds_a_box_past_its_support_only_as_far_as_friction_lets_it():
    # The cube 1 in past its tower's edge again, its far side x = 10 against a brick standing on end on
    # x 10..15 (y 3..10 or 3..12): 10 high, its top 4 in above the cube's base, or 8 high, 2 in above.
    # Held at height z, the tipping cube pushes the wall with m g e / z (its weight's moment about the
    # tower's edge, e = 1 in), and two frictions must resist that push: the tower's edge's, pushing the
    # cube back, and the wall's on what it stands on. `wall_friction` is e / z (1/4, 1/2); `wall_slack`
    # holds both. A wall of 200 kg does not move: at friction 0.3 the tower's edge holds 1/4 and not 1/2.
    # A wall of 2 kg at the default 0.5 slides instead: the push at 1/2 (1.5 kg of 3 kg x g) is more
    # than its floor's friction (0.5 x 2 kg x g), at 1/4 (0.75 kg) it is not.
    cell = (4, 5)
    grippy = dataclasses.replace(LONG_CONFIG, friction=0.3)
    noise = Noise(np.array([[0.0, -0.1]]), np.zeros((1, 2)), np.zeros((1, 2)))
    for orientation, top, friction, stands in ((5, 10, 0.25, True), (4, 8, 0.5, False)):
        for wall_mass, config in ((200.0, grippy), (TOWER_MASS, LONG_CONFIG)):
            walled = build((CUBE, 0, 5, TOWER_MASS), (BRICK, 10, 3, wall_mass, orientation))
            assert int(walled.heightmap[10, 5]) == top
            features = geometry.placement_features(walled.heightmap, jnp.asarray(CUBE_DIMS), ENV, with_wall=True,
                                                   with_friction=True)
            assert float(features.wall_slack[cell]) == pytest.approx(3.0)
            assert float(features.wall_friction[cell]) == pytest.approx(friction)
            expected = [[stands, stands]]
            np.testing.assert_array_equal(c_stable(walled, CUBE_DIMS, BRICK_MASS, [cell], noise, config), expected)
            np.testing.assert_array_equal(mjx_stable(walled, CUBE_DIMS, BRICK_MASS, [cell], noise, config), expected)


# -- labels ----------------------------------------------------------------------------------------


def test_labels_match_the_c_reference_under_the_same_draws(labeller, tower, tower_labels):
    # One pair a call: a batch of another size would compile the labeller again (tens of seconds).
    scenes = {"tower": tower, "bridge": bridge_scene(), "step": step_scene()}
    compared, on_edge = 0, 0
    for name, scene in scenes.items():
        labels = tower_labels if name == "tower" else label_one(labeller, KEY, scene)
        cells = np.argwhere(np.asarray(labels.simulated[0]))
        reference = c_stable(scene, BRICK_DIMS, BRICK_MASS, cells, labeller_noise(KEY, 0, cells), CONFIG)
        in_mjx = np.asarray(labels.probability[0])[cells[:, 0], cells[:, 1]]
        clear = ~knife_edge(scene.heightmap, BRICK_DIMS, cells)
        mismatch = cells[clear & (in_mjx != reference.mean(axis=1))]
        assert len(mismatch) == 0, f"{name}: MJX and C disagree off the knife edge at {mismatch.tolist()}"
        compared += clear.sum()
        on_edge += (~clear).sum()
        assert 0 < reference[clear].mean() < 1, "each scene needs stable and unstable cells off the edge"
    assert compared >= 100 and on_edge >= 10


@pytest.fixture(scope="module")
def warp_labeller() -> Labeller:
    return Labeller(ENV, dataclasses.replace(CONFIG, mjx_impl="warp"), NOISY)


def test_warp_labels_match_the_c_reference_under_the_same_draws(warp_labeller, tower, tower_labels):
    # MuJoCo Warp (on the CPU here) on the labeller's scenes: the same cells, and C's verdicts off the knife edge.
    labels = label_one(warp_labeller, KEY, tower)
    np.testing.assert_array_equal(np.asarray(labels.simulated), np.asarray(tower_labels.simulated))
    cells = np.argwhere(np.asarray(labels.simulated[0]))
    reference = c_stable(tower, BRICK_DIMS, BRICK_MASS, cells, labeller_noise(KEY, 0, cells), CONFIG)
    in_warp = np.asarray(labels.probability[0])[cells[:, 0], cells[:, 1]]
    in_jax = np.asarray(tower_labels.probability[0])[cells[:, 0], cells[:, 1]]
    clear = ~knife_edge(tower.heightmap, BRICK_DIMS, cells)
    mismatch = cells[clear & (in_warp != reference.mean(axis=1))]
    assert len(mismatch) == 0, f"MuJoCo Warp and C disagree off the knife edge at {mismatch.tolist()}"
    assert clear.sum() >= 30 and 0 < reference[clear].mean() < 1
    np.testing.assert_array_equal(in_warp[clear], in_jax[clear])


def test_warp_parks_idle_slots_without_changing_a_verdict(warp_labeller, tower, tower_labels, monkeypatch):
    # 24 cells x K = 2 in a batch of 64 slots: 16 padding slots from the start, and finished rollouts
    # with none waiting after. Parked (the default) or simulated on, the verdicts are the same.
    cells = np.argwhere(np.asarray(tower_labels.simulated[0]))[:24]
    assert len(cells) == 24
    args = (KEY, stack([tower]), jnp.asarray([BRICK_DIMS]), jnp.asarray([BRICK_MASS], jnp.float32),
            np.zeros(len(cells), np.int32), (cells[:, 0] * ENV.pallet_width + cells[:, 1]).astype(np.int32))
    idle_counts, park = [], warp_labeller._park
    monkeypatch.setattr(warp_labeller, "_park", lambda flight, idle: idle_counts.append(int(np.sum(idle))) or park(flight, idle))
    parked = warp_labeller.rollout_cells(*args)
    assert idle_counts and idle_counts[0] == 64 - 48 and max(idle_counts) > 16  # padding, then finished slots
    monkeypatch.setattr(warp_labeller, "park_idle_slots", False)
    idle_counts.clear()
    np.testing.assert_array_equal(warp_labeller.rollout_cells(*args), parked)
    assert not idle_counts
    assert 0 < parked.mean() < 1


def test_warp_parked_slots_fall_free_through_the_longest_segment(tower):
    # A parked slot touches nothing however long the segment PhysicsConfig allows (5 s): its boxes fall
    # freely from rest, far over the floor at the end, and the segment overflows no buffer.
    config = dataclasses.replace(CONFIG, mjx_impl="warp", settle_time=5.0, check_every=5.0, early_exit=False,
                                 max_free=2, max_static=2, free_tiers=())
    scene = physics.local_scene(tower, jnp.asarray([3, 4, 6]), jnp.asarray(BRICK_DIMS), jnp.float32(BRICK_MASS),
                                Noise(0.0, 0.0, 0.0), ENV, config)
    zeros = jnp.zeros((2, 6 * config.max_free))
    flight = physics.Flight(stack([scene, scene]), jnp.stack([physics._initial_qpos(scene)] * 2), zeros, zeros,
                            jnp.zeros(2, jnp.int32))
    parked = physics._parked(flight)
    flight, checked = jax.jit(functools.partial(physics._advance, config=config))(parked)
    seconds = config.segment_steps * config.timestep
    assert seconds == pytest.approx(5.0)
    qpos, qvel = np.asarray(flight.qpos).reshape(2, -1, 7), np.asarray(flight.qvel).reshape(2, -1, 6)
    start = np.asarray(parked.qpos).reshape(2, -1, 7)
    np.testing.assert_allclose(qpos[..., :2], start[..., :2], atol=1e-6)  # no push sideways: no contact
    np.testing.assert_allclose(qvel[..., 2], -9.81 * seconds, rtol=1e-3)  # free fall, never caught
    np.testing.assert_allclose(qvel[..., [0, 1, 3, 4, 5]], 0.0, atol=1e-6)
    assert np.all(qpos[..., 2] / physics.INCH > 500) and not np.asarray(checked.overflow).any()


def test_warp_buffers_that_overflow_raise(tower):
    # One contact a body cannot hold a brick on a tower (4 corners on the tower): the labeller says so.
    config = dataclasses.replace(CONFIG, mjx_impl="warp", contacts_per_free_body=1)
    with pytest.raises(RuntimeError, match="overflowed.*contacts_per_free_body=1"):
        label_one(Labeller(ENV, config, NOISY), KEY, tower)


def test_warp_is_refused_where_it_cannot_run(tower):
    config = dataclasses.replace(CONFIG, mjx_impl="warp")
    with pytest.raises(ValueError, match="PhysicsJudge runs PhysicsConfig.mjx_impl='jax'"):
        PhysicsJudge(ENV, config)
    scene = physics.local_scene(tower, jnp.asarray([3, 4, 6]), jnp.asarray(BRICK_DIMS), jnp.float32(BRICK_MASS),
                                Noise(0.0, 0.0, 0.0), ENV, config)
    with pytest.raises(ValueError, match="simulate .* run mjx_impl='jax'"):
        physics.simulate(scene, config)
    with pytest.raises(ValueError, match="PhysicsConfig.contacts_per_free_body must be in 1..1024 with mjx_impl='warp'"):
        dataclasses.replace(config, contacts_per_free_body=0)
    assert physics.parse_physics_settings(["mjx_impl=warp"]) == {"mjx_impl": "warp"}
    with pytest.raises(ValueError, match="PhysicsConfig.mjx_impl must be one of"):
        physics.parse_physics_settings(["mjx_impl=cuda"])


def test_c_on_the_labellers_own_scenes_gives_its_rollouts_verdicts(labeller, tower, tower_labels):
    # C MuJoCo on the very scenes MJX rolls out (the same free carriers, the statics fixed, the same
    # draws): the two engines alone, without what the local scene leaves out.
    cells = np.argwhere(np.asarray(tower_labels.simulated[0]))
    flat = jnp.asarray(cells[:, 0] * ENV.pallet_width + cells[:, 1], jnp.int32)
    pair = jnp.zeros(len(cells), jnp.int32)
    states, dims, masses = stack([tower]), jnp.asarray([BRICK_DIMS]), jnp.asarray([BRICK_MASS], jnp.float32)
    in_mjx = labeller.rollout_cells(KEY, states, dims, masses, np.asarray(pair), np.asarray(flat))
    np.testing.assert_array_equal(in_mjx.mean(axis=1), np.asarray(tower_labels.probability[0])[cells[:, 0], cells[:, 1]])
    scenes = physics.drawn_scenes(KEY, states, dims, masses, pair, flat, ENV, CONFIG, NOISY)
    noise = labeller_noise(KEY, 0, cells)
    new_box = np.asarray(scenes.free_position)[:, :, 0]  # (M, K, 3) in: the new box's centre per draw
    np.testing.assert_allclose(new_box[..., 0], cells[:, :1] + BRICK_DIMS[0] / 2 + noise.dx, atol=1e-5)
    np.testing.assert_allclose(new_box[..., 1], cells[:, 1:] + BRICK_DIMS[1] / 2 + noise.dy, atol=1e-5)
    rows = jax.tree.map(lambda leaf: np.asarray(leaf).reshape((-1,) + leaf.shape[2:]), scenes)
    in_c = physics.local_reference_stability(rows, CONFIG).reshape(in_mjx.shape)
    clear = ~knife_edge(tower.heightmap, BRICK_DIMS, cells)
    np.testing.assert_array_equal(in_c[clear], in_mjx[clear])
    assert 0 < in_c[clear].mean() < 1, "the scene needs stable and unstable cells off the edge"


def test_c_early_exit_stops_settled_rollouts_with_the_whole_lengths_verdicts(labeller, tower, tower_labels, monkeypatch):
    # The MJX labeller's rule in C (CLabeller's rollouts): a toppling brick stops at the first check
    # past a threshold, a resting one at the first check from rest_after on; off the knife edge the
    # verdicts are the whole-length ones. The references run whole length.
    cells = np.argwhere(np.asarray(tower_labels.simulated[0]))
    flat = jnp.asarray(cells[:, 0] * ENV.pallet_width + cells[:, 1], jnp.int32)
    states, dims, masses = stack([tower]), jnp.asarray([BRICK_DIMS]), jnp.asarray([BRICK_MASS], jnp.float32)
    scenes = physics.drawn_scenes(KEY, states, dims, masses, jnp.zeros(len(cells), jnp.int32), flat, ENV, CONFIG, NOISY)
    rows = jax.tree.map(lambda leaf: np.asarray(leaf).reshape((-1,) + leaf.shape[2:]), scenes)
    whole, whole_steps = physics._local_reference(rows, CONFIG, early_exit=False)
    early, early_steps = physics._local_reference(rows, CONFIG, early_exit=True)
    np.testing.assert_array_equal(whole, physics.local_reference_stability(rows, CONFIG))  # whole by default
    assert np.all(whole_steps == CONFIG.num_steps)
    clear = np.repeat(~knife_edge(tower.heightmap, BRICK_DIMS, cells), CONFIG.num_draws)
    np.testing.assert_array_equal(early[clear], whole[clear])
    segment, checks = CONFIG.segment_steps, np.arange(1, CONFIG.num_steps // CONFIG.segment_steps + 1)
    assert set(early_steps.tolist()) <= set((segment * checks).tolist()) | {CONFIG.num_steps}
    stopped = early_steps < CONFIG.num_steps
    assert np.any(stopped & ~early) and np.any(stopped & early), "both verdicts stop early on this scene"
    assert np.all(early_steps[stopped & early] >= CONFIG.rest_steps)  # no rest verdict before rest_after
    assert early_steps.sum() < 0.8 * whole_steps.sum()
    # The switch off: whole length whatever the caller asks.
    off = dataclasses.replace(CONFIG, early_exit=False)
    np.testing.assert_array_equal(physics._local_reference(rows, off, early_exit=True)[1], whole_steps)
    # Checks that do not divide the settle time: 38 steps apart, the last segment cut at 100.
    ragged = dataclasses.replace(CONFIG, check_every=0.15)
    stops, stop_steps = physics._local_reference(rows, ragged, early_exit=True)
    assert set(stop_steps.tolist()) <= {38, 76, 100} and np.any(stop_steps < 100)
    np.testing.assert_array_equal(stops[clear], whole[clear])
    # CLabeller's pool tasks ask for the early exit.
    asked = []
    real = physics.local_reference_stability
    monkeypatch.setattr(physics, "local_reference_stability",
                        lambda scenes, config, early_exit=False: asked.append(early_exit) or real(scenes, config, early_exit))
    physics.CLabeller(ENV, CONFIG, NOISY, workers=1).rollout_cells(KEY, states, dims, masses, np.zeros(2, np.int32),
                                                                   np.asarray(flat[:2]))
    assert asked and all(asked)


def test_c_labeller_labels_as_the_mjx_labeller_does_on_its_draws(tower, tower_labels):
    # physics.CLabeller: the same plan, scenes, draws and early-exit rule, C MuJoCo in a process pool,
    # so only the knife edge may differ.
    c_labeller = physics.CLabeller(ENV, CONFIG, NOISY, workers=2)
    c_labels = label_one(c_labeller, KEY, tower)
    np.testing.assert_array_equal(np.asarray(c_labels.simulated), np.asarray(tower_labels.simulated))
    assert c_labels.num_draws == CONFIG.num_draws
    cells = np.argwhere(np.asarray(tower_labels.simulated[0]))
    in_c, in_mjx = (np.asarray(l.probability[0])[cells[:, 0], cells[:, 1]] for l in (c_labels, tower_labels))
    clear = ~knife_edge(tower.heightmap, BRICK_DIMS, cells)
    mismatch = cells[clear & (in_c != in_mjx)]
    assert len(mismatch) == 0, f"C and MJX labellers disagree off the knife edge at {mismatch.tolist()}"
    assert 0 < in_c[clear].mean() < 1 and clear.sum() >= 30
    np.testing.assert_array_equal(np.asarray(c_labels.hard), np.asarray(c_labels.probability) >= CONFIG.hard_threshold)
    # One process or two: the same labels (each rollout's draw is fixed by key, pair and cell).
    alone = label_one(physics.CLabeller(ENV, CONFIG, NOISY, workers=1), KEY, tower)
    np.testing.assert_array_equal(np.asarray(alone.probability), np.asarray(c_labels.probability))
    # Three pairs (padded to four for the plan): pair 0 draws as alone; pair 2, the same scene, its own
    # draws, so it differs on the knife edge only.
    with physics.CLabeller(ENV, CONFIG, NOISY, workers=2) as c_labeller:
        three = c_labeller.label(KEY, stack([tower, bridge_scene(), tower]), jnp.asarray([BRICK_DIMS] * 3),
                                 jnp.asarray([BRICK_MASS] * 3))
        # Leaving the block drops work still queued (as after an error or interrupt mid-call) rather
        # than waiting for it: a task that would never end holds nothing up (the test timeout would).
        c_labeller._pool.apply_async(time.sleep, (10**6,))
    np.testing.assert_array_equal(np.asarray(three.probability[0]), np.asarray(c_labels.probability[0]))
    third = np.asarray(three.probability[2])[cells[:, 0], cells[:, 1]]
    np.testing.assert_array_equal(third[clear], in_c[clear])
    with pytest.raises(ValueError, match="workers must be an integer in 1..1024"):
        physics.CLabeller(ENV, CONFIG, NOISY, workers=0)


def test_c_labeller_routes_cells_to_scene_sizes_and_labels_as_one_size_does():
    """As the MJX labeller's tiers (test_scene_tiers_label_as_one_scene_size_does): each cell in the
    smallest scene that holds its free boxes, with the labels of the full-size scene."""
    tower = build((CUBE, 5, 5, TOWER_MASS))
    states = jax.tree.map(lambda leaf: jnp.asarray(leaf)[None], tower)
    dims, masses = jnp.asarray([[4, 4, 4]]), jnp.asarray([BRICK_MASS])
    one_size = PhysicsConfig(max_free=2, max_static=1, settle_time=0.3, num_draws=1, skip_floor=False,
                             free_tiers=(), free_neighbours=False)
    tiered = dataclasses.replace(one_size, free_tiers=(1,))
    cells = np.array([[0, 0], [12, 0], [6, 6], [2, 6], [4, 6]])  # floor, floor, on the tower, overhangs
    pair, flat = np.zeros(len(cells), np.int32), cells[:, 0] * ENV.pallet_width + cells[:, 1]
    labeller = physics.CLabeller(ENV, tiered, QUIET, workers=1)
    needed = np.asarray(labeller._free_needed(states, dims, jnp.asarray(pair), jnp.asarray(flat)))
    assert set(needed.tolist()) == {1, 2}, needed  # both scene sizes are used
    expected = physics.CLabeller(ENV, one_size, QUIET, workers=1).rollout_cells(KEY, states, dims, masses, pair, flat)
    np.testing.assert_array_equal(labeller.rollout_cells(KEY, states, dims, masses, pair, flat), expected)
    assert expected.any() and not expected.all()


def test_same_key_same_labels_and_other_keys_other_draws(labeller, tower, tower_labels):
    again = label_one(labeller, KEY, tower)
    for field in ("probability", "hard", "simulated"):
        np.testing.assert_array_equal(np.asarray(getattr(again, field)), np.asarray(getattr(tower_labels, field)))
    other_key = jax.random.PRNGKey(8)
    cells = np.argwhere(np.asarray(tower_labels.simulated[0]))
    assert not np.allclose(labeller_noise(KEY, 0, cells).dx, labeller_noise(other_key, 0, cells).dx)
    other = label_one(labeller, other_key, tower)
    edge = knife_edge(tower.heightmap, BRICK_DIMS, cells)
    first, second = (np.asarray(l.probability[0])[cells[:, 0], cells[:, 1]] for l in (tower_labels, other))
    # The noise decides the knife edge: other draws give other labels there, and only there.
    assert np.any(first[edge] != second[edge])
    np.testing.assert_array_equal(first[~edge], second[~edge])


def test_doubling_the_settle_time_keeps_labels_off_the_knife_edge(tower, tower_labels):
    cells = np.argwhere(np.asarray(tower_labels.simulated[0]))
    longer = mjx_stable(tower, BRICK_DIMS, BRICK_MASS, cells, labeller_noise(KEY, 0, cells), LONG_CONFIG)
    shorter = np.asarray(tower_labels.probability[0])[cells[:, 0], cells[:, 1]]
    clear = ~knife_edge(tower.heightmap, BRICK_DIMS, cells)
    assert 0 < shorter[clear].mean() < 1
    mismatch = cells[clear & (longer.mean(axis=1) != shorter)]
    assert len(mismatch) == 0, f"settle {CONFIG.settle_time} s and {LONG_CONFIG.settle_time} s disagree at {mismatch.tolist()}"


def test_a_box_balanced_on_an_edge_keeps_its_label_when_the_default_settle_time_doubles(tower):
    # The brick's centre exactly over the tower's edge (corner (6, 4): x 6..15, the tower's top ends at
    # x = 11, the brick's centre x = 11), pushed along x by the given offsets. It stays only when pushed
    # well onto the tower: the contacts' give puts the edge it tips over about 0.01 in inside the
    # tower's. Pushed 0.005 in onto the tower it still falls, slowly: past 5 deg between 0.5 s and
    # 0.6 s. C MuJoCo, every box free, the physics defaults otherwise.
    cell = (6, 4)
    assert abs(support_distance(tower.heightmap, BRICK_DIMS, cell)) < 1e-9
    pushes = np.array([[-0.05, -0.02, -0.005, 0.02, 0.05]], np.float32)  # in, along x (+ toward the overhang)
    noise = Noise(pushes, np.zeros_like(pushes), np.zeros_like(pushes))
    default = PhysicsConfig(num_draws=pushes.shape[1])
    verdicts = {time_s: c_stable(tower, BRICK_DIMS, BRICK_MASS, [cell], noise,
                                 dataclasses.replace(default, settle_time=time_s))[0]
                for time_s in (0.5, default.settle_time, 2 * default.settle_time)}
    np.testing.assert_array_equal(verdicts[default.settle_time], [True, True, False, False, False])
    np.testing.assert_array_equal(verdicts[2 * default.settle_time], verdicts[default.settle_time])
    # At the old default, 0.5 s, the slow one is still turning: labelled stable though it falls
    # (README, "The settle time").
    np.testing.assert_array_equal(verdicts[0.5], [True, True, True, False, False])


def plan_one(state, dims, config=SHORTCUTS) -> physics.CellPlan:
    plan = jax.jit(physics.plan_cells, static_argnums=(2, 3))(state, jnp.asarray(dims, jnp.int32), ENV, config)
    return jax.tree.map(np.asarray, plan)


def square_inside_numpy(heightmap, dims, cell, margin) -> bool:
    """Whether the square of half-size `margin` around the box centre lies in the convex hull of the
    supported footprint cells (scipy's hull of their corners)."""
    heightmap = np.asarray(heightmap)
    x, y = cell
    window = heightmap[x : x + int(dims[0]), y : y + int(dims[1])]
    rows, columns = np.nonzero(window == window.max())
    points = np.concatenate([np.stack([rows + a, columns + b], -1) for a in (0, 1) for b in (0, 1)])
    centre = np.array([dims[0] / 2.0, dims[1] / 2.0])
    square = centre + margin * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
    if len(np.unique(points[:, 0])) < 2 or len(np.unique(points[:, 1])) < 2:
        return False
    hull = ConvexHull(points)
    return bool(np.all(square @ hull.equations[:, :2].T + hull.equations[:, 2] <= 1e-6))


def surroundings_numpy(heightmap, dims, cell, ring):
    """(ring_max, lower_max, reach_slack) of one corner cell, by brute force (see physics._surroundings)."""
    heightmap = np.asarray(heightmap)
    x, y = cell
    length, width = int(dims[0]), int(dims[1])
    resting = heightmap[x : x + length, y : y + width].max()
    padded = np.pad(heightmap, ring + 12)  # the floor (0) beyond the pallet
    window = padded[x + 12 : x + 12 + length + 2 * ring, y + 12 : y + 12 + width + 2 * ring]
    inside = np.zeros(window.shape, bool)
    inside[ring : ring + length, ring : ring + width] = True
    ring_max = int(window[~inside].max()) if ring else 0
    lower = window[window < resting]
    lower_max = int(lower.max()) if lower.size else -1
    rows, columns = np.nonzero(window == resting)
    centre = np.array([length / 2.0 + ring, width / 2.0 + ring])
    slack = np.inf
    for a, b in geometry.HULL_DIRECTIONS:
        reach = np.max(a * (rows + 0.5) + b * (columns + 0.5)) + 0.5 * (abs(a) + abs(b))
        slack = min(slack, (reach - (a * centre[0] + b * centre[1])) / np.hypot(a, b))
    return ring_max, lower_max, slack


@pytest.mark.parametrize("seed", [0, 1])
def test_surroundings_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    heightmap = jnp.asarray(rng.choice([0, 4, 6, 10, 12], size=(ENV.pallet_length, ENV.pallet_width)), jnp.int32)
    for dims, ring in (((10, 8, 6), 1), ((6, 6, 6), 2), ((4, 4, 4), 0)):
        dims = np.asarray(dims)
        resting = geometry.resting_height(heightmap, jnp.asarray(dims), ENV)
        margin = jnp.asarray(rng.choice([0.0, 0.5, 0.75, 1.5], size=resting.shape), jnp.float32)
        around = jax.tree.map(np.asarray, physics._surroundings(heightmap, jnp.asarray(dims), resting, ring, margin, ENV))
        inside_count = 0
        for cell in np.argwhere(feasible_cells(dims))[::5]:
            ring_max, lower_max, slack = surroundings_numpy(heightmap, dims, cell, ring)
            assert around.ring_max[tuple(cell)] == ring_max, (dims, ring, cell)
            assert around.lower_max[tuple(cell)] == lower_max, (dims, ring, cell)
            assert around.reach_slack[tuple(cell)] == pytest.approx(slack, abs=1e-4), (dims, ring, cell)
            # The quadrant test is sufficient, not necessary: never inside where the hull says outside.
            inside = bool(around.square_inside[tuple(cell)])
            assert not inside or square_inside_numpy(heightmap, dims, cell, float(margin[tuple(cell)])), (dims, cell)
            inside_count += inside
        assert inside_count > 0


def test_floor_cells_are_decided_unless_a_taller_box_is_within_the_ring():
    # Two cubes stacked on x, y 10..16 (top 12 in); the brick stood on its end (10 in tall): every
    # cell on the tower is over the height limit, every other cell is on the floor.
    tall = build((CUBE, 10, 10, TOWER_MASS), (CUBE, 10, 10, TOWER_MASS))
    dims = np.array([8, 6, 10])
    plan = plan_one(tall, dims)
    heightmap = np.asarray(tall.heightmap)
    on_pallet = feasible_cells(dims)
    resting = np.zeros_like(heightmap)
    near_wall = np.zeros_like(heightmap, bool)
    padded = np.pad(heightmap, 1)
    for x, y in np.argwhere(on_pallet):
        resting[x, y] = heightmap[x : x + dims[0], y : y + dims[1]].max()
        near_wall[x, y] = padded[x : x + dims[0] + 2, y : y + dims[1] + 2].max() > resting[x, y]
    floor = on_pallet & (resting == 0)
    over_limit = on_pallet & (resting + dims[2] > ENV.height_limit)
    assert np.all(floor | over_limit | ~on_pallet)
    assert (floor & near_wall).any() and (floor & ~near_wall).any() and over_limit.any()
    np.testing.assert_array_equal(plan.simulate, floor & near_wall)  # a turned box may push the tower
    np.testing.assert_array_equal(plan.decided, (floor & ~near_wall).astype(np.float32))
    # With every shortcut off, every feasible cell is simulated.
    np.testing.assert_array_equal(plan_one(tall, dims, CONFIG).simulate, floor)


def test_toppling_cells_are_decided_unstable_and_the_c_reference_agrees(tower):
    plan = plan_one(tower, CUBE_DIMS)
    heightmap = np.asarray(tower.heightmap)
    on_tower = feasible_cells(CUBE_DIMS) & (plan.resting_height == 6)
    toppling = on_tower & ~plan.simulate & (plan.decided == 0)
    # A cube on the cube tower, 1 to 5 in of overhang (a brick on the 16 in pallet overhangs at most 1 in).
    assert toppling.sum() >= 10
    for cell in np.argwhere(on_tower):
        _, _, slack = surroundings_numpy(heightmap, CUBE_DIMS, cell, 0)  # < 0: centre outside the support
        _, _, reach_slack = surroundings_numpy(heightmap, CUBE_DIMS, cell, SHORTCUTS.decide_ring)
        # Decided exactly where the centre is more than the margin outside the support polygon, and
        # outside that of the tower cells a turned box could reach (the floor, 6 in down, catches nothing).
        expected = slack < -SHORTCUTS.decide_margin and reach_slack < -SHORTCUTS.decide_margin
        assert not expected or support_distance(heightmap, CUBE_DIMS, cell) > 0
        assert bool(toppling[tuple(cell)]) == expected, (cell, slack, reach_slack)
    cells = np.argwhere(toppling)[::3]
    reference = c_stable(tower, CUBE_DIMS, BRICK_MASS, cells, labeller_noise(KEY, 0, cells), CONFIG)
    assert not reference.any(), f"the reference kept boxes standing at {cells[reference.any(1)].tolist()}"


def test_a_ledge_within_the_catch_drop_keeps_a_toppling_cell_simulated():
    # Heightmaps set by hand (the toppling shortcut reads only the heightmap): a 6 in block on
    # x 0..5 and beside it, on x 5..16, a ledge 1 in or 4 in lower.
    empty = build()
    dims = np.array([10, 8, 6])
    cell = (2, 4)  # brick on x 2..12: 3 in on the block, centre x = 7, 2 in past its edge
    decided = {}
    for ledge in (5, 2):
        heightmap = np.zeros((ENV.pallet_length, ENV.pallet_width), np.int32)
        heightmap[0:5, :] = 6
        heightmap[5:, :] = ledge
        plan = plan_one(empty.replace(heightmap=jnp.asarray(heightmap)), dims)
        assert plan.resting_height[cell] == 6 and support_distance(heightmap, dims, cell) == pytest.approx(2.0)
        decided[ledge] = not plan.simulate[cell]
    catch = np.hypot(10, 8) * np.tan(np.deg2rad(1.5 * SHORTCUTS.turn_threshold))  # 1.7 in
    assert 1 < catch < 4
    assert decided == {5: False, 2: True}  # 1 in down it is caught within the turn threshold; 4 in down it falls


def test_brick_centred_on_a_solid_tower_is_decided_stable_and_the_c_reference_agrees(tower):
    plan = plan_one(tower, BRICK_DIMS)
    cell = (3, 4)  # centre (8, 8) on the tower's centre: 3 in inside every edge
    assert not plan.simulate[cell] and plan.decided[cell] == 1.0
    on_tower = feasible_cells(BRICK_DIMS) & (plan.resting_height == 6)
    stable = on_tower & ~plan.simulate & (plan.decided == 1)
    for x, y in np.argwhere(on_tower):
        expected = square_inside_numpy(tower.heightmap, BRICK_DIMS, (x, y), SHORTCUTS.decide_margin)
        assert bool(stable[x, y]) == expected, (x, y)
    cells = np.argwhere(stable)
    reference = c_stable(tower, BRICK_DIMS, BRICK_MASS, cells, labeller_noise(KEY, 0, cells), CONFIG)
    assert reference.all()
    # A light brick on the tower: the cube under a heavy box is not solid, so the shortcut is off.
    balanced = build((CUBE, 2, 3, TOWER_MASS), (BRICK, 2, 2, 0.5))
    plan = plan_one(balanced, CUBE_DIMS)
    assert plan.simulate[6, 3] and plan.simulate[2, 3]  # on the brick's overhang, and over the tower


def test_cell_conditions_sort_every_simulated_cell_into_one_kind_and_the_toppling_overhang_is_inside_nonsolid():
    """`physics.cell_conditions` gives what `plan_cells` decides by, and `shortcut_headroom.py`'s kinds
    split the cells, with the shortcuts on or off: a shortcut for carriers that are not solid would
    need the carriers' statics, since the heavy cube on the balanced brick's overhang (which topples
    it, the test above) has its centre well inside its support and no wall."""
    script = load_experiment("shortcut_headroom")
    statics = dataclasses.replace(CONFIG, skip_toppling=True)  # as the script computes them

    @functools.partial(jax.jit, static_argnums=2)
    def sorted_cells(state, dims, config):
        conditions = physics.cell_conditions(state, dims, ENV, statics)
        return physics.plan_cells(state, dims, ENV, config), conditions, physics.plan_from_conditions(conditions, config)

    balanced = build((CUBE, 2, 3, TOWER_MASS), (BRICK, 2, 2, 0.5))
    for config in (SHORTCUTS, CONFIG):  # every shortcut on, every one off
        for state in (balanced, tower_scene(), step_scene()):
            plan, conditions, derived = jax.tree.map(np.asarray, sorted_cells(state, jnp.asarray(CUBE_DIMS), config))
            chex.assert_trees_all_equal(derived, plan)  # the shared statics give plan_cells's own plan
            np.testing.assert_array_equal(conditions.resting_height, plan.resting_height)
            kinds = script.kinds_of(conditions)
            np.testing.assert_array_equal(sum(mask.astype(int) for mask in kinds.values()), 1)  # one kind a cell
            if config is CONFIG:  # nothing decided: every feasible cell simulated
                np.testing.assert_array_equal(plan.simulate, conditions.feasible)
            else:  # what the shortcuts decide are the kinds without a reason to simulate
                decided = kinds["floor_clear"] | kinds["inside_solid"] | kinds["outside_clear"]
                np.testing.assert_array_equal(plan.simulate, conditions.feasible & ~decided)
            if state is balanced:
                overhang, over_tower = (6, 3), (2, 3)  # the cube toppling the brick, and standing over the tower
                assert kinds["inside_nonsolid"][overhang] and kinds["inside_nonsolid"][over_tower]


@pytest.mark.parametrize(
    "field, value",
    [
        ("timestep", 0.0),
        ("settle_time", 10.0),
        ("solver_iterations", 0),
        ("friction", -0.1),
        ("max_free", 0),
        ("max_static", -1),
        ("move_threshold", -1.0),
        ("num_draws", 0),
        ("hard_threshold", 1.5),
        ("max_rollouts_per_call", 0),
        ("max_free", 2.5),
        ("num_draws", "4"),
        ("max_free", True),
        ("free_tiers", (9,)),
        ("check_every", 0.0),
        ("rest_speed", -1.0),
        ("early_exit", 1),
        ("mjx_impl", "cuda"),
    ],
)
def test_bad_physics_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"PhysicsConfig.{field}"):
        PhysicsConfig(**{field: value})


# -- the environment's physics judge --------------------------------------------------------------


@pytest.fixture(scope="module")
def physics_env():
    env = Palletization(ENV, stability=PhysicsJudge(ENV, CONFIG, NOISY))
    step = jax.jit(chex.assert_max_traces(env.step, n=1))
    start = queue_state(env, [CUBE, BRICK, BRICK], [TOWER_MASS, BRICK_MASS, BRICK_MASS])
    first, timestep = step(start, action(5, 5))  # the tower, on the floor: simulated too
    assert bool(timestep.placed_ok) and float(timestep.reward) > 0
    return env, step, first


def test_physics_judge_writes_settled_poses_back(physics_env):
    _, step, first = physics_env
    tower_nominal = np.array([8.0, 8.0, 3.0])
    tower_first = np.asarray(first.placed_position[0])
    assert np.linalg.norm(tower_first - tower_nominal) < CONFIG.move_threshold
    assert not np.array_equal(tower_first, tower_nominal)

    second, timestep = step(first, action(3, 4))  # the brick centred on the tower
    assert bool(timestep.placed_ok) and not bool(timestep.done)
    assert float(timestep.reward) == pytest.approx(10 * 8 * 6 / ENV.max_volume)
    assert int(second.num_placed) == 2
    brick = np.asarray(second.placed_position[1])
    brick_nominal = np.array([8.0, 8.0, 9.0])
    assert np.linalg.norm(brick - brick_nominal) < CONFIG.move_threshold
    assert not np.array_equal(brick, brick_nominal)  # noise and settling moved it a little
    assert not np.allclose(np.asarray(second.placed_quaternion[1]), [1.0, 0.0, 0.0, 0.0], atol=1e-6)
    # The carrier's pose was updated by the second rollout, and stayed close to where it was.
    tower_second = np.asarray(second.placed_position[0])
    assert not np.array_equal(tower_second, tower_first)
    assert np.linalg.norm(tower_second - tower_nominal) < CONFIG.move_threshold
    np.testing.assert_allclose(np.linalg.norm(np.asarray(second.placed_quaternion[:2]), axis=-1), 1.0, atol=1e-5)
    # Slots not simulated keep their poses.
    np.testing.assert_array_equal(np.asarray(second.placed_position[2:]), np.asarray(first.placed_position[2:]))


def test_physics_judge_writes_a_freed_neighbours_pose_back():
    """A cube set on the floor flush against a cube tower's side: with `free_neighbours` (the default)
    the tower is freed in the judge's scene, the noisy placement shoves it, and its settled pose is
    written back; carriers only, it is a static wall and keeps the pose it had."""
    poses = {}
    for free_neighbours in (True, False):
        config = dataclasses.replace(CONFIG, free_neighbours=free_neighbours)
        env = Palletization(ENV, stability=PhysicsJudge(ENV, config, NOISY))
        step = jax.jit(env.step)
        first, _ = step(queue_state(env, [CUBE, CUBE], [TOWER_MASS, TOWER_MASS]), action(0, 0))
        second, timestep = step(first, action(6, 0))  # on the floor, touching the first cube's side
        assert bool(timestep.placed_ok) and int(second.num_placed) == 2
        poses[free_neighbours] = np.asarray(first.placed_position[0]), np.asarray(second.placed_position[0])
    before, after = poses[True]
    assert 0.01 < np.linalg.norm(after - before) < CONFIG.move_threshold  # shoved a little (0.13 in), kept
    before, after = poses[False]
    np.testing.assert_array_equal(after, before)


def test_physics_judge_ends_the_episode_on_a_fall(physics_env):
    _, step, first = physics_env
    fallen, timestep = step(first, action(8, 4))  # brick centre 2 in past the tower edge
    assert not bool(timestep.placed_ok)
    assert float(timestep.reward) == 0.0
    assert bool(timestep.done) and bool(fallen.done)
    assert int(fallen.num_placed) == 1
    np.testing.assert_array_equal(np.asarray(fallen.placed_position), np.asarray(first.placed_position))


def test_physics_step_traces_once(physics_env):
    _, step, first = physics_env
    state = first
    for x, y in [(3, 4), (0, 0)]:
        state, _ = step(state, action(x, y))
    _, timestep = step(first.replace(key=jax.random.PRNGKey(3)), action(3, 4))
    assert bool(timestep.placed_ok)  # chex raises on a second trace


def test_physics_stability_by_name_constructs():
    env = Palletization(ENV, stability="physics")
    assert isinstance(env.judge, PhysicsJudge)
    assert env.judge.config == PhysicsConfig() and env.judge.env_config == ENV


def test_settled_pose_offsets_widen_the_margin(tower):
    # The brick's centre 1 in inside the tower's x edge (x 5..15 on the tower's 5..11): decided stable
    # on the nominal pose; once the tower has settled 0.5 in off the grid, the margin (0.75 in + 0.5 in)
    # no longer fits and the cell goes to MJX. The centred cell (3 in inside) stays decided.
    near_edge, centred = (5, 4), (3, 4)
    nominal = plan_one(tower, BRICK_DIMS)
    assert not nominal.simulate[near_edge] and nominal.decided[near_edge] == 1.0
    np.testing.assert_allclose(np.asarray(physics.pose_offsets(tower))[:1], 0.0, atol=1e-6)
    moved = tower.replace(placed_position=tower.placed_position.at[0, 0].add(0.5))
    assert float(physics.pose_offsets(moved)[0]) == pytest.approx(0.5)
    settled = plan_one(moved, BRICK_DIMS)
    assert settled.simulate[near_edge]
    assert not settled.simulate[centred] and settled.decided[centred] == 1.0


def test_contact_cap_limits_the_contacts_the_solver_sees():
    from mujoco import mjx

    def contacts(config, free, static):
        return mjx.make_data(physics.scene_model(free, static, config)[1])._impl.contact.dist.shape[0]

    # Uncapped: 4 per box pair (F(F-1)/2 free pairs and F x S free-static pairs) and 4 per box on the floor.
    assert contacts(PhysicsConfig(contacts_per_free_body=0), 4, 8) == 4 * (6 + 32) + 4 * 4
    assert contacts(PhysicsConfig(contacts_per_free_body=16), 4, 8) == 64
    assert contacts(PhysicsConfig(contacts_per_free_body=16), 1, 1) == 8  # never more than uncapped


def test_scene_tiers_label_as_one_scene_size_does():
    """Cells routed to smaller scenes (fewer free slots) get the labels of the full-size scene."""
    tower = build((CUBE, 5, 5, TOWER_MASS))
    states = jax.tree.map(lambda leaf: jnp.asarray(leaf)[None], tower)
    dims, masses = jnp.asarray([[4, 4, 4]]), jnp.asarray([BRICK_MASS])  # small enough to fit beside it
    # Carriers only: with free_neighbours the tower beside the floor cells would be freed too, and every
    # cell would need both slots.
    one_size = PhysicsConfig(max_free=2, max_static=1, settle_time=0.3, num_draws=1, skip_floor=False,
                             free_tiers=(), max_rollouts_per_call=16, free_neighbours=False)
    tiered = dataclasses.replace(one_size, free_tiers=(1,))
    cells = np.array([[0, 0], [12, 0], [6, 6], [2, 6], [4, 6]])  # floor, floor, on the tower, overhangs
    pair, flat = np.zeros(len(cells), np.int32), cells[:, 0] * ENV.pallet_width + cells[:, 1]
    labeller = physics.Labeller(ENV, tiered, QUIET)
    needed = np.asarray(labeller._free_needed(states, dims, jnp.asarray(pair), jnp.asarray(flat)))
    assert set(needed.tolist()) == {1, 2}, needed  # both scene sizes are used
    expected = physics.Labeller(ENV, one_size, QUIET).rollout_cells(KEY, states, dims, masses, pair, flat)
    np.testing.assert_array_equal(labeller.rollout_cells(KEY, states, dims, masses, pair, flat), expected)
    assert expected.any() and not expected.all()


def test_labellers_that_differ_only_in_scene_selection_share_the_rollout_programs():
    """The rollouts read the filled scene, not the rules that chose its boxes: switching the selection
    (free neighbours, the static ranking, solid carriers, the gap) or the draws reuses the compiled
    segments; a field the rollouts read (the friction) does not."""
    base = PhysicsConfig(max_free=2, max_static=1, free_tiers=(), settle_time=0.3)
    programs = physics.Labeller(ENV, base, NOISY)._advance
    for change in ({"free_neighbours": False}, {"static_new_box_first": False}, {"solid_carriers_static": True},
                   {"neighbour_gap": 2.0}, {"num_draws": 4, "skip_floor": False}):
        other = physics.Labeller(ENV, dataclasses.replace(base, **change), NOISY)._advance
        assert other[2] is programs[2], change
    assert physics.Labeller(ENV, dataclasses.replace(base, friction=0.8), NOISY)._advance[2] is not programs[2]


def test_a_new_number_of_pairs_reuses_the_compiled_labeller():
    """Pair counts are padded to a power of two: 3 and then 4 pairs share one compilation of the plan
    and the rollouts, and a (pair, cell) gets the same draws and verdict in either batch. 5 pairs (the
    next bucket) recompile only the cheap plan and scene selection: the MJX rollouts hold no pair count."""
    scenes = [build((CUBE, 5, 5, TOWER_MASS)), build((CUBE, 0, 0, TOWER_MASS)), build((CUBE, 9, 3, TOWER_MASS)),
              build((CUBE, 2, 9, TOWER_MASS))]
    config = PhysicsConfig(max_free=2, max_static=1, settle_time=0.3, num_draws=1, skip_floor=False,
                           free_tiers=(), max_rollouts_per_call=16)
    labeller = physics.Labeller(ENV, config, NOISY)
    pair = np.array([0, 1, 2, 2], np.int32)
    flat = np.array([6 * 16 + 6, 3 * 16 + 3, 8 * 16 + 2, 0], np.int32)  # on the towers' edges, the floor
    results, caches = [], []
    segments_before = labeller._advance[2]._cache_size()  # shared by labellers of this config: other tests'
    for count in (3, 4, 5):
        states = stack((scenes * 2)[:count])
        dims, masses = jnp.asarray([BRICK_DIMS] * count), jnp.full(count, BRICK_MASS)
        plan = labeller.plan(states, dims)
        assert plan.simulate.shape == (count, ENV.pallet_length, ENV.pallet_width)
        results.append(labeller.rollout_cells(KEY, states, dims, masses, pair, flat))
        caches.append((labeller._plan._cache_size(), labeller._fresh[2]._cache_size(),
                       labeller._advance[2]._cache_size()))
    # The MJX segment is shared by every labeller of this config (another test may have compiled this
    # width): at most one compilation, and none after the first call.
    assert caches[0][2] - segments_before <= 1 and all(entry[2] == caches[0][2] for entry in caches), caches
    assert [entry[:2] for entry in caches] == [(1, 1), (1, 1), (2, 2)], caches
    np.testing.assert_array_equal(results[0], results[1])
    np.testing.assert_array_equal(results[0], results[2])
    # Pairs that do not line up are refused before any padding could clamp or drop them.
    states = stack(scenes[:3])
    with pytest.raises(ValueError, match="states: every leaf must have 4 rows"):
        labeller.plan(states, jnp.asarray([BRICK_DIMS] * 4))
    with pytest.raises(ValueError, match="masses: every leaf must have 3 rows"):
        labeller.rollout_cells(KEY, states, jnp.asarray([BRICK_DIMS] * 3), jnp.ones(2), pair[:1], flat[:1])
    with pytest.raises(ValueError, match="pair indices in 0..2"):
        labeller.rollout_cells(KEY, states, jnp.asarray([BRICK_DIMS] * 3), jnp.ones(3), np.array([3]), flat[:1])
    grid_cells = labeller.env_config.pallet_length * labeller.env_config.pallet_width
    for bad_cell in (-1, grid_cells):  # a gather would clamp it to another cell, simulated under its noise
        with pytest.raises(ValueError, match=f"flat cells in 0..{grid_cells - 1}"):
            labeller.rollout_cells(KEY, states, jnp.asarray([BRICK_DIMS] * 3), jnp.ones(3), pair[:1],
                                   np.array([bad_cell]))
    with pytest.raises(ValueError, match="at least one"):
        labeller.plan(jax.tree.map(lambda leaf: leaf[:0], states), jnp.zeros((0, 3), jnp.int32))


@pytest.mark.parametrize("chunk", [1, 2, 5, 64, 100, 8192])
def test_chunk_buckets_hold_every_size_in_at_most_four_shapes(chunk):
    shapes = {physics._bucket(size, chunk) for size in range(1, chunk + 1)}
    assert len(shapes) <= 4 and chunk in shapes
    for size in range(1, chunk + 1):
        padded = physics._bucket(size, chunk)
        assert size <= padded <= max(4 * size, chunk // 64), (size, padded)


@pytest.mark.parametrize("field, value", [("noise_xy_std", -0.1), ("noise_yaw_std", float("nan")), ("noise_yaw_std", 90.0)])
def test_bad_physics_params_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"PhysicsParams.{field}"):
        physics.Labeller(ENV, CONFIG, PhysicsParams(**{field: value}))
    with pytest.raises(ValueError, match=f"PhysicsParams.{field}"):
        PhysicsJudge(ENV, CONFIG, PhysicsParams(**{field: value}))


def _agreement_report(simulated: int, knife: int, dp: float, confident: int, agreeing: int, groups: dict,
                      early_exit: bool, per_draw: tuple[float, float, float], floor_cells: int, seed: int) -> dict:
    """A `physics_agreement.py` report with only the fields `--pool` reads; `floor_cells` shortcut cells.
    per_draw: (a) same-draw agreement off the knife edge, on it, and C against C."""
    off, on, fresh = per_draw
    probability = {"mean_abs_dp": dp, "confident_cells": confident, "confident_agreement": agreeing / confident}
    return {
        "draws": 16, "env_config": {"pallet_length": 25}, "physics_config": {"early_exit": early_exit, "max_free": 8},
        "device": "cpu", "pairs": simulated // 5, "cells": simulated + floor_cells, "shortcut_cells_sampled": floor_cells,
        "knife_edge_fraction": knife / simulated, "decided_fraction_of_feasible": {"simulated": 0.5},
        "args": {"seed": seed, "episodes": 8},
        "a_same_draws": {"all": ((simulated - knife) * off + knife * on) / simulated, "off_knife_edge": off,
                         "on_knife_edge": on},
        "b_probability": probability, "c_noise_floor": {"per_draw_agreement": fresh, **probability},
        "shortcut_cells": {"floor": {"cells": floor_cells, "label": 1.0, "reference_stable_fraction": 1.0,
                                     "mean_abs_dp": 0.0, "reference_agrees_all_draws": 1.0, "mjx_stable_fraction": 1.0}},
        "by_source": {group: {"cells": cells, "reference_stable": 0.5, "mean_abs_dp": value, "confident_cells": 2,
                              "confident_agreement": 1.0} for group, (cells, value) in groups.items()},
    }


def test_agreement_mask_scores_weight_the_stratified_cells():
    """`physics_agreement.classification`: a sampled cell standing for w cells counts w times."""
    script = load_experiment("physics_agreement")
    predicted, truth = np.array([1, 1, 0, 0], bool), np.array([1, 0, 1, 0], bool)
    plain = script.classification(predicted, truth)
    assert plain["iou"] == pytest.approx(1 / 3) and plain["false_stable_rate"] == pytest.approx(1 / 2)
    weighted = script.classification(predicted, truth, np.array([2.0, 1.0, 3.0, 4.0]))
    assert weighted["iou"] == pytest.approx(2 / 6) and weighted["precision"] == pytest.approx(2 / 3)
    assert weighted["recall"] == pytest.approx(2 / 5) and weighted["false_stable_rate"] == pytest.approx(1 / 5)
    assert weighted["cells"] == 4


def test_agreement_pool_weights_each_figure_by_its_cells(tmp_path):
    """`physics_agreement.py --pool`: each pooled figure is the mean weighted by its own cells (the
    knife-edge figure by knife-edge cells), confident counts add up, a group or shortcut kind in one
    sample only keeps its own figures; the same sample twice, or other K, is refused."""
    script = load_experiment("physics_agreement")
    first = _agreement_report(100, 20, 0.02, 40, 40, {"dbl@5": (60, 0.01), "hm@5": (40, 0.035)}, early_exit=False,
                              per_draw=(1.0, 0.5, 0.8), floor_cells=10, seed=0)
    second = _agreement_report(300, 30, 0.04, 60, 57, {"dbl@5": (300, 0.04)}, early_exit=True,
                               per_draw=(0.9, 0.7, 0.9), floor_cells=20, seed=1)
    second["shortcut_cells"]["toppling"] = {"cells": 5, "label": 0.0, "reference_stable_fraction": 0.2,
                                            "mean_abs_dp": 0.2, "reference_agrees_all_draws": 0.8,
                                            "mjx_stable_fraction": 0.0}
    paths = []
    for name, report in (("first", first), ("second", second)):
        paths.append(str(tmp_path / f"{name}.json"))
        json.dump(report, open(paths[-1], "w"))
    out = str(tmp_path / "pooled.json")
    assert script.main(["--pool", *paths, "--out", out]) == 0
    pooled = json.load(open(out))
    assert pooled["simulated_cells"] == 400 and pooled["pairs"] == 80 and pooled["shortcut_cells_sampled"] == 30
    assert pooled["b_probability"]["mean_abs_dp"] == pytest.approx((100 * 0.02 + 300 * 0.04) / 400)
    assert pooled["b_probability"]["confident_agreeing"] == 97 and pooled["b_probability"]["confident_cells"] == 100
    assert pooled["knife_edge_fraction"] == pytest.approx(50 / 400)
    assert pooled["a_same_draws"]["off_knife_edge"] == pytest.approx((80 * 1.0 + 270 * 0.9) / 350)
    assert pooled["a_same_draws"]["on_knife_edge"] == pytest.approx((20 * 0.5 + 30 * 0.7) / 50)
    assert pooled["a_same_draws"]["all"] == pytest.approx((80 * 1.0 + 20 * 0.5 + 270 * 0.9 + 30 * 0.7) / 400)
    assert pooled["c_noise_floor"]["per_draw_agreement"] == pytest.approx((100 * 0.8 + 300 * 0.9) / 400)
    assert pooled["by_source"]["dbl@5"]["mean_abs_dp"] == pytest.approx((60 * 0.01 + 300 * 0.04) / 360)
    assert pooled["by_source"]["hm@5"]["cells"] == 40 and pooled["by_source"]["hm@5"]["mean_abs_dp"] == 0.035
    assert pooled["shortcut_cells"]["floor"]["cells"] == 30 and pooled["shortcut_cells"]["toppling"]["cells"] == 5
    assert pooled["shortcut_cells_agreeing_every_draw"] == 30 + 4
    assert pooled["physics_config_differences"] == {"early_exit": [False, True]}
    # The same seed with other physics (a variant's): the same sample, refused; so is a file twice.
    json.dump({**second, "args": first["args"]}, open(paths[1], "w"))
    for pair in ([paths[0], paths[0]], paths):
        with pytest.raises(SystemExit, match="the same sample"):
            script.main(["--pool", *pair])
    json.dump({**second, "args": {"seed": 1, "episodes": 8, "only": ["dbl@5"]}}, open(paths[1], "w"))
    with pytest.raises(SystemExit, match="some groups only"):  # part of a sample
        script.main(["--pool", *paths])
    json.dump({**second, "draws": 8}, open(paths[1], "w"))
    with pytest.raises(SystemExit, match="K = 8 draws"):
        script.main(["--pool", *paths])
    with pytest.raises(SystemExit, match="drop --seed"):
        script.main(["--pool", *paths, "--seed", "3"])


@pytest.mark.parametrize("argv, message", [
    (["--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["--cells", "-1"], "--cells must be >= 1"),
    (["--workers", "0"], "--workers must be >= 1"),
    (["--seed", str(2**32)], "--seed must be in 0..4294967295"),
    (["--fill-levels", "5", "80"], r"--fill-levels must be in 0..79 \(boxes placed\), got \[80\]"),
    (["--only", "dbl@20"], "--only 'dbl@20': PLANNER@FILL"),
    (["--only", "greedy@5"], "--only 'greedy@5'"),
    (["--draws", "0"], "--draws: PhysicsConfig.num_draws"),
    (["--buffer", "9"], "--buffer / --max-free / --max-static / --draws: EnvConfig.buffer_size"),
])
def test_agreement_refuses_bad_flags_before_any_rollout(argv, message, tmp_path):
    """A sampling run's flags are checked, and its configs built, before the planners' rollouts compile."""
    script = load_experiment("physics_agreement")
    with pytest.raises(SystemExit, match=message):
        script.main([*argv, "--out", str(tmp_path / "report.json")])
    assert not (tmp_path / "report.json").exists()


@pytest.mark.parametrize("argv, message", [
    (["--workers", "0"], "--workers and --reference-cells must be >= 1 for the C pool"),  # not a silent skip
    (["--episodes", "0"], "--episodes must be >= 1"),
    (["--fill-levels", "30", "80"], r"--fill-levels must be in 0..79 \(boxes placed\), got \[80\]"),
    (["--draws", "1", "2000"], "PhysicsConfig.num_draws must be in 1..1024, got 2000"),
    (["--chunks", "20000000"], "PhysicsConfig.max_rollouts_per_call"),
    (["--physics", "timestep=0.1"], "--physics: .*timestep"),  # out of its range, named
    (["--physics", "frobnicate=1"], "--physics: physics setting 'frobnicate=1' must be FIELD=VALUE"),
    (["--physics", "early_exit=false"], r"--physics \['early_exit'\]: set by the rows"),  # the rows set it
    (["--physics", "free_neighbours=true", "max_free=2"],  # a flag's field: one way to set it
     r"--physics \['free_neighbours', 'max_free'\]: set by --carriers-only, --max-free"),
    (["--physics", "solver_iterations=0"], "--physics: .*solver_iterations"),
    (["--compare-unparked"], "--compare-unparked needs --physics mjx_impl=warp"),  # MJX-JAX parks nothing
])
def test_labeling_benchmark_refuses_bad_flags_before_any_rollout(argv, message, tmp_path):
    script = load_experiment("labeling_throughput", folder="benchmarks")
    with pytest.raises(SystemExit, match=message):
        script.main([*argv, "--out", str(tmp_path / "report.json")])
    assert not (tmp_path / "report.json").exists()


def test_agreement_pool_takes_a_reports_variant_in_place_of_its_default(tmp_path):
    """`--pool REPORT:VARIANT`: that variant's (a), (b) and groups' (b) stand in for the default's, with
    the groups' cells and the physics config (its overrides applied) from the report; a missing variant
    is refused by name."""
    script = load_experiment("physics_agreement")
    first = _agreement_report(100, 20, 0.02, 40, 40, {"dbl@5": (60, 0.01)}, early_exit=True,
                              per_draw=(1.0, 0.5, 0.8), floor_cells=10, seed=0)
    second = _agreement_report(300, 30, 0.04, 60, 57, {"dbl@5": (300, 0.04)}, early_exit=True,
                               per_draw=(0.9, 0.7, 0.9), floor_cells=20, seed=1)
    second["variants"] = {"freenb": {
        "overrides": {"free_neighbours": True}, "mjx_seconds": 2.0,
        "a_same_draws": {"all": 0.95, "off_knife_edge": 0.97, "on_knife_edge": 0.75},
        "b_probability": {"mean_abs_dp": 0.01, "confident_cells": 60, "confident_agreement": 1.0},
        "by_source": {"dbl@5": {"mean_abs_dp": 0.01, "confident_cells": 2, "confident_agreement": 1.0}}}}
    second["shortcut_cells"]["floor"]["mjx_stable_fraction"] = 0.5  # the default's MJX: not the variant's
    paths = [str(tmp_path / "first.json"), str(tmp_path / "second.json")]
    for path, report in zip(paths, (first, second)):
        json.dump(report, open(path, "w"))
    out = str(tmp_path / "pooled.json")
    assert script.main(["--pool", paths[0], paths[1] + ":freenb", "--out", out]) == 0
    pooled = json.load(open(out))
    assert pooled["b_probability"]["mean_abs_dp"] == pytest.approx((100 * 0.02 + 300 * 0.01) / 400)
    assert pooled["b_probability"]["confident_agreeing"] == 100 and pooled["b_probability"]["confident_cells"] == 100
    assert pooled["a_same_draws"]["on_knife_edge"] == pytest.approx((20 * 0.5 + 30 * 0.75) / 50)
    assert pooled["by_source"]["dbl@5"]["cells"] == 360
    assert pooled["by_source"]["dbl@5"]["mean_abs_dp"] == pytest.approx((60 * 0.01 + 300 * 0.01) / 360)
    assert pooled["physics_config_differences"] == {"free_neighbours": [False, True]}  # first: before the field
    assert pooled["c_noise_floor"]["per_draw_agreement"] == pytest.approx((100 * 0.8 + 300 * 0.9) / 400)
    assert pooled["shortcut_cells"]["floor"]["mjx_stable_fraction"] == 1.0  # the first's: no variant ran MJX there
    for missing in ("whole", ""):  # an empty name is no variant either, not the default
        with pytest.raises(SystemExit, match=f"no variant '{missing}'.*freenb"):
            script.main(["--pool", paths[0], paths[1] + ":" + missing])
    # A variant without a group the default has, or without a field, is named as such.
    del second["variants"]["freenb"]["by_source"]["dbl@5"], second["variants"]["freenb"]["mjx_seconds"]
    json.dump(second, open(paths[1], "w"))
    with pytest.raises(SystemExit, match=r"no field mjx_seconds and results for the group dbl@5 in variant 'freenb'"):
        script.main(["--pool", paths[0], paths[1] + ":freenb"])


def test_agreement_cells_rebuilds_a_reports_config_and_reads_cells():
    """`experiments/agreement_cells.py`: a report's physics config, through JSON, is the config it
    ran (tuples back from lists, fields a newer version added at what the report's version ran, else their
    defaults); bad cells are refused."""
    script = load_experiment("agreement_cells")
    config = PhysicsConfig(max_free=4, free_tiers=(1, 2), early_exit=False, solver_iterations=12, decide_ring=2)
    stored = json.loads(json.dumps({"physics_config": dataclasses.asdict(config)}))
    del stored["physics_config"]["decide_ring"]
    assert script.config_of_report(stored) == dataclasses.replace(config, decide_ring=PhysicsConfig.decide_ring)
    stored["physics_config"]["decide_ring"] = 2
    assert script.config_of_report(stored) == config
    del stored["physics_config"]["static_new_box_first"]  # a report from before the field ran the old ranking
    assert script.config_of_report(stored) == dataclasses.replace(config, static_new_box_first=False)
    assert palletjax_io.as_tuples([[6, 6, 6], [10, 8, 6]]) == ((6, 6, 6), (10, 8, 6))
    assert script.parse_cell("29:6,12") == (29, 6, 12)
    for text in ("29:6", "29-6,12", "a:1,2"):
        with pytest.raises(SystemExit, match="PAIR:X,Y"):
            script.parse_cell(text)


def test_static_neighbour_count_sees_a_support_the_cap_drops():
    """`experiments/static_neighbours.py`: a two-cube tower under a new cube, one free slot for a
    carrier: the lower cube is a static support, kept with room for it and dropped with none."""
    script = load_experiment("static_neighbours")
    tower = build((CUBE, 0, 0, TOWER_MASS), (CUBE, 0, 0, TOWER_MASS))
    corner, dims = jnp.asarray([0, 0, 12]), jnp.asarray(CUBE_DIMS)
    for max_static, dropped in ((8, 0), (0, 1)):
        config = PhysicsConfig(max_free=2, max_static=max_static, free_tiers=())
        counts = tuple(int(v) for v in script.cell_counts(tower, corner, dims, ENV, config))
        assert counts == (1, 1, dropped, 0, 0), (max_static, counts)
    # The four-cube scene of the next test, two static slots: the old ranking drops the cube the new one
    # touches (and keeps the first-placed one, no support); the default drops the first-placed one.
    for new_box_first, counts in ((False, (3, 1, 0, 1, 1)), (True, (3, 1, 0, 1, 0))):
        config = PhysicsConfig(max_free=2, max_static=2, free_tiers=(), static_new_box_first=new_box_first)
        assert tuple(int(v) for v in script.cell_counts(four_cube_scene(), corner, dims, ENV, config)) == counts


def four_cube_scene():
    """Cubes at (6, 0) and (0, 0) on the floor, then one on each: a two-cube tower with a cube beside
    its foot and one beside its top (placement indices 0 side, 1 foot, 2 top, 3 beside the top)."""
    return build((CUBE, 6, 0, TOWER_MASS), (CUBE, 0, 0, TOWER_MASS), (CUBE, 0, 0, TOWER_MASS),
                 (CUBE, 6, 0, TOWER_MASS))


def test_static_cap_keeps_supports_then_the_new_box_neighbours():
    """A cube on a two-cube tower, one free carrier (the upper tower cube): three static candidates,
    all touching a free body (gap 0): a cube beside the tower's foot (placed first), the tower's foot
    (it carries the free cube) and a cube beside the free cube that the new cube also touches at an
    edge. The cap keeps the foot first, then the new cube's neighbour; the old ranking (nearest to any
    free body, ties by index) kept the first-placed cube instead of either."""
    state = four_cube_scene()
    side, foot, carrier, beside = 0, 1, 2, 3
    corner, dims = jnp.asarray([0, 0, 12]), jnp.asarray(CUBE_DIMS)

    def kept(max_static, new_box_first):
        config = PhysicsConfig(max_free=2, max_static=max_static, free_tiers=(), static_new_box_first=new_box_first)
        boxes = physics.scene_boxes(state, corner, dims, ENV, config)
        assert [int(i) for i in boxes.free_pick[boxes.free_used]] == [carrier]
        assert np.flatnonzero(np.asarray(boxes.static_candidate)).tolist() == [side, foot, beside]
        np.testing.assert_array_equal(np.asarray(boxes.gap_new)[:4], [6.0, 6.0, 0.0, 0.0])
        return [int(i) for i in boxes.static_pick[boxes.static_active]]

    assert kept(1, True) == [foot]
    assert kept(2, True) == [foot, beside]
    assert kept(3, True) == [foot, beside, side]
    assert kept(4, True) == [foot, beside, side]  # a slot more than candidates stays empty
    assert kept(ENV.num_boxes + 2, True) == [foot, beside, side]  # more slots than placed boxes
    assert kept(1, False) == [side]
    assert kept(2, False) == [side, foot]
    assert kept(3, False) == [side, foot, beside]
    with pytest.raises(ValueError, match="static_new_box_first must be True or False"):
        PhysicsConfig(static_new_box_first=1)


def test_free_neighbours_frees_the_boxes_on_the_carriers_and_beside_the_new_box_after_the_carriers():
    """A cube placed on a brick's overhang: the brick carries it; a cube resting on the brick 2 in away
    (ballast: it holds the brick down) and a cube on the floor touching the new one at an edge. With
    `free_neighbours` off both are static neighbours; on (the default) they are freed too, after the
    carrier and highest first, in the free slots there are."""
    state = build((BRICK, 0, 0, BRICK_MASS), (CUBE, 0, 0, TOWER_MASS), (CUBE, 10, 8, TOWER_MASS))
    brick, ballast, beside = 0, 1, 2
    corner, dims = jnp.asarray([8, 2, 6]), jnp.asarray(CUBE_DIMS)

    def scene(max_free, free_neighbours, solid_static=False):
        config = PhysicsConfig(max_free=max_free, free_tiers=(), free_neighbours=free_neighbours,
                               solid_carriers_static=solid_static)
        boxes = physics.scene_boxes(state, corner, dims, ENV, config)
        np.testing.assert_array_equal(np.asarray(boxes.gap_new)[:3], [0.0, 2.0, 0.0])
        candidates = np.flatnonzero(np.asarray(physics.free_candidates(state, corner, dims, ENV, config)))
        free = [int(i) for i in boxes.free_pick[boxes.free_used]]
        return candidates.tolist(), free, [int(i) for i in boxes.static_pick[boxes.static_active]]

    assert scene(4, False) == ([brick], [brick], [beside, ballast])  # the new box's neighbour first
    assert scene(4, True) == ([brick, ballast, beside], [brick, ballast, beside], [])
    assert scene(3, True) == ([brick, ballast, beside], [brick, ballast], [beside])
    assert scene(2, True) == ([brick, ballast, beside], [brick], [beside, ballast])
    # A solid carrier (the brick, on the floor) kept static is not freed as a neighbour; nothing rests
    # on a free carrier then, and the ballast, 2 in from the new box, is no neighbour of it.
    assert scene(4, True, solid_static=True) == ([beside], [beside], [brick])
    with pytest.raises(ValueError, match="free_neighbours must be True or False"):
        PhysicsConfig(free_neighbours="yes")


def test_static_cap_ranks_the_new_box_neighbours_by_their_gap_to_it():
    """A cube tower on x 1..7 carries the new cube (x 0..6); a cube beside the tower on x 7..13 touches
    the tower (gap 0) and is 1 in from the new cube; a cube resting on both at x 6..12 touches the new
    cube. One static slot: the default keeps the cube the new one touches; the old ranking (gap 0 to
    the tower for both, ties by index) kept the first-placed one."""
    state = build((CUBE, 1, 0, TOWER_MASS), (CUBE, 7, 0, TOWER_MASS), (CUBE, 6, 0, TOWER_MASS))
    tower, beside_tower, touching = 0, 1, 2
    corner, dims = jnp.asarray([0, 0, 6]), jnp.asarray(CUBE_DIMS)
    for new_box_first, expected in ((True, touching), (False, beside_tower)):
        config = PhysicsConfig(max_free=2, max_static=1, free_tiers=(), static_new_box_first=new_box_first)
        boxes = physics.scene_boxes(state, corner, dims, ENV, config)
        assert [int(i) for i in boxes.free_pick[boxes.free_used]] == [tower]
        np.testing.assert_array_equal(np.asarray(boxes.gap_new)[:3], [0.0, 1.0, 0.0])
        assert np.flatnonzero(np.asarray(boxes.static_candidate)).tolist() == [beside_tower, touching]
        assert [int(i) for i in boxes.static_pick[boxes.static_active]] == [expected], new_box_first
