"""The learned action mask: a small Flax U-Net from (heightmap, box) to per-cell stability logits.

Linen, not NNX: the network is used as a pure function `apply(params, x)` inside jitted and vmapped
code (the environment's mask every step, the PPO learner), and Linen's parameters are a plain pytree
that orbax saves and optax updates with no module state to split or merge. The network has no
normalisation layers: BatchNorm would add state, and GroupNorm / InstanceNorm subtract the spatial
mean, which is exactly where the box planes (constant over the grid) put their information.

Input: 4 planes over the pallet grid, the paper's: heightmap / H, and the oriented box's l / L,
w / W, h / H broadcast over the grid. `extra_inputs` adds planes the geometry derives from the same
(heightmap, box), per corner cell (`EXTRA_INPUTS`): the supported fraction of the base, the centre's
signed distance inside the support hull, the resting height, and the centre's distance inside the
hull widened by the footprint edges flush with a neighbour at the resting height (`ring_slack`: the
noise puts a box flush with such a neighbour partly on it), and that hull widened by taller
neighbours on the side the box would tip to (`wall_slack`: a wall stops a box tipping into it), and
the friction the support edge needs for such a wall to hold it (`wall_friction`: a low wall holds
a box far past its edge only by pushing it back along its support, which then slides); they
cost one `placement_features` pass per mask and are measured against the 4 planes in the mask
experiment. `MASS_INPUTS` add the
boxes' masses, which no plane above holds though the labels depend on them: the box's mass, the
mass of the box topping each cell (`MassInputs`, from the state's placed boxes), and the push of a box
tipping into walls over their weight (`wall_push`: a light wall slides where `wall_friction` says a
fixed one holds; computed in the same `placement_features` pass). `STATE_INPUTS` add
what the heightmap hides under each box: how well the box topping each cell was supported when it
was placed (`top_slack`, from the same placed boxes). The grid is padded up to a multiple of 2^depth (25 -> 28 for two poolings;
the pad reads as a wall at the height limit) and the output is cropped back to (L, W) logits.
Loss and metrics count only geometrically feasible cells: the rest are infeasible by construction.

Training (`train`) is the impure host loop: jitted steps over the train split, validation metrics
each epoch, early stopping on validation IoU without ties (cells whose label is exactly 0.5; or on
the IoU, or the loss: `TrainConfig.select_on`), and an orbax checkpoint (`checkpoint.py`) per epoch
that a later call resumes from.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import time
from typing import Any, Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from palletjax import checkpoint, geometry
from palletjax.types import EnvConfig, EnvState, Observation

NUM_BINS = 10  # calibration bins over the predicted probability
TIE_TOLERANCE = 1e-6  # a stable target less than this above the label threshold is a tie (k / K is exact at 1/2)
# Extra input planes, each per corner cell of the (heightmap, oriented box) pair, in [-1, 1]:
EXTRA_INPUTS = {
    "support": "footprint cells at the resting height / footprint area",
    "slack": "centre of mass's distance inside the support hull, in, clipped to +-SLACK_SCALE, / SLACK_SCALE",
    "resting": "resting height (max height under the footprint) / H",
    "ring_slack": "the centre's distance inside the hull of the supported cells and of the footprint's edges "
                  "where a neighbour stands at exactly the resting height (a box the noise shifts or turns "
                  "onto it rests on it in part), in, clipped to +-SLACK_SCALE, / SLACK_SCALE",
    "wall_slack": "ring_slack's least slack over the hull normals u with the stretches of the footprint's sides "
                  "facing u where a taller neighbour stands added along u (a wall the box's far side runs "
                  "into as it tips along u), in, clipped and scaled as ring_slack",
    "wall_friction": "the friction the support edge needs for the walls to hold the box if they neither move "
                     "nor grip it (geometry.PlacementFeatures.wall_friction: e / z, the centre e in past the "
                     "widened hull's edge, z in the height of the wall it tips into), clipped to FRICTION_SCALE, "
                     "/ FRICTION_SCALE",
}
SLACK_SCALE = 4.0  # in
FRICTION_SCALE = 1.0  # twice the physics' default friction (0.5): a support edge holds less than that
# Input planes of the boxes' masses, which the geometry cannot give: the labels are physics at each
# sample's own masses (EnvParams' uniform draw), so a network without them can only learn the
# probability averaged over masses. They need `MassInputs` next to the heightmaps and boxes.
MASS_INPUTS = {
    "box_mass": "the box's mass / MASS_SCALE, broadcast over the grid",
    "top_mass": "mass of the placed box whose top each grid cell shows (0 on the floor) / MASS_SCALE",
    "wall_push": "the push of the box tipping into the walls over their weight (geometry.PlacementFeatures."
                 "wall_push: m e / (z M), M the walls' top masses summed over the cells they touch the footprint "
                 "along; a light wall slides), clipped to PUSH_SCALE, / PUSH_SCALE",
}
MASS_SCALE = 10.0  # kg: EnvParams' default heaviest box
PUSH_SCALE = 0.5  # the physics' default friction: one wall cell of a box pushed harder than that slides
GEOMETRY_MASS_INPUTS = ("wall_push",)  # MASS_INPUTS that `placement_features` computes from the masses
# A plane of the placed boxes' support, which the heightmap hides under each box: it needs `MassInputs`
# with its `slack` field (`sample_masses(..., slack=True)`, `buffer_masses(..., slack=True)`).
STATE_INPUTS = {
    "top_slack": "how far the centre of the placed box whose top each cell shows was inside the hull of the "
                 "cells it rested on, in, clipped to +-SLACK_SCALE, / SLACK_SCALE (1 on the floor)",
}
LR_SCHEDULES = ("constant", "cosine")
LR_FLOOR = 0.01  # a cosine schedule's last learning rate, as a fraction of the first
# What picks the kept epoch and drives early stopping: validation IoU, the IoU without ties
# (`finalize_metrics`), or the validation BCE against the soft targets (unweighted, as
# `finalize_metrics` gives it, whatever TrainConfig.positive_weight). The default is the IoU without
# ties: with labels of an even number of draws a tie (2 stable draws of 4) counts as stable, so IoU
# rewards an epoch that leans to stable (docs/results/learned_mask.md, "The boxes' masses": 2.7 % of the validation cells
# moved the kept epoch to one with 4x the held-out false-stable rate); with single-draw labels, which
# have no ties, the two are the same.
SELECT_ON = ("decided_iou", "iou", "loss")
# What a checkpoint that lacks a TrainConfig field was trained with, where that differs from today's default.
LEGACY_TRAIN_DEFAULTS = {"select_on": "iou"}


@dataclasses.dataclass(frozen=True)
class MaskModelConfig:
    """Static network configuration: everything needed to rebuild the network (stored with checkpoints)."""

    pallet_length: int = 25  # L, cells
    pallet_width: int = 25  # W, cells
    height_limit: int = 25  # H, inches: normalises heights
    features: tuple[int, ...] = (32, 64, 128)  # channels per level; len - 1 poolings
    extra_inputs: tuple[str, ...] = ()  # names from EXTRA_INPUTS, MASS_INPUTS and STATE_INPUTS, planes after the paper's 4
    # K, inches: bounds every box side the extra planes are computed for (None: the pallet's longer side)
    max_footprint: int | None = None

    def __post_init__(self) -> None:
        for name in ("features", "extra_inputs"):  # lists (from JSON or a caller) as tuples: the config is a cache key
            if isinstance(getattr(self, name), list):
                object.__setattr__(self, name, tuple(getattr(self, name)))
        for name in ("pallet_length", "pallet_width", "height_limit", "max_footprint"):
            value = getattr(self, name)
            if name == "max_footprint" and value is None:
                continue
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"MaskModelConfig.{name} must be a positive integer, got {value!r}")
        if len(self.features) < 1 or any(not isinstance(f, int) or isinstance(f, bool) or f < 1 for f in self.features):
            raise ValueError(f"MaskModelConfig.features must be positive integers, got {self.features!r}")
        known = {**EXTRA_INPUTS, **MASS_INPUTS, **STATE_INPUTS}
        unknown = [name for name in self.extra_inputs if name not in known]
        if unknown or len(set(self.extra_inputs)) != len(self.extra_inputs):
            raise ValueError(f"MaskModelConfig.extra_inputs must be distinct names from "
                             f"{sorted(EXTRA_INPUTS) + sorted(MASS_INPUTS) + sorted(STATE_INPUTS)}, "
                             f"got {self.extra_inputs!r}")
        if self.max_footprint is not None and self.max_footprint > max(self.pallet_length, self.pallet_width):
            raise ValueError(f"MaskModelConfig.max_footprint must be in 1..{max(self.pallet_length, self.pallet_width)} "
                             f"(the pallet's longer side), got {self.max_footprint}")

    @classmethod
    def for_env(cls, config: EnvConfig, **kwargs) -> "MaskModelConfig":
        """The network for an environment's grid and box set (any box side may become a footprint side)."""
        bound = min(config.max_footprint, max(config.pallet_length, config.pallet_width))
        return cls(config.pallet_length, config.pallet_width, config.height_limit,
                   **{"max_footprint": bound, **kwargs})

    @property
    def num_inputs(self) -> int:
        """Input planes: heightmap, l, w, h, then the extra ones."""
        return 4 + len(self.extra_inputs)

    @property
    def geometry_inputs(self) -> tuple[str, ...]:
        """The extra planes derived from (heightmap, box) by `geometry.placement_features`, in their
        order in `extra_inputs` (GEOMETRY_MASS_INPUTS with the masses too)."""
        return tuple(name for name in self.extra_inputs if name in EXTRA_INPUTS or name in GEOMETRY_MASS_INPUTS)

    @property
    def geometry_reads_masses(self) -> bool:
        """Whether a geometry plane (GEOMETRY_MASS_INPUTS) needs the masses in its `placement_features` pass."""
        return any(name in GEOMETRY_MASS_INPUTS for name in self.extra_inputs)

    @property
    def uses_masses(self) -> bool:
        """Whether the network reads the placed boxes (their masses or support): every call then needs
        `MassInputs`."""
        return any(name in MASS_INPUTS or name in STATE_INPUTS for name in self.extra_inputs)

    @property
    def uses_slack(self) -> bool:
        """Whether the network reads the top boxes' support slack: its `MassInputs` need `slack`."""
        return "top_slack" in self.extra_inputs

    def geometry_config(self) -> EnvConfig:
        """An EnvConfig with this grid, H and footprint bound: all `geometry.placement_features` reads."""
        return EnvConfig(pallet_length=self.pallet_length, pallet_width=self.pallet_width,
                         height_limit=self.height_limit, box_counts=(1,), box_sizes=((self.footprint_bound, 1, 1),))

    @property
    def depth(self) -> int:
        """Poolings (and upsamplings)."""
        return len(self.features) - 1

    @property
    def padded_shape(self) -> tuple[int, int]:
        """(L', W'): the grid rounded up to a multiple of 2^depth."""
        step = 2**self.depth
        return (math.ceil(self.pallet_length / step) * step, math.ceil(self.pallet_width / step) * step)

    @property
    def footprint_bound(self) -> int:
        """K: the longest footprint side the extra planes are computed for."""
        return self.max_footprint or max(self.pallet_length, self.pallet_width)

    def check_boxes(self, box_dims: np.ndarray, field: str = "box_dims") -> None:
        """Raise if an oriented box's footprint side exceeds K: its extra planes would be computed over
        a truncated footprint (a host check; the planes are computed under jit and cannot raise)."""
        if not self.geometry_inputs or len(box_dims) == 0:
            return
        longest = int(np.max(np.asarray(box_dims)[:, :2]))
        if longest > self.footprint_bound:
            raise ValueError(f"{field}: a footprint side of {longest} in exceeds the model's max_footprint "
                             f"{self.footprint_bound}; its extra input planes need sides in 1..{self.footprint_bound}")

    def check_env(self, config: EnvConfig, field: str = "env_config") -> None:
        """Raise unless the network fits an environment whose buffer it will mask: the same grid and H
        (H normalises heights) and, with extra planes, a footprint bound K covering every box side (the
        buffer mask tries all 6 orientations, so any side may become a footprint side). A host check, to
        call once before `buffer_mask` runs inside jit, where it cannot raise."""
        ours = (self.pallet_length, self.pallet_width, self.height_limit)
        theirs = (config.pallet_length, config.pallet_width, config.height_limit)
        if ours != theirs:
            raise ValueError(f"{field}: the pallet (L, W, H) is {theirs}, the mask model's is {ours}")
        # a side longer than the pallet's longer side is never a footprint side (`for_env` bounds K so too)
        longest = min(config.max_footprint, max(config.pallet_length, config.pallet_width))
        if self.geometry_inputs and longest > self.footprint_bound:
            raise ValueError(f"{field}: a box side of {longest} in exceeds the mask model's max_footprint "
                             f"{self.footprint_bound}; its extra input planes would be computed over a cut footprint")

    def to_json(self) -> dict:
        return {**dataclasses.asdict(self), "features": list(self.features), "extra_inputs": list(self.extra_inputs)}

    @classmethod
    def from_json(cls, payload: dict) -> "MaskModelConfig":
        return cls(**{**payload, "features": tuple(payload["features"]),
                      "extra_inputs": tuple(payload.get("extra_inputs", ()))})


