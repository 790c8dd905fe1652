"""On-disk dataset of physics-labelled placements: (heightmap, oriented box, stability probability).

Layout of a dataset folder:
  index.json            {"format", "version", "grid": [L, W], "height_limit": H, "max_boxes": B,
                        "shards": [...]}, one
                        entry per shard: file name, sample count, sha256 of the file, metadata
  shard-00000-<sha>.npz  one append's samples, every `Samples` field plus `sample_hash`

Why `.npz`: numpy alone reads it, `allow_pickle=False` makes loading safe (strings are stored as
fixed-width unicode arrays, not objects), and one append is one file. Shards are compressed
(`np.savez_compressed`): heightmaps and placed-box arrays are mostly zeros and shrink ~10x.

Appends are atomic in two steps: the shard is written to a temporary file and renamed into place,
then the index is rewritten the same way. A crash before the index rename leaves at most an orphan
shard that no index entry names, so the dataset reads exactly as before. The loader checks every
shard's sha256 against the index and names the shard that does not match. One writer at a time.

Deduplication: a sample's identity is a sha256 of its heightmap, oriented box and the placed boxes
(corner, dims, masses) and the box's mass; appends skip samples already present in the dataset or
earlier in the same append. The train / validation split is by episode: a stable hash of
(source, iteration, seed, episode) picks the side, so states of one episode never straddle it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import os
import re
from types import SimpleNamespace
from typing import Callable, Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from palletjax import geometry
from palletjax.env import Palletization
from palletjax.heuristics import Planner
from palletjax.io import TEMPORARY_PREFIX, atomic_write_bytes, json_bytes
from palletjax.rollout import make_visited_states
from palletjax.types import ORIENTATIONS, EnvConfig, EnvState

FORMAT = "palletjax-dataset"
VERSION = 1
INDEX_NAME = "index.json"
SPLITS = ("train", "validation")
_SHARD_PATTERN = re.compile(r"^shard-\d{5}-[0-9a-f]{12}\.npz$")


class DatasetError(ValueError):
    """A dataset folder that cannot be read as it claims: a damaged, missing or mismatched shard."""


@struct.dataclass
class Samples:
    """M labelled placements (host numpy arrays). One sample is one (state, oriented box) pair."""

    heightmap: np.ndarray  # (M, L, W) int32, inches
    box_dims: np.ndarray  # (M, 3) int32, oriented (l, w, h) of the box being placed, inches
    box_mass: np.ndarray  # (M,) float32, kg
    probability: np.ndarray  # (M, L, W) float32, stable fraction over K draws (0 off the geometric mask)
    num_draws: np.ndarray  # (M,) int32, K
    geometric: np.ndarray  # (M, L, W) bool, inside the pallet and under the height limit
    simulated: np.ndarray  # (M, L, W) bool, cells settled in physics (the rest decided analytically)
    source: np.ndarray  # (M,) unicode, the policy that visited the state ("dbl", "ppo", ...)
    iteration: np.ndarray  # (M,) int32, outer-loop iteration of Algorithm 1
    seed: np.ndarray  # (M,) int64, seed of the collection run
    episode: np.ndarray  # (M,) int64, episode index within the collection run
    episode_step: np.ndarray  # (M,) int32, step of the episode at which the state was visited
    slot: np.ndarray  # (M,) int32, buffer slot holding the box
    orientation: np.ndarray  # (M,) int32, 0..5, index into types.ORIENTATIONS
    placed_corner: np.ndarray  # (M, B, 3) int32, the state's placed boxes, as EnvState
    placed_dims: np.ndarray  # (M, B, 3) int32
    placed_masses: np.ndarray  # (M, B) float32, kg
    placed_position: np.ndarray  # (M, B, 3) float32, settled centres, inches
    placed_quaternion: np.ndarray  # (M, B, 4) float32, (w, x, y, z)
    num_placed: np.ndarray  # (M,) int32

    def __len__(self) -> int:
        return int(self.heightmap.shape[0])

    def take(self, indices) -> "Samples":
        """The samples at `indices` (an int array or a boolean mask), in that order."""
        return jax.tree.map(lambda field: field[np.asarray(indices)], self)

    @property
    def grid(self) -> tuple[int, int]:
        """(L, W)."""
        return int(self.heightmap.shape[1]), int(self.heightmap.shape[2])

    @property
    def max_boxes(self) -> int:
        """B, the length of the placed-box arrays."""
        return int(self.placed_corner.shape[1])


FIELD_DTYPES: dict[str, str] = {
    "heightmap": "int32", "box_dims": "int32", "box_mass": "float32", "probability": "float32",
    "num_draws": "int32", "geometric": "bool", "simulated": "bool", "source": "U",
    "iteration": "int32", "seed": "int64", "episode": "int64", "episode_step": "int32",
    "slot": "int32", "orientation": "int32", "placed_corner": "int32", "placed_dims": "int32",
    "placed_masses": "float32", "placed_position": "float32", "placed_quaternion": "float32",
    "num_placed": "int32",
}  # fmt: skip
FIELDS = tuple(field.name for field in dataclasses.fields(Samples))
assert set(FIELDS) == set(FIELD_DTYPES)


def make_samples(**fields) -> Samples:
    """Samples from arrays, cast to the stored dtypes and checked for consistent shapes.

    Raises ValueError naming a missing field or one whose leading size or trailing shape is wrong.
    """
    missing = [name for name in FIELDS if name not in fields]
    if missing:
        raise ValueError(f"Samples is missing fields {missing}")
    unknown = sorted(set(fields) - set(FIELDS))
    if unknown:
        raise ValueError(f"Samples has no fields {unknown}")
    arrays = {}
    for name in FIELDS:
        dtype = FIELD_DTYPES[name]
        value = np.asarray(fields[name])
        arrays[name] = value.astype(str) if dtype == "U" else value.astype(dtype)
    count = arrays["heightmap"].shape[0]
    if arrays["heightmap"].ndim != 3:
        raise ValueError(f"Samples.heightmap must be (M, L, W), got shape {arrays['heightmap'].shape}")
    grid = arrays["heightmap"].shape[1:]
    boxes = arrays["placed_corner"].shape[1] if arrays["placed_corner"].ndim == 3 else -1
    expected = {
        "box_dims": (3,), "box_mass": (), "probability": grid, "num_draws": (), "geometric": grid,
        "simulated": grid, "source": (), "iteration": (), "seed": (), "episode": (),
        "episode_step": (), "slot": (), "orientation": (), "placed_corner": (boxes, 3),
        "placed_dims": (boxes, 3), "placed_masses": (boxes,), "placed_position": (boxes, 3),
        "placed_quaternion": (boxes, 4), "num_placed": (),
    }  # fmt: skip
    for name, trailing in expected.items():
        shape = arrays[name].shape
        if shape != (count, *trailing):
            raise ValueError(f"Samples.{name} must have shape {(count, *trailing)} (M={count}), got {shape}")
    _check_values(fields, arrays, boxes)
    return Samples(**arrays)


def _check_values(given: dict, arrays: dict, boxes: int) -> None:
    """Raises ValueError naming the first field outside its allowed range (checked on what was given,
    so an integer field handed 0.7 or 2**31 is refused, not truncated or wrapped by the cast)."""
    for name, dtype in FIELD_DTYPES.items():
        if dtype in ("int32", "int64") and arrays[name].size:
            value = np.asarray(given[name])
            fractional = value.ravel()[value.ravel() != np.round(value.ravel())] if value.dtype.kind == "f" else ()
            if len(fractional) or value.dtype.kind not in "iubf":
                raise ValueError(f"Samples.{name} must hold integers, got {value.dtype} values such as "
                                 f"{fractional[0] if len(fractional) else value.ravel()[0]}")
            info = np.iinfo(dtype)
            if value.min() < info.min or value.max() > info.max:
                raise ValueError(f"Samples.{name} must lie in {info.min}..{info.max} ({dtype}), got "
                                 f"{value.min()}..{value.max()}")
    ranges = {  # field: (low, high), inclusive
        "probability": (0.0, 1.0), "num_draws": (1, None), "heightmap": (0, None), "box_dims": (1, None),
        "box_mass": (0.0, None), "slot": (0, None), "orientation": (0, 5), "num_placed": (0, boxes),
        "iteration": (0, None), "episode_step": (0, None), "placed_masses": (0.0, None),
    }  # fmt: skip
    for name, (low, high) in ranges.items():
        value = arrays[name]
        if not value.size:
            continue
        if np.issubdtype(value.dtype, np.floating) and not np.isfinite(value).all():
            raise ValueError(f"Samples.{name} must be finite, got {value[~np.isfinite(value)][0]}")
        if (low is not None and value.min() < low) or (high is not None and value.max() > high):
            allowed = f"{low}..{high}" if high is not None else f">= {low}"
            raise ValueError(f"Samples.{name} must be {allowed}, got values {value.min()}..{value.max()}")


def concatenate(parts: Iterable[Samples]) -> Samples:
    """One Samples from several with the same grid and box count."""
    parts = list(parts)
    if not parts:
        raise ValueError("concatenate needs at least one Samples")
    return jax.tree.map(lambda *fields: np.concatenate(fields), *parts)


IDENTITY_FIELDS = ("heightmap", "box_dims", "box_mass", "num_placed", "placed_corner", "placed_dims", "placed_masses")


def sample_hashes(samples) -> np.ndarray:
    """(M,) hex sha256 of each sample's identity: heightmap, oriented box and mass, and the placed boxes.

    `samples`: anything with the `IDENTITY_FIELDS` as (M, ...) arrays (Samples, or a state batch's
    fields before labelling); each is cast to its stored dtype first, so the hash does not depend
    on the dtypes a caller happened to use.
    """
    parts = {name: np.asarray(getattr(samples, name)).astype(FIELD_DTYPES[name]) for name in IDENTITY_FIELDS}
    hashes = []
    for i in range(len(parts["heightmap"])):
        n = int(parts["num_placed"][i])
        digest = hashlib.sha256()
        for name in IDENTITY_FIELDS:
            part = parts[name][i, :n] if name.startswith("placed_") else parts[name][i]
            digest.update(np.ascontiguousarray(part).tobytes())
        hashes.append(digest.hexdigest())
    return np.asarray(hashes, dtype="U64")


def model_input_keys(samples: Samples) -> np.ndarray:
    """(M,) bytes of what a mask network sees of each sample, its heightmap and oriented box: two
    samples with equal keys are the same input (say, the empty pallet in two episodes). The masses
    a network with mass inputs also reads are left out: samples that differ only in them count as
    one input, the cautious side for dropping validation samples training holds."""
    return np.asarray([samples.heightmap[i].tobytes() + samples.box_dims[i].astype(np.int32).tobytes()
                       for i in range(len(samples))], dtype=object)


def without_inputs(samples: Samples, seen: set) -> tuple[Samples, int]:
    """(the samples whose `model_input_keys` are not in `seen`, how many were dropped)."""
    keep = np.asarray([key not in seen for key in model_input_keys(samples)], bool)
    return samples.take(np.nonzero(keep)[0]), int((~keep).sum())


def load_folders(folders: Sequence[str]) -> tuple[Samples | None, int | None]:
    """Every sample of several dataset folders (the datasets of DAgger's iterations, say) as one
    Samples, and their height limit H (None if none records it); None for no samples at all.

    Raises ValueError, naming the folders, for a folder that is not a dataset (no index: a typo
    would otherwise train on the others alone), for folders that differ in grid, box count or
    height limit (samples of two pallets cannot train one network), and for a folder given twice or
    folders sharing samples (a relabelled copy beside its source): those samples would count twice.
    """
    if isinstance(folders, str):
        raise TypeError("load_folders takes a sequence of folders, not one path")
    missing = [folder for folder in folders if not os.path.exists(os.path.join(folder, INDEX_NAME))]
    if missing:
        raise ValueError(f"not a dataset (no {INDEX_NAME}): {missing}")
    real = [os.path.realpath(folder) for folder in folders]
    repeated = sorted({folder for folder, path in zip(folders, real) if real.count(path) > 1})
    if repeated:
        raise ValueError(f"dataset folders given more than once: {repeated}")
    stores = [store for store in (Dataset(folder) for folder in folders) if store.shards]
    for field in ("grid", "max_boxes", "height_limit"):  # folders holding samples all record each
        values = {store.path: store.index.get(field) for store in stores}
        if len({json.dumps(value) for value in values.values()}) > 1:
            raise ValueError(f"the dataset folders differ in {field}: {values}")
    parts = [store.load() for store in stores]
    seen: dict[str, str] = {}
    for store in stores:
        hashes = store.hashes()  # verified by the load just now: no shard is read again
        shared = sorted({seen[h] for h in hashes if h in seen})
        if shared:
            raise ValueError(f"dataset folders {shared} and {store.path} hold the same samples (a relabelled "
                             "copy beside its source?): pool one of them")
        seen.update(dict.fromkeys(hashes, store.path))
    return (concatenate(parts) if parts else None), (stores[0].height_limit if stores else None)


def held_out_validation(samples: Samples, validation_fraction: float = 0.1) -> tuple[Samples, int]:
    """(the validation split without the inputs its training split also holds, how many were dropped).

    The split is by episode, but one input (say, the empty pallet) can open episodes on both sides:
    `train-mask` validates, and `mask_iou.py --split validation` scores, only inputs training lacks.
    """
    train_keys = model_input_keys(split(samples, "train", validation_fraction))
    return without_inputs(split(samples, "validation", validation_fraction), set(train_keys.tolist()))


def first_occurrences(hashes: np.ndarray, exclude: Iterable[str] = ()) -> np.ndarray:
    """(M,) bool: the first sample of each hash, and none whose hash is in `exclude`."""
    seen = set(exclude)
    keep = np.zeros(len(hashes), bool)
    for i, value in enumerate(hashes):
        if value not in seen:
            keep[i] = True
            seen.add(value)
    return keep


def deduplicate(samples: Samples) -> Samples:
    """The samples with later copies of an identical sample dropped."""
    return samples.take(first_occurrences(sample_hashes(samples)))


def episode_key_fraction(source, iteration, seed, episode) -> np.ndarray:
    """(M,) float64 in [0, 1): a stable hash of (source, iteration, seed, episode), the same on every machine."""
    values = np.broadcast_arrays(np.asarray(source).astype(str), np.asarray(iteration), np.asarray(seed),
                                 np.asarray(episode))
    fractions = []
    for s, i, d, e in zip(*(np.atleast_1d(v) for v in values)):
        digest = hashlib.sha256(f"{s}\x00{int(i)}\x00{int(d)}\x00{int(e)}".encode()).digest()
        fractions.append(int.from_bytes(digest[:8], "big") / 2.0**64)
    return np.asarray(fractions, np.float64)


def is_validation(samples: Samples, validation_fraction: float = 0.1) -> np.ndarray:
    """(M,) bool: whether each sample's episode falls in the validation split."""
    if not 0.0 <= validation_fraction <= 1.0:
        raise ValueError(f"validation_fraction must be in 0..1, got {validation_fraction!r}")
    if len(samples) == 0:
        return np.zeros(0, bool)
    return episode_key_fraction(samples.source, samples.iteration, samples.seed, samples.episode) < validation_fraction


def split(samples: Samples, name: str, validation_fraction: float = 0.1) -> Samples:
    """The train or validation part of `samples`, split by episode."""
    if name not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {name!r}")
    validation = is_validation(samples, validation_fraction)
    return samples.take(validation if name == "validation" else ~validation)


def states_from_samples(samples: Samples, config: EnvConfig) -> EnvState:
    """Batched EnvState (M, ...) holding each sample's heightmap and placed boxes, for relabelling.

    The queue and buffer are not stored and are left empty; the physics labeller reads only the
    heightmap and the placed boxes.
    """
    count, boxes = len(samples), samples.max_boxes
    if samples.grid != (config.pallet_length, config.pallet_width) or boxes != config.num_boxes:
        raise ValueError(
            f"samples have grid {samples.grid} and {boxes} boxes; the config has "
            f"{(config.pallet_length, config.pallet_width)} and {config.num_boxes}"
        )
    placed_sizes = np.full((count, boxes), -1, np.int32)
    placed_sizes[np.arange(boxes)[None, :] < samples.num_placed[:, None]] = 0  # size index not stored
    volume = np.sum(np.prod(samples.placed_dims, axis=-1) * (np.arange(boxes)[None] < samples.num_placed[:, None]), -1)
    return EnvState(
        heightmap=jnp.asarray(samples.heightmap),
        queue_sizes=jnp.zeros((count, boxes), jnp.int32),
        queue_masses=jnp.zeros((count, boxes), jnp.float32),
        next_in_queue=jnp.full((count,), boxes, jnp.int32),
        buffer_index=jnp.zeros((count, config.buffer_size), jnp.int32),
        buffer_valid=jnp.zeros((count, config.buffer_size), bool),
        placed_corner=jnp.asarray(samples.placed_corner),
        placed_dims=jnp.asarray(samples.placed_dims),
        placed_masses=jnp.asarray(samples.placed_masses),
        placed_sizes=jnp.asarray(placed_sizes),
        placed_position=jnp.asarray(samples.placed_position),
        placed_quaternion=jnp.asarray(samples.placed_quaternion),
        num_placed=jnp.asarray(samples.num_placed),
        placed_volume=jnp.asarray(volume.astype(np.int32)),
        step_count=jnp.asarray(samples.num_placed),
        done=jnp.zeros((count,), bool),
        key=jax.random.split(jax.random.PRNGKey(0), count),
    )


# ---------------------------------------------------------------------------------------------
# The dataset folder
# ---------------------------------------------------------------------------------------------


class Dataset:
    """A folder of shards and its index. Reading never changes it; `append` is atomic."""

    def __init__(self, path: str):
        self.path = path
        self.index = self._read_index()
        # shard file -> (its stat and index sha256 when verified, its sample hashes): `hashes` reads a
        # shard again only when the file changed, so appending batch after batch stays linear
        self._verified: dict[str, tuple[tuple, frozenset[str]]] = {}

    @property
    def index_path(self) -> str:
        return os.path.join(self.path, INDEX_NAME)

    def _read_index(self) -> dict:
        if not os.path.exists(self.index_path):
            return {"format": FORMAT, "version": VERSION, "grid": None, "max_boxes": None, "height_limit": None,
                    "shards": []}
        try:
            with open(self.index_path) as file:
                index = json.load(file)
        except (OSError, json.JSONDecodeError) as error:
            raise DatasetError(f"dataset index {self.index_path} cannot be read: {error}") from error
        if index.get("format") != FORMAT or index.get("version") != VERSION:
            raise DatasetError(
                f"{self.index_path} is not a {FORMAT} version {VERSION} index "
                f"(format={index.get('format')!r}, version={index.get('version')!r})"
            )
        return index

    @property
    def shards(self) -> list[dict]:
        """Index entries: {"file", "num_samples", "sha256", "bytes", "meta"}."""
        return list(self.index["shards"])

    def __len__(self) -> int:
        return sum(int(shard["num_samples"]) for shard in self.index["shards"])

    def orphans(self) -> list[str]:
        """Files a crash or kill mid-append left in the folder: shards the index does not name, and
        temporary files of a write cut short before its rename. Safe to delete; nothing reads them."""
        if not os.path.isdir(self.path):
            return []
        named = {shard["file"] for shard in self.index["shards"]}
        return sorted(name for name in os.listdir(self.path)
                      if (_SHARD_PATTERN.match(name) and name not in named) or name.startswith(TEMPORARY_PREFIX))

    def read_shard(self, entry: dict) -> dict[str, np.ndarray]:
        """One shard's arrays, after checking the file against the index's sha256 and sample count."""
        name = entry["file"]
        path = os.path.join(self.path, name)
        try:
            with open(path, "rb") as file:
                data = file.read()
        except OSError as error:
            raise DatasetError(f"shard {name} of {self.path} cannot be read: {error}") from error
        digest = hashlib.sha256(data).hexdigest()
        if digest != entry["sha256"]:
            raise DatasetError(
                f"shard {name} of {self.path} is damaged: sha256 {digest[:16]}... does not match the "
                f"index's {entry['sha256'][:16]}..."
            )
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as archive:
                arrays = {key: archive[key] for key in archive.files}
        except Exception as error:  # a matching checksum on an unreadable file: written damaged
            raise DatasetError(f"shard {name} of {self.path} cannot be decoded: {error}") from error
        missing = [field for field in (*FIELDS, "sample_hash") if field not in arrays]
        if missing:
            raise DatasetError(f"shard {name} of {self.path} lacks fields {missing}")
        if len(arrays["heightmap"]) != int(entry["num_samples"]):
            raise DatasetError(
                f"shard {name} of {self.path} holds {len(arrays['heightmap'])} samples, the index says "
                f"{entry['num_samples']}"
            )
        return arrays

    def _file_key(self, entry: dict) -> tuple | None:
        """What identifies a shard file's verified state: the index's sha256 and the file's inode,
        size and modification time (None if the file cannot be stat'ed: `read_shard` says why)."""
        try:
            info = os.stat(os.path.join(self.path, entry["file"]))
        except OSError:
            return None
        return entry["sha256"], info.st_ino, info.st_size, info.st_mtime_ns

    def hashes(self) -> set[str]:
        """Identity hashes of every stored sample.

        Each shard's checksum is verified the first time this object reads it, and again whenever the
        file's inode, size or modification time has changed since: a writer that damages a shard within
        the file system's timestamp resolution (milliseconds) of the last verification, without changing
        its size, goes unnoticed here until the next `load`, which always verifies every shard.
        """
        found: set[str] = set()
        for entry in self.index["shards"]:
            key = self._file_key(entry)
            cached = self._verified.get(entry["file"])
            if key is None or cached is None or cached[0] != key:
                self._read_verified(entry)
                cached = self._verified[entry["file"]]
            found.update(cached[1])
        return found

    def _read_verified(self, entry: dict) -> dict[str, np.ndarray]:
        """`read_shard`, remembering the verified file's sample hashes for `hashes` (so a `load`
        followed by `hashes` or an append reads each shard once)."""
        key = self._file_key(entry)  # before the read: a write during it changes the key
        arrays = self.read_shard(entry)
        self._verified[entry["file"]] = (key, frozenset(arrays["sample_hash"].tolist()))
        return arrays

    def load(self, split_name: str | None = None, validation_fraction: float = 0.1) -> Samples | None:
        """Every sample (or one split's), checksums verified; None for an empty dataset.

        Raises DatasetError naming the first damaged or missing shard.
        """
        parts = []
        for entry in self.index["shards"]:
            arrays = self._read_verified(entry)
            try:
                parts.append(make_samples(**{name: arrays[name] for name in FIELDS}))
            except ValueError as error:  # written wrong, under a matching checksum
                raise DatasetError(f"shard {entry['file']} of {self.path} holds bad samples: {error}") from error
        if not parts:
            return None
        samples = concatenate(parts)
        return samples if split_name is None else split(samples, split_name, validation_fraction)

    @property
    def height_limit(self) -> int | None:
        """H of the pallet the samples come from (normalises heights for the model); None if empty."""
        return self.index.get("height_limit")

    def check_fits(self, grid, max_boxes: int, height_limit: int | None = None) -> None:
        """Raises ValueError unless samples of this grid [L, W], box count B and height limit H (None:
        any) could be appended: callers check before any physics runs, not after."""
        grid = list(grid)
        if self.index["grid"] is not None and (self.index["grid"] != grid or self.index["max_boxes"] != max_boxes):
            raise ValueError(
                f"samples have grid {grid} and {max_boxes} boxes, the dataset at {self.path} has "
                f"{self.index['grid']} and {self.index['max_boxes']}"
            )
        stored = self.index.get("height_limit")
        if height_limit is not None and stored is not None and height_limit != stored:
            raise ValueError(f"env_config.height_limit is {height_limit}, the dataset at {self.path} has {stored}")

    def append(self, samples: Samples, env_config: EnvConfig | None = None, meta: dict | None = None) -> int:
        """Write the samples not already stored as a new shard; returns how many were written.

        Args:
          samples: the new samples; their grid and box count must match the dataset's.
          env_config: the environment they come from; its pallet (L, W, H) must match the dataset's.
          meta: JSON-serialisable facts about the collection (policy, physics config, ...),
            kept in the shard's index entry.
        """
        if len(samples) == 0:
            return 0
        samples = make_samples(**{name: getattr(samples, name) for name in FIELDS})  # stored dtypes, checked
        grid, boxes = list(samples.grid), samples.max_boxes
        if env_config is not None and [env_config.pallet_length, env_config.pallet_width] != grid:
            env_grid = [env_config.pallet_length, env_config.pallet_width]
            raise ValueError(f"samples have grid {grid} but env_config has {env_grid}")
        self.check_fits(grid, boxes, None if env_config is None else int(env_config.height_limit))
        stored_height = self.index.get("height_limit")
        height = stored_height if env_config is None else int(env_config.height_limit)
        hashes = sample_hashes(samples)
        keep = first_occurrences(hashes, exclude=self.hashes())
        if not keep.any():
            return 0
        samples, hashes = samples.take(keep), hashes[keep]
        buffer = io.BytesIO()
        np.savez_compressed(buffer, sample_hash=hashes, **{name: getattr(samples, name) for name in FIELDS})
        data = buffer.getvalue()
        digest = hashlib.sha256(data).hexdigest()
        name = f"shard-{len(self.index['shards']):05d}-{digest[:12]}.npz"
        entry = {"file": name, "num_samples": len(samples), "sha256": digest, "bytes": len(data),
                 "meta": meta or {}}
        index = {**self.index, "grid": grid, "max_boxes": boxes, "shards": [*self.index["shards"], entry],
                 "height_limit": height}
        try:  # the index is encoded before the shard is written: bad meta leaves no orphan shard
            index_bytes = json_bytes(index)
        except (TypeError, ValueError) as error:
            raise ValueError(f"append meta must be JSON-serialisable: {error}") from error
        os.makedirs(self.path, exist_ok=True)
        atomic_write_bytes(os.path.join(self.path, name), data)
        atomic_write_bytes(self.index_path, index_bytes)
        self.index = index
        self._verified[name] = (self._file_key(entry), frozenset(hashes.tolist()))  # what was just written
        return len(samples)


# ---------------------------------------------------------------------------------------------
# Collection
# ---------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _visitor(env: Palletization, policy: Planner):
    """The compiled visited-states rollout of (env, policy), kept so repeated collections with the
    same env and planner objects (rounds, or one per outer-loop iteration) compile it once."""
    return make_visited_states(env, policy)


@functools.lru_cache(maxsize=8)
def _geometric_masks(config: EnvConfig):
    """jit: heightmaps (P, L, W), oriented dims (P, 3) -> (P, L, W) bool geometric masks."""

    def one(heightmap, dims):
        return geometry.geometric_feasible(geometry.resting_height(heightmap, dims, config), dims, config)

    return jax.jit(jax.vmap(one))


def _to_host(states: EnvState) -> EnvState:
    """The states as numpy arrays (host indexing is cheap; eager device gathers compile per shape).

    PRNG keys become raw key data; nothing downstream of the rollout reads them.
    """

    def host(leaf):
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        return np.asarray(leaf)

    return jax.tree.map(host, states)


def _in_buckets(function, *arrays: np.ndarray) -> np.ndarray:
    """function(*arrays) with the leading axis padded to a power of two, so few shapes compile."""
    count = len(arrays[0])
    size = 1 << max(0, (count - 1).bit_length())
    padded = [
        np.concatenate([a, np.repeat(a[:1], size - count, axis=0)]) if count else np.zeros((1, *a.shape[1:]), a.dtype)
        for a in arrays
    ]
    return np.asarray(function(*(jnp.asarray(a) for a in padded)))[:count]


def _state_pairs(state: dict[str, np.ndarray], config: EnvConfig, orientations: tuple[int, ...]):
    """(slot, orientation, oriented dims, mass) for each distinct oriented box of the state's buffer.

    Slots holding a box of an already-seen size, and orientations repeating an earlier oriented box
    (a cube's six are one), are skipped: they would label the same placement twice.
    """
    sizes = np.asarray(config.box_sizes, np.int32)
    pairs, seen = [], set()
    for slot in range(config.buffer_size):
        if not state["buffer_valid"][slot]:
            continue
        queue_index = int(state["buffer_index"][slot])
        listed = sizes[int(state["queue_sizes"][queue_index])]
        for orientation in orientations:
            dims = listed[list(ORIENTATIONS[orientation])]
            if tuple(dims) in seen:
                continue
            seen.add(tuple(dims))
            pairs.append((slot, orientation, dims, float(state["queue_masses"][queue_index])))
    return pairs


def collect(
    key: jax.Array,
    env: Palletization,
    policy: Planner,
    num_states: int,
    labeller,
    *,
    source: str = "policy",
    iteration: int = 0,
    seed: int = 0,
    orientations: tuple[int, ...] = tuple(range(len(ORIENTATIONS))),
    episodes_per_batch: int = 32,
    states_per_episode: int = 4,
    progress: Callable[[int], None] | None = None,
    on_batch: Callable[[int, Samples], None] | None = None,
    stored: set[str] | frozenset[str] = frozenset(),
) -> Samples:
    """Run `policy` in `env`, sample visited states uniformly, and physics-label their buffered boxes.

    Episodes run in batches of `episodes_per_batch` (one compiled program); from each batch,
    `states_per_episode * episodes_per_batch` states (fewer at the end) are drawn uniformly without
    replacement from the batch's live states. Each drawn state yields one sample per distinct
    oriented box of its buffer (the given orientations of each distinct box size) that has at least
    one geometrically feasible cell; those are labelled with `labeller.label` and deduplicated.

    Args:
      key: PRNG key for episodes, state picks and physics noise.
      env: the environment the policy acts in (its judge decides when episodes end).
      policy: planner (key, observation) -> action.
      num_states: states to draw (samples are about states x distinct orientations).
      labeller: a `physics.Labeller` (or anything with its `label(key, states, dims, masses)`).
      source, iteration, seed: metadata stored with every sample (and keying the split).
      orientations: orientation indices 0..5 to label for each box.
      progress: called with the number of states labelled after each batch.
      on_batch: called with (batch index, that batch's new samples) once it is labelled (say, to
        `Dataset.append` them, so a kill loses at most the batch in flight).
      stored: `sample_hashes` already stored: a batch whose samples all have one is not labelled
        again and yields nothing. The batches' keys do not depend on the labels, so rerunning a
        killed collection with the same arguments and `stored=Dataset.hashes()` redoes only the
        batches it had not written.
    Returns: the new Samples (deduplicated); empty if no drawn state had a feasible placement.
    """
    config = env.config
    if num_states < 1:
        raise ValueError(f"num_states must be >= 1, got {num_states}")
    if episodes_per_batch < 1 or states_per_episode < 1:
        raise ValueError(
            f"episodes_per_batch and states_per_episode must be >= 1, got {episodes_per_batch}, {states_per_episode}"
        )
    if not orientations or any(o not in range(len(ORIENTATIONS)) for o in orientations):
        raise ValueError(f"orientations must be a non-empty subset of 0..5, got {orientations!r}")
    visit = _visitor(env, policy)
    geometric_masks = _geometric_masks(config)
    parts: list[Samples] = []
    remaining, batch = num_states, 0
    while remaining > 0:
        key, episodes_key, pick_key, label_key = jax.random.split(key, 4)
        states = _to_host(visit(jax.random.split(episodes_key, episodes_per_batch)))  # (E, T, ...)
        live = ~states.done  # (E, T); step 0 is always live
        scores = np.where(live, np.asarray(jax.random.uniform(pick_key, live.shape)), np.inf)
        quota = min(remaining, states_per_episode * episodes_per_batch, int(live.sum()))
        flat = np.argsort(scores, axis=None, kind="stable")[:quota]
        episode_index, step_index = np.unravel_index(flat, live.shape)
        host = {name: getattr(states, name)[episode_index, step_index]
                for name in ("queue_sizes", "queue_masses", "buffer_index", "buffer_valid")}

        rows, slots, orients, dims, masses = [], [], [], [], []
        for row in range(quota):
            state = {name: value[row] for name, value in host.items()}
            for slot, orientation, oriented, mass in _state_pairs(state, config, orientations):
                rows.append(row), slots.append(slot), orients.append(orientation)
                dims.append(oriented), masses.append(mass)
        rows = np.asarray(rows, np.int64)
        pair_states = jax.tree.map(lambda leaf: leaf[episode_index[rows], step_index[rows]], states)
        dims, masses = np.asarray(dims, np.int32).reshape(-1, 3), np.asarray(masses, np.float32)
        geometric = _in_buckets(geometric_masks, pair_states.heightmap, dims)
        feasible = geometric.reshape(len(rows), -1).any(axis=1)
        if feasible.any() and stored:  # identities need no labels: a batch already written is skipped
            candidates = SimpleNamespace(box_dims=dims[feasible], box_mass=masses[feasible], **{
                name: getattr(pair_states, name)[feasible] for name in IDENTITY_FIELDS if name not in ("box_dims", "box_mass")})
            if set(sample_hashes(candidates).tolist()) <= stored:
                feasible[:] = False
        if feasible.any():
            chosen = np.nonzero(feasible)[0]
            pair_states = jax.tree.map(lambda leaf: leaf[chosen], pair_states)
            labels = labeller.label(label_key, pair_states, dims[chosen], masses[chosen])
            count = len(chosen)
            parts.append(deduplicate(make_samples(
                heightmap=pair_states.heightmap,
                box_dims=dims[chosen],
                box_mass=masses[chosen],
                probability=np.asarray(labels.probability),
                num_draws=np.full(count, labels.num_draws),
                geometric=geometric[chosen],
                simulated=np.asarray(labels.simulated),
                source=np.full(count, source),
                iteration=np.full(count, iteration),
                seed=np.full(count, seed),
                episode=batch * episodes_per_batch + episode_index[rows[chosen]],
                episode_step=step_index[rows[chosen]],
                slot=np.asarray(slots)[chosen],
                orientation=np.asarray(orients)[chosen],
                placed_corner=pair_states.placed_corner,
                placed_dims=pair_states.placed_dims,
                placed_masses=pair_states.placed_masses,
                placed_position=pair_states.placed_position,
                placed_quaternion=pair_states.placed_quaternion,
                num_placed=pair_states.num_placed,
            )))  # fmt: skip
            if on_batch is not None:
                on_batch(batch, parts[-1])
        remaining -= quota
        batch += 1
        if progress is not None:
            progress(quota)
    if not parts:
        return empty_samples(config)
    return deduplicate(concatenate(parts))


def check_planned_cells(labeller, samples: Samples, env_config: EnvConfig, where: str = "the samples") -> None:
    """Raises ValueError unless `labeller.plan` would simulate the stored cells (pooling needs it); no physics."""
    planned = labeller.plan(states_from_samples(samples, env_config), jnp.asarray(samples.box_dims)).simulate
    check_same_cells(np.asarray(planned), samples.simulated, where)


def check_same_cells(simulated: np.ndarray, stored: np.ndarray, where: str = "the samples") -> None:
    """Raises ValueError unless a labeller's (M, L, W) simulated cells are the stored ones (pooling needs it)."""
    differ = np.nonzero(np.any(simulated != stored, axis=(1, 2)))[0]
    if len(differ):
        raise ValueError(f"relabel add=True: the labeller simulates other cells than the stored labels did on "
                         f"{len(differ)} of {len(stored)} samples of {where} (first: {int(differ[0])}); pooled "
                         "draws need the physics config the samples were collected with")


# Folded into the relabelling key: its draws never repeat a collection's (which splits the same seed).
_RELABEL_TAG = 0x5E1AB


def relabel_key(seed: int) -> jax.Array:
    """The PRNG key `relabel` draws its noise from for a seed; independent of `collect`'s for any seed."""
    return jax.random.fold_in(jax.random.key(seed), _RELABEL_TAG)


def relabel(
    key: jax.Array,
    samples: Samples,
    labeller,
    env_config: EnvConfig,
    *,
    add: bool = False,
    pairs_per_call: int = 256,
    progress: Callable[[int], None] | None = None,
    cells_checked: bool = False,
) -> Samples:
    """The samples labelled again from their stored states, with the labeller's K' fresh draws.

    add=False: the fresh labels replace the stored ones (K' draws). add=True: they are pooled with
    them, the stable fraction over K + K' draws, which needs the labeller to simulate exactly the cells
    the stored labels did (the same physics shortcuts); a mismatch raises ValueError. Everything but
    the probability and the draw count is kept. The same key and `pairs_per_call` give the same draws
    (call c of the samples draws from fold_in(key, c * pairs_per_call)). `cells_checked`: the caller
    has run `check_planned_cells` on these samples with this labeller (the CLI does, for every shard
    before any physics), so it is not planned again here.
    """
    if pairs_per_call < 1:
        raise ValueError(f"pairs_per_call must be >= 1, got {pairs_per_call}")
    if len(samples) == 0:
        return samples
    planned = hasattr(labeller, "plan")
    if add and planned and not cells_checked:  # the cells to simulate are known before any physics runs
        check_planned_cells(labeller, samples, env_config)
    states = states_from_samples(samples, env_config)
    probability, simulated, fresh_draws = [], [], 0
    for begin in range(0, len(samples), pairs_per_call):
        index = np.arange(begin, min(begin + pairs_per_call, len(samples)))
        labels = labeller.label(jax.random.fold_in(key, begin), jax.tree.map(lambda leaf: leaf[index], states),
                                samples.box_dims[index], samples.box_mass[index])
        probability.append(np.asarray(labels.probability)), simulated.append(np.asarray(labels.simulated))
        fresh_draws = int(labels.num_draws)
        if progress is not None:
            progress(len(index))
    fresh, fresh_simulated = np.concatenate(probability), np.concatenate(simulated)
    if not add:
        return samples.replace(probability=fresh.astype(np.float32), simulated=fresh_simulated,
                               num_draws=np.full(len(samples), fresh_draws, np.int32))
    if not planned:  # a labeller without `plan`: its cells are known only now
        check_same_cells(fresh_simulated, samples.simulated)
    stored = samples.num_draws[:, None, None].astype(np.float64)
    pooled = (samples.probability * stored + fresh * fresh_draws) / (stored + fresh_draws)
    return samples.replace(probability=pooled.astype(np.float32), num_draws=samples.num_draws + fresh_draws)


def empty_samples(config: EnvConfig) -> Samples:
    """Zero samples with the config's grid and box count."""
    length, width, boxes = config.pallet_length, config.pallet_width, config.num_boxes
    shapes = {
        "heightmap": (length, width), "box_dims": (3,), "probability": (length, width),
        "geometric": (length, width), "simulated": (length, width), "placed_corner": (boxes, 3),
        "placed_dims": (boxes, 3), "placed_masses": (boxes,), "placed_position": (boxes, 3),
        "placed_quaternion": (boxes, 4),
    }  # fmt: skip
    return make_samples(**{name: np.zeros((0, *shapes.get(name, ())), "U1" if FIELD_DTYPES[name] == "U"
                                          else FIELD_DTYPES[name]) for name in FIELDS})


def summarize(samples: Samples) -> dict:
    """Counts and the stable fraction (probability >= 0.5) over geometric cells."""
    geometric = samples.geometric
    cells = int(geometric.sum())
    stable = int(((samples.probability >= 0.5) & geometric).sum())
    states = len({(s, int(i), int(d), int(e), int(t)) for s, i, d, e, t in zip(
        samples.source, samples.iteration, samples.seed, samples.episode, samples.episode_step)})
    return {
        "samples": len(samples),
        "states": states,
        "episodes": len({(s, int(i), int(d), int(e)) for s, i, d, e in zip(
            samples.source, samples.iteration, samples.seed, samples.episode)}),
        "geometric_cells": cells,
        "simulated_cells": int(samples.simulated.sum()),
        "stable_fraction": stable / max(1, cells),
        "mean_probability": float(samples.probability[geometric].mean()) if cells else 0.0,
    }
