"""Configuration, parameters and state pytrees of the palletization environment.

Units: lengths are inches on the 1-inch grid (int32) unless a field says otherwise; masses are kg.
Axes: x runs along the pallet length L (first array axis), y along its width W, z is up.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# The paper's five box sizes (inches) and, since the paper gives no counts, 16 of each.
PAPER_BOX_SIZES: tuple[tuple[int, int, int], ...] = (
    (10, 8, 6),
    (9, 6, 4),
    (6, 6, 6),
    (6, 4, 4),
    (4, 4, 4),
)
PAPER_BOX_COUNTS: tuple[int, ...] = (16, 16, 16, 16, 16)

# The 6 axis-aligned orientations: orientation o places the box's (l, w, h) as
# dims[ORIENTATIONS[o]] along (x, y, z). Orientation 0 is the box as listed.
ORIENTATIONS: tuple[tuple[int, int, int], ...] = tuple(itertools.permutations(range(3)))
NUM_ORIENTATIONS = len(ORIENTATIONS)
MAX_BUFFER_SIZE = 5


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static environment configuration: Python ints and tuples, hashable; a change recompiles."""

    pallet_length: int = 25  # L, cells along x (inches)
    pallet_width: int = 25  # W, cells along y (inches)
    height_limit: int = 25  # H, inches; no box top may exceed it
    box_sizes: tuple[tuple[int, int, int], ...] = PAPER_BOX_SIZES  # (S, 3) inches
    box_counts: tuple[int, ...] = PAPER_BOX_COUNTS  # (S,) boxes of each size per episode
    buffer_size: int = 1  # N, boxes the planner can choose from (1..5)
    com_margin: float = 0.0  # inches; the CoM rule wants the centre this far inside the support hull

    def __post_init__(self) -> None:
        # Lists and arrays are taken as tuples, so the config stays hashable (jit's static arguments need it).
        for name in ("box_sizes", "box_counts"):
            if isinstance(getattr(self, name), np.ndarray):
                object.__setattr__(self, name, getattr(self, name).tolist())
        if isinstance(self.box_sizes, (list, tuple)):
            sizes = tuple(tuple(size) if isinstance(size, (list, tuple)) else size for size in self.box_sizes)
            object.__setattr__(self, "box_sizes", sizes)
        if isinstance(self.box_counts, list):
            object.__setattr__(self, "box_counts", tuple(self.box_counts))
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming the bad field and its allowed range."""
        for name in ("pallet_length", "pallet_width", "height_limit"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"EnvConfig.{name} must be a positive integer (inches), got {value!r}")
        if not isinstance(self.box_sizes, tuple) or len(self.box_sizes) == 0:
            raise ValueError("EnvConfig.box_sizes must list at least one box size, got none")
        for index, size in enumerate(self.box_sizes):
            if len(size) != 3:
                raise ValueError(f"EnvConfig.box_sizes[{index}] must be (l, w, h), got {size!r}")
            for dim in size:
                if not isinstance(dim, (int, np.integer)) or isinstance(dim, bool) or dim < 1:
                    raise ValueError(
                        f"EnvConfig.box_sizes[{index}] dims must be positive integers (inches), got {size!r}"
                    )
            if not self._fitting_dims(size):
                raise ValueError(
                    f"EnvConfig.box_sizes[{index}]={size!r} fits the {self.pallet_length}x"
                    f"{self.pallet_width}x{self.height_limit} pallet in no orientation"
                )
        self._validate_com_margin()
        if not isinstance(self.box_counts, tuple):
            raise ValueError(f"EnvConfig.box_counts must be a tuple of one count per size, got {self.box_counts!r}")
        if len(self.box_counts) != len(self.box_sizes):
            raise ValueError(
                f"EnvConfig.box_counts has {len(self.box_counts)} entries but box_sizes has "
                f"{len(self.box_sizes)}: give one count per size"
            )
        for index, count in enumerate(self.box_counts):
            if not isinstance(count, (int, np.integer)) or isinstance(count, bool) or count < 0:
                raise ValueError(f"EnvConfig.box_counts[{index}] must be an integer >= 0, got {count!r}")
        if self.num_boxes < 1:
            raise ValueError("EnvConfig.box_counts must sum to at least 1 box")
        if not isinstance(self.buffer_size, (int, np.integer)) or isinstance(self.buffer_size, bool) or not (
            1 <= self.buffer_size <= min(MAX_BUFFER_SIZE, self.num_boxes)
        ):
            raise ValueError(
                f"EnvConfig.buffer_size must be in 1..{min(MAX_BUFFER_SIZE, self.num_boxes)} "
                f"(at most 5 and at most the box count {self.num_boxes}), got {self.buffer_size!r}"
            )

    def _fitting_dims(self, size: tuple[int, int, int]) -> list[tuple[int, int, int]]:
        """The box's oriented (l, w, h) in every orientation that fits the empty pallet."""
        oriented = [(size[p[0]], size[p[1]], size[p[2]]) for p in ORIENTATIONS]
        return [dims for dims in oriented if dims[0] <= self.pallet_length and dims[1] <= self.pallet_width
                and dims[2] <= self.height_limit]

    def _validate_com_margin(self) -> None:
        """com_margin must leave every box a placement on the empty pallet under the CoM rule: there
        the centre's slack is half the shorter side of the footprint, so the margin must be below half
        the middle dimension of the box's best fitting orientation."""
        margin = self.com_margin
        if isinstance(margin, bool) or not isinstance(margin, (int, float, np.integer, np.floating)) or not np.isfinite(margin):
            raise ValueError(f"EnvConfig.com_margin must be a finite number of inches >= 0, got {margin!r}")
        limits = [max(0.5 * min(length, width) for length, width, _ in self._fitting_dims(size))
                  for size in self.box_sizes]
        limit = min(limits)
        if not 0.0 <= float(margin) < limit - 1e-6:  # the rule asks for slack > margin + 1e-6
            tightest = int(np.argmin(limits))
            raise ValueError(
                f"EnvConfig.com_margin must be in [0, {limit}) inches, got {margin!r}: at {limit} or more "
                f"box_sizes[{tightest}]={self.box_sizes[tightest]!r} has no placement under the com rule, "
                f"even on the empty pallet (its slack there is at most half its footprint's shorter side)"
            )

    @property
    def num_boxes(self) -> int:
        """B: boxes per episode."""
        return int(sum(self.box_counts))

    @property
    def num_sizes(self) -> int:
        """S: distinct box sizes."""
        return len(self.box_sizes)

    @property
    def num_actions(self) -> int:
        """N * 6 * L * W."""
        return self.buffer_size * NUM_ORIENTATIONS * self.pallet_length * self.pallet_width

    @property
    def action_shape(self) -> tuple[int, int, int, int]:
        """(N, 6, L, W): slot, orientation, x, y."""
        return (self.buffer_size, NUM_ORIENTATIONS, self.pallet_length, self.pallet_width)

    @property
    def max_volume(self) -> int:
        """V_max = L * W * H, cubic inches."""
        return self.pallet_length * self.pallet_width * self.height_limit

    @property
    def max_footprint(self) -> int:
        """K: the largest box dimension; bounds every footprint side (static loop length)."""
        return int(max(max(size) for size in self.box_sizes))