class _ConvBlock(nn.Module):
    """Two 3x3 'SAME' convolutions with ReLU."""

    features: int

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            x = nn.Conv(self.features, (3, 3), padding="SAME")(x)
            x = nn.relu(x)
        return x


class UNet(nn.Module):
    """(B, L', W', C) -> (B, L', W') logits; L', W' multiples of 2^(len(features) - 1)."""

    features: tuple[int, ...]

    @nn.compact
    def __call__(self, x):
        skips = []
        for width in self.features[:-1]:
            x = _ConvBlock(width)(x)
            skips.append(x)
            x = nn.max_pool(x, (2, 2), strides=(2, 2))
        x = _ConvBlock(self.features[-1])(x)
        for width, skip in zip(reversed(self.features[:-1]), reversed(skips)):
            x = nn.ConvTranspose(width, (2, 2), strides=(2, 2))(x)
            x = _ConvBlock(width)(jnp.concatenate([x, skip], axis=-1))
        return nn.Conv(1, (1, 1))(x)[..., 0]


class MaskModel:
    """The network and its pure functions of `params`. Holds only static configuration."""

    def __init__(self, config: MaskModelConfig):
        self.config = config
        self.network = UNet(config.features)

    def inputs(self, heightmaps: jax.Array, boxes: jax.Array, masses: MassInputs | None = None) -> jax.Array:
        """(B, L, W) int heights, (B, 3) oriented dims -> (B, L', W', C) float32 normalised planes.

        masses: the placed boxes' masses (and support slack), required when the config names MASS_INPUTS or
          STATE_INPUTS (ignored otherwise).
        Shapes are checked (when traced too): another grid would be cropped or padded silently.
        """
        config = self.config
        grid = (config.pallet_length, config.pallet_width)
        if heightmaps.ndim != 3 or tuple(heightmaps.shape[1:]) != grid:
            raise ValueError(f"heightmaps must be (B, {grid[0]}, {grid[1]}) for this model, got {tuple(heightmaps.shape)}")
        if boxes.shape != (heightmaps.shape[0], 3):
            raise ValueError(f"boxes must be ({heightmaps.shape[0]}, 3) oriented dims, got {tuple(boxes.shape)}")
        scale = jnp.array([config.pallet_length, config.pallet_width, config.height_limit], jnp.float32)
        height = heightmaps.astype(jnp.float32) / config.height_limit
        pad = ((0, 0), (0, config.padded_shape[0] - config.pallet_length), (0, config.padded_shape[1] - config.pallet_width))
        height = jnp.pad(height, pad, constant_values=1.0)  # a wall
        box = boxes.astype(jnp.float32) / scale  # (B, 3)
        planes = [height[..., None], jnp.broadcast_to(box[:, None, None, :], (*height.shape, 3))]
        extra = {}  # name -> (B, L', W')
        if config.uses_masses:
            if masses is None:
                raise ValueError(f"this mask model's extra_inputs {config.extra_inputs} read the placed boxes: "
                                 "pass masses=MassInputs(box (B,) kg, top (B, L, W) kg[, slack (B, L, W) in])")
            if masses.box.shape != heightmaps.shape[:1] or masses.top.shape != heightmaps.shape:
                raise ValueError(f"masses must be MassInputs(box {heightmaps.shape[:1]}, top {tuple(heightmaps.shape)}), "
                                 f"got box {tuple(masses.box.shape)}, top {tuple(masses.top.shape)}")
        if config.geometry_inputs:
            weights = ((jnp.asarray(masses.box, jnp.float32), jnp.asarray(masses.top, jnp.float32))
                       if config.geometry_reads_masses else None)
            geometric = jax.vmap(self._extra_planes)(heightmaps, boxes, weights)
            geometric = jnp.pad(geometric, (*pad, (0, 0)))  # 0 off the pallet
            extra.update({name: geometric[..., i] for i, name in enumerate(config.geometry_inputs)})
        if config.uses_masses:
            extra["box_mass"] = jnp.broadcast_to(jnp.asarray(masses.box, jnp.float32)[:, None, None] / MASS_SCALE,
                                                 height.shape)
            extra["top_mass"] = jnp.pad(jnp.asarray(masses.top, jnp.float32) / MASS_SCALE, pad)
        if config.uses_slack:
            if masses.slack is None or masses.slack.shape != heightmaps.shape:
                got = None if masses.slack is None else tuple(masses.slack.shape)
                raise ValueError(f"this mask model reads top_slack: masses.slack must be {tuple(heightmaps.shape)} "
                                 f"inches (sample_masses(..., slack=True)), got {got}")
            slack = jnp.clip(jnp.asarray(masses.slack, jnp.float32), -SLACK_SCALE, SLACK_SCALE) / SLACK_SCALE
            extra["top_slack"] = jnp.pad(slack, pad)
        planes.extend(extra[name][..., None] for name in config.extra_inputs)
        return jnp.concatenate(planes, axis=-1)

    def _extra_planes(self, heightmap: jax.Array, box: jax.Array,
                      masses: tuple[jax.Array, jax.Array] | None) -> jax.Array:
        """(L, W) heights, (3,) oriented dims and, for GEOMETRY_MASS_INPUTS, the masses (box () kg, top
        (L, W) kg) -> (L, W, E) float32 planes named by `geometry_inputs`."""
        config = self.config
        box = box.astype(jnp.int32)
        features = geometry.placement_features(heightmap.astype(jnp.int32), box, config.geometry_config(),
                                               with_com="slack" in config.extra_inputs,
                                               with_ring="ring_slack" in config.extra_inputs,
                                               with_wall="wall_slack" in config.extra_inputs,
                                               with_friction="wall_friction" in config.extra_inputs,
                                               masses=masses)
        area = (box[0] * box[1]).astype(jnp.float32)
        planes = {
            "support": lambda: features.support_count.astype(jnp.float32) / jnp.maximum(area, 1.0),
            "slack": lambda: jnp.clip(features.com_slack, -SLACK_SCALE, SLACK_SCALE) / SLACK_SCALE,
            "ring_slack": lambda: jnp.clip(features.ring_slack, -SLACK_SCALE, SLACK_SCALE) / SLACK_SCALE,
            "wall_slack": lambda: jnp.clip(features.wall_slack, -SLACK_SCALE, SLACK_SCALE) / SLACK_SCALE,
            "wall_friction": lambda: jnp.minimum(features.wall_friction, FRICTION_SCALE) / FRICTION_SCALE,
            "wall_push": lambda: jnp.minimum(features.wall_push, PUSH_SCALE) / PUSH_SCALE,
            "resting": lambda: features.resting_height.astype(jnp.float32) / config.height_limit,
        }
        stacked = jnp.stack([planes[name]() for name in config.geometry_inputs], axis=-1)
        return jnp.where(features.geometric[..., None], stacked, 0.0)  # 0 where the box leaves the pallet or H

    def init(self, key: jax.Array) -> Any:
        """Fresh parameters."""
        shape = (1, *self.config.padded_shape, self.config.num_inputs)
        return _compiled_init(self.config)(key, jnp.zeros(shape, jnp.float32))

    def logits(self, params, heightmaps: jax.Array, boxes: jax.Array, masses: MassInputs | None = None) -> jax.Array:
        """(B, L, W) int32 heightmaps, (B, 3) int32 oriented boxes -> (B, L, W) float32 logits.
        masses: required when the config names MASS_INPUTS or STATE_INPUTS."""
        out = self.network.apply(params, self.inputs(heightmaps, boxes, masses))
        return out[:, : self.config.pallet_length, : self.config.pallet_width]

    def predict(self, params, heightmaps: jax.Array, boxes: jax.Array, masses: MassInputs | None = None) -> jax.Array:
        """(B, L, W) heightmaps, (B, 3) oriented boxes -> (B, L, W) float32 probability of stability."""
        return jax.nn.sigmoid(self.logits(params, heightmaps, boxes, masses))

    def buffer_probability(self, params, observation: Observation, masses: MassInputs | None = None) -> jax.Array:
        """(N, 6, L, W) float32 stability probability of every buffered box in every orientation.
        masses: `buffer_masses(state, slack=model.config.uses_slack)`, MassInputs(box (N,), top (L, W)[, slack
        (L, W)]), when the config names MASS_INPUTS or STATE_INPUTS."""
        oriented = geometry.all_orientations(observation.buffer_dims).reshape(-1, 3)  # (N*6, 3)
        heightmaps = jnp.broadcast_to(observation.heightmap, (oriented.shape[0], *observation.heightmap.shape))
        if masses is not None:  # each slot's mass for its 6 orientations; one top-mass (and slack) map for all
            slack = None if masses.slack is None else jnp.broadcast_to(masses.slack, heightmaps.shape)
            masses = MassInputs(jnp.repeat(masses.box, 6), jnp.broadcast_to(masses.top, heightmaps.shape), slack)
        return self.predict(params, heightmaps, oriented, masses).reshape(observation.geometric_mask.shape)

    def buffer_mask(self, params, observation: Observation, threshold: float | jax.Array = 0.5,
                    masses: MassInputs | None = None) -> jax.Array:
        """(N, 6, L, W) bool: predicted stable (probability >= threshold) and geometrically feasible.
        Check the environment once on the host first: `model.config.check_env(env.config)`."""
        return (self.buffer_probability(params, observation, masses) >= threshold) & observation.geometric_mask


