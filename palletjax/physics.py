"""Physics stability labels: batched MJX rollouts of local scenes, and a C MuJoCo reference.

What is simulated (the design that makes MJX fast, see README "Physics"):
  * free: the new box, plus the boxes that carry it (those under its footprint whose top is its
    resting height, and what carries those, recursively), the highest `max_free - 1` of them; with
    `free_neighbours`, then the boxes resting on those carriers and those beside the new box;
  * static: up to `max_static` other boxes within `neighbour_gap` of a free box (walls it can lean on,
    carriers below the free ones), those carrying a free box first, then the new box's neighbours;
    static geoms share the world body, so static-static pairs cost nothing;
  * absent: every other box;
  * not simulated at all: cells that leave the pallet or the height limit (label 0), and, when
    `skip_floor`, cells whose box rests on the floor (label 1: nothing under it can give way).
The labeller's rollouts stop once their verdict is settled (`PhysicsConfig.early_exit`) and stream
through a batch of fixed width (`Labeller._rollout_chunks`); the environment's judge settles the whole time.
The C reference (`reference_stability`) simulates every box free, with the same noise draws;
`local_reference_stability` runs C on MJX's own scenes, to tell the two engines apart from what the
local scene leaves out.

Units: the environment's inches (and degrees) outside, SI (m, kg, s) inside the MuJoCo models.
Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import importlib.util
import multiprocessing
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx
from mujoco.mjx._src import math as mjx_math

from palletjax import geometry
from palletjax.env import Judgement
from palletjax.io import as_tuples
from palletjax.types import EnvConfig, EnvState, Placement

INCH = 0.0254  # m
IDENTITY_QUATERNION = (1.0, 0.0, 0.0, 0.0)
MJX_IMPLS = ("jax", "warp")  # PhysicsConfig.mjx_impl


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Static physics settings: a change recompiles. Defaults follow the measured facts in anchors.md."""

    timestep: float = 0.004  # s; 4 ms with 8 Newton iterations agreed with C MuJoCo off the knife edge
    # s of simulated settling before the verdict. A box whose centre lies exactly over an edge of its
    # support (30 % of the simulated cells of the 447 held-out samples) tips slowly from the noise's
    # small offsets: at 0.5 s (the default until 2026-12-20) 16 % of such cells were labelled stable
    # that fall by 1.0 s, while from 1.0 s to 2.0 s 99.6 % keep their label (README, "The settle time";
    # experiments/settle_time.py).
    settle_time: float = 1.0
    solver_iterations: int = 8  # Newton; 4 makes resting stacks jitter or explode
    line_search_iterations: int = 8
    friction: float = 0.5  # sliding friction coefficient, cardboard on cardboard and on the pallet
    # F: the new box plus at most F-1 carriers simulated free. At 30 boxes placed half the simulated cells
    # have more than 3 carriers; 8 rather than 4 moved mean |dP| against the all-free reference from
    # 0.047 and 0.058 to 0.035 and 0.036 on two samples of 30-box cells (CPU; README).
    max_free: int = 8
    free_tiers: tuple[int, ...] = (1, 2, 4)  # smaller scene sizes (free bodies) a cell is routed to if it fits
    # Solid carriers (`solid_boxes`) as static instead of free: measured on a tower-and-overhang scene,
    # off the knife edge it agreed with C as well (100 %), on it worse (78 % vs 96 %): off by default.
    solid_carriers_static: bool = False
    # Free too, after the carriers (while free slots last): the boxes resting on a free carrier (their
    # weight holds it down) and those within `neighbour_gap` of the new box (a noisy placement that
    # overlaps a wall shoves it instead of bouncing off a fixed one). The all-free reference has both.
    # On four CPU samples (249 pairs) it moved mean |dP| against that reference from 0.025 to 0.016, and
    # confident agreement from 835 to 836 of 836 (README "Physics agreement"); on by default since 2026-12-17.
    free_neighbours: bool = True
    max_static: int = 8  # S: static neighbours
    # Which static candidates the cap of S keeps: first those that carry a free body or the new box, then
    # those within `neighbour_gap` of the new box, nearest first, then the rest, nearest to a free body
    # first; ties by index. False: nearest to any free body first, ties by index (the ranking before
    # 2026-12-17, which at 30 boxes could drop a wall the new box touches for one 2 to 8 in away from it:
    # README "Physics").
    static_new_box_first: bool = True
    neighbour_gap: float = 1.0  # in; boxes farther than this from every free box are left out
    drop_height: float = 0.02  # in; the new box starts this far above its resting height
    move_threshold: float = 0.5  # in; a box that moved farther is unstable
    turn_threshold: float = 5.0  # deg; a box that turned farther is unstable
    # Cells decided without simulating (`plan_cells`): each shortcut is a static argument, measured
    # against the all-free C reference in experiments/physics_agreement.py.
    skip_floor: bool = True  # floor placements with no taller box within `decide_ring`: stable
    skip_solid: bool = True  # centre inside the support hull by `decide_margin`, carriers all solid: stable
    skip_toppling: bool = True  # centre outside the support hull by `decide_margin`, nothing to catch it: unstable
    decide_margin: float = 0.75  # in, beyond the placement noise; settled poses' offsets are added
    # Cells around the footprint inspected for walls and ledges: a 10 x 8 box turned by 13 deg (2.6 sigma
    # of the yaw noise) reaches 1 in past its long side.
    decide_ring: int = 1
    num_draws: int = 1  # K noise draws per cell (1 = the paper's single draw)
    hard_threshold: float = 0.5  # hard label = probability >= this
    max_rollouts_per_call: int = 8192  # batch width: rollouts in flight at once in one MJX call
    # MJX-JAX's `max_contact_points`: keep only the deepest `contacts_per_free_body * F` contacts of a scene
    # of F free boxes for the solver (0: keep all 4 per box pair, most of them far apart and idle).
    # MuJoCo Warp keeps every contact: there it sizes the buffers (`mjx_impl`, below).
    # 16 gave the uncapped verdicts on every one of 672 rollouts compared (CPU) and ran 2.3x faster on
    # 30-box scenes; it drops the shallowest contacts, flush side contacts first (on 8 DBL states at 30
    # boxes, 44 % of 4-free scenes had more touching pairs than the cap allows, support contacts never).
    contacts_per_free_body: int = 16
    # Early exit: the labeller's rollouts run in segments of `check_every` s and stop at the first check
    # where the verdict is settled: a box past the move or turn threshold (unstable), or, from
    # `rest_after` on, every free box slower than `rest_speed` and `rest_spin` (stable). Finished rollouts
    # free their batch slots for waiting ones; `CLabeller` stops its C rollouts by the same rule. Off,
    # every rollout runs the whole `settle_time` (the C references do: `reference_stability` always,
    # `local_reference_stability` by default). The physics judge of the environment always settles the whole time.
    # With the 1.0 s settle time the rule of 0.5 s days (0.05 in/s from 0.2 s) called 2 of 384 CPU
    # rollouts stable that fell later (slow tippers on an edge); 0.02 in/s and 1 deg/s from 0.3 s changed
    # none of those (experiments/results/early_exit_settle1_cpu.json) but 1 of 3,072 on an H200 (10, 30 and
    # 50 boxes placed, experiments/results/early_exit_settle1_h200.json), a box turning 0.25-1 deg/s;
    # 0.25 deg/s changed none of either, with any rest_speed up to 0.5 in/s, for 3.4x fewer steps (1.6 %
    # more than 1 deg/s). The default since 2026-12-21.
    early_exit: bool = True
    check_every: float = 0.1  # s between checks, rounded to whole steps (the last segment may be shorter)
    rest_after: float = 0.3  # s, rounded up to whole steps; a rest verdict before this is not trusted (a box
    # on a knife edge starts slowly)
    rest_speed: float = 0.02  # in/s, every free box's centre
    rest_spin: float = 0.25  # deg/s, every free box's angular speed
    # MJX's implementation of the labeller's rollouts (`Labeller`): "jax" (MJX-JAX, XLA-compiled) or
    # "warp" (MuJoCo Warp's CUDA kernels called from JAX; needs the `warp-lang` package, the `warp`
    # extra, and one device). On an H200, 30-box scenes of 8 free and 8 static boxes: 2,869 whole
    # rollouts/s against MJX-JAX's 818 at a batch of 4,096; its single-draw verdicts equal to C MuJoCo's
    # on 252 of 256 (MJX-JAX's on 253; benchmarks/warp_rollouts.py's first version, with buffers of
    # 16 x F contacts a scene). Warp's buffers hold `contacts_per_free_body * (F + S)`
    # contacts a scene (and 4 constraint rows each); a rollout that overflows them raises. The
    # environment's physics judge and `simulate` run MJX-JAX only.
    mjx_impl: str = "jax"

    def __post_init__(self) -> None:
        checks = {
            "timestep": (0.0005, 0.02),
            "settle_time": (0.01, 5.0),
            "solver_iterations": (1, 100),
            "line_search_iterations": (1, 100),
            "friction": (0.0, 5.0),
            "max_free": (1, 32),
            "max_static": (0, 64),
            "neighbour_gap": (0.0, 25.0),
            "drop_height": (0.0, 1.0),
            "decide_margin": (0.0, 25.0),
            "decide_ring": (0, 10),
            "move_threshold": (0.0, 25.0),
            "turn_threshold": (0.0, 180.0),
            "num_draws": (1, 1024),
            "hard_threshold": (1e-6, 1.0),
            "max_rollouts_per_call": (1, 10_000_000),
            "contacts_per_free_body": (0, 1024),
            "check_every": (0.0005, 5.0),
            "rest_after": (0.0, 5.0),
            "rest_speed": (0.0, 100.0),
            "rest_spin": (0.0, 1000.0),
        }
        integers = ("solver_iterations", "line_search_iterations", "max_free", "max_static", "num_draws",
                    "max_rollouts_per_call", "decide_ring", "contacts_per_free_body")
        for name, (low, high) in checks.items():
            value = getattr(self, name)
            if name in integers and (not isinstance(value, (int, np.integer)) or isinstance(value, bool)):
                raise ValueError(f"PhysicsConfig.{name} must be an integer in {low}..{high}, got {value!r}")
            if not isinstance(value, (int, float, np.integer, np.floating)) or isinstance(value, bool):
                raise ValueError(f"PhysicsConfig.{name} must be a number in {low}..{high}, got {value!r}")
            if not (low <= value <= high):
                raise ValueError(f"PhysicsConfig.{name} must be in {low}..{high}, got {value!r}")
        for name in ("early_exit", "static_new_box_first", "solid_carriers_static", "free_neighbours", "skip_floor",
                     "skip_solid", "skip_toppling"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"PhysicsConfig.{name} must be True or False, got {getattr(self, name)!r}")
        if any(not (1 <= tier <= self.max_free) for tier in self.free_tiers):
            raise ValueError(f"PhysicsConfig.free_tiers must lie in 1..max_free={self.max_free}, got {self.free_tiers!r}")
        if self.mjx_impl not in MJX_IMPLS:
            raise ValueError(f"PhysicsConfig.mjx_impl must be one of {MJX_IMPLS}, got {self.mjx_impl!r}")
        if self.mjx_impl == "warp" and self.contacts_per_free_body < 1:
            raise ValueError("PhysicsConfig.contacts_per_free_body must be in 1..1024 with mjx_impl='warp' (it "
                             f"sizes MuJoCo Warp's contact buffers), got {self.contacts_per_free_body}")

    @property
    def scene_sizes(self) -> tuple[int, ...]:
        """The free-body counts of the compiled scenes, ascending; the last is max_free."""
        return tuple(sorted(set(self.free_tiers) - {self.max_free})) + (self.max_free,)

    @property
    def num_steps(self) -> int:
        """Physics steps per rollout."""
        return int(round(self.settle_time / self.timestep))

    @property
    def segment_steps(self) -> int:
        """Physics steps between the labeller's checks (at least 1): all of them without early exit."""
        if not self.early_exit:
            return self.num_steps
        return min(max(1, int(round(self.check_every / self.timestep))), self.num_steps)

    @property
    def rest_steps(self) -> int:
        """Steps before which a rest verdict is not taken: `rest_after` rounded up to whole steps."""
        return int(np.ceil(round(self.rest_after / self.timestep, 6)))