@struct.dataclass
class EnvParams:
    """Traced environment parameters: can differ across a vmapped batch without recompiling."""

    box_mass_min: jax.Array | float = 1.0  # kg, lower end of the uniform box-mass draw
    box_mass_max: jax.Array | float = 10.0  # kg, upper end

    def validate(self) -> None:
        """Raises ValueError unless 0 < min <= max (kg), finite, elementwise for batched parameters.
        Traced values (inside jit or vmap) cannot be checked and pass."""
        if any(isinstance(value, jax.core.Tracer) for value in (self.box_mass_min, self.box_mass_max)):
            return
        low = np.asarray(self.box_mass_min, np.float64)
        high = np.asarray(self.box_mass_max, np.float64)
        if not np.all(np.isfinite(low) & np.isfinite(high) & (0.0 < low) & (low <= high)):
            raise ValueError(
                f"EnvParams.box_mass_min and box_mass_max must satisfy 0 < min <= max (kg, finite), "
                f"got {low.tolist()}, {high.tolist()}"
            )


@struct.dataclass
class EnvState:
    """Everything about one episode. Fixed-size buffers of B boxes; `num_placed` says how many are used."""

    heightmap: jax.Array  # (L, W) int32, inches
    queue_sizes: jax.Array  # (B,) int32, index into box_sizes of each box in arrival order
    queue_masses: jax.Array  # (B,) float32, kg
    next_in_queue: jax.Array  # () int32, first queue index not yet moved into the buffer
    buffer_index: jax.Array  # (N,) int32, queue index held by each buffer slot
    buffer_valid: jax.Array  # (N,) bool, whether the slot holds a box
    placed_corner: jax.Array  # (B, 3) int32, front-left-bottom cell (x, y, z) of each placed box
    placed_dims: jax.Array  # (B, 3) int32, oriented (l, w, h) of each placed box
    placed_masses: jax.Array  # (B,) float32, kg
    placed_sizes: jax.Array  # (B,) int32, index into box_sizes, -1 where unused
    placed_position: jax.Array  # (B, 3) float32, settled centre (inches); nominal under the support judge
    placed_quaternion: jax.Array  # (B, 4) float32, settled orientation (w, x, y, z) relative to the grid
    num_placed: jax.Array  # () int32
    placed_volume: jax.Array  # () int32, cubic inches
    step_count: jax.Array  # () int32
    done: jax.Array  # () bool
    key: jax.Array  # (2,) uint32 PRNG key for the stochastic parts of `step` (placement noise)