class MassInputs(NamedTuple):
    """What a network with MASS_INPUTS or STATE_INPUTS reads of the placed boxes, for B (heightmap,
    box) pairs: the boxes' masses and, for `top_slack`, the top boxes' support slack."""

    box: jax.Array  # (B,) float32 kg, the box being placed
    top: jax.Array  # (B, L, W) float32 kg, the placed box topping each cell (`geometry.top_masses`), 0 on the floor
    slack: jax.Array | None = None  # (B, L, W) float32 in, `geometry.top_slacks` (SLACK_SCALE on the floor)

    def mirrored(self, flip: np.ndarray) -> "MassInputs":
        """Host arrays under `mirror_samples`' symmetries flip (B, 3): the grid planes move, the masses stay."""
        return MassInputs(self.box, mirror_grid(self.top, flip),
                          None if self.slack is None else mirror_grid(self.slack, flip))

    def rows(self, index) -> "MassInputs":
        """The rows `index` (host or device arrays)."""
        return MassInputs(self.box[index], self.top[index], None if self.slack is None else self.slack[index])


def buffer_masses(state: EnvState, slack: bool = False) -> MassInputs:
    """MassInputs(box (N,), top (L, W)[, slack (L, W)]) of one environment state's buffer, for
    `buffer_probability` (jit- and vmap-able: the robot knows the mass of each box it holds and has
    placed, and where it placed them); 0 kg for an empty slot, which the geometric mask rules out anyway.
    slack: also the top boxes' support slack, for a network that reads `top_slack`."""
    length, width = state.heightmap.shape
    top = geometry.top_masses(state.placed_corner, state.placed_dims, state.placed_masses, state.num_placed,
                              length, width)
    slacks = geometry.top_slacks(state.placed_corner, state.placed_dims, state.num_placed, length, width,
                                 SLACK_SCALE) if slack else None
    box = jnp.where(state.buffer_valid, state.queue_masses[state.buffer_index], 0.0)  # 0: empty slot
    return MassInputs(box, top, slacks)