# Fields that a record (a dataset shard's meta, an experiment's report) written before they existed
# lacks, and the value its labels ran with: read such a record back with these, not today's defaults.
RAN_BEFORE_FIELD = {
    "early_exit": False,  # every rollout ran its whole settle time
    "static_new_box_first": False,  # statics nearest to any free body first, ties by index
    "free_neighbours": False,  # only the carriers free (the default before 2026-12-17)
    "mjx_impl": "jax",  # MJX-JAX (the only implementation before 2026-12-22)
}


def parse_physics_settings(settings: list[str] | tuple[str, ...]) -> dict:
    """PhysicsConfig fields from 'FIELD=VALUE' strings (a CLI's), each VALUE read as its field's type:
    a number, true/false, or comma-separated integers for `free_tiers` (empty for none). ValueError
    naming the setting for an unknown field, a malformed value or one out of its range, or
    `num_draws` (its own flag)."""
    fields = {field.name: field.default for field in dataclasses.fields(PhysicsConfig)}
    parsed = {}
    for setting in settings:
        name, equals, text = setting.partition("=")
        if not equals or name not in fields or name == "num_draws":
            raise ValueError(f"physics setting {setting!r} must be FIELD=VALUE with FIELD one of "
                             f"{sorted(set(fields) - {'num_draws'})} (num_draws is --draws)")
        default = fields[name]
        try:
            if isinstance(default, bool):
                if text.lower() not in ("true", "false"):
                    raise ValueError(text)
                value = text.lower() == "true"
            elif isinstance(default, tuple):
                value = tuple(int(part) for part in text.split(",") if part.strip())
            else:
                value = type(default)(text)
        except ValueError:
            kind = {bool: "true or false", tuple: "comma-separated integers", int: "an integer",
                    float: "a number", str: "text"}[type(default)]
            raise ValueError(f"physics setting {setting!r}: {name} must be {kind}") from None
        # Its own range now (beside the widest max_free, no tiers); with the fields it joins where it
        # meets a config (`recorded_configs`): max_free=2 alone fits a record whose tiers are (1,).
        dataclasses.replace(PhysicsConfig(max_free=32, free_tiers=()), **{name: value})
        parsed[name] = value
    return parsed


def relabel_history(meta: dict) -> list[dict]:
    """A shard's relabel records, oldest first (meta 'relabel': one dict before they became a list)."""
    history = meta.get("relabel") or []
    return history if isinstance(history, list) else [history]


def recorded_engine(meta: dict) -> str:
    """The engine a shard's labels came from ('mjx', 'c', or 'mjx+c' for pooled draws): its meta's
    'engine', or for records from before engines were named the last replacing relabel's, else MJX."""
    return meta.get("engine") or next(
        (record.get("engine", "mjx") for record in reversed(relabel_history(meta)) if not record.get("add")), "mjx")


def has_c_draws(engine: str) -> bool:
    """Whether labels of `engine` ('mjx', 'c', 'mjx+c') hold C MuJoCo draws."""
    return "c" in engine.split("+")


def c_rule_record(engine: str, config: PhysicsConfig) -> dict:
    """The meta a shard labelled by `engine` records of how its C draws ran ({} without C draws):
    'c_early_exit', which `recorded_configs` reads back."""
    return {"c_early_exit": config.early_exit} if has_c_draws(engine) else {}


def recorded_configs(meta: dict, where: str, num_draws: int | None = None,
                     overrides: dict | None = None) -> tuple[EnvConfig, PhysicsConfig]:
    """The EnvConfig and PhysicsConfig a dataset shard's meta records ('env', 'physics'), to label
    its states again the way they were labelled (`num_draws`: K of the new labels, else the recorded
    K; `overrides`: PhysicsConfig fields to change, say a longer settle time). A field the record
    lacks ran its behaviour from before it existed (`RAN_BEFORE_FIELD`). C MuJoCo's rollouts
    (`CLabeller`) ran whole length until 2026-12-20 whatever `early_exit` the shard records; shards
    with C draws since then record what they ran as meta 'c_early_exit', and those without it read
    as whole length. ValueError naming `where` if the meta lacks them or they do not fit this
    version's configs."""
    if "env" not in meta or "physics" not in meta:
        raise ValueError(f"{where} does not record the env and physics configs it was collected with "
                         "(meta 'env', 'physics')")
    env = {k: as_tuples(v) for k, v in meta["env"].items()}
    physics = {**RAN_BEFORE_FIELD, **{k: as_tuples(v) for k, v in meta["physics"].items()}}
    if has_c_draws(recorded_engine(meta)):
        physics["early_exit"] = bool(meta.get("c_early_exit", False))
    physics.update({k: as_tuples(v) for k, v in (overrides or {}).items()})
    if num_draws is not None:
        physics["num_draws"] = num_draws
    try:
        return EnvConfig(**env), PhysicsConfig(**physics)
    except TypeError as error:  # a field this version of the configs does not have
        raise ValueError(f"{where}: its recorded configs do not fit this palletjax's EnvConfig and "
                         f"PhysicsConfig ({error})") from error
    except ValueError as error:  # a value out of range (an override, or a record of another version's ranges)
        raise ValueError(f"{where}: {error}") from error


def default_tiers(max_free: int) -> tuple[int, ...]:
    """The default `free_tiers` that lie below `max_free` (for a config with fewer free bodies)."""
    return tuple(tier for tier in PhysicsConfig.free_tiers if tier < max_free)


@struct.dataclass
class PhysicsParams:
    """Traced noise parameters (the paper's): vmappable without recompiling."""

    noise_xy_std: jax.Array | float = 0.05  # in, per axis, on the placed box's centre
    noise_yaw_std: jax.Array | float = 5.0  # deg, about z

    def validate(self) -> None:
        """Raises ValueError for a noise scale outside 0..1 in / 0..45 deg (eager values only)."""
        for name, high in (("noise_xy_std", 1.0), ("noise_yaw_std", 45.0)):
            value = float(getattr(self, name))
            if not (0.0 <= value <= high):  # NaN fails too
                raise ValueError(f"PhysicsParams.{name} must be in 0..{high}, got {value}")


class Noise(NamedTuple):
    """One placement-noise draw per rollout."""

    dx: jax.Array  # (...,) in
    dy: jax.Array  # (...,) in
    yaw: jax.Array  # (...,) rad


def draw_noise(key: jax.Array, params: PhysicsParams, shape: tuple[int, ...] = ()) -> Noise:
    """Placement noise: xy ~ N(0, noise_xy_std) in, yaw ~ N(0, noise_yaw_std) deg (returned in rad)."""
    xy_key, yaw_key = jax.random.split(key)
    dxy = jax.random.normal(xy_key, shape + (2,)) * params.noise_xy_std
    yaw = jax.random.normal(yaw_key, shape) * jnp.deg2rad(params.noise_yaw_std)
    return Noise(dxy[..., 0], dxy[..., 1], yaw)


def cell_noise(key: jax.Array, pair: jax.Array, cell: jax.Array, num_draws: int, params: PhysicsParams) -> Noise:
    """The K draws of (state-box pair, flat cell): the same wherever and however they are batched."""
    cell_key = jax.random.fold_in(jax.random.fold_in(key, pair), cell)
    return draw_noise(cell_key, params, (num_draws,))


def yaw_quaternion(yaw: jax.Array) -> jax.Array:
    """(...,) rad -> (..., 4) rotation about z."""
    half = 0.5 * yaw
    zero = jnp.zeros_like(half)
    return jnp.stack([jnp.cos(half), zero, zero, jnp.sin(half)], axis=-1)