@struct.dataclass
class Observation:
    """What a planner sees. Masks are over (slot, orientation, x, y) of the box's corner cell."""

    heightmap: jax.Array  # (L, W) int32, inches
    buffer_dims: jax.Array  # (N, 3) int32, (l, w, h) inches as listed; 0 for an empty slot
    buffer_valid: jax.Array  # (N,) bool
    geometric_mask: jax.Array  # (N, 6, L, W) bool: inside the pallet, under the height limit, slot full
    support_mask: jax.Array  # (N, 6, L, W) bool: geometric and the paper's 60/80/95 % support rule
    com_mask: jax.Array | None  # (N, 6, L, W) bool: geometric and centre of mass inside the support
    #   hull; None when the environment was built with with_com_mask=False


@struct.dataclass
class TimeStep:
    """Result of `reset` or `step`."""

    observation: Observation
    reward: jax.Array  # () float32, stable * V_box / V_max
    discount: jax.Array  # () float32, 0 once the episode has ended
    done: jax.Array  # () bool
    utilisation: jax.Array  # () float32, placed volume / V_max
    num_placed: jax.Array  # () int32
    placed_ok: jax.Array  # () bool, the last action placed a box that stayed put


class Placement(NamedTuple):
    """A decoded action: which box goes where. All fields are traced int32 scalars or (3,) arrays."""

    slot: jax.Array  # () int32, buffer slot
    orientation: jax.Array  # () int32, 0..5
    corner: jax.Array  # (3,) int32, (x, y, z) of the front-left-bottom corner; z = resting height
    dims: jax.Array  # (3,) int32, oriented (l, w, h)


def box_size_table(config: EnvConfig) -> jax.Array:
    """(S, 3) int32 box sizes as a constant array."""
    return jnp.asarray(np.asarray(config.box_sizes, dtype=np.int32))


def orientation_table() -> np.ndarray:
    """(6, 3) int32 permutations: oriented dims = dims[ORIENTATIONS[o]]."""
    return np.asarray(ORIENTATIONS, dtype=np.int32)