MASS_FIELDS = ("box_mass", "placed_corner", "placed_dims", "placed_masses", "num_placed")


def check_mass_fields(data, field: str = "data") -> None:
    """Raise unless `data` has the fields `sample_masses` reads (a host check, before any jit)."""
    missing = [name for name in MASS_FIELDS if not hasattr(data, name)]
    if missing:
        raise ValueError(f"{field}: a mask model with mass inputs needs the samples' {missing}")


@functools.lru_cache(maxsize=8)
def _compiled_top_masses(length: int, width: int):
    return jax.jit(jax.vmap(functools.partial(geometry.top_masses, length=length, width=width)))


@functools.lru_cache(maxsize=8)
def _compiled_top_slacks(length: int, width: int):
    return jax.jit(jax.vmap(functools.partial(geometry.top_slacks, length=length, width=width, floor=SLACK_SCALE)))


def sample_masses(data, indices: np.ndarray | None = None, chunk: int = 512, slack: bool = False) -> MassInputs:
    """MassInputs of rows `indices` (all if None) of any object with box_mass (M,), placed_corner,
    placed_dims (M, B, 3), placed_masses (M, B) and num_placed (M,) (e.g. dataset.Samples), host
    arrays; `chunk` rows at a time (the cover test holds B x L x W per row). slack: also the top
    boxes' support slack (`geometry.top_slacks`), for a network that reads `top_slack`."""
    check_mass_fields(data)
    rows = np.arange(len(data.box_mass)) if indices is None else np.asarray(indices)
    length, width = (int(n) for n in np.asarray(data.heightmap).shape[1:])
    corner, dims, masses, placed = (np.asarray(getattr(data, name)) for name in (
        "placed_corner", "placed_dims", "placed_masses", "num_placed"))

    def chunks(function, *fields):
        parts = [np.asarray(function(*(jnp.asarray(field[rows[begin : begin + chunk]]) for field in fields)))
                 for begin in range(0, len(rows), chunk)]
        return np.concatenate(parts) if parts else np.zeros((0, length, width), np.float32)

    corner, dims, placed = corner.astype(np.int32), dims.astype(np.int32), placed.astype(np.int32)
    top = chunks(_compiled_top_masses(length, width), corner, dims, masses.astype(np.float32), placed)
    slacks = chunks(_compiled_top_slacks(length, width), corner, dims, placed) if slack else None
    return MassInputs(np.asarray(data.box_mass, np.float32)[rows], top, slacks)


@functools.lru_cache(maxsize=8)
def _compiled_init(config: MaskModelConfig):
    """The network's init under jit, one per config: eager Linen init dispatches every initialiser op
    on its own, and threefry draws are slow to compile on the CPU, so compile them once, together."""
    return jax.jit(UNet(config.features).init)


@functools.lru_cache(maxsize=8)
def compiled_predict(config: MaskModelConfig):
    """`MaskModel(config).predict` under jit, one per config: host loops that score a network several
    times (plain and symmetry-averaged, `experiments/mask_iou.py`) compile it once."""
    return jax.jit(MaskModel(config).predict)


# ---------------------------------------------------------------------------------------------
# Loss and metrics
# ---------------------------------------------------------------------------------------------


def masked_bce(
    logits: jax.Array, target: jax.Array, mask: jax.Array, positive_weight: float | jax.Array = 1.0
) -> jax.Array:
    """() mean binary cross-entropy over `mask` cells against soft targets in [0, 1].

    positive_weight scales the stable term: w t (-log s(z)) + (1 - t)(-log(1 - s(z))).
    """
    mask = mask.astype(jnp.float32)
    target = target.astype(jnp.float32)
    per_cell = positive_weight * target * jax.nn.softplus(-logits) + (1.0 - target) * jax.nn.softplus(logits)
    return jnp.sum(per_cell * mask) / jnp.maximum(jnp.sum(mask), 1.0)