def quaternion_multiply(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product of (..., 4) quaternions."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def rotation_angle(a: jax.Array, b: jax.Array) -> jax.Array:
    """(...,) deg: the angle of the rotation taking unit quaternion a to b."""
    dot = jnp.abs(jnp.sum(a * b, axis=-1)) / (jnp.linalg.norm(a, axis=-1) * jnp.linalg.norm(b, axis=-1))
    return jnp.rad2deg(2.0 * jnp.arccos(jnp.clip(dot, 0.0, 1.0)))


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------


@struct.dataclass
class Scene:
    """One rollout's boxes, in the environment's units (inches). Slot 0 of `free` is the new box."""

    free_half_size: jax.Array  # (F, 3) in
    free_position: jax.Array  # (F, 3) in, centre
    free_quaternion: jax.Array  # (F, 4)
    free_mass: jax.Array  # (F,) kg
    free_index: jax.Array  # (F,) int32 placed-box index; -1 for the new box, -2 for an unused slot
    static_half_size: jax.Array  # (S, 3) in
    static_position: jax.Array  # (S, 3) in
    static_quaternion: jax.Array  # (S, 4)
    static_active: jax.Array  # (S,) bool

    @property
    def free_active(self) -> jax.Array:
        """(F,) bool."""
        return self.free_index > -2


def _aabb_gap(lo_a: jax.Array, hi_a: jax.Array, lo_b: jax.Array, hi_b: jax.Array) -> jax.Array:
    """Largest per-axis separation between boxes (..., 3); <= 0 where they touch or overlap."""
    return jnp.max(jnp.maximum(lo_b - hi_a, lo_a - hi_b), axis=-1)


def _stack_depth(config: EnvConfig) -> int:
    """Most boxes one stack can hold: bounds the fixed-point loops over the carrying relation."""
    return config.height_limit // max(1, min(min(size) for size in config.box_sizes)) + 1


def _carrying(state: EnvState, config: EnvConfig) -> tuple[jax.Array, jax.Array]:
    """carries[i, j] (B, B) bool: placed box j carries box i (top of j at bottom of i, bases overlap),
    and area[i, j] (B, B) int32: the overlap of their footprints, square inches."""
    lo, hi = state.placed_corner, state.placed_corner + state.placed_dims
    valid = jnp.arange(config.num_boxes) < state.num_placed
    overlap = jnp.maximum(
        0, jnp.minimum(hi[:, None, :2], hi[None, :, :2]) - jnp.maximum(lo[:, None, :2], lo[None, :, :2])
    )
    area = overlap[..., 0] * overlap[..., 1]
    carries = valid[:, None] & valid[None, :] & (hi[None, :, 2] == lo[:, None, 2]) & (area > 0)
    return carries, area


def _direct_carriers(state: EnvState, corner: jax.Array, dims: jax.Array, config: EnvConfig) -> jax.Array:
    """(B,) bool: placed boxes whose top is the base of a box at corner (3,) with dims (3,), bases overlapping."""
    lo = state.placed_corner
    hi = state.placed_corner + state.placed_dims
    valid = jnp.arange(config.num_boxes) < state.num_placed
    overlap = jnp.minimum(hi[:, :2], corner[:2] + dims[:2]) - jnp.maximum(lo[:, :2], corner[:2])
    return valid & (hi[:, 2] == corner[2]) & jnp.all(overlap > 0, axis=-1)


def _carrier_closure(direct: jax.Array, carries: jax.Array, config: EnvConfig) -> jax.Array:
    """(B,) bool: the boxes under the direct carriers (B,) through carries[i, j] (j carries i), them included."""
    closure = direct
    for _ in range(_stack_depth(config)):
        closure = closure | jnp.any(carries & closure[:, None], axis=0)
    return closure


def carriers(state: EnvState, corner: jax.Array, dims: jax.Array, config: EnvConfig) -> jax.Array:
    """(B,) bool: placed boxes that carry a box at corner (3,) with dims (3,), directly or through others."""
    carries, _ = _carrying(state, config)
    return _carrier_closure(_direct_carriers(state, corner, dims, config), carries, config)


def _may_move(carried: jax.Array, state: EnvState, env_config: EnvConfig, config: PhysicsConfig) -> jax.Array:
    """(B,) bool: the carriers (B,) left free; with `solid_carriers_static`, solid ones stay static."""
    if config.solid_carriers_static:
        carried = carried & ~solid_boxes(state, env_config)
    return carried


class _FreeSets(NamedTuple):
    direct: jax.Array  # (B,) bool: carry the new box
    carries: jax.Array  # (B, B) bool: carries[i, j], j carries i
    carried: jax.Array  # (B,) bool: the carriers that may move
    extra: jax.Array  # (B,) bool: with `free_neighbours`, the other boxes to free after the carriers
    gap_new: jax.Array  # (B,) float32 in: each placed box's gap to the new box (<= 0: touching)


def _free_sets(state: EnvState, corner: jax.Array, dims: jax.Array, env_config: EnvConfig,
               config: PhysicsConfig) -> _FreeSets:
    """The boxes a scene may simulate free: the movable carriers, then (`free_neighbours`) the others."""
    lo = state.placed_corner.astype(jnp.float32)
    new_lo = corner.astype(jnp.float32)
    gap_new = _aabb_gap(new_lo, new_lo + dims.astype(jnp.float32), lo, lo + state.placed_dims.astype(jnp.float32))
    direct = _direct_carriers(state, corner, dims, env_config)
    carries, _ = _carrying(state, env_config)
    closure = _carrier_closure(direct, carries, env_config)
    carried = _may_move(closure, state, env_config, config)
    if config.free_neighbours:  # never a carrier: solid ones stay static with `solid_carriers_static`
        valid = jnp.arange(env_config.num_boxes) < state.num_placed
        on_carried = jnp.any(carries & carried[None, :], axis=1)  # resting on a movable carrier
        extra = valid & ~closure & (on_carried | (gap_new <= config.neighbour_gap))
    else:
        extra = jnp.zeros_like(carried)
    return _FreeSets(direct, carries, carried, extra, gap_new)


def free_candidates(
    state: EnvState, corner: jax.Array, dims: jax.Array, env_config: EnvConfig, config: PhysicsConfig
) -> jax.Array:
    """(B,) bool: the boxes that may move: the carriers (solid ones static with `solid_carriers_static`)
    and, with `free_neighbours`, the boxes on them and beside the new box."""
    sets = _free_sets(state, corner, dims, env_config, config)
    return sets.carried | sets.extra


def _top(score: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """The k best of (B,) scores: (k,) bool used (score finite) and (k,) int32 index, any k >= 0."""
    padded = jnp.concatenate([score, jnp.full((max(0, k - score.shape[0]),), -jnp.inf)])
    if k == 0:
        return jnp.zeros((0,), bool), jnp.zeros((0,), jnp.int32)
    best, index = jax.lax.top_k(padded, k)
    return jnp.isfinite(best), jnp.minimum(index, score.shape[0] - 1).astype(jnp.int32)


class SceneBoxes(NamedTuple):
    """Which placed boxes a scene holds (indices into the placed-box arrays, B of them)."""

    free_used: jax.Array  # (F-1,) bool: the free slot holds a box
    free_pick: jax.Array  # (F-1,) int32: its index
    static_active: jax.Array  # (S,) bool
    static_pick: jax.Array  # (S,) int32
    static_candidate: jax.Array  # (B,) bool: within `neighbour_gap` of the new box or a free one (before the cap)
    gap_new: jax.Array  # (B,) float32 in: each placed box's gap to the new box (<= 0: touching)


def scene_boxes(state: EnvState, corner: jax.Array, dims: jax.Array, env_config: EnvConfig,
                config: PhysicsConfig) -> SceneBoxes:
    """The free and static boxes of the scene of a new box of oriented dims (3,) at corner (3,).

    Free: the highest carriers that may move (they move first when the new box pushes), at most
    `max_free` - 1, ties by index; with `free_neighbours`, then the boxes resting on those carriers
    and those beside the new box, highest first, in the slots left. Static: the other boxes within
    `neighbour_gap` of the new box or any free carrier, at most `max_static`: with `static_new_box_first`, those carrying the new box or a
    free one, then the new box's neighbours by their gap to it, then the rest by their gap to the
    nearest free box; without, all by that nearest gap. Ties by index.
    """
    num_boxes = env_config.num_boxes
    valid = jnp.arange(num_boxes) < state.num_placed
    lo = state.placed_corner.astype(jnp.float32)
    hi = lo + state.placed_dims.astype(jnp.float32)

    sets = _free_sets(state, corner, dims, env_config, config)
    direct, carries, gap_new = sets.direct, sets.carries, sets.gap_new
    height_rank = lo[:, 2] * num_boxes + jnp.arange(num_boxes)  # < (height_limit + 1) * B
    free_score = jnp.where(sets.carried, height_rank + (env_config.height_limit + 1) * num_boxes,
                           jnp.where(sets.extra, height_rank, -jnp.inf))  # carriers before the extras
    free_used, free_pick = _top(free_score, config.max_free - 1)
    is_free = jnp.zeros((num_boxes,), bool).at[free_pick].max(free_used)

    gap_free = _aabb_gap(lo[free_pick][:, None], hi[free_pick][:, None], lo[None], hi[None])  # (F-1, B)
    gap_free = jnp.where(free_used[:, None], gap_free, jnp.inf)
    gap = jnp.minimum(gap_new, jnp.min(gap_free, axis=0, initial=jnp.inf))
    static_candidate = valid & ~is_free & (gap <= config.neighbour_gap)
    if config.static_new_box_first:
        holds = direct | jnp.any(carries & is_free[:, None], axis=0)
        near_new = gap_new <= config.neighbour_gap
        tier = jnp.where(holds, 2, jnp.where(near_new, 1, 0))
        rank_gap = jnp.where(near_new & ~holds, gap_new, gap)
    else:
        tier, rank_gap = jnp.zeros((num_boxes,), jnp.int32), gap
    tier = jnp.where(static_candidate, tier, -1)  # non-candidates last
    order = jnp.lexsort((jnp.arange(num_boxes), rank_gap, -tier))  # the last key sorts first
    picked = jnp.concatenate([order, jnp.zeros((max(0, config.max_static - num_boxes),), order.dtype)])
    static_pick = picked[: config.max_static].astype(jnp.int32)
    static_active = static_candidate[static_pick] & (jnp.arange(config.max_static) < num_boxes)
    return SceneBoxes(free_used, free_pick, static_active, static_pick, static_candidate, gap_new)


def _unused_slot_positions(num_free: int, num_static: int, free_height: float) -> tuple[jax.Array, jax.Array]:
    """Centres (in) for unused slots, far from the pallet and from each other: (F, 3) free boxes of half
    size 1 in, 40 in apart at `free_height` (1 in: on the floor), and (S, 3) static ones far below the floor."""
    far = 1000.0 + 40.0 * jnp.arange(num_free, dtype=jnp.float32)
    free = jnp.stack([far, jnp.zeros_like(far), jnp.full_like(far, free_height)], axis=-1)
    static = jnp.stack(
        [-1000.0 - 40.0 * jnp.arange(num_static, dtype=jnp.float32),
         jnp.zeros((num_static,)), jnp.full((num_static,), -1000.0)], axis=-1
    )  # fmt: skip
    return free, static


def local_scene(
    state: EnvState,
    corner: jax.Array,
    dims: jax.Array,
    mass: jax.Array,
    noise: Noise,
    env_config: EnvConfig,
    config: PhysicsConfig,
) -> Scene:
    """The simulated neighbourhood of a new box of oriented dims (3,) at corner (3,) (inches).

    The new box gets the noise (its centre shifted by (dx, dy), turned by yaw) and starts
    `drop_height` above its resting height; placed boxes sit at their settled poses.
    """
    num_free, num_static = config.max_free, config.max_static
    boxes = scene_boxes(state, corner, dims, env_config, config)
    free_used, free_pick = boxes.free_used, boxes.free_pick
    static_active, static_pick = boxes.static_active, boxes.static_pick

    half = state.placed_dims.astype(jnp.float32) / 2.0
    new_half = dims.astype(jnp.float32) / 2.0
    new_centre = corner.astype(jnp.float32) + new_half + jnp.array([0.0, 0.0, config.drop_height])
    new_centre = new_centre + jnp.stack([noise.dx, noise.dy, jnp.zeros_like(noise.dx)])

    free_half = jnp.concatenate([new_half[None], half[free_pick]])
    free_position = jnp.concatenate([new_centre[None], state.placed_position[free_pick]])
    free_quaternion = jnp.concatenate([yaw_quaternion(noise.yaw)[None], state.placed_quaternion[free_pick]])
    free_mass = jnp.concatenate([jnp.reshape(mass, (1,)), state.placed_masses[free_pick]])
    free_index = jnp.concatenate([jnp.array([-1], jnp.int32), jnp.where(free_used, free_pick, -2)])
    # Unused free slots: small boxes resting on the floor far from the pallet; unused static slots far
    # below the floor (static geoms never touch the floor or each other).
    unused_position, static_far = _unused_slot_positions(num_free, num_static, 1.0)
    active = free_index > -2
    free_half = jnp.where(active[:, None], free_half, 1.0)
    free_position = jnp.where(active[:, None], free_position, unused_position)
    free_quaternion = jnp.where(active[:, None], free_quaternion, jnp.array(IDENTITY_QUATERNION))
    free_mass = jnp.where(active, free_mass, 1.0)

    static_half = jnp.where(static_active[:, None], half[static_pick], 1.0)
    static_position = jnp.where(static_active[:, None], state.placed_position[static_pick], static_far)
    static_quaternion = jnp.where(
        static_active[:, None], state.placed_quaternion[static_pick], jnp.array(IDENTITY_QUATERNION)
    )
    return Scene(
        free_half_size=free_half,
        free_position=free_position,
        free_quaternion=free_quaternion,
        free_mass=free_mass,
        free_index=free_index,
        static_half_size=static_half,
        static_position=static_position,
        static_quaternion=static_quaternion,
        static_active=static_active,
    )


# ---------------------------------------------------------------------------------------------
# MJX rollouts
# ---------------------------------------------------------------------------------------------


def scene_xml(num_free: int, num_static: int, config: PhysicsConfig) -> str:
    """MJCF for F free boxes, S static boxes on the world body and the floor; sizes set per rollout."""
    parts = [
        "<mujoco model='palletjax-scene'>",
        f"<option timestep='{config.timestep}' iterations='{config.solver_iterations}' "
        f"ls_iterations='{config.line_search_iterations}' solver='Newton' cone='pyramidal' "
        "jacobian='dense'><flag eulerdamp='disable'/></option>",
        f"<default><geom friction='{config.friction} 0.005 0.0001' condim='3'/></default>",
        "<worldbody><geom name='floor' type='plane' size='0 0 1'/>",
    ]
    if config.contacts_per_free_body > 0:
        cap = config.contacts_per_free_body * num_free
        parts.insert(1, f"<custom><numeric name='max_contact_points' data='{cap}'/></custom>")
    for s in range(num_static):
        parts.append(f"<geom name='static{s}' type='box' size='0.01 0.01 0.01' pos='{-20 - s} 0 -20'/>")
    for f in range(num_free):
        parts.append(
            f"<body name='free{f}' pos='{20 + f} 0 1'><freejoint/>"
            "<geom type='box' size='0.05 0.05 0.05' mass='1'/></body>"
        )
    parts.append("</worldbody></mujoco>")
    return "".join(parts)


@functools.lru_cache(maxsize=16)
def scene_model(num_free: int, num_static: int, config: PhysicsConfig) -> tuple[mujoco.MjModel, mjx.Model]:
    """The compiled C model and its MJX copy for a scene layout (cached per layout and config)."""
    model = mujoco.MjModel.from_xml_string(scene_xml(num_free, num_static, config))
    if config.mjx_impl == "warp":
        _require_warp()
    # Called first under a trace (simulate inside jit), put_model would cache tracers that leak into
    # every later trace: build concrete arrays whatever the context.
    with jax.ensure_compile_time_eval():
        mjx_model = mjx.put_model(model, impl=config.mjx_impl)
    if config.mjx_impl == "warp":
        # Warp's own overflow messages off (one print per scene and step where the 8 Newton iterations
        # do not converge, as MJX-JAX runs them silently); its buffers' overflow is raised by the labeller.
        mjx_model = mjx_model.replace(opt=mjx_model.opt.replace(_impl=mjx_model.opt._impl.replace(warn_overflow=0)))
    return model, mjx_model


def _require_warp() -> None:
    """ImportError with the install line if MuJoCo Warp's `warp` package is missing."""
    if importlib.util.find_spec("warp") is None:
        raise ImportError("PhysicsConfig.mjx_impl='warp' needs the warp-lang package: "
                          "pip install -e '.[warp]' (or mujoco-mjx[warp])")


def _warp_data(num_free: int, num_static: int, config: PhysicsConfig, batch: int) -> mjx.Data:
    """MuJoCo Warp's Data for a batch of `batch` scenes of the layout, built inside the trace: its
    buffers hold `contacts_per_free_body * (F + S)` contacts a scene (one buffer the batch shares) and
    4 constraint rows a contact (pyramidal cone, condim 3) in each scene."""
    model, _ = scene_model(num_free, num_static, config)
    capacity = config.contacts_per_free_body * (num_free + num_static)
    with jax.ensure_compile_time_eval():
        host = jax.device_get(mjx.make_data(model, impl="warp", naconmax=capacity * batch, njmax=4 * capacity))

    def constant(leaf):
        # Most leaves are one value throughout (the contact buffers): a broadcast, not a constant
        # of naconmax entries folded into the program.
        if not isinstance(leaf, np.ndarray) or leaf.size <= 1 or not np.all(leaf == leaf.flat[0]):
            return jnp.asarray(leaf) if isinstance(leaf, np.ndarray) else leaf
        return jnp.full(leaf.shape, leaf.flat[0], leaf.dtype)

    return jax.tree.map(constant, host)


def _box_inertia(half: jax.Array, mass: jax.Array) -> jax.Array:
    """(..., 3) half sizes (m), (...,) kg -> (..., 3) principal inertia of a solid box."""
    xp = np if isinstance(half, np.ndarray) else jnp  # the C local reference runs no JAX
    squared = half**2
    return mass[..., None] / 3.0 * xp.stack(
        [squared[..., 1] + squared[..., 2], squared[..., 0] + squared[..., 2], squared[..., 0] + squared[..., 1]],
        axis=-1,
    )


def _scene_model(model: mjx.Model, scene: Scene) -> mjx.Model:
    """The MJX model with this scene's sizes, static poses, masses and inertias (SI)."""
    free_half = scene.free_half_size * INCH
    inertia = _box_inertia(free_half, scene.free_mass)
    geom_size = jnp.concatenate([model.geom_size[:1], scene.static_half_size * INCH, free_half])
    num_static = scene.static_half_size.shape[0]
    geom_pos = model.geom_pos.at[1 : 1 + num_static].set(scene.static_position * INCH)
    geom_quat = model.geom_quat.at[1 : 1 + num_static].set(scene.static_quaternion)
    body_mass = model.body_mass.at[1:].set(scene.free_mass)
    body_inertia = model.body_inertia.at[1:].set(inertia)
    # As mj_setConst computes them for a free box at rest: [1/m, mean(1/I)].
    invweight = jnp.stack([1.0 / scene.free_mass, jnp.mean(1.0 / inertia, axis=-1)], axis=-1)
    body_invweight0 = model.body_invweight0.at[1:].set(invweight)
    rbound = jnp.linalg.norm(geom_size, axis=-1).at[0].set(0.0)
    model = model.replace(
        geom_size=geom_size,
        geom_pos=geom_pos,
        geom_quat=geom_quat,
        geom_rbound=rbound,
        body_mass=body_mass,
        body_inertia=body_inertia,
        body_invweight0=body_invweight0,
    )
    if model.impl != mjx.Impl.WARP:
        return model
    # MuJoCo Warp reads more of what its put_model derived (its set_const), here as mj_setConst derives
    # them for boxes: bounding boxes (centre 0, the half sizes), each free body its own subtree, a free
    # joint's dof weights [1/m x3, mean(1/I) x3].
    free_mass = scene.free_mass
    dof_invweight0 = jnp.concatenate(
        [jnp.repeat(1.0 / free_mass[:, None], 3, axis=1), jnp.repeat(invweight[:, 1:], 3, axis=1)], axis=1)
    return model.replace(
        geom_aabb=model.geom_aabb.at[1:, 1].set(geom_size[1:]),
        body_subtreemass=model.body_subtreemass.at[1:].set(free_mass).at[0].set(jnp.sum(free_mass)),
        dof_invweight0=dof_invweight0.reshape(-1),
    )


class Rollout(NamedTuple):
    stable: jax.Array  # () bool: every active free box within the move and turn thresholds
    position: jax.Array  # (F, 3) in, settled centres
    quaternion: jax.Array  # (F, 4), settled orientations


def _settle(model: mjx.Model, qpos: jax.Array, qvel: jax.Array, warmstart: jax.Array, num_steps: int,
            limit: jax.Array | None = None, template: mjx.Data | None = None):
    """num_steps MJX steps from (qpos (7F,), qvel (6F,), the solver's qacc warm start (6F,)): the same
    three after, so a rollout can go on in a later call exactly where it stopped, and () bool whether
    MuJoCo Warp's buffers overflowed on any step (always False on MJX-JAX). With `limit` (a traced step
    count), the steps from the limit on leave the state as it was. MuJoCo Warp needs `template`
    (`_warp_data`); it keeps a static geom's world pose from that Data, so the scene's are set here."""
    if model.impl == mjx.Impl.WARP:
        statics = slice(1, model.ngeom - model.nbody + 1)  # after the floor, before one geom per free body
        shape = template.geom_xmat[statics].shape
        xmat = jax.vmap(mjx_math.quat_to_mat)(model.geom_quat[statics]).reshape(shape)
        data = template.replace(geom_xpos=template.geom_xpos.at[statics].set(model.geom_pos[statics]),
                                geom_xmat=template.geom_xmat.at[statics].set(xmat))
    else:
        data = mjx.make_data(model, impl=model.impl)
    data = data.replace(qpos=qpos, qvel=qvel, qacc_warmstart=warmstart)

    def body(carry, index):
        data, overflow = carry
        stepped = mjx.step(model, data)
        keep = True if limit is None else index < limit
        if model.impl == mjx.Impl.WARP:  # Warp counts past its buffers and drops what does not fit:
            impl = stepped._impl  # candidate pairs (ncollision) and contacts (nacon) of the batch, rows (nefc)
            overflow |= keep & ((jnp.max(impl.ncollision) > impl.naconmax) | (jnp.max(impl.nacon) > impl.naconmax)
                                | (jnp.max(impl.nefc) > impl.njmax))
        if limit is None:
            return (stepped, overflow), None
        return (stepped.replace(**{field: jnp.where(keep, getattr(stepped, field), getattr(data, field))
                                   for field in ("qpos", "qvel", "qacc_warmstart")}), overflow), None

    (data, overflow), _ = jax.lax.scan(body, (data, jnp.bool_(False)), jnp.arange(num_steps))
    return data.qpos, data.qvel, data.qacc_warmstart, overflow


def _judge(scene: Scene, qpos: jax.Array, config: PhysicsConfig) -> Rollout:
    """The verdict on a scene's free boxes at qpos (7F,): every active one within the thresholds."""
    final = qpos.reshape(-1, 7)
    position = final[:, :3] / INCH
    quaternion = final[:, 3:] / jnp.linalg.norm(final[:, 3:], axis=-1, keepdims=True)
    moved = jnp.linalg.norm(position - scene.free_position, axis=-1)
    turned = rotation_angle(scene.free_quaternion, quaternion)
    ok = (moved < config.move_threshold) & (turned < config.turn_threshold) & jnp.all(jnp.isfinite(final), -1)
    return Rollout(jnp.all(ok | ~scene.free_active), position, quaternion)


def _at_rest(scene: Scene, qvel: jax.Array, config: PhysicsConfig) -> jax.Array:
    """() bool: every active free box slower than rest_speed (in/s) and rest_spin (deg/s); qvel (6F,)."""
    velocity = qvel.reshape(-1, 6)  # a free joint's (linear m/s, angular rad/s)
    slow = (jnp.linalg.norm(velocity[:, :3], axis=-1) / INCH < config.rest_speed) & (
        jnp.rad2deg(jnp.linalg.norm(velocity[:, 3:], axis=-1)) < config.rest_spin
    )
    return jnp.all(slow | ~scene.free_active)


def _initial_qpos(scene: Scene) -> jax.Array:
    """(7F,) MuJoCo qpos of a scene's free boxes (SI); NumPy leaves give NumPy (the C local reference)."""
    xp = np if isinstance(scene.free_position, np.ndarray) else jnp
    return xp.concatenate([scene.free_position * INCH, scene.free_quaternion], axis=-1).reshape(-1)


def simulate(scene: Scene, config: PhysicsConfig) -> Rollout:
    """Settle one scene in MJX for `config.num_steps` steps and judge it. vmap for batches. MJX-JAX only:
    MuJoCo Warp sizes its buffers by the batch, which only the `Labeller`'s rollouts know."""
    if config.mjx_impl != "jax":
        raise ValueError(f"simulate (and the physics judge) run mjx_impl='jax', got {config.mjx_impl!r}: "
                         "MuJoCo Warp runs in the Labeller")
    num_free, num_static = scene.free_half_size.shape[0], scene.static_half_size.shape[0]
    _, base = scene_model(num_free, num_static, config)
    model = _scene_model(base, scene)
    zeros = jnp.zeros((6 * num_free,))
    qpos, _, _, _ = _settle(model, _initial_qpos(scene), zeros, zeros, config.num_steps)
    return _judge(scene, qpos, config)


class Flight(NamedTuple):
    """Rollouts in progress, one per batch slot (B,): each goes on from where the last segment left it."""

    scene: Scene  # (B, ...) the scene with its draw of the noise applied
    qpos: jax.Array  # (B, 7F)
    qvel: jax.Array  # (B, 6F)
    warmstart: jax.Array  # (B, 6F) the solver's qacc warm start
    steps: jax.Array  # (B,) int32 steps simulated so far


class Checked(NamedTuple):
    """What the check after a segment says of each slot (B,)."""

    finished: jax.Array  # bool: the verdict is settled (or the settle time is over)
    stable: jax.Array  # bool: the verdict (meaningful where finished)
    overflow: jax.Array  # bool: MuJoCo Warp's contact or constraint buffers overflowed in the segment


def _advance(flight: Flight, config: PhysicsConfig) -> tuple[Flight, Checked]:
    """One segment (`config.segment_steps`) of every slot's rollout, then the check."""
    num_free, num_static = flight.scene.free_half_size.shape[1], flight.scene.static_half_size.shape[1]
    _, base = scene_model(num_free, num_static, config)

    segment = config.segment_steps
    ragged = config.num_steps % segment != 0  # the last segment is cut short at num_steps
    template = None
    if config.mjx_impl == "warp":
        template = _warp_data(num_free, num_static, config, flight.steps.shape[0])

    def one(scene, qpos, qvel, warmstart, steps):
        limit = config.num_steps - steps if ragged else None
        qpos, qvel, warmstart, overflow = _settle(_scene_model(base, scene), qpos, qvel, warmstart, segment, limit,
                                                  template)
        steps = jnp.minimum(steps + segment, config.num_steps)
        stable = _judge(scene, qpos, config).stable
        rest = _at_rest(scene, qvel, config) & (steps >= config.rest_steps)
        finished = (steps >= config.num_steps) | (config.early_exit & (~stable | rest))
        return Flight(scene, qpos, qvel, warmstart, steps), Checked(finished, stable, overflow)

    return jax.vmap(one)(*flight)


# ---------------------------------------------------------------------------------------------
# Labels
# ---------------------------------------------------------------------------------------------


class CellPlan(NamedTuple):
    """Which cells of a (state, box) pair need simulation, and the answer for those that do not."""

    simulate: jax.Array  # (L, W) bool
    decided: jax.Array  # (L, W) float32, the probability of cells not simulated
    resting_height: jax.Array  # (L, W) int32


def solid_boxes(state: EnvState, config: EnvConfig) -> jax.Array:
    """(B,) bool: placed boxes whose whole base rests on the floor or on solid boxes, recursively.

    Uses the nominal grid poses: a solid box has no overhang anywhere below it.
    """
    valid = jnp.arange(config.num_boxes) < state.num_placed
    carries, area = _carrying(state, config)
    base_area = state.placed_dims[:, 0] * state.placed_dims[:, 1]
    full_base = jnp.sum(jnp.where(carries, area, 0), axis=1) == base_area
    on_floor = state.placed_corner[:, 2] == 0
    solid = valid & on_floor
    for _ in range(_stack_depth(config)):
        carriers_solid = jnp.all(~carries | solid[None, :], axis=1)
        solid = valid & (on_floor | (full_base & carriers_solid))
    return solid


class Surroundings(NamedTuple):
    """What a box turned or tipping at each corner cell can touch; every field (L, W)."""

    ring_max: jax.Array  # int32 in: the highest cell within the ring outside the footprint (0 off the pallet)
    lower_max: jax.Array  # int32 in: the highest cell of footprint and ring below the resting height (-1: none)
    reach_slack: jax.Array  # float32 in: the centre's slack in the 16-normal polygon of the footprint
    # and ring cells at the resting height (what a box turned by the noise may stand on); < 0 outside
    square_inside: jax.Array  # bool: the square of half-size `margin` around the centre lies inside the
    # convex hull of the supported footprint cells (so the centre is at least `margin` inside it);
    # a sufficient test, exact for rectangular supports


def _surroundings(
    heightmap: jax.Array, dims: jax.Array, resting: jax.Array, ring: int, margin: jax.Array, config: EnvConfig
) -> Surroundings:
    """Surroundings of a box of oriented dims (3,) resting at `resting` (L, W) on every corner cell;
    `margin` (L, W) in is the half-size of the square around the centre that `square_inside` tests.

    (K + 2 ring)^2 shifted views, 16 hull normals each: fine once per labelled pair, too slow for
    every env step.
    """
    size_x, size_y = config.pallet_length, config.pallet_width
    k = config.max_footprint
    padded = jnp.pad(heightmap.astype(jnp.int32), ((ring, k - 1 + ring), (ring, k - 1 + ring)))
    centre = dims[:2].astype(jnp.float32) / 2.0
    ring_max = jnp.zeros((size_x, size_y), jnp.int32)
    lower_max = jnp.full((size_x, size_y), -1, jnp.int32)
    reach = [jnp.full((size_x, size_y), -jnp.inf, jnp.float32) for _ in geometry.HULL_DIRECTIONS]
    # A point p is in the convex hull of the supported cells if each closed quadrant around it holds
    # a supported point (no line through p then has them all strictly on one side). The square of
    # half-size `margin` around the centre is inside iff its 4 corners are: 4 x 4 quadrant flags.
    signs = ((1, 1), (1, -1), (-1, 1), (-1, -1))
    corners = [(centre[0] + sx * margin, centre[1] + sy * margin) for sx, sy in signs]
    quadrant = [[jnp.zeros((size_x, size_y), bool) for _ in signs] for _ in signs]
    for i in range(-ring, k + ring):
        for j in range(-ring, k + ring):
            heights = padded[i + ring : i + ring + size_x, j + ring : j + ring + size_y]
            inside = (i >= 0) & (i < dims[0]) & (j >= 0) & (j < dims[1])
            near = (i < dims[0] + ring) & (j < dims[1] + ring)
            ring_max = jnp.where(near & ~inside, jnp.maximum(ring_max, heights), ring_max)
            lower_max = jnp.where(near & (heights < resting), jnp.maximum(lower_max, heights), lower_max)
            level = near & (heights == resting)
            supported = inside & (heights == resting)  # the unit cell [i, i+1] x [j, j+1]
            for c, (px, py) in enumerate(corners):
                for q, (qx, qy) in enumerate(signs):
                    reaches_x = (i + 1 >= px) if qx > 0 else (i <= px)
                    reaches_y = (j + 1 >= py) if qy > 0 else (j <= py)
                    quadrant[c][q] = quadrant[c][q] | (supported & reaches_x & reaches_y)
            for d, (a, b) in enumerate(geometry.HULL_DIRECTIONS):
                value = a * (i + 0.5) + b * (j + 0.5) + 0.5 * (abs(a) + abs(b))
                reach[d] = jnp.where(level, jnp.maximum(reach[d], value), reach[d])
    reach_slack = jnp.full((size_x, size_y), jnp.inf, jnp.float32)
    for d, (a, b) in enumerate(geometry.HULL_DIRECTIONS):
        slack = (reach[d] - (a * centre[0] + b * centre[1])) / float(np.hypot(a, b))
        reach_slack = jnp.minimum(reach_slack, slack)
    square_inside = functools.reduce(jnp.logical_and, [flag for flags in quadrant for flag in flags])
    return Surroundings(ring_max, lower_max, reach_slack, square_inside)


def pose_offsets(state: EnvState) -> jax.Array:
    """(B,) in: how far each placed box's settled pose may put its edges from the grid's nominal ones:
    the centre's offset plus the half-diagonal times the turn (0 under an analytic judge)."""
    nominal = state.placed_corner.astype(jnp.float32) + state.placed_dims.astype(jnp.float32) / 2.0
    shift = jnp.linalg.norm(state.placed_position - nominal, axis=-1)
    half_diagonal = jnp.linalg.norm(state.placed_dims.astype(jnp.float32), axis=-1) / 2.0
    turn = jnp.deg2rad(rotation_angle(jnp.asarray(IDENTITY_QUATERNION), state.placed_quaternion))
    placed = jnp.arange(state.placed_dims.shape[0]) < state.num_placed
    return jnp.where(placed, shift + half_diagonal * turn, 0.0)  # unplaced rows hold zero quaternions


class CellConditions(NamedTuple):
    """What `plan_cells` decides a cell by, every field (L, W): the statics each shortcut tests."""

    feasible: jax.Array  # bool: on the pallet and under the height limit
    resting_height: jax.Array  # int32 in
    no_wall: jax.Array  # bool: no cell of the ring is taller than the resting height
    on_solid: jax.Array  # bool: every box under the footprint at the resting height is solid (`solid_boxes`)
    square_inside: jax.Array  # bool: the square of half-size `margin` around the centre is inside the supported hull
    outside: jax.Array  # bool: the centre is more than `margin` outside the supported hull and the reach polygon
    clear_below: jax.Array  # bool: nothing of footprint or ring below the resting height within the tipping drop
    margin: jax.Array  # float32 in: decide_margin plus the carriers' pose offsets


def cell_conditions(state: EnvState, dims: jax.Array, env_config: EnvConfig, config: PhysicsConfig) -> CellConditions:
    """The statics of every corner cell of a (state, box of oriented dims (3,)) pair that `plan_cells`
    combines into its shortcuts (see there); `outside` and `clear_below` are False unless
    `config.skip_toppling`, whose centre-of-mass features they need."""
    features = geometry.placement_features(state.heightmap, dims, env_config, with_com=config.skip_toppling)
    resting = features.resting_height
    lo, hi = state.placed_corner, state.placed_corner + state.placed_dims
    cells_x = jnp.arange(env_config.pallet_length)[None, :, None]
    cells_y = jnp.arange(env_config.pallet_width)[None, None, :]
    touches = (  # (B, L, W): box j's top carries a footprint with its corner on the cell
        (cells_x < hi[:, 0, None, None]) & (cells_x + dims[0] > lo[:, 0, None, None])
        & (cells_y < hi[:, 1, None, None]) & (cells_y + dims[1] > lo[:, 1, None, None])
        & (hi[:, 2, None, None] == resting[None])
        & (jnp.arange(env_config.num_boxes) < state.num_placed)[:, None, None]
    )  # fmt: skip
    offset = jnp.max(jnp.where(touches, pose_offsets(state)[:, None, None], 0.0), axis=0)
    margin = config.decide_margin + offset  # (L, W) in
    around = _surroundings(state.heightmap, dims, resting, config.decide_ring, margin, env_config)
    on_solid = ~jnp.any(touches & ~solid_boxes(state, env_config)[:, None, None], axis=0)
    if config.skip_toppling:
        diagonal = jnp.sqrt(jnp.sum(dims[:2].astype(jnp.float32) ** 2))  # in
        catch = diagonal * np.tan(np.deg2rad(1.5 * config.turn_threshold))  # in of drop
        clear_below = (resting - around.lower_max) > catch
        outside = (features.com_slack < -margin) & (around.reach_slack < -margin)
    else:
        clear_below = outside = jnp.zeros_like(features.geometric)
    return CellConditions(features.geometric, resting, around.ring_max <= resting, on_solid, around.square_inside,
                          outside, clear_below, margin)


def plan_cells(state: EnvState, dims: jax.Array, env_config: EnvConfig, config: PhysicsConfig) -> CellPlan:
    """Which cells need simulating; the others are decided by statics alone.

    Off the pallet or over the height limit: 0. The rest, each shortcut a PhysicsConfig switch, with
    a ring of `decide_ring` cells around the footprint and a margin d = `decide_margin` plus the
    largest `pose_offsets` of the boxes the footprint rests on:
      * skip_floor: on the floor, no taller box in the ring (a turned box would push into it): 1;
      * skip_solid: every box it rests on is solid (`solid_boxes`: nothing below can tip or slide),
        the square of half-size d around its centre lies in the hull of its supported cells, and no
        taller box is in the ring: 1;
      * skip_toppling: its centre is outside the hull of its supported cells by more than d (the
        16-normal polygon circumscribes the hull, so its slack is an upper bound), and outside that
        of the footprint and ring cells at the resting height too (a turned box may reach those), no
        taller box is in the ring, and no cell of footprint or ring below the resting height lies
        within the drop that would catch the box before it turns 1.5 x `turn_threshold`: it tips
        about a hull edge and falls: 0.
    d covers the placement noise (4 sigma of 0.05 in is 0.2 in); the agreement experiment measures
    what is left. `cell_conditions` gives the statics these combine.
    """
    return plan_from_conditions(cell_conditions(state, dims, env_config, config), config)


def plan_from_conditions(c: CellConditions, config: PhysicsConfig) -> CellPlan:
    """`plan_cells`'s decision from its statics: conditions computed with skip_toppling on serve any
    `config` (the toppling statics are read only where config.skip_toppling is)."""
    up = c.resting_height > 0
    decided_stable = (~up & c.no_wall) if config.skip_floor else jnp.zeros_like(c.feasible)
    if config.skip_solid:
        decided_stable = decided_stable | (c.on_solid & c.square_inside & c.no_wall & up)
    decided_unstable = (c.outside & c.no_wall & c.clear_below & up) if config.skip_toppling else jnp.zeros_like(c.feasible)
    decided = (decided_stable | decided_unstable) & c.feasible
    return CellPlan(
        simulate=c.feasible & ~decided,
        decided=jnp.where(c.feasible & decided_stable, 1.0, 0.0).astype(jnp.float32),
        resting_height=c.resting_height,
    )


def _cell_corner(state: EnvState, dims: jax.Array, cell: jax.Array, env_config: EnvConfig) -> jax.Array:
    """(3,) int32 corner (x, y, resting height) of a box of oriented dims (3,) at flat cell x * W + y."""
    x, y = cell // env_config.pallet_width, cell % env_config.pallet_width
    return jnp.stack([x, y, geometry.resting_height(state.heightmap, dims, env_config)[x, y]])


def _cell_scenes(
    states: EnvState,
    dims: jax.Array,
    masses: jax.Array,
    pair: jax.Array,
    cell: jax.Array,
    env_config: EnvConfig,
    config: PhysicsConfig,
) -> Scene:
    """(M,) pairs and flat cells -> their noise-free scenes, a Scene of (M, F or S, ...) leaves.

    Which boxes are free or static does not depend on the draw, so it is selected once per cell; the
    rollouts then shift and turn only the new box (free slot 0) per draw, exactly as local_scene would.
    """

    def one(pair_index, cell_index):
        state = jax.tree.map(lambda leaf: leaf[pair_index], states)
        box = dims[pair_index]
        corner = _cell_corner(state, box, cell_index, env_config)
        return local_scene(state, corner, box, masses[pair_index], Noise(0.0, 0.0, 0.0), env_config, config)

    return jax.vmap(one)(pair, cell)


def _fresh_flight(
    key: jax.Array, scenes: Scene, pair: jax.Array, cell: jax.Array, draw: jax.Array, num_draws: int,
    params: PhysicsParams,
) -> Flight:
    """(B,) noise-free scenes of (pair, flat cell) and a draw index each in 0..K-1 -> rollouts at their start.

    The draw is the `draw`-th of the cell's K (`cell_noise`), whatever the batch: the new box (free
    slot 0) is shifted and turned by it, exactly as local_scene would.
    """

    def one(nominal: Scene, pair_index, cell_index, draw_index):
        noise = jax.tree.map(lambda part: part[draw_index], cell_noise(key, pair_index, cell_index, num_draws, params))
        scene = _drawn(nominal, noise)
        zeros = jnp.zeros((6 * scene.free_half_size.shape[0],))
        return Flight(scene, _initial_qpos(scene), zeros, zeros, jnp.int32(0))

    return jax.vmap(one)(scenes, pair, cell, draw)


def _drawn(nominal: Scene, noise: Noise) -> Scene:
    """A noise-free scene with one draw (scalar dx, dy in, yaw rad) applied to its new box (free slot 0),
    exactly as local_scene applies it."""
    return nominal.replace(
        free_position=nominal.free_position.at[0].add(jnp.stack([noise.dx, noise.dy, jnp.zeros_like(noise.dx)])),
        free_quaternion=nominal.free_quaternion.at[0].set(yaw_quaternion(noise.yaw)),
    )


def drawn_scenes(key: jax.Array, states: EnvState, dims: jax.Array, masses: jax.Array, pair: jax.Array,
                 cell: jax.Array, env_config: EnvConfig, config: PhysicsConfig,
                 params: PhysicsParams = PhysicsParams()) -> Scene:
    """The scenes the MJX rollouts of (M,) (pair, flat cell) run under `Labeller.rollout_cells(key, ...)`:
    a Scene of (M, K, F or S, ...) leaves with `max_free` free slots (a cell routed to a smaller tier
    holds the same boxes; the extra slots are unused). For `local_reference_stability`. Built outside
    the labeller's jitted programs, so its floats may differ from theirs in the last place."""
    params = jax.tree.map(jnp.float32, params)
    dims, masses = jnp.asarray(dims, jnp.int32), jnp.asarray(masses, jnp.float32)  # as rollout_cells casts
    nominal = _cell_scenes(states, dims, masses, pair, cell, env_config, config)

    def one(scene: Scene, pair_index, cell_index):
        noise = cell_noise(key, pair_index, cell_index, config.num_draws, params)  # (K,) each
        return jax.vmap(lambda draw: _drawn(scene, draw))(noise)

    return jax.vmap(one)(nominal, pair, cell)


@functools.lru_cache(maxsize=32)
def _advance_program(config: PhysicsConfig, sharding: jax.sharding.NamedSharding):
    """The jitted `_advance` for a config whose fields the rollouts do not read are normalised, shared
    by every Labeller (one per K, per chunk size, per test...) on the same devices."""
    return jax.jit(functools.partial(_advance, config=config), out_shardings=sharding, donate_argnums=0)


def _compiled_advance(config: PhysicsConfig, sharding: jax.sharding.NamedSharding):
    """`_advance_program` of config with the draws, chunk, threshold, shortcut and scene-selection fields
    normalised (the selection decides which boxes fill a scene's slots, not the program that rolls it out)."""
    unread = {"num_draws": 1, "max_rollouts_per_call": 1, "hard_threshold": 0.5, "skip_floor": False,
              "skip_solid": False, "skip_toppling": False, "decide_margin": 0.0, "decide_ring": 0,
              "free_neighbours": False, "static_new_box_first": True, "solid_carriers_static": False,
              "neighbour_gap": 1.0}
    return _advance_program(dataclasses.replace(config, **unread), sharding)


@jax.jit
def _pack_checked(checked: Checked) -> jax.Array:
    """(B,) int8: 4 x overflow + 2 x finished + stable, so a segment's verdicts come to the host in one transfer."""
    return checked.overflow.astype(jnp.int8) * 4 + checked.finished.astype(jnp.int8) * 2 + checked.stable


def _merge(flight: Flight, fresh: Flight, refill: jax.Array) -> Flight:
    """The fresh rollouts in the slots where refill (B,) is set, the flight's elsewhere."""
    return jax.tree.map(lambda old, new: jnp.where(refill.reshape((-1,) + (1,) * (old.ndim - 1)), new, old), flight, fresh)


# in: a parked box's height. The longest segment PhysicsConfig allows (check_every or settle_time, 5 s)
# drops a box from rest 4,828 in; from 6,000 in it is still over 1,000 in above the floor at its end.
PARKED_HEIGHT = 6000.0


def _parked(flight: Flight) -> Flight:
    """A flight of the same shapes (B, ...) whose slots hold nothing that can touch: every free slot
    unused and `PARKED_HEIGHT` up in the air, 40 in apart far from the pallet (re-parked from rest
    before each segment, it falls about 2 in in the default 0.1 s one), every static slot unused far
    below the floor (as `local_scene` parks them). MuJoCo Warp finds no contact there and its solver
    no constraint row, so an idle slot costs a fraction of a rollout; its verdict is never read."""
    _, num_free = flight.scene.free_index.shape
    num_static = flight.scene.static_active.shape[1]
    free_far, static_far = _unused_slot_positions(num_free, num_static, PARKED_HEIGHT)
    identity = jnp.array(IDENTITY_QUATERNION, jnp.float32)
    scene = Scene(
        free_half_size=jnp.ones((num_free, 3)),
        free_position=free_far,
        free_quaternion=jnp.tile(identity, (num_free, 1)),
        free_mass=jnp.ones((num_free,)),
        free_index=jnp.full((num_free,), -2, jnp.int32),
        static_half_size=jnp.ones((num_static, 3)),
        static_position=static_far,
        static_quaternion=jnp.tile(identity, (num_static, 1)),
        static_active=jnp.zeros((num_static,), bool),
    )
    zeros = jnp.zeros((6 * num_free,))
    one = Flight(scene, _initial_qpos(scene), zeros, zeros, jnp.int32(0))
    return jax.tree.map(lambda leaf, like: jnp.broadcast_to(leaf, like.shape).astype(like.dtype), one, flight)


def _free_needed(state: EnvState, dims: jax.Array, cell: jax.Array, env_config: EnvConfig, config: PhysicsConfig):
    """() int32: free bodies the scene of a flat cell needs (the new box, its movable carriers and, with
    `free_neighbours`, the boxes freed after them)."""
    corner = _cell_corner(state, dims, cell, env_config)
    return 1 + jnp.sum(free_candidates(state, corner, dims, env_config, config)).astype(jnp.int32)


class Labels(NamedTuple):
    probability: jax.Array  # (P, L, W) float32, stable fraction over K draws
    hard: jax.Array  # (P, L, W) bool, probability >= hard_threshold
    simulated: jax.Array  # (P, L, W) bool, cells that were simulated (the rest decided analytically)
    num_draws: int  # K


class _CellLabeller:
    """What the MJX and C labellers share: the plan (`plan_cells`: which cells need simulating), the
    scene size of each simulated cell, and the labels made from them by the subclass's
    `rollout_cells(key, states, dims, masses, pair, cell) -> (M, K)`, its engine."""

    def __init__(self, env_config: EnvConfig, config: PhysicsConfig, params: PhysicsParams):
        params.validate()
        self.env_config, self.config, self.params = env_config, config, params
        self._plan = jax.jit(jax.vmap(lambda s, d: plan_cells(s, d, env_config, config)))
        self._free_needed = jax.jit(
            lambda states, dims, pair, cell: jax.vmap(
                lambda p, c: _free_needed(jax.tree.map(lambda leaf: leaf[p], states), dims[p], c, env_config, config)
            )(pair, cell)
        )
        # Each scene size's config: each cell goes to the smallest scene that holds its free boxes.
        self._sized = {size: dataclasses.replace(config, max_free=size, free_tiers=()) for size in config.scene_sizes}

    def _scene_tiers(self, states: EnvState, dims: jax.Array, pair: np.ndarray, cell: np.ndarray) -> np.ndarray:
        """(M,) int: each (pair, flat cell)'s index into `config.scene_sizes`; states and dims padded."""
        sizes = self.config.scene_sizes
        if len(sizes) == 1 or not len(pair):
            return np.zeros(len(pair), np.int64)
        needed = [np.asarray(self._free_needed(states, dims, jnp.asarray(p), jnp.asarray(c)))[:size]
                  for size, p, c in _chunks(pair, cell, self.config.max_rollouts_per_call)]
        return np.searchsorted(np.asarray(sizes), np.minimum(np.concatenate(needed), sizes[-1]))

    def label(self, key: jax.Array, states: EnvState, dims: jax.Array, masses: jax.Array) -> Labels:
        """Args:
          key: PRNG key; draws depend on (key, pair index, cell) only.
          states: batched EnvState (P, ...).
          dims: (P, 3) int32 oriented box dims (inches).
          masses: (P,) float32 kg.
        Returns: Labels with (P, L, W) arrays.
        """
        dims = jnp.asarray(dims, jnp.int32)
        masses = jnp.asarray(masses, jnp.float32)
        plan = self.plan(states, dims)
        to_simulate = np.asarray(plan.simulate)
        pair, x, y = np.nonzero(to_simulate)
        stable = self.rollout_cells(key, states, dims, masses, pair, x * self.env_config.pallet_width + y)
        probability = np.asarray(plan.decided).copy()
        probability[pair, x, y] = stable.mean(axis=1)
        probability = jnp.asarray(probability)
        return Labels(
            probability, probability >= self.config.hard_threshold, jnp.asarray(to_simulate), self.config.num_draws
        )

    def plan(self, states: EnvState, dims: jax.Array) -> CellPlan:
        """Which cells of each pair need simulating: CellPlan of (P, L, W) arrays."""
        count = _check_pairs(states, dims)
        states, dims = _pad_pairs((states, jnp.asarray(dims, jnp.int32)), count)
        return jax.tree.map(lambda leaf: leaf[:count], self._plan(states, dims))

    def close(self) -> None:
        """Release what the engine holds between calls: C's worker processes; MJX holds none."""

    def _checked_cells(self, states: EnvState, dims, masses, pair, cell) -> tuple[int, np.ndarray, np.ndarray]:
        """(P, pair (M,) int32, flat cell (M,) int32), or ValueError naming what is out of range."""
        count = _check_pairs(states, dims, masses)
        pair, cell = np.asarray(pair, np.int32), np.asarray(cell, np.int32)
        cells = self.env_config.pallet_length * self.env_config.pallet_width
        if len(pair) != len(cell) or (len(pair) and not (0 <= pair.min() and pair.max() < count
                                                         and 0 <= cell.min() and cell.max() < cells)):
            raise ValueError(f"pair and cell must have one length, pair indices in 0..{count - 1} and flat cells "
                             f"in 0..{cells - 1} (x * W + y), got {len(pair)} and {len(cell)} entries, pairs "
                             f"{pair.min(initial=0)}..{pair.max(initial=0)}, cells "
                             f"{cell.min(initial=0)}..{cell.max(initial=0)}")
        return count, pair, cell


class Labeller(_CellLabeller):
    """Labels every cell of many (state, oriented box) pairs: the MJX segments compile once per scene
    size and batch width (`_bucket`: at most 4), whatever the number of pairs or draws, and are shared
    by every labeller of one physics setting; the cheap plan and scene selection compile once per
    pair-count bucket (a power of two) too.

    Rollouts are sharded over `devices` (default: every visible device, on every host after
    `jax.distributed.initialize()`): each batch of rollouts is split evenly along a one-axis `Mesh`, the
    states are replicated, and results come back in order. A rollout's noise depends only on
    (key, pair, cell), so labels are identical on any number of devices.
    """

    min_narrow_width = 256  # slots: the tail of a stream narrows no further (see `_rollout_chunks`)
    # MuJoCo Warp: slots with no rollout (a first batch's padding, rollouts finished with none waiting)
    # are parked (`_parked`) before each segment, so the batch spends little on them; their
    # verdicts are never read, so the labels are the same either way (False: they go on simulating).
    park_idle_slots = True

    def __init__(
        self,
        env_config: EnvConfig,
        config: PhysicsConfig = PhysicsConfig(),
        params: PhysicsParams = PhysicsParams(),
        devices: int | None = None,
    ):
        available = jax.devices()
        if devices is not None and not (1 <= devices <= len(available)):
            raise ValueError(f"devices must be in 1..{len(available)} (the visible devices), got {devices}")
        if config.mjx_impl == "warp":
            _require_warp()
            if (devices or len(available)) > 1:
                raise ValueError(f"PhysicsConfig.mjx_impl='warp' labels on one device; pass devices=1 (of the "
                                 f"{len(available)} visible) or run mjx_impl='jax'")
        super().__init__(env_config, config, params)
        self.mesh = jax.sharding.Mesh(np.asarray(available[: devices or len(available)]), ("cells",))
        self._cells_sharding = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec("cells"))
        self._replicated = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec())
        # Per scene size: the rollouts' start, scene selection and draws (cheap to compile; its shapes
        # hold the pair count), and a segment of MJX steps with its check (expensive to compile; its
        # shapes hold only the batch width). PhysicsParams is an argument, not a constant, so new noise
        # scales reuse them.
        sized = self._sized
        # Rollouts come out split over the devices like the cells they belong to (left to the compiler,
        # some leaves came back replicated), so the segments always see one input sharding.
        cells = self._cells_sharding
        self._fresh = {
            size: jax.jit(
                lambda key, states, dims, masses, pair, cell, draw, params, size=size: _fresh_flight(
                    key, _cell_scenes(states, dims, masses, pair, cell, env_config, sized[size]), pair, cell, draw,
                    config.num_draws, params),
                out_shardings=cells)
            for size in sized
        }
        self._advance = {size: _compiled_advance(sized[size], cells) for size in sized}
        self._merge = jax.jit(_merge, out_shardings=cells, donate_argnums=0)
        self._take = jax.jit(lambda flight, index: jax.tree.map(lambda leaf: leaf[index], flight), out_shardings=cells)
        self._park = jax.jit(lambda flight, idle: _merge(flight, _parked(flight), idle), out_shardings=cells,
                             donate_argnums=0)

    def rollout_cells(
        self, key: jax.Array, states: EnvState, dims: jax.Array, masses: jax.Array, pair: np.ndarray, cell: np.ndarray
    ) -> np.ndarray:
        """Simulate the given (pair index, flat cell) list: (M,) each -> (M, K) bool stable, streamed
        through a batch of at most `max_rollouts_per_call` slots per scene size."""
        count, pair, cell = self._checked_cells(states, dims, masses, pair, cell)
        # P padded to a power of two: a new number of pairs mostly reuses the compiled free-body count
        # and scene selection (the MJX rollouts hold no P at all); pair indices, and so the draws,
        # are unchanged.
        states, dims, masses = _pad_pairs((states, jnp.asarray(dims, jnp.int32), jnp.asarray(masses, jnp.float32)),
                                          len(dims))
        key, states, dims, masses, params = jax.tree.map(
            lambda leaf: self._put_any(leaf, self._replicated),
            (key, states, dims, masses, jax.tree.map(jnp.float32, self.params)),
        )
        stable = np.zeros((len(pair), self.config.num_draws), bool)
        tier = self._scene_tiers(states, dims, pair, cell)
        for index, size in enumerate(self.config.scene_sizes):
            rows = np.nonzero(tier == index)[0]
            if len(rows):
                stable[rows] = self._rollout_chunks(size, key, states, dims, masses, params, pair[rows], cell[rows])
        return stable

    def _rollout_chunks(self, free_bodies, key, states, dims, masses, params, pair, cell) -> np.ndarray:
        """(M,) cells through the scene of `free_bodies` free boxes -> (M, K) bool stable.

        The M x K rollouts stream through a batch of at most `max_rollouts_per_call` slots sharded over
        the devices (the `_bucket` shape of M x K if fewer), a segment of `segment_steps` at a time:
        after each, the finished ones leave and waiting ones take their slots. A rollout's steps are
        the same wherever it runs, so only the early exit (a PhysicsConfig switch) changes a verdict.
        Once none wait and at most a quarter of the slots are busy, those rollouts move to the
        narrowest `_bucket` width that holds them (another MJX compilation per width, at most three),
        though never below `min_narrow_width` slots: a GPU runs a batch that narrow in about the time
        of its dispatch.
        """
        draws = self.config.num_draws
        total = len(pair) * draws
        item_cell = np.repeat(np.arange(len(pair)), draws)  # rollout r: cell r // K, draw r % K
        item_draw = np.tile(np.arange(draws, dtype=np.int32), len(pair))
        stable = np.zeros(total, bool)
        chunk = self.config.max_rollouts_per_call
        width = self._width(min(total, chunk))
        slot = np.full(width, -1)  # the rollout in each slot, -1: none
        waiting, flight = 0, None
        while True:
            empty = np.nonzero(slot < 0)[0][: total - waiting]
            if len(empty):  # waiting rollouts take the free slots (empty slots of a first batch: dummies)
                refill = np.zeros(width, bool)
                refill[empty] = True
                slot[empty] = np.arange(waiting, waiting + len(empty))
                waiting += len(empty)
                index = np.where(refill, slot, 0)
                pair_slot = np.where(refill, pair[item_cell[index]], 0).astype(np.int32)
                cell_slot = np.where(refill, cell[item_cell[index]], 0).astype(np.int32)
                draw_slot = np.where(refill, item_draw[index], 0).astype(np.int32)
                fresh = self._fresh[free_bodies](key, states, dims, masses, *(
                    self._put(part, self._cells_sharding) for part in (pair_slot, cell_slot, draw_slot)), params)
                flight = fresh if flight is None else self._merge(flight, fresh, self._put(refill, self._cells_sharding))
            busy = np.nonzero(slot >= 0)[0]
            if not len(busy):
                break
            narrower = [w for w in self._widths() if len(busy) <= w <= width // 4 and w >= self.min_narrow_width]
            if waiting == total and narrower:
                # The tail, none waiting: the busy rollouts move to the narrowest batch that holds them.
                narrower = narrower[0]
                index = np.resize(busy, narrower)  # padded with repeats of busy ones, marked empty
                flight = self._take(flight, self._put(index.astype(np.int32), self._cells_sharding))
                slot = np.where(np.arange(narrower) < len(busy), slot[index], -1)
                width = narrower
            idle = slot < 0
            if self.config.mjx_impl == "warp" and self.park_idle_slots and np.any(idle):
                flight = self._park(flight, self._put(idle, self._cells_sharding))  # each segment: from rest
            flight, checked = self._advance[free_bodies](flight)
            flags = _gather(_pack_checked(checked))  # one transfer for all three
            overflowed = ((flags & 4) > 0) & (slot >= 0)
            if np.any(overflowed):
                raise RuntimeError(  # the contact buffer is the batch's: one overflow flags every slot
                    f"MuJoCo Warp's buffers overflowed in a segment of {int(overflowed.sum())} rollouts of {free_bodies} "
                    f"free boxes (contacts_per_free_body={self.config.contacts_per_free_body} sizes them): "
                    "raise it, or run mjx_impl='jax'")
            finished = ((flags & 2) > 0) & (slot >= 0)
            stable[slot[finished]] = (flags[finished] & 1).astype(bool)
            slot[finished] = -1
        return stable.reshape(len(pair), draws)

    def _widths(self) -> list[int]:
        """Every batch width `_width` gives, ascending."""
        chunk = self.config.max_rollouts_per_call
        return sorted({self._width(max(1, chunk >> (2 * k))) for k in range(4)})

    def _width(self, size: int) -> int:
        """The batch width for `size` rollouts: its `_bucket` shape, a multiple of the device count."""
        return -(-_bucket(size, self.config.max_rollouts_per_call) // self.mesh.size) * self.mesh.size

    @staticmethod
    def _put(array: np.ndarray, sharding: jax.sharding.NamedSharding) -> jax.Array:
        """A global array from a host array every process holds in full (works across hosts)."""
        return jax.make_array_from_callback(array.shape, sharding, lambda index: array[index])

    def _put_any(self, leaf, sharding: jax.sharding.NamedSharding) -> jax.Array:
        """`_put` for any leaf, typed PRNG keys included."""
        if isinstance(leaf, jax.Array) and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(self._put(np.asarray(jax.random.key_data(leaf)), sharding))
        return self._put(np.asarray(leaf), sharding)


def _gather(array: jax.Array) -> np.ndarray:
    """The whole of a (possibly multi-host) sharded array on this host."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(array, tiled=True))
    return np.asarray(array)


def _bucket(size: int, chunk: int) -> int:
    """The batch shape for `size` (<= chunk) rollouts: the smallest of chunk, chunk // 4, chunk // 16
    and chunk // 64 that holds them. A scene size's MJX rollouts then compile for at most 4 chunk
    shapes, whatever the number of pairs (each compilation costs seconds to a minute on a GPU: a
    short `collect` run that met a new shape in every call spent most of its time compiling); the
    price is padding a partial chunk up to 4-fold (or up to chunk // 64)."""
    padded = chunk
    for _ in range(3):
        if size > padded // 4 or padded // 4 < 1:
            break
        padded //= 4
    return padded


def _chunks(pair: np.ndarray, cell: np.ndarray, chunk: int):
    """Yield (size, pair chunk, cell chunk): consecutive pieces of at most `chunk` entries, each padded
    with zeros to its `_bucket` shape; the first `size` entries are real."""
    for begin in range(0, len(pair), chunk):
        size = min(chunk, len(pair) - begin)
        padded = _bucket(size, chunk)
        pair_chunk, cell_chunk = np.zeros((2, padded), np.int32)
        pair_chunk[:size], cell_chunk[:size] = pair[begin : begin + size], cell[begin : begin + size]
        yield size, pair_chunk, cell_chunk


def _check_pairs(states: EnvState, dims, masses=None) -> int:
    """P, the number of (state, box) pairs, checked on the host: every leaf of `states` (and `masses`)
    must have P rows, P >= 1 (padding would otherwise clamp or drop pairs silently)."""
    count = len(dims)
    if count < 1:
        raise ValueError("dims: at least one (state, box) pair is needed, got 0")
    for name, tree in (("states", states), ("masses", masses)):
        rows = {int(np.shape(leaf)[0]) for leaf in jax.tree.leaves(tree)} if tree is not None else set()
        if rows - {count}:
            raise ValueError(f"{name}: every leaf must have {count} rows (one per pair in dims), got {sorted(rows)}")
    return count


def _pad_pairs(tree, count: int):
    """Pad the leading (pair) axis of every leaf from `count` to a power of two, repeating the last
    pair: the jitted plan and rollouts then compile once per bucket, not once per pair count."""
    padded = 1 << max(0, (count - 1).bit_length())
    if padded == count:
        return tree
    index = np.minimum(np.arange(padded), count - 1)
    return jax.tree.map(lambda leaf: leaf[index], tree)


def label_placements(
    key: jax.Array,
    state: EnvState,
    dims: jax.Array,
    mass: float,
    env_config: EnvConfig,
    config: PhysicsConfig = PhysicsConfig(),
    params: PhysicsParams = PhysicsParams(),
) -> Labels:
    """Stability probability over K draws, and the hard label, of every cell for one state and box.

    dims: (3,) oriented (l, w, h) inches; mass: kg. Returns Labels with (L, W) arrays.
    """
    labeller = Labeller(env_config, config, params)
    batched = jax.tree.map(lambda leaf: jnp.asarray(leaf)[None], state)
    labels = labeller.label(key, batched, jnp.asarray(dims)[None], jnp.asarray([mass]))
    return Labels(labels.probability[0], labels.hard[0], labels.simulated[0], labels.num_draws)


# ---------------------------------------------------------------------------------------------
# The environment's physics judge
# ---------------------------------------------------------------------------------------------


class PhysicsJudge:
    """A StabilityJudge that settles the chosen placement once in MJX and writes poses back."""

    needs_com = False  # the placement's analytic features are not read

    def __init__(self, env_config: EnvConfig, config: PhysicsConfig = PhysicsConfig(), params: PhysicsParams = PhysicsParams()):
        params.validate()
        if config.mjx_impl != "jax":
            raise ValueError(f"PhysicsJudge runs PhysicsConfig.mjx_impl='jax', got {config.mjx_impl!r} "
                             "(MuJoCo Warp runs in the Labeller)")
        self.env_config = env_config
        self.config = config
        self.params = params

    def __call__(self, key, candidate: EnvState, placement: Placement, features) -> Judgement:
        del features
        index = candidate.num_placed - 1
        before = candidate.replace(num_placed=index)
        mass = candidate.placed_masses[index]
        noise = draw_noise(key, self.params)
        scene = local_scene(before, placement.corner, placement.dims, mass, noise, self.env_config, self.config)
        rollout = simulate(scene, self.config)
        target = jnp.where(scene.free_index == -1, index, scene.free_index)  # new box -> its slot
        target = jnp.where(scene.free_active, target, self.env_config.num_boxes)  # unused -> dropped
        position = candidate.placed_position.at[target].set(rollout.position, mode="drop")
        quaternion = candidate.placed_quaternion.at[target].set(rollout.quaternion, mode="drop")
        return Judgement(rollout.stable, position, quaternion)


# ---------------------------------------------------------------------------------------------
# The C MuJoCo reference: every box free
# ---------------------------------------------------------------------------------------------


def full_scene_xml(
    half_sizes: np.ndarray, positions: np.ndarray, quaternions: np.ndarray, masses: np.ndarray, config: PhysicsConfig
) -> str:
    """MJCF with every box a free body at its pose (SI). half_sizes, positions: (n, 3) in."""
    parts = [
        "<mujoco model='palletjax-reference'>",
        f"<option timestep='{config.timestep}' iterations='{config.solver_iterations}' "
        f"ls_iterations='{config.line_search_iterations}' solver='Newton' cone='pyramidal'>"
        "<flag eulerdamp='disable'/></option>",
        f"<default><geom friction='{config.friction} 0.005 0.0001' condim='3'/></default>",
        "<worldbody><geom name='floor' type='plane' size='0 0 1'/>",
    ]
    for i, (half, position, quaternion, mass) in enumerate(zip(half_sizes, positions, quaternions, masses)):
        h = half * INCH
        p = position * INCH
        parts.append(
            f"<body name='box{i}' pos='{p[0]:.9g} {p[1]:.9g} {p[2]:.9g}' "
            f"quat='{quaternion[0]:.9g} {quaternion[1]:.9g} {quaternion[2]:.9g} {quaternion[3]:.9g}'>"
            f"<freejoint/><geom type='box' size='{h[0]:.9g} {h[1]:.9g} {h[2]:.9g}' mass='{mass:.9g}'/></body>"
        )
    parts.append("</worldbody></mujoco>")
    return "".join(parts)


def reference_stability(
    state: EnvState,
    dims: np.ndarray,
    mass: float,
    cells: np.ndarray,
    noise: Noise,
    env_config: EnvConfig,
    config: PhysicsConfig,
) -> np.ndarray:
    """C MuJoCo, every placed box free: stable (M, K) bool for cells (M, 2) under noise (M, K) draws.

    state is one unbatched EnvState; the new box of oriented dims (3,) rests at each cell's resting
    height plus `drop_height`, shifted and turned by the given draws (the MJX path's draws replay).
    """
    count = int(state.num_placed)
    dims = np.asarray(dims, np.int64)
    half = np.asarray(state.placed_dims, np.float64)[:count] / 2.0
    positions = np.asarray(state.placed_position, np.float64)[:count]
    quaternions = np.asarray(state.placed_quaternion, np.float64)[:count]
    masses = np.asarray(state.placed_masses, np.float64)[:count]
    heightmap = np.asarray(state.heightmap)
    xml = full_scene_xml(
        np.concatenate([half, dims[None] / 2.0]),
        np.concatenate([positions, np.zeros((1, 3))]),
        np.concatenate([quaternions, np.array([IDENTITY_QUATERNION])]),
        np.concatenate([masses, [mass]]),
        config,
    )
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    qpos0 = model.qpos0.copy()
    dx, dy, yaw = (np.asarray(v, np.float64) for v in noise)
    cells = np.asarray(cells)
    stable = np.zeros(dx.shape, bool)
    for m, (x, y) in enumerate(cells):
        for k in range(dx.shape[1]):
            resting = heightmap[x : x + dims[0], y : y + dims[1]].max()  # NumPy, no JAX in workers
            centre = np.array([x, y, resting], np.float64) + dims / 2.0
            centre += np.array([dx[m, k], dy[m, k], config.drop_height])
            qpos = qpos0.copy()
            qpos[7 * count : 7 * count + 3] = centre * INCH
            qpos[7 * count + 3 : 7 * count + 7] = [np.cos(yaw[m, k] / 2), 0.0, 0.0, np.sin(yaw[m, k] / 2)]
            mujoco.mj_resetData(model, data)
            data.qpos[:] = qpos
            mujoco.mj_step(model, data, nstep=config.num_steps)
            stable[m, k] = bool(np.all(_within_thresholds(qpos, data.qpos, config)))
    return stable


def _within_thresholds(start: np.ndarray, final: np.ndarray, config: PhysicsConfig) -> np.ndarray:
    """(n,) bool per free body of C qpos (7n,) (SI): moved less than `move_threshold` and turned less
    than `turn_threshold` from start, and finite (NumPy: the reference's workers run no JAX)."""
    start, final = start.reshape(-1, 7), final.reshape(-1, 7)
    moved = np.linalg.norm(final[:, :3] - start[:, :3], axis=-1) / INCH
    dot = np.abs(np.sum(final[:, 3:] * start[:, 3:], axis=-1)) / np.linalg.norm(final[:, 3:], axis=-1)
    turned = np.rad2deg(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))
    return (moved < config.move_threshold) & (turned < config.turn_threshold) & np.all(np.isfinite(final), -1)


def _c_settle(model, data, qpos: np.ndarray, active: np.ndarray, config: PhysicsConfig,
              early_exit: bool) -> tuple[bool, int]:
    """One C rollout from qpos (7F,) (SI) at rest: (stable, steps run), judged over the `active` (F,)
    free boxes.

    early_exit: the MJX labeller's rule (`_advance`), checked every `segment_steps`: stop at the first
    check with a box past a threshold (unstable) or, from `rest_steps` on, every active box slower than
    `rest_speed` and `rest_spin` (stable). Else (or with `config.early_exit` off) the whole settle time.
    """
    mujoco.mj_resetData(model, data)
    data.qpos[:] = qpos
    total = config.num_steps
    segment = config.segment_steps if early_exit else total
    steps = 0
    while True:
        mujoco.mj_step(model, data, nstep=min(segment, total - steps))
        steps = min(steps + segment, total)
        stable = bool(np.all(_within_thresholds(qpos, data.qpos, config) | ~active))
        if steps >= total or not stable:
            return stable, steps
        velocity = data.qvel.reshape(-1, 6)  # a free joint's (linear m/s, angular rad/s), as `_at_rest`
        slow = (np.linalg.norm(velocity[:, :3], axis=-1) / INCH < config.rest_speed) & (
            np.rad2deg(np.linalg.norm(velocity[:, 3:], axis=-1)) < config.rest_spin)
        if steps >= config.rest_steps and np.all(slow | ~active):
            return stable, steps


def local_reference_stability(scenes: Scene, config: PhysicsConfig, early_exit: bool = False) -> np.ndarray:
    """C MuJoCo on the MJX rollouts' own scenes: (R,) bool stable for a Scene of (R, F or S, ...) NumPy
    leaves (`drawn_scenes`, flattened), judged as the MJX rollouts judge (active free boxes only).

    The same boxes, free or fixed, as MJX simulates, in `scene_xml`'s model with `_scene_model`'s fields
    set: against `reference_stability` (every placed box free) it tells what the local scene leaves out
    from where the two engines part on one scene. Whole-length rollouts unless `early_exit` (and
    `config.early_exit`): then the MJX labeller's rule stops each one (`_c_settle`), as `CLabeller` runs.
    """
    return _local_reference(scenes, config, early_exit)[0]


def _local_reference(scenes: Scene, config: PhysicsConfig, early_exit: bool) -> tuple[np.ndarray, np.ndarray]:
    """`local_reference_stability`'s (R,) bool stable and the (R,) int steps each rollout ran."""
    num_free, num_static = scenes.free_half_size.shape[1], scenes.static_half_size.shape[1]
    model = mujoco.MjModel.from_xml_string(scene_xml(num_free, num_static, config))
    data = mujoco.MjData(model)
    stable = np.zeros(scenes.free_half_size.shape[0], bool)
    steps = np.zeros(len(stable), np.int64)
    for r in range(len(stable)):
        scene = jax.tree.map(lambda leaf: np.asarray(leaf[r], np.float64), scenes)
        free_half, mass = scene.free_half_size * INCH, scene.free_mass
        inertia = _box_inertia(free_half, mass)
        model.geom_size[1:] = np.concatenate([scene.static_half_size * INCH, free_half])
        model.geom_pos[1 : 1 + num_static] = scene.static_position * INCH
        model.geom_quat[1 : 1 + num_static] = scene.static_quaternion
        model.body_mass[1:] = mass
        model.body_inertia[1:] = inertia
        # The constants C derives from those: the geoms' bounds (rbound, aabb, bvh_aabb), and the
        # invweights, which for free boxes come out as `_scene_model` sets them ([1/m, mean(1/I)]);
        # mj_setConst leaves the solver's mean inertia (the mean of diag M at rest) to be set here.
        mujoco.mj_setConst(model, data)
        model.stat.meaninertia = float(np.sum(3.0 * mass + inertia.sum(-1)) / (6 * num_free))
        stable[r], steps[r] = _c_settle(model, data, _initial_qpos(scene), scene.free_active, config, early_exit)
    return stable, steps


def _local_reference_task(task: tuple[Scene, PhysicsConfig]) -> np.ndarray:
    """A pool task: (R,) bool stable for a Scene of (R, F or S, ...) NumPy leaves, as `CLabeller` runs
    them (`local_reference_stability` with the config's early exit)."""
    scenes, config = task
    return local_reference_stability(scenes, config, early_exit=True)


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity, which containers and `taskset` narrow)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


class CLabeller(_CellLabeller):
    """Labels like `Labeller`, with C MuJoCo on CPU cores instead of MJX: the same plan (the same cells
    decided by statics), each cell in the same scene size (`free_tiers`) with the same boxes, and the
    same noise draws (`drawn_scenes`, under the same key); each rollout run by
    `local_reference_stability` in a process pool of `workers`, started at the first call that needs
    it and kept until `close()` (or the end of a `with` block).

    For machines without an accelerator (the README's "Without an accelerator" has its measured rate
    on 2 cores). Its rollouts stop by the labeller's early-exit rule when `config.early_exit` is on
    (whole length before 2026-12-20, whatever the shards of then record), and C and MJX part on a
    few draws of the same scene (about 1 % of draws in the agreement experiments), so labels from the
    two engines are close, not identical.
    """

    cells_per_task = 16  # cells (of K draws each) per pool task: the batch of the jitted scene builder
    tasks_in_flight_per_worker = 4  # tasks built ahead of the pool: bounds the scenes held in memory

    def __init__(self, env_config: EnvConfig, config: PhysicsConfig = PhysicsConfig(),
                 params: PhysicsParams = PhysicsParams(), workers: int | None = None):
        workers = usable_cores() if workers is None else workers
        if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or not 1 <= workers <= 1024:
            raise ValueError(f"workers must be an integer in 1..1024 (processes running C MuJoCo), got {workers!r}")
        super().__init__(env_config, config, params)
        self.workers = int(workers)
        self._pool = None
        # Per scene size: the scenes of a batch of (pair, cell), all draws.
        self._scenes = {
            size: jax.jit(lambda key, states, dims, masses, pair, cell, sized=sized: drawn_scenes(
                key, states, dims, masses, pair, cell, env_config, sized, params))
            for size, sized in self._sized.items()
        }

    def close(self) -> None:
        """Stop the worker processes at once (a later call starts new ones). A call returns only once
        every task's result is in, so between calls the workers are idle and nothing is lost; after an
        error or an interrupt mid-call, the tasks still queued are dropped rather than run to the end."""
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> "CLabeller":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def rollout_cells(self, key: jax.Array, states: EnvState, dims: jax.Array, masses: jax.Array,
                      pair: np.ndarray, cell: np.ndarray) -> np.ndarray:
        """(M,) (pair index, flat cell) -> (M, K) bool stable, on `workers` processes."""
        count, pair, cell = self._checked_cells(states, dims, masses, pair, cell)
        draws = self.config.num_draws
        stable = np.zeros((len(pair), draws), bool)
        if not len(pair):
            return stable
        states, dims, masses = _pad_pairs((states, jnp.asarray(dims, jnp.int32), jnp.asarray(masses, jnp.float32)),
                                          count)
        tier = self._scene_tiers(states, dims, pair, cell)

        def tasks():  # (rows (n,), pool task) per batch of cells, each in its scene size
            for index, free_bodies in enumerate(self.config.scene_sizes):
                rows = np.nonzero(tier == index)[0]
                for begin in range(0, len(rows), self.cells_per_task):
                    batch = rows[begin : begin + self.cells_per_task]
                    size, pad = len(batch), (0, self.cells_per_task - len(batch))  # one shape for the jitted builder
                    scenes = self._scenes[free_bodies](key, states, dims, masses, jnp.asarray(np.pad(pair[batch], pad)),
                                                       jnp.asarray(np.pad(cell[batch], pad)))
                    flat = jax.tree.map(lambda leaf: np.asarray(leaf)[:size].reshape((size * draws,) + leaf.shape[2:]),
                                        scenes)
                    yield batch, (flat, self._sized[free_bodies])

        if self.workers == 1:
            for batch, task in tasks():
                stable[batch] = _local_reference_task(task).reshape(len(batch), draws)
            return stable
        if self._pool is None:
            self._pool = multiprocessing.get_context("spawn").Pool(self.workers)
        in_flight = collections.deque()  # (rows, AsyncResult), at most tasks_in_flight_per_worker per worker
        for batch, task in tasks():
            in_flight.append((batch, self._pool.apply_async(_local_reference_task, (task,))))
            while len(in_flight) >= self.tasks_in_flight_per_worker * self.workers:
                done, result = in_flight.popleft()
                stable[done] = result.get().reshape(len(done), draws)
        for done, result in in_flight:
            stable[done] = result.get().reshape(len(done), draws)
        return stable