class MetricCounts(NamedTuple):
    """Sums over cells, additive across batches; `finalize_metrics` turns them into rates."""

    true_stable: jax.Array  # () float32: predicted stable, physically stable
    false_stable: jax.Array  # () predicted stable, physically unstable (the dangerous error)
    false_unstable: jax.Array  # () predicted unstable, physically stable
    true_unstable: jax.Array  # ()
    loss_sum: jax.Array  # () sum of per-cell BCE (positive weight 1)
    bin_count: jax.Array  # (10,) cells per predicted-probability bin
    bin_predicted: jax.Array  # (10,) sum of predicted probability per bin
    bin_target: jax.Array  # (10,) sum of target probability per bin
    # Ties: cells whose target is at the label threshold (at 0.5: 2 stable draws of 4, 8 of 16), which
    # count as stable; under few draws they are coin flips, and `decided_iou` leaves them out.
    tie_true_stable: jax.Array  # () ties predicted stable (part of true_stable)
    tie_false_unstable: jax.Array  # () ties predicted unstable (part of false_unstable)


def metric_counts(probability: jax.Array, target: jax.Array, mask: jax.Array, threshold: float = 0.5,
                  label_threshold: float = 0.5) -> MetricCounts:
    """Counts over `mask` cells: predicted probability and target probability, any matching shapes.
    A cell is predicted stable at probability >= threshold, and is stable at target >= label_threshold
    (the denoised label); moving the prediction's threshold leaves the labels as they are."""
    mask = mask.astype(bool)
    weight = mask.astype(jnp.float32)
    predicted = probability >= threshold
    truth = target >= label_threshold
    # stable cells within TIE_TOLERANCE of the threshold (a pooled mean may land a hair above it), so
    # ties are part of the true-stable and false-unstable counts by construction
    tie = truth & (target < label_threshold + TIE_TOLERANCE)

    def count(condition):
        return jnp.sum(jnp.where(condition & mask, 1.0, 0.0))

    clipped = jnp.clip(probability, 1e-7, 1.0 - 1e-7)
    bce = -(target * jnp.log(clipped) + (1.0 - target) * jnp.log1p(-clipped))
    bins = jnp.clip((probability * NUM_BINS).astype(jnp.int32), 0, NUM_BINS - 1)
    one_hot = jax.nn.one_hot(bins, NUM_BINS) * weight[..., None]
    axes = tuple(range(probability.ndim))
    return MetricCounts(
        true_stable=count(predicted & truth),
        false_stable=count(predicted & ~truth),
        false_unstable=count(~predicted & truth),
        true_unstable=count(~predicted & ~truth),
        loss_sum=jnp.sum(bce * weight),
        bin_count=jnp.sum(one_hot, axis=axes),
        bin_predicted=jnp.sum(one_hot * probability[..., None], axis=axes),
        bin_target=jnp.sum(one_hot * target[..., None], axis=axes),
        tie_true_stable=count(predicted & tie),
        tie_false_unstable=count(~predicted & tie),
    )


def add_counts(a: MetricCounts, b: MetricCounts) -> MetricCounts:
    return jax.tree.map(lambda x, y: x + y, a, b)


def finalize_metrics(counts: MetricCounts) -> dict:
    """Host: IoU of the stable class, precision, recall, false-stable rate, ECE and the reliability curve.

    false_stable_rate = FP / (FP + TN): the fraction of physically unstable cells predicted stable.
    decided_iou: the IoU over the cells that are not ties (target at the label threshold, which counts
    as stable); tie_fraction: the share of cells that are.
    ECE = sum over bins of (cells in bin / cells) * |mean predicted - mean target|, 10 equal bins.
    """
    c = jax.tree.map(lambda x: np.asarray(x, np.float64), counts)
    tp, fp, fn, tn = c.true_stable, c.false_stable, c.false_unstable, c.true_unstable
    cells = tp + fp + fn + tn
    decided_tp, decided_fn = tp - c.tie_true_stable, fn - c.tie_false_unstable
    filled = c.bin_count > 0
    mean_predicted = np.where(filled, c.bin_predicted / np.maximum(c.bin_count, 1), np.nan)
    mean_target = np.where(filled, c.bin_target / np.maximum(c.bin_count, 1), np.nan)
    gaps = np.where(filled, np.abs(np.nan_to_num(mean_predicted) - np.nan_to_num(mean_target)), 0.0)
    return {
        "iou": float(tp / max(1.0, tp + fp + fn)) if tp + fp + fn > 0 else 1.0,
        "decided_iou": (float(decided_tp / max(1.0, decided_tp + fp + decided_fn))
                        if decided_tp + fp + decided_fn > 0 else 1.0),
        "tie_fraction": float((c.tie_true_stable + c.tie_false_unstable) / max(1.0, cells)),
        "precision": float(tp / max(1.0, tp + fp)),
        "recall": float(tp / max(1.0, tp + fn)),
        "false_stable_rate": float(fp / max(1.0, fp + tn)),
        "accuracy": float((tp + tn) / max(1.0, cells)),
        "loss": float(c.loss_sum / max(1.0, cells)),
        "ece": float(np.sum(c.bin_count * gaps) / max(1.0, cells)),
        "cells": int(cells),
        "stable_fraction": float((tp + fn) / max(1.0, cells)),
        "reliability": {
            "bin_edges": np.linspace(0.0, 1.0, NUM_BINS + 1).tolist(),
            "count": c.bin_count.astype(int).tolist(),
            "mean_predicted": [None if np.isnan(v) else float(v) for v in mean_predicted],
            "mean_target": [None if np.isnan(v) else float(v) for v in mean_target],
        },
    }


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training settings (stored with checkpoints)."""

    epochs: int = 30
    batch_size: int = 64
    learning_rate: float = 1e-3
    patience: int = 5  # epochs without a better selection score (`select_on`) before stopping
    positive_weight: float = 1.0  # weight of the stable class in the BCE
    seed: int = 0  # parameter init, per-epoch shuffles and symmetries
    # Each training sample mirrored in x and / or y, and transposed on a square pallet, at random
    # (`mirror_samples`): the physics has these symmetries, so the labels map exactly.
    augment: bool = False
    # "constant", or "cosine": the learning rate decays from learning_rate to LR_FLOOR of it over
    # `epochs` epochs (a cosine run resumes only with the same epochs, since they set the decay)
    lr_schedule: str = "constant"
    select_on: str = "decided_iou"  # one of SELECT_ON; without validation data, the training loss decides

    def __post_init__(self) -> None:
        for name, low in (("epochs", 1), ("batch_size", 1), ("patience", 1), ("seed", 0)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"TrainConfig.{name} must be an integer >= {low}, got {value!r}")
        if not 0 < self.learning_rate < math.inf:  # nan and inf too: either trains to a NaN loss
            raise ValueError(f"TrainConfig.learning_rate must be finite and > 0, got {self.learning_rate!r}")
        if not 0 < self.positive_weight < math.inf:
            raise ValueError(f"TrainConfig.positive_weight must be finite and > 0, got {self.positive_weight!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"TrainConfig.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.select_on not in SELECT_ON:
            raise ValueError(f"TrainConfig.select_on must be one of {SELECT_ON}, got {self.select_on!r}")


class Batch(NamedTuple):
    heightmap: jax.Array  # (B, L, W) int32
    box_dims: jax.Array  # (B, 3) int32
    probability: jax.Array  # (B, L, W) float32 target
    geometric: jax.Array  # (B, L, W) bool; all False for padding samples
    masses: MassInputs | None = None  # for networks with MASS_INPUTS


def make_batch(data, indices: np.ndarray, valid: np.ndarray | None = None,
               symmetries: np.random.Generator | None = None, masses: bool = False, slack: bool = False,
               mass_inputs: MassInputs | None = None) -> Batch:
    """Gather rows of any object with heightmap, box_dims, probability, geometric (e.g. dataset.Samples);
    with `symmetries`, each row under a random symmetry of the pallet (`mirror_samples`); with `masses`,
    the rows' MassInputs too (`sample_masses`: the object needs the placed boxes and masses), with
    their top boxes' support slack if `slack`, taken from `mass_inputs` (`sample_masses` of every row
    of `data`, host arrays) if given rather than computed for these rows."""
    heightmap, box_dims, probability, geometric = (
        np.asarray(getattr(data, name))[indices] for name in ("heightmap", "box_dims", "probability", "geometric"))
    mass = None
    if masses:
        mass = sample_masses(data, indices, slack=slack) if mass_inputs is None else mass_inputs.rows(indices)
    if valid is not None:
        geometric = geometric & valid[:, None, None]
    if symmetries is not None:
        flip = symmetries.random((len(indices), 3)) < 0.5
        flip[:, 2] &= heightmap.shape[1] == heightmap.shape[2]  # a transpose needs a square pallet
        heightmap, box_dims, probability, geometric = mirror_samples(heightmap, box_dims, probability, geometric, flip)
        if mass is not None:
            mass = mass.mirrored(flip)
    return Batch(
        jnp.asarray(heightmap, jnp.int32),
        jnp.asarray(box_dims, jnp.int32),
        jnp.asarray(probability, jnp.float32),
        jnp.asarray(geometric),
        None if mass is None else jax.tree.map(jnp.asarray, mass),
    )


def mirror_grid(planes: np.ndarray, flip: np.ndarray) -> np.ndarray:
    """(B, L, W) planes per grid cell (the heightmap, top masses) under `mirror_samples`' symmetries,
    host-side: mirrored along x and / or y, then transposed, as flip (B, 3) says."""
    if np.any(flip[:, 2]) and planes.shape[1] != planes.shape[2]:
        raise ValueError(f"flip: a transpose needs a square pallet, got {planes.shape[1]} x {planes.shape[2]}")
    planes = planes.copy()
    for i in np.nonzero(flip.any(axis=1))[0]:
        for axis in (0, 1):
            if flip[i, axis]:
                planes[i] = np.flip(planes[i], axis)
        if flip[i, 2]:
            planes[i] = planes[i].T
    return planes


def mirror_samples(heightmap: np.ndarray, box_dims: np.ndarray, probability: np.ndarray, geometric: np.ndarray,
                   flip: np.ndarray) -> tuple[np.ndarray, ...]:
    """The samples under a symmetry of the pallet, host-side.

    Args:
      heightmap: (B, L, W) heights; box_dims: (B, 3) oriented dims; probability, geometric: (B, L, W)
        per corner cell.
      flip: (B, 3) bool: mirror along x, mirror along y, then transpose (swap x and y and the box's
        l and w; square pallets only).
    A box with its corner at x covers cells x..x+l-1; mirrored along x it covers L-x-l..L-x-1, so the
    label of corner x' is the label of corner L-l-x' (corners past L-l stay infeasible).
    Returns: the four arrays, transformed.
    """
    box_dims = box_dims.copy()
    probability, geometric = probability.copy(), geometric.copy()
    length, width = heightmap.shape[1:]
    if np.any(flip[:, 2]) and length != width:
        raise ValueError(f"flip: a transpose needs a square pallet, got {length} x {width}")
    heightmap = mirror_grid(heightmap, flip)
    for i in np.nonzero(flip.any(axis=1))[0]:
        for axis in (0, 1):
            if not flip[i, axis]:
                continue
            last = heightmap.shape[1 + axis] - int(box_dims[i, axis])  # the last feasible corner
            for plane in (probability, geometric):
                moved = np.zeros_like(plane[i])
                source = np.moveaxis(plane[i], axis, 0)
                np.moveaxis(moved, axis, 0)[: last + 1] = source[last::-1] if last >= 0 else source[:0]
                plane[i] = moved
        if flip[i, 2]:
            probability[i], geometric[i] = probability[i].T, geometric[i].T
            box_dims[i, :2] = box_dims[i, 1::-1]
    return heightmap, box_dims, probability, geometric


def unmirror_planes(planes: np.ndarray, box_dims: np.ndarray, flip: np.ndarray) -> np.ndarray:
    """The inverse of `mirror_samples` for per-corner-cell planes, host-side.

    Args:
      planes: (B, L, W) per corner cell of the moved samples (say, a prediction on them).
      box_dims: (B, 3) the original (unmoved) oriented dims; flip: (B, 3) bool, as given to `mirror_samples`.
    Returns: (B, L, W) the planes in the original frame. Mirroring is its own inverse and the two
    mirrors commute, so undoing (mirror x, mirror y, then transpose) is: transpose, then both mirrors.
    """
    planes = planes.copy()
    for i in np.nonzero(flip[:, 2])[0]:  # square pallets only (`mirror_samples` refuses others)
        planes[i] = planes[i].T
    no_transpose = flip.copy()
    no_transpose[:, 2] = False
    zeros = np.zeros(planes.shape, np.int32)
    _, _, planes, _ = mirror_samples(zeros, box_dims, planes, zeros.astype(bool), no_transpose)
    return planes


def pallet_symmetries(length: int, width: int) -> np.ndarray:
    """(S, 3) bool: every symmetry `mirror_samples` applies, identity first (8 on a square pallet, else 4)."""
    flips = np.array(list(itertools.product((False, True), repeat=3)), bool)
    return flips if length == width else flips[~flips[:, 2]]


def symmetric_probability(predict, heightmaps: np.ndarray, boxes: np.ndarray, geometric: np.ndarray,
                          masses: MassInputs | None = None) -> np.ndarray:
    """(B, L, W) float32: a prediction averaged over the pallet's symmetries (test-time augmentation).

    predict: (heightmaps (B, L, W), boxes (B, 3)) -> (B, L, W) probability, host arrays in and out;
    with `masses` (host MassInputs), predict(heightmaps, boxes, masses), the top masses moved too.
    The physics is symmetric, so each moved sample's prediction, moved back, is an estimate of the
    same cells' probability; their mean is an ensemble of S views for S times the inference cost.
    Only cells on `geometric` (B, L, W) are meaningful: corners past L - l or W - w come back 0.
    """
    total = np.zeros(heightmaps.shape, np.float64)
    flips = pallet_symmetries(*heightmaps.shape[1:])
    for flip in flips:
        flip = np.broadcast_to(flip, (len(heightmaps), 3))
        zeros = np.zeros(heightmaps.shape, np.float32)
        moved_h, moved_d, _, _ = mirror_samples(heightmaps, boxes, zeros, geometric, flip)
        moved = () if masses is None else (masses.mirrored(flip),)
        total += unmirror_planes(np.asarray(predict(moved_h, moved_d, *moved), np.float32), boxes, flip)
    return (total / len(flips)).astype(np.float32)


def make_optimizer(config: TrainConfig, steps_per_epoch: int | None = None) -> optax.GradientTransformation:
    """Adam at `config.learning_rate`, or under its cosine decay over `config.epochs * steps_per_epoch`
    steps (`num_batches` of the training data; required for a cosine schedule).

    The optimiser state's structure depends on the schedule only, not on the step count.
    """
    if config.lr_schedule == "cosine":
        if steps_per_epoch is None or steps_per_epoch < 1:
            raise ValueError(f"make_optimizer: a cosine schedule needs steps_per_epoch >= 1, got {steps_per_epoch!r}")
        decay_steps = config.epochs * steps_per_epoch
        return optax.adam(optax.cosine_decay_schedule(config.learning_rate, decay_steps, alpha=LR_FLOOR))
    return optax.adam(config.learning_rate)


def make_train_step(model: MaskModel, optimizer: optax.GradientTransformation, positive_weight: float = 1.0):
    """-> jitted step(params, opt_state, batch) -> (params, opt_state, loss ())."""

    def loss_fn(params, batch: Batch):
        logits = model.logits(params, batch.heightmap, batch.box_dims, batch.masses)
        return masked_bce(logits, batch.probability, batch.geometric, positive_weight)

    def step(params, opt_state, batch: Batch):
        loss, grads = jax.value_and_grad(loss_fn)(params, batch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    return jax.jit(step)


def make_eval_step(model: MaskModel):
    """-> jitted evaluate(params, batch) -> MetricCounts over the batch's geometric cells."""

    def evaluate(params, batch: Batch) -> MetricCounts:
        probability = model.predict(params, batch.heightmap, batch.box_dims, batch.masses)
        return metric_counts(probability, batch.probability, batch.geometric)

    return jax.jit(evaluate)


# Compiled steps kept per setting, so repeated `train` / `evaluate` calls (a resume, one training per
# outer-loop iteration, the final evaluation) compile once.
@functools.lru_cache(maxsize=8)
def _compiled_train_step(model_config: MaskModelConfig, learning_rate: float, positive_weight: float,
                         lr_schedule: str = "constant", epochs: int = 1, steps_per_epoch: int = 1):
    optimizer = make_optimizer(TrainConfig(epochs=epochs, learning_rate=learning_rate, lr_schedule=lr_schedule),
                               steps_per_epoch)
    return make_train_step(MaskModel(model_config), optimizer, positive_weight)


@functools.lru_cache(maxsize=8)
def _compiled_eval_step(model_config: MaskModelConfig):
    return make_eval_step(MaskModel(model_config))


def data_masses(model: MaskModel, data) -> MassInputs | None:
    """`sample_masses` of every row of `data` for a network that reads mass planes, else None: they
    never change, so a training run computes them once (`make_batch`'s `mass_inputs`)."""
    return sample_masses(data, slack=model.config.uses_slack) if model.config.uses_masses else None


def evaluate(model: MaskModel, params, data, batch_size: int = 256, mass_inputs: MassInputs | None = None) -> dict:
    """Metrics of `params` on every sample of `data` (host loop over fixed-size batches);
    `mass_inputs`: `data_masses(model, data)`, if already computed."""
    model.config.check_boxes(data.box_dims)
    eval_step = _compiled_eval_step(model.config)
    count = len(data.heightmap)
    total = None
    for begin in range(0, count, batch_size):
        indices = np.arange(begin, begin + batch_size)
        valid = indices < count
        counts = eval_step(params, make_batch(data, np.minimum(indices, count - 1), valid,
                                              masses=model.config.uses_masses, slack=model.config.uses_slack,
                                              mass_inputs=mass_inputs))
        total = counts if total is None else add_counts(total, counts)
    if total is None:
        total = metric_counts(jnp.zeros((0,)), jnp.zeros((0,)), jnp.zeros((0,), bool))  # every count 0
    return finalize_metrics(total)


class TrainResult(NamedTuple):
    params: Any  # the best parameters by the selection score (TrainConfig.select_on)
    history: list  # one dict per epoch: train loss, validation metrics
    step: int  # optimiser steps taken in all (across resumes)
    best_epoch: int  # 1-based epoch of `params`
    stopped_early: bool


def selection_score(record: dict, select_on: str) -> float:
    """The score (higher is better) that keeps an epoch, from its record in `train`'s history: the
    validation metric `select_on` (the loss negated), or the negated training loss where the record
    has no validation metrics (no validation data)."""
    if select_on not in SELECT_ON:
        raise ValueError(f"select_on must be one of {SELECT_ON}, got {select_on!r}")
    if "validation/loss" not in record:
        return -record["train/loss"]
    value = record.get(f"validation/{select_on}")
    if value is None:
        raise KeyError(f"the epoch's record holds no 'validation/{select_on}' (an older run's history?)")
    return -value if select_on == "loss" else value


def num_batches(count: int, batch_size: int) -> int:
    """Optimiser steps per epoch over `count` training samples (the last batch wrapped round)."""
    return max(1, math.ceil(count / batch_size))


def epoch_order(seed: int, epoch: int, count: int, batch_size: int) -> np.ndarray:
    """(num_batches, batch_size) sample indices for an epoch: a seeded shuffle, wrapped to whole batches."""
    order = np.random.default_rng([seed, epoch]).permutation(count)
    batches = num_batches(count, batch_size)
    return np.resize(order, batches * batch_size).reshape(batches, batch_size)


def _json_value(value):
    """JSON for numpy scalars and arrays in `extra_config`; anything else is an error naming it."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"extra_config holds {value!r}, which JSON cannot store")


def _resumable(train_settings: dict, extra: dict, samples: list[int]) -> dict:
    """The flat {"train.<field>", "extra.<key>", "samples": value} a resumed run must match."""
    return {**{f"train.{name}": value for name, value in train_settings.items()},
            **{f"extra.{name}": value for name, value in extra.items()}, "samples": samples}


def train(
    model: MaskModel,
    train_data,
    validation_data,
    config: TrainConfig,
    checkpoint_dir: str | None = None,
    progress: bool = True,
    extra_config: dict | None = None,
    log: Callable[[str], None] | None = print,
) -> TrainResult:
    """Impure host loop: epochs of jitted steps, validation each epoch, early stopping, checkpoints.

    With `checkpoint_dir`, each epoch ends with a checkpoint (params, optimiser state, step, the best
    params, and the JSON model / training configs and history); a later call with the same folder
    resumes after the last completed epoch, with the same shuffles as an uninterrupted run.

    Args:
      train_data, validation_data: objects with heightmap (M, L, W), box_dims (M, 3), probability
        (M, L, W) and geometric (M, L, W) arrays, e.g. dataset.Samples.
      extra_config: more JSON stored with each checkpoint (say, the dataset path).
    """
    count = len(train_data.heightmap)
    if count == 0:
        raise ValueError("train_data is empty")
    model.config.check_boxes(train_data.box_dims, "train_data.box_dims")
    if model.config.uses_masses:
        check_mass_fields(train_data, "train_data")
        if validation_data is not None:
            check_mass_fields(validation_data, "validation_data")
    if validation_data is not None:
        model.config.check_boxes(validation_data.box_dims, "validation_data.box_dims")
    steps_per_epoch = num_batches(count, config.batch_size)
    optimizer = make_optimizer(config, steps_per_epoch)
    # a constant rate's step ignores epochs: one compiled step serves every epoch count
    decay = (config.epochs, steps_per_epoch) if config.lr_schedule == "cosine" else (1, 1)
    train_step = _compiled_train_step(model.config, config.learning_rate, config.positive_weight,
                                      config.lr_schedule, *decay)
    params = model.init(jax.random.PRNGKey(config.seed))
    opt_state = optimizer.init(params)
    best_params, history, step, start_epoch = params, [], 0, 0
    # best_score: higher is better (validation IoU, IoU without ties, or -loss; -train loss without validation)
    best_score, best_epoch, stale = None, 0, 0
    validation_count = len(validation_data.heightmap) if validation_data is not None else 0
    # extra_config as the checkpoint's JSON gives it back (tuples as lists, numpy values as numbers)
    extra = json.loads(json.dumps(extra_config or {}, default=_json_value))
    # What a resumed run must share with the saved one (patience may change, and epochs under a
    # constant rate), its data's size included.
    free = ("epochs", "patience") if config.lr_schedule == "constant" else ("patience",)
    train_settings = {name: value for name, value in dataclasses.asdict(config).items() if name not in free}
    resumable = _resumable(train_settings, extra, [count, validation_count])

    checkpointer = checkpoint.Checkpointer(checkpoint_dir) if checkpoint_dir else None
    if checkpointer is not None and checkpointer.latest_step() is not None:
        # The saved configs first: another network's arrays would fail orbax's shape check unexplained.
        saved = checkpointer.restore_config()
        if MaskModelConfig.from_json(saved["model"]) != model.config:  # payloads of older versions lack new fields
            raise ValueError(
                f"checkpoint in {checkpoint_dir} is for model {saved['model']}, not {model.config.to_json()}"
            )
        # A field older checkpoints lack had its default then (augment False, positive_weight 1.0,
        # lr_schedule "constant", select_on "iou").
        defaults = {**dataclasses.asdict(TrainConfig()), **LEGACY_TRAIN_DEFAULTS}
        saved_resumable = _resumable({name: saved["train"].get(name, defaults[name]) for name in train_settings},
                                     saved.get("extra", {}), saved.get("samples", [count, validation_count]))
        differ = {name: (saved_resumable.get(name), resumable.get(name))
                  for name in sorted(saved_resumable.keys() | resumable.keys())
                  if saved_resumable.get(name) != resumable.get(name)}  # older checkpoints lack "samples"
        if differ:
            raise ValueError(f"checkpoint in {checkpoint_dir} was trained with other settings or data "
                             f"(saved, now: {differ}): resume with the same ones, or use another folder")
        template = {"params": params, "opt_state": opt_state, "best_params": params, "step": 0}
        state, saved = checkpointer.restore(template)
        params, opt_state, best_params = state["params"], state["opt_state"], state["best_params"]
        step = int(state["step"])
        history = saved["history"]
        best_score = saved.get("best_score", saved.get("best_iou"))  # older checkpoints: "best_iou"
        best_epoch, stale, start_epoch = saved["best_epoch"], saved["stale_epochs"], saved["epoch"]
        if log:
            log(f"resumed from {checkpoint_dir} at epoch {start_epoch}, step {step}")

    stopped = stale >= config.patience
    train_masses = data_masses(model, train_data)
    validation_masses = data_masses(model, validation_data) if validation_count else None
    for epoch in range(start_epoch, config.epochs):
        if stopped:
            break
        order = epoch_order(config.seed, epoch, count, config.batch_size)
        symmetries = np.random.default_rng((config.seed, epoch, 1))  # per epoch: a resume repeats them
        losses = []
        started = time.perf_counter()
        bar = tqdm(order, desc=f"epoch {epoch + 1}/{config.epochs}", unit="batch", disable=not progress, leave=False)
        for indices in bar:
            batch = make_batch(train_data, indices, symmetries=symmetries if config.augment else None,
                               masses=model.config.uses_masses, slack=model.config.uses_slack,
                               mass_inputs=train_masses)
            params, opt_state, loss = train_step(params, opt_state, batch)
            losses.append(loss)
            step += 1
        train_loss = float(np.mean(np.asarray(jax.device_get(losses))))
        seconds = time.perf_counter() - started
        record = {"epoch": epoch + 1, "step": step, "train/loss": train_loss,
                  "train/samples_per_second": order.size / max(seconds, 1e-9)}
        if validation_count:
            metrics = evaluate(model, params, validation_data, config.batch_size, validation_masses)
            record.update({f"validation/{name}": value for name, value in metrics.items()})
        score = selection_score(record, config.select_on)  # without a validation split, the training loss
        if best_score is None or score > best_score:
            best_score, best_epoch, stale, best_params = score, epoch + 1, 0, params
        else:
            stale += 1
        stopped = stale >= config.patience
        history.append(record)
        if log:
            shown = f"validation IoU {record['validation/iou']:.4f}" if validation_count else "no validation"
            if validation_count and config.select_on != "iou":
                shown += f", {config.select_on} {record['validation/' + config.select_on]:.4f}"
            log(f"epoch {epoch + 1}: train loss {train_loss:.4f}, {shown}, best epoch {best_epoch}")
        if checkpointer is not None:
            checkpointer.save(
                step,
                {"params": params, "opt_state": opt_state, "best_params": best_params, "step": step},
                {
                    "model": model.config.to_json(),
                    "train": dataclasses.asdict(config),
                    "extra": extra,
                    "history": history,
                    "epoch": epoch + 1,
                    "best_score": best_score,
                    "best_epoch": best_epoch,
                    "stale_epochs": stale,
                    "samples": resumable["samples"],
                },
            )
    if checkpointer is not None:
        checkpointer.close()
    return TrainResult(best_params, history, step, best_epoch, stopped)


def restore_training(directory: str, step: int | None = None) -> tuple[MaskModel, dict, dict]:
    """-> (model, state, saved JSON) of a `train` checkpoint (default: the latest). state holds
    "params" (the network as trained up to that step), "opt_state", "best_params" (the best epoch's
    so far) and "step"."""
    with checkpoint.Checkpointer(directory, create=False) as checkpointer:
        saved = checkpointer.restore_config(step)
        model = MaskModel(MaskModelConfig.from_json(saved["model"]))
        params = model.init(jax.random.PRNGKey(0))
        optimizer = make_optimizer(TrainConfig(**saved["train"]), steps_per_epoch=1)  # the state's structure only
        template = {"params": params, "opt_state": optimizer.init(params), "best_params": params, "step": 0}
        state, saved = checkpointer.restore(template, step)
    return model, state, saved


def load_trained(directory: str, step: int | None = None) -> tuple[MaskModel, Any, dict]:
    """-> (model, best params, saved JSON) from a `train` checkpoint folder."""
    model, state, saved = restore_training(directory, step)
    return model, state["best_params"], saved
