"""The labelled-placement dataset: shards and index, atomic appends, damage reports, dedup, the split,
and collection from a policy.

Most samples are synthetic numpy arrays, and most collection tests use a stand-in labeller (full
footprint support as the "probability"), so no physics runs; one test runs the `collect` command with
the MJX labeller on a tiny setting.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from palletjax import cli as cli_module, dataset, geometry, io as palletjax_io
from palletjax.cli import main
from palletjax.dataset import Dataset, DatasetError
from palletjax.env import Palletization
from palletjax.heuristics import make_planner
from palletjax.physics import (RAN_BEFORE_FIELD, Labeller, Labels, PhysicsConfig, parse_physics_settings, plan_cells,
                               recorded_configs)
from palletjax.types import EnvConfig

from conftest import load_experiment, replay_heightmap

GRID = (6, 5)
BOXES = 4
GRID_CONFIG = EnvConfig(pallet_length=6, pallet_width=5, height_limit=7, box_sizes=((2, 2, 1),), box_counts=(4,))


def synthetic(num_episodes: int, per_episode: int = 2, seed: int = 0, source: str = "dbl", iteration: int = 0,
              first_episode: int = 0, grid: tuple[int, int] = GRID) -> dataset.Samples:
    """Random but well-formed samples: `per_episode` states from each of `num_episodes` episodes."""
    rng = np.random.default_rng(seed)
    count = num_episodes * per_episode
    geometric = rng.random((count, *grid)) < 0.7
    return dataset.make_samples(
        heightmap=rng.integers(0, 6, (count, *grid)),
        box_dims=rng.integers(1, 4, (count, 3)),
        box_mass=rng.uniform(1, 10, count),
        probability=np.where(geometric, rng.integers(0, 5, (count, *grid)) / 4.0, 0.0),
        num_draws=np.full(count, 4),
        geometric=geometric,
        simulated=geometric & (rng.random((count, *grid)) < 0.5),
        source=np.full(count, source),
        iteration=np.full(count, iteration),
        seed=np.full(count, seed),
        episode=first_episode + np.repeat(np.arange(num_episodes), per_episode),
        episode_step=np.tile(np.arange(per_episode), num_episodes),
        slot=np.zeros(count),
        orientation=rng.integers(0, 6, count),
        placed_corner=rng.integers(0, 5, (count, BOXES, 3)),
        placed_dims=rng.integers(1, 4, (count, BOXES, 3)),
        placed_masses=rng.uniform(1, 10, (count, BOXES)),
        placed_position=rng.uniform(0, 5, (count, BOXES, 3)),
        placed_quaternion=np.tile([1.0, 0.0, 0.0, 0.0], (count, BOXES, 1)),
        num_placed=rng.integers(0, BOXES + 1, count),
    )


def assert_samples_equal(a: dataset.Samples, b: dataset.Samples) -> None:
    assert len(a) == len(b)
    for name in dataset.FIELDS:
        left, right = getattr(a, name), getattr(b, name)
        assert left.dtype.kind == right.dtype.kind, name
        np.testing.assert_array_equal(left, right, err_msg=name)


def folder_snapshot(path: str) -> dict[str, bytes]:
    """Every file of a folder and its bytes."""
    return {name: open(os.path.join(path, name), "rb").read() for name in sorted(os.listdir(path))}


# -- storage -------------------------------------------------------------------------------------


def test_round_trip_preserves_every_field_and_dtype(tmp_path):
    samples = synthetic(5)
    store = Dataset(str(tmp_path))
    assert store.load() is None and len(store) == 0
    assert store.append(samples, GRID_CONFIG, meta={"policy": "dbl"}) == len(samples)

    reopened = Dataset(str(tmp_path))
    loaded = reopened.load()
    assert_samples_equal(loaded, samples)
    for name in dataset.FIELDS:
        expected = dataset.FIELD_DTYPES[name]
        assert getattr(loaded, name).dtype.kind == "U" if expected == "U" else getattr(loaded, name).dtype == expected
    index = json.load(open(tmp_path / "index.json"))
    (entry,) = index["shards"]
    assert entry["num_samples"] == len(samples) and entry["meta"] == {"policy": "dbl"}
    assert index["grid"] == list(GRID) and index["max_boxes"] == BOXES and index["height_limit"] == 7
    shard = tmp_path / entry["file"]
    assert hashlib.sha256(shard.read_bytes()).hexdigest() == entry["sha256"]
    with np.load(shard, allow_pickle=False) as archive:  # loadable without pickle
        assert set(archive.files) == set(dataset.FIELDS) | {"sample_hash"}


def test_appends_accumulate_and_deduplicate_across_appends(tmp_path):
    first, second = synthetic(3, seed=1), synthetic(4, seed=2)
    store = Dataset(str(tmp_path))
    assert store.append(first) == len(first)
    both = dataset.concatenate([first, second])
    assert store.append(both) == len(second)  # the copies of `first` are skipped
    assert store.append(first) == 0  # nothing new: no shard is written
    assert len(store.shards) == 2 and len(os.listdir(tmp_path)) == 3
    assert_samples_equal(Dataset(str(tmp_path)).load(), both)


def test_load_folders_pools_datasets_of_one_pallet_and_refuses_two(tmp_path):
    first, second = synthetic(3, seed=1), synthetic(2, seed=2, iteration=1)
    Dataset(str(tmp_path / "a")).append(first, GRID_CONFIG)
    Dataset(str(tmp_path / "b")).append(second, GRID_CONFIG)
    folders = [str(tmp_path / name) for name in ("a", "b")]
    pooled, height = dataset.load_folders(folders)
    assert height == GRID_CONFIG.height_limit
    assert_samples_equal(pooled, dataset.concatenate([first, second]))
    assert dataset.load_folders([]) == (None, None)
    refused = {  # each named in its error
        "not a dataset": [folders[0], str(tmp_path / "typo")],
        "given more than once": [folders[0], folders[1], folders[0] + "/"],
        "hold the same samples": [folders[0], folders[1], str(tmp_path / "copy")],
        "differ in height_limit": [folders[0], str(tmp_path / "taller")],
        "differ in grid": [folders[0], str(tmp_path / "wider")],
    }
    Dataset(str(tmp_path / "copy")).append(first.take(np.arange(2)), GRID_CONFIG)
    Dataset(str(tmp_path / "taller")).append(synthetic(1, seed=3), dataclasses.replace(GRID_CONFIG, height_limit=9))
    Dataset(str(tmp_path / "wider")).append(synthetic(1, seed=3, grid=(6, 6)),
                                            dataclasses.replace(GRID_CONFIG, pallet_width=6))
    for message, given in refused.items():
        with pytest.raises(ValueError, match=message):
            dataset.load_folders(given)
    with pytest.raises(TypeError, match="not one path"):
        dataset.load_folders(folders[0])


def test_duplicates_within_an_append_are_dropped():
    samples = synthetic(3)
    doubled = dataset.concatenate([samples, samples.take(np.array([4, 0]))])
    kept = dataset.deduplicate(doubled)
    assert_samples_equal(kept, samples)
    # Identity ignores the label and metadata, and sees placed boxes beyond num_placed as padding.
    changed = samples.take(np.array([0]))
    changed = changed.replace(probability=1.0 - changed.probability, episode=changed.episode + 9)
    n = int(changed.num_placed[0])
    if n < BOXES:
        changed = changed.replace(placed_corner=changed.placed_corner.copy())
        changed.placed_corner[0, n:] += 1
    assert dataset.sample_hashes(changed)[0] == dataset.sample_hashes(samples)[0]
    moved = samples.take(np.array([0]))
    moved = moved.replace(box_dims=moved.box_dims + 1)
    assert dataset.sample_hashes(moved)[0] != dataset.sample_hashes(samples)[0]


def test_crash_while_writing_a_shard_leaves_the_dataset_unchanged(tmp_path, monkeypatch):
    store = Dataset(str(tmp_path))
    store.append(synthetic(3, seed=1))
    before = folder_snapshot(str(tmp_path))
    real_fdopen = os.fdopen

    class HalfWriter:
        """A file that writes half of what it is given, then fails (a full disk, a crash)."""

        def __init__(self, *args, **kwargs):
            self.file = real_fdopen(*args, **kwargs)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.file.close()

        def write(self, data):
            self.file.write(data[: len(data) // 2])
            self.file.flush()
            raise OSError("simulated crash mid-write")

    monkeypatch.setattr(palletjax_io.os, "fdopen", HalfWriter)
    with pytest.raises(OSError, match="simulated crash"):
        store.append(synthetic(2, seed=2))
    monkeypatch.undo()
    assert folder_snapshot(str(tmp_path)) == before  # no temporary file, no new shard, same index
    assert_samples_equal(Dataset(str(tmp_path)).load(), synthetic(3, seed=1))


def test_crash_between_shard_and_index_leaves_an_ignored_orphan(tmp_path, monkeypatch):
    store = Dataset(str(tmp_path))
    store.append(synthetic(3, seed=1))
    index_before = (tmp_path / "index.json").read_bytes()
    real_replace = os.replace
    calls = []

    def replace(source, target):
        calls.append(target)
        if str(target).endswith("index.json"):
            raise KeyboardInterrupt  # killed after the shard landed, before the index did
        return real_replace(source, target)

    monkeypatch.setattr(palletjax_io.os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        store.append(synthetic(2, seed=2))
    monkeypatch.undo()
    assert len(calls) == 2
    assert (tmp_path / "index.json").read_bytes() == index_before
    reopened = Dataset(str(tmp_path))
    orphans = reopened.orphans()
    assert len(orphans) == 1
    assert_samples_equal(reopened.load(), synthetic(3, seed=1))
    # A kill inside atomic_write_bytes can also leave a temporary file: it is ignored too.
    (tmp_path / ".tmp-abandoned").write_bytes(b"half a shard")
    assert_samples_equal(Dataset(str(tmp_path)).load(), synthetic(3, seed=1))
    assert Dataset(str(tmp_path)).orphans() == sorted([*orphans, ".tmp-abandoned"])
    # The retried append succeeds (its shard takes the orphan's name, or another if the zip's
    # timestamps made other bytes: either way the index names only what it wrote).
    assert reopened.append(synthetic(2, seed=2)) == 4
    expected = dataset.concatenate([synthetic(3, seed=1), synthetic(2, seed=2)])
    assert_samples_equal(Dataset(str(tmp_path)).load(), expected)


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete"])
def test_damaged_shard_is_reported_by_name(tmp_path, damage):
    store = Dataset(str(tmp_path))
    store.append(synthetic(2, seed=1))
    store.append(synthetic(2, seed=2))
    name = store.shards[1]["file"]
    path = tmp_path / name
    data = bytearray(path.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    elif damage == "truncate":
        path.write_bytes(bytes(data[: len(data) // 3]))
    else:
        path.unlink()
    with pytest.raises(DatasetError, match=name):
        Dataset(str(tmp_path)).load()
    with pytest.raises(DatasetError, match=name):  # appending onto a damaged dataset is refused too
        Dataset(str(tmp_path)).append(synthetic(1, seed=3))


def test_appending_reads_each_stored_shard_once_and_a_changed_shard_again(tmp_path, monkeypatch):
    """`hashes` verifies a shard once per Dataset object, not once per append (collect appends every
    batch) nor again after a `load`, but a shard whose file changed afterwards is verified again and its damage reported."""
    reads = []
    read_shard = Dataset.read_shard
    monkeypatch.setattr(Dataset, "read_shard", lambda self, entry: reads.append(entry["file"]) or read_shard(self, entry))
    Dataset(str(tmp_path)).append(synthetic(2, seed=0))
    store = Dataset(str(tmp_path))
    for seed in range(1, 5):
        store.append(synthetic(2, seed=seed))
    assert reads == [store.shards[0]["file"]]  # the shard this object found; the ones it wrote it knows
    assert len(store.hashes()) == len(store) == 20 and len(reads) == 1
    reads.clear()
    fresh = Dataset(str(tmp_path))  # a load verifies every shard, and `hashes` after it reads none again
    assert len(fresh.load()) == 20 and fresh.hashes() == store.hashes()
    assert reads == [entry["file"] for entry in fresh.shards]
    reads.clear()
    path = tmp_path / store.shards[2]["file"]
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    info = path.stat()
    path.write_bytes(bytes(data))  # same size; the clock may not have ticked since the append, so:
    os.utime(path, ns=(info.st_atime_ns, info.st_mtime_ns + 10_000_000))
    with pytest.raises(DatasetError, match=store.shards[2]["file"]):
        store.append(synthetic(1, seed=9))


@pytest.mark.parametrize("content, message", [
    ("garbage", "cannot be decoded"), ("no_probability", r"lacks fields \['probability'\]"),
    ("one_sample_short", "holds 3 samples, the index says 4"),
])
def test_a_shard_written_wrong_under_a_matching_checksum_is_reported(tmp_path, content, message):
    """Checksums catch damage after the write; these catch a shard that was wrong when written."""
    store = Dataset(str(tmp_path))
    store.append(synthetic(2, seed=1))
    arrays = store.read_shard(store.shards[0])
    if content == "garbage":
        data = b"not an npz archive"
    else:
        if content == "no_probability":
            del arrays["probability"]
        else:
            arrays = {key: value[1:] for key, value in arrays.items()}
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **arrays)
        data = buffer.getvalue()
    (tmp_path / store.shards[0]["file"]).write_bytes(data)
    index = json.load(open(tmp_path / "index.json"))
    index["shards"][0].update(sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))
    (tmp_path / "index.json").write_text(json.dumps(index))
    with pytest.raises(DatasetError, match=f"{store.shards[0]['file']} .*{message}"):
        Dataset(str(tmp_path)).load()


def test_mismatched_samples_are_rejected(tmp_path):
    store = Dataset(str(tmp_path))
    store.append(synthetic(2), GRID_CONFIG)
    with pytest.raises(ValueError, match="grid"):
        store.append(synthetic(2, seed=4, grid=(7, 5)))
    with pytest.raises(ValueError, match="height_limit"):
        store.append(synthetic(2, seed=5), EnvConfig(6, 5, 9, box_sizes=((2, 2, 1),), box_counts=(4,)))


def test_make_samples_names_the_bad_field():
    fields = {name: getattr(synthetic(1), name) for name in dataset.FIELDS}
    with pytest.raises(ValueError, match="probability"):
        dataset.make_samples(**{**fields, "probability": np.zeros((2, 6, 4))})
    with pytest.raises(ValueError, match="missing"):
        dataset.make_samples(**{k: v for k, v in fields.items() if k != "seed"})
    # Values outside a field's range are refused by name, not stored (or truncated, or wrapped).
    for name, value, message in (
        ("probability", np.where(fields["geometric"], np.nan, 0.0), "probability must be finite"),
        ("probability", fields["probability"] + 1.5, r"probability must be 0.0..1.0"),
        ("orientation", fields["orientation"] * 0 + 9, "orientation must be 0..5"),
        ("num_placed", fields["num_placed"] * 0 + BOXES + 1, f"num_placed must be 0..{BOXES}"),
        ("num_draws", fields["num_draws"] * 0, "num_draws must be >= 1"),
        ("heightmap", fields["heightmap"] + 0.7, "heightmap must hold integers"),
        ("iteration", np.full(fields["iteration"].shape, 2**31, np.int64), "iteration must lie in"),
    ):  # fmt: skip
        with pytest.raises(ValueError, match=message):
            dataset.make_samples(**{**fields, name: value})


def test_append_stores_the_dtypes_it_hashes_and_refuses_bad_meta_before_writing(tmp_path):
    store = Dataset(str(tmp_path))
    samples = synthetic(2)
    assert store.append(samples) == 4
    # The same samples in the caller's other dtypes are the same samples: nothing new is written.
    wider = samples.replace(box_mass=samples.box_mass.astype(np.float64), heightmap=samples.heightmap.astype(np.int64))
    assert np.array_equal(dataset.sample_hashes(wider), dataset.sample_hashes(samples))
    assert store.append(wider) == 0 and len(Dataset(str(tmp_path))) == 4
    before = folder_snapshot(str(tmp_path))
    for meta in ({"states": np.int64(5)}, {1: "a", "b": 2}):  # the second only fails with sorted keys
        with pytest.raises(ValueError, match="meta must be JSON-serialisable"):
            store.append(synthetic(1, seed=9), meta=meta)
    assert folder_snapshot(str(tmp_path)) == before  # no orphan shard, no new index
    # A folder's fit is checked on its own, before any physics (collect does).
    store.check_fits(GRID, BOXES, None)
    with pytest.raises(ValueError, match="the dataset at"):
        store.check_fits((7, 5), BOXES)


# -- the split -----------------------------------------------------------------------------------


def episode_keys(samples: dataset.Samples) -> set:
    return set(zip(samples.source.tolist(), samples.iteration.tolist(), samples.seed.tolist(),
                   samples.episode.tolist()))


def test_split_is_by_episode_and_stable():
    samples = dataset.concatenate(
        [synthetic(30, per_episode=3, seed=1), synthetic(30, per_episode=3, seed=2, source="hm")])
    train = dataset.split(samples, "train", 0.25)
    validation = dataset.split(samples, "validation", 0.25)
    assert len(train) + len(validation) == len(samples)
    assert episode_keys(train).isdisjoint(episode_keys(validation))
    assert 0.1 < len(episode_keys(validation)) / 60 < 0.4
    # The same episode lands on the same side whatever the order or the company of its samples.
    order = np.random.default_rng(0).permutation(len(samples))
    assert episode_keys(dataset.split(samples.take(order), "validation", 0.25)) == episode_keys(validation)
    alone = dataset.split(samples.take(np.arange(9)), "validation", 0.25)
    assert episode_keys(alone) == episode_keys(validation) & episode_keys(samples.take(np.arange(9)))
    # Every field of a sample (iteration, seed) keys it: the same episode number of another run moves.
    fractions = dataset.episode_key_fraction(["dbl"] * 4, [0, 1, 0, 0], [0, 0, 1, 0], [5, 5, 5, 6])
    assert len(set(fractions.tolist())) == 4 and np.all((0 <= fractions) & (fractions < 1))
    with pytest.raises(ValueError, match="split"):
        dataset.split(samples, "test")


# -- collection ----------------------------------------------------------------------------------


class FlatSupportLabeller:
    """Stands in for physics.Labeller: 'probability' 1 where the whole footprint is supported, K = 1."""

    def __init__(self, config: EnvConfig):
        physics_config = PhysicsConfig()

        def one(state, dims):
            plan = plan_cells(state, dims, config, physics_config)
            flat = geometry.footprint_sum(state.heightmap, dims, config) == dims[0] * dims[1] * plan.resting_height
            feasible = geometry.geometric_feasible(plan.resting_height, dims, config)
            return (flat & feasible).astype(jnp.float32), plan.simulate

        self._label = jax.jit(jax.vmap(one))
        self.calls = []

    def label(self, key, states, dims, masses) -> Labels:
        self.calls.append(len(dims))
        count = len(dims)
        size = 1 << max(0, (count - 1).bit_length())  # padded to a power of two: few compilations
        pad = lambda leaf: jnp.concatenate([leaf, jnp.repeat(leaf[:1], size - count, axis=0)])
        probability, simulate = self._label(jax.tree.map(pad, states), pad(jnp.asarray(dims)))
        return Labels(probability[:count], probability[:count] >= 0.5, simulate[:count], 1)


# Two sizes (one a cube, whose 6 orientations are one box), a buffer of 2, footprints at most 3 wide
# so the shifted-view loops compile quickly.
COLLECT_CONFIG = EnvConfig(pallet_length=6, pallet_width=6, height_limit=6, box_sizes=((3, 2, 1), (2, 2, 2)),
                           box_counts=(4, 4), buffer_size=2)
COLLECT_ENV = Palletization(COLLECT_CONFIG)
COLLECT_POLICY = make_planner("random", COLLECT_CONFIG)
COLLECT_LABELLER = FlatSupportLabeller(COLLECT_CONFIG)


@pytest.fixture(scope="module")
def collected():
    done = []
    samples = dataset.collect(jax.random.PRNGKey(3), COLLECT_ENV, COLLECT_POLICY, 12, COLLECT_LABELLER,
                              source="random", iteration=2, seed=11, episodes_per_batch=4, states_per_episode=2,
                              progress=done.append)
    return samples, done


def test_collect_killed_after_a_batch_resumes_labelling_only_the_batches_not_written(collected, tmp_path):
    kwargs = dict(source="random", iteration=2, seed=11, episodes_per_batch=4, states_per_episode=2)  # the fixture's
    run = lambda store, **more: dataset.collect(jax.random.PRNGKey(3), COLLECT_ENV, COLLECT_POLICY, 12,
                                                COLLECT_LABELLER, **kwargs, **more,
                                                on_batch=lambda b, s: store.append(s, COLLECT_CONFIG, {"batch": b}))
    whole = Dataset(str(tmp_path / "whole"))
    run(whole)
    assert [entry["meta"]["batch"] for entry in whole.shards] == [0, 1]
    assert_samples_equal(whole.load(), collected[0])  # batch by batch, the samples of one collection
    killed = Dataset(str(tmp_path / "killed"))  # as left by a kill during the second batch
    first = whole.read_shard(whole.shards[0])
    killed.append(dataset.make_samples(**{name: first[name] for name in dataset.FIELDS}), COLLECT_CONFIG, {"batch": 0})
    calls = len(COLLECT_LABELLER.calls)
    run(killed, stored=killed.hashes())
    assert len(COLLECT_LABELLER.calls) == calls + 1  # the first batch recognised without labelling it
    assert [entry["meta"]["batch"] for entry in killed.shards] == [0, 1]
    assert_samples_equal(killed.load(), whole.load())


def test_collect_samples_live_states_with_their_buffered_boxes(collected):
    samples, done = collected
    assert sum(done) == 12 and done == [8, 4]  # two batches: 8 states, then the remaining 4
    assert len(samples) > 12
    config = COLLECT_CONFIG
    assert np.all(samples.source == "random") and np.all(samples.iteration == 2) and np.all(samples.seed == 11)
    # Every sample has feasible cells, the label lives on them, and the geometric mask is the env's.
    assert np.all(samples.geometric.reshape(len(samples), -1).any(axis=1))
    assert not np.any(samples.probability[~samples.geometric])
    for i in range(len(samples)):
        expected = geometry.geometric_feasible(
            geometry.resting_height(jnp.asarray(samples.heightmap[i]), jnp.asarray(samples.box_dims[i]), config),
            jnp.asarray(samples.box_dims[i]), config)
        np.testing.assert_array_equal(samples.geometric[i], np.asarray(expected))
        n = int(samples.num_placed[i])
        # The stored placed boxes rebuild the heightmap: enough state to relabel.
        np.testing.assert_array_equal(
            replay_heightmap(samples.placed_corner[i, :n], samples.placed_dims[i, :n], config), samples.heightmap[i])
        assert n == samples.episode_step[i]  # a live state has placed one box per step
    # Per state: distinct oriented boxes only, each a permutation of a box size.
    states = {}
    for i in range(len(samples)):
        state = (int(samples.episode[i]), int(samples.episode_step[i]))
        states.setdefault(state, []).append(tuple(samples.box_dims[i]))
    assert len(states) == 12
    sizes = {tuple(sorted(size)) for size in config.box_sizes}
    for boxes in states.values():
        assert len(boxes) == len(set(boxes))
        assert all(tuple(sorted(box)) in sizes for box in boxes)
    assert set(samples.episode.tolist()) <= set(range(8))  # two batches of 4 episodes
    assert len(dataset.deduplicate(samples)) == len(samples)


def test_collect_orientation_subset_and_relabel_state(collected):
    samples = dataset.collect(jax.random.PRNGKey(3), COLLECT_ENV, COLLECT_POLICY, 5, COLLECT_LABELLER,
                              orientations=(0,), episodes_per_batch=4, states_per_episode=2)
    assert np.all(samples.orientation == 0)
    # The first batch draws the same states as the full collection with the same key.
    full, _ = collected
    first = {(int(e), int(t)) for e, t in zip(full.episode, full.episode_step) if e < 4}
    assert {(int(e), int(t)) for e, t in zip(samples.episode, samples.episode_step)} <= first
    # states_from_samples rebuilds what the labeller reads: the same plan as at collection.
    states = dataset.states_from_samples(full, COLLECT_CONFIG)
    relabelled = COLLECT_LABELLER.label(None, states, full.box_dims, full.box_mass)
    np.testing.assert_array_equal(np.asarray(relabelled.simulated), full.simulated)
    np.testing.assert_array_equal(np.asarray(relabelled.probability), full.probability)


def test_collect_rejects_bad_arguments():
    with pytest.raises(ValueError, match="num_states"):
        dataset.collect(jax.random.PRNGKey(0), COLLECT_ENV, COLLECT_POLICY, 0, COLLECT_LABELLER)
    with pytest.raises(ValueError, match="orientations"):
        dataset.collect(jax.random.PRNGKey(0), COLLECT_ENV, COLLECT_POLICY, 1, COLLECT_LABELLER, orientations=(6,))


@pytest.mark.timeout(600)
def test_collect_command_labels_with_physics(tmp_path, capsys, monkeypatch):
    """The one MJX test here: `palletjax collect` on a 12-inch pallet, 3 states, one orientation, K = 2,
    carriers only (`--carriers-only`, recorded in the shard), then `palletjax relabel` of what it wrote."""
    jax.config.update("jax_cpu_enable_async_dispatch", False)  # MJX batches on the CPU can deadlock with it
    try:
        argv = ["collect", "--policy", "dbl", "--states", "3", "--out", str(tmp_path / "data"), "--draws", "2",
                "--max-free", "2", "--max-static", "2", "--settle-time", "0.2", "--orientations", "0",
                "--episodes-per-batch", "2", "--states-per-episode", "2", "--pallet", "12", "12", "12",
                "--box-counts", "1", "1", "1", "1", "1", "--seed", "4", "--carriers-only",
                "--json", str(tmp_path / "summary.json")]
        assert main(argv) == 0
    finally:
        jax.config.update("jax_cpu_enable_async_dispatch", True)
    out = capsys.readouterr().out
    assert "stable" in out and "rollouts/s" in out
    summary = json.load(open(tmp_path / "summary.json"))
    samples = Dataset(str(tmp_path / "data")).load()
    assert summary["written"] == len(samples) == summary["samples"] >= 1
    assert np.all(samples.num_draws == 2) and np.all(samples.source == "dbl") and np.all(samples.orientation == 0)
    physics_meta = Dataset(str(tmp_path / "data")).shards[0]["meta"]["physics"]
    assert physics_meta["free_neighbours"] is False and physics_meta["max_free"] == 2 and PhysicsConfig().free_neighbours
    assert Dataset(str(tmp_path / "data")).shards[0]["meta"]["engine"] == "mjx"
    # Probabilities are fractions of K = 2 draws; 0 off the mask; feasible cells decided without
    # simulating are certain: 1 (on the floor, on solid boxes) or 0 (toppling).
    assert set(np.unique(samples.probability).tolist()) <= {0.0, 0.5, 1.0}
    assert not np.any(samples.probability[~samples.geometric])
    decided = samples.geometric & ~samples.simulated
    assert np.all(np.isin(samples.probability[decided], [0.0, 1.0])) and np.any(samples.probability[decided] == 1.0)
    assert samples.simulated.any()  # some cells did go through MJX
    # Every labelled batch is appended as it is done, so a rerun of a killed collection redoes only
    # the batches not written: here, all were, and it labels nothing.
    labelled = []
    monkeypatch.setattr(Labeller, "label", lambda self, *args, **kwargs: labelled.append(1))
    assert main(argv) == 0 and not labelled
    assert json.load(open(tmp_path / "summary.json"))["written"] == 0 and len(Dataset(str(tmp_path / "data"))) == len(samples)
    # Samples of another pallet do not fit the folder: refused before any physics.
    other = ["--pallet", "10", "10", "12"]
    assert main([*argv[: argv.index("--pallet")], *other, *argv[argv.index("--pallet") + 4 :]]) == 2
    assert "the dataset at" in capsys.readouterr().err and not labelled
    monkeypatch.undo()

    # `relabel` from the stored states, same physics (read from the shard's meta), fresh draws: once
    # replacing the labels, once pooled with them under the same seed (so the same fresh draws).
    checks = []  # `--add` plans each shard's cells once, before any physics (not again in dataset.relabel)
    check = dataset.check_planned_cells

    def counted_check(labeller, samples, env_config, where="the samples"):
        checks.append(where)
        return check(labeller, samples, env_config, where)

    monkeypatch.setattr(dataset, "check_planned_cells", counted_check)
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    try:
        for name, extra in (("fresh", []), ("pooled", ["--add"])):
            argv = ["relabel", "--data", str(tmp_path / "data"), "--out", str(tmp_path / name), "--draws", "2",
                    "--seed", "5", "--json", str(tmp_path / f"{name}.json"), *extra]
            assert main(argv) == 0
        assert main(argv) == 0  # a rerun finds every shard written and adds nothing
    finally:
        jax.config.update("jax_cpu_enable_async_dispatch", True)
    assert json.load(open(tmp_path / "pooled.json"))["written"] == 0
    shards = [entry["file"] for entry in Dataset(str(tmp_path / "data")).shards]
    assert checks == shards  # the pooled run plans each shard once; its rerun finds them written, plans none
    fresh, pooled = Dataset(str(tmp_path / "fresh")).load(), Dataset(str(tmp_path / "pooled")).load()
    assert np.all(fresh.num_draws == 2) and np.all(pooled.num_draws == 4)
    assert Dataset(str(tmp_path / "fresh")).shards[0]["meta"]["physics"]["free_neighbours"] is False  # as stored
    np.testing.assert_array_equal(fresh.simulated, samples.simulated)
    np.testing.assert_allclose(pooled.probability, (samples.probability + fresh.probability) / 2)
    assert set(np.unique(pooled.probability).tolist()) <= {0.0, 0.25, 0.5, 0.75, 1.0}
    meta = Dataset(str(tmp_path / "pooled")).shards[0]["meta"]
    assert meta["relabel"][-1]["add"] is True and meta["relabel"][-1]["draws_total"] == [4]
    assert meta["physics"]["num_draws"] == 2 and meta["policy"] == "dbl"
    # A rerun into that folder with other arguments would mix two labellings: refused, before physics.
    assert main(["relabel", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "pooled"), "--draws", "3",
                 "--seed", "5", "--add"]) == 2
    assert "relabelled with" in capsys.readouterr().err

    # `--engine c`: C MuJoCo on the same scenes under the same key, so the MJX run's draws: the same
    # cells simulated, and the same labels but where the two engines part (a knife-edge draw or so).
    assert main(["relabel", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "in_c"), "--draws", "2",
                 "--seed", "5", "--engine", "c", "--workers", "1", "--json", str(tmp_path / "in_c.json")]) == 0
    in_c = Dataset(str(tmp_path / "in_c")).load()
    np.testing.assert_array_equal(in_c.simulated, fresh.simulated)
    np.testing.assert_array_equal(in_c.probability[~in_c.simulated], fresh.probability[~fresh.simulated])
    same = np.mean(in_c.probability[in_c.simulated] == fresh.probability[fresh.simulated])
    assert same >= 0.9, f"C and MJX labels agree on only {same:.0%} of the simulated cells, on the same draws"
    record = Dataset(str(tmp_path / "in_c")).shards[0]["meta"]["relabel"][-1]
    assert record["engine"] == "c" and record["device"] == "cpu: C MuJoCo, 1 process"
    assert Dataset(str(tmp_path / "in_c")).shards[0]["meta"]["engine"] == "c"
    assert Dataset(str(tmp_path / "pooled")).shards[0]["meta"]["engine"] == "mjx"
    # C's draws pooled into MJX's, then more of C's: the shards say both engines made them, once each.
    for source, name in (("pooled", "pooled_c"), ("pooled_c", "pooled_cc")):
        assert main(["relabel", "--data", str(tmp_path / source), "--out", str(tmp_path / name), "--draws", "2",
                     "--seed", "6", "--add", "--engine", "c", "--workers", "1"]) == 0
        meta = Dataset(str(tmp_path / name)).shards[0]["meta"]
        assert meta["engine"] == "mjx+c" and meta["device"].endswith(" + cpu: C MuJoCo, 1 process")
    assert np.all(Dataset(str(tmp_path / "pooled_cc")).load().num_draws == 8)
    # A rerun into the C folder with the other engine would mix two labellings: refused, before physics.
    assert main(["relabel", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "in_c"), "--draws", "2",
                 "--seed", "5"]) == 2
    assert "relabelled with" in capsys.readouterr().err
    assert json.load(open(tmp_path / "in_c.json"))["engine"] == "c"

    # The masses' worth (experiments/mass_blind.py) on these states: refused before any physics when
    # the mass sets do not divide K, or a --run holds no network; the masses it draws reach the labeller.
    mass_blind = load_experiment("mass_blind")
    for bad, message in ((["--draws", "3", "--mass-sets", "2"], "--mass-sets must divide --draws"),
                         (["--run", str(tmp_path / "data")], "no train-mask checkpoint there")):
        with pytest.raises(SystemExit) as refused:
            mass_blind.main(["--data", str(tmp_path / "data"), "--out", str(tmp_path / "mb.json"), "--engine", "c",
                             "--workers", "1", *bad])
        assert message in capsys.readouterr().err + str(refused.value) and not (tmp_path / "mb.json").exists()
    env_config, _ = mass_blind.folder_configs(Dataset(str(tmp_path / "data")), 2)
    cells = mass_blind.choose_cells(samples, 6, 0)
    states = dataset.states_from_samples(samples, env_config)

    class Recording:  # what relabel_cells hands the labeller
        calls = []

        def rollout_cells(self, key, states, dims, masses, pair, cell):
            self.calls.append((np.asarray(states.placed_masses), np.asarray(masses), pair, cell))
            return np.ones((len(pair), 2), bool)

    other = (samples.placed_masses + 1.0, samples.box_mass * 2.0)
    for masses in (None, other):
        assert np.all(mass_blind.relabel_cells(Recording(), jax.random.PRNGKey(1), states, samples, cells, masses) == 1)
    (placed, box, pair, cell), (placed_other, box_other, _, _) = Recording.calls
    np.testing.assert_array_equal(placed, samples.placed_masses), np.testing.assert_array_equal(box, samples.box_mass)
    np.testing.assert_array_equal(placed_other, other[0]), np.testing.assert_array_equal(box_other, other[1])
    np.testing.assert_array_equal(pair, cells[0]), np.testing.assert_array_equal(cell, cells[1] * 12 + cells[2])
    assert mass_blind.main(["--data", str(tmp_path / "data"), "--out", str(tmp_path / "mb.json"),
                            "--cells", "6", "--draws", "2", "--mass-sets", "2", "--engine", "c", "--workers", "1"]) == 0
    report = json.load(open(tmp_path / "mb.json"))
    assert report["cells"] == min(6, int((samples.simulated & samples.geometric).sum())) and report["draws"] == 2
    assert set(report["table"]["all"]) == {"stored", "mass_blind", "support", "com"}
    assert report["table"]["dbl"] == report["table"]["all"]  # one source
    assert 0.0 <= report["table"]["all"]["mass_blind"]["mean_abs_dp"] <= 1.0

    # What the settle time does (experiments/settle_time.py) on these states, labelled at 0.2 s: refused
    # before any physics without the data's own time; the three strata split the simulated cells, and
    # the reference time, on its own draws, agrees with itself.
    settle = load_experiment("settle_time")
    common = ["--data", str(tmp_path / "data"), "--out", str(tmp_path / "st.json"), "--cells", "2", "--draws", "2",
              "--engine", "c", "--workers", "1"]
    with pytest.raises(SystemExit):
        settle.main([*common, "--settle-times", "0.5", "1.0"])
    assert "must hold the dataset's own settle time, 0.2 s" in capsys.readouterr().err
    assert not (tmp_path / "st.json").exists()
    made, relabelled = [], []  # each labeller's settle time and rollout mode; each relabel's key and cells
    make_labeller, relabel_cells = cli_module._make_labeller, settle.mass_blind.relabel_cells

    def recording_labeller(args, env_config, physics_config):
        made.append((physics_config.settle_time, physics_config.early_exit))
        return make_labeller(args, env_config, physics_config)

    def recording_relabel(labeller, key, states, samples, cells, masses=None):
        relabelled.append((np.asarray(jax.random.key_data(key)), tuple(np.asarray(part) for part in cells)))
        return relabel_cells(labeller, key, states, samples, cells, masses)

    monkeypatch.setattr(cli_module, "_make_labeller", recording_labeller)
    monkeypatch.setattr(settle.mass_blind, "relabel_cells", recording_relabel)
    assert settle.main([*common, "--settle-times", "0.4", "0.2"]) == 0
    assert made == [(0.2, False), (0.4, False)]  # each time, whole length
    (key_a, cells_a), (key_b, cells_b) = relabelled
    np.testing.assert_array_equal(key_a, key_b)  # the same draws
    for a, b in zip(cells_a, cells_b):
        np.testing.assert_array_equal(a, b)
    report = json.load(open(tmp_path / "st.json"))
    assert report["reference_settle_time"] == 0.2 and report["settle_times"] == [0.2, 0.4]
    assert sum(report["stratum_share"].values()) == pytest.approx(1.0)
    assert report["simulated_cells"] == int((samples.simulated & samples.geometric).sum())
    for stratum in settle.STRATA:
        if stratum in report["table"]:
            rows = report["table"][stratum]
            assert rows["0.2"]["agreement"] == 1.0 and rows["0.2"]["mean_abs_dp"] == 0.0
            assert rows["0.4"]["cells"] == rows["0.2"]["cells"] <= 2


@pytest.mark.timeout(600)
def test_collect_command_labels_with_c_mujoco(tmp_path, capsys):
    """`palletjax collect --engine c`: the same collection labelled by C MuJoCo in this process
    (physics.CLabeller, one worker), recorded as such."""
    argv = ["collect", "--policy", "dbl", "--states", "2", "--out", str(tmp_path / "data"), "--draws", "2",
            "--max-free", "2", "--max-static", "2", "--settle-time", "0.2", "--orientations", "0",
            "--episodes-per-batch", "2", "--states-per-episode", "1", "--pallet", "12", "12", "12",
            "--box-counts", "1", "1", "1", "1", "1", "--seed", "4", "--engine", "c", "--workers", "1"]
    assert main(argv) == 0
    assert "cpu: C MuJoCo, 1 process" in capsys.readouterr().out
    store = Dataset(str(tmp_path / "data"))
    samples, meta = store.load(), store.shards[0]["meta"]
    assert meta["engine"] == "c" and meta["device"] == "cpu: C MuJoCo, 1 process"
    assert len(samples) >= 1 and samples.simulated.any() and np.all(samples.num_draws == 2)
    assert set(np.unique(samples.probability[samples.simulated]).tolist()) <= {0.0, 0.5, 1.0}
    assert not np.any(samples.probability[~samples.geometric])
    # Collecting into it again with other physics is allowed (each shard records its own), and said.
    again = [{"0.2": "0.3", "4": "5"}.get(value, value) for value in argv]  # another settle time and seed
    assert again.count("0.3") == 1 and again[again.index("--seed") + 1] == "5"
    assert main(again) == 0
    assert "holds shards labelled with other physics settings (settle_time)" in capsys.readouterr().err
    settle_times = sorted(entry["meta"]["physics"]["settle_time"] for entry in Dataset(str(tmp_path / "data")).shards)
    assert settle_times[0] == 0.2 and settle_times[-1] == 0.3


class ConstantLabeller:
    """Stands in for physics.Labeller: every feasible cell simulated and stable in half of K = 2 draws."""

    def __init__(self, inner: FlatSupportLabeller):
        self.inner = inner

    def label(self, key, states, dims, masses) -> Labels:
        labels = self.inner.label(key, states, dims, masses)
        probability = jnp.where(labels.simulated, 0.5, labels.probability)
        return Labels(probability, probability >= 0.5, labels.simulated, 2)


class KeyedLabeller:
    """Stands in for physics.Labeller in the CLI: simulated cells get a K = 2 fraction drawn from the key."""

    def __init__(self, env_config, physics_config, devices=None):
        self.inner = FlatSupportLabeller(env_config)

    def close(self) -> None:  # the CLI closes its labellers (C's worker processes)
        pass

    def label(self, key, states, dims, masses) -> Labels:
        labels = self.inner.label(key, states, dims, masses)
        drawn = jax.random.randint(key, labels.probability.shape, 0, 3) / 2.0
        probability = jnp.where(labels.simulated, drawn, labels.probability)
        return Labels(probability, probability >= 0.5, labels.simulated, 2)


def recording_labeller(monkeypatch) -> list:
    """Puts a KeyedLabeller in the CLI's place that records the PhysicsConfig of each one made, in the list returned."""
    seen = []

    class Recording(KeyedLabeller):
        def __init__(self, env_config, physics_config, devices=None, workers=None):
            seen.append(physics_config)
            super().__init__(env_config, physics_config, devices)

    monkeypatch.setattr("palletjax.physics.Labeller", Recording)
    monkeypatch.setattr("palletjax.physics.CLabeller", Recording)  # --engine c
    return seen


def test_relabel_command_resumes_after_a_kill_with_the_draws_it_would_have_had(collected, tmp_path, monkeypatch):
    samples, _ = collected
    meta = {"env": dataclasses.asdict(COLLECT_CONFIG), "physics": dataclasses.asdict(PhysicsConfig(num_draws=1))}
    source = Dataset(str(tmp_path / "data"))
    half = len(samples) // 2
    for part in (samples.take(np.arange(half)), samples.take(np.arange(half, len(samples)))):
        source.append(part, COLLECT_CONFIG, meta)
    monkeypatch.setattr("palletjax.physics.Labeller", KeyedLabeller)
    argv = ["relabel", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "fresh"), "--draws", "2", "--seed", "5"]
    assert main([*argv, "--json", str(tmp_path / "whole.json")]) == 0
    index_path = tmp_path / "fresh" / "index.json"
    whole, uninterrupted = json.loads(index_path.read_text()), Dataset(str(tmp_path / "fresh")).load()
    assert len(whole["shards"]) == 2 and np.any(uninterrupted.probability != samples.probability)
    # Killed after its first shard (the index names only that one): the rerun labels the second alone.
    index_path.write_text(json.dumps({**whole, "shards": whole["shards"][:1]}))
    assert main([*argv, "--json", str(tmp_path / "resumed.json")]) == 0
    assert json.load(open(tmp_path / "resumed.json"))["written"] == len(samples) - half
    assert_samples_equal(Dataset(str(tmp_path / "fresh")).load(), uninterrupted)  # the same draws, in order


def test_relabel_runs_an_old_shards_physics_as_it_ran(collected, tmp_path, monkeypatch):
    """A shard recorded before a PhysicsConfig field existed is relabelled with the value its labels
    ran (`physics.RAN_BEFORE_FIELD`: whole-length rollouts, the old static ranking, carriers only), not today's
    default, and the output records it."""
    samples, _ = collected
    physics_fields = dataclasses.asdict(PhysicsConfig(num_draws=1))
    for name in RAN_BEFORE_FIELD:
        del physics_fields[name]
    Dataset(str(tmp_path / "data")).append(samples, COLLECT_CONFIG,
                                           {"env": dataclasses.asdict(COLLECT_CONFIG), "physics": physics_fields})
    seen = recording_labeller(monkeypatch)
    assert main(["relabel", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "fresh"), "--draws", "2"]) == 0
    assert len(seen) == 1 and not seen[0].early_exit and not seen[0].static_new_box_first
    assert not seen[0].free_neighbours
    # the defaults are otherwise
    assert PhysicsConfig().early_exit and PhysicsConfig().static_new_box_first and PhysicsConfig().free_neighbours
    recorded = Dataset(str(tmp_path / "fresh")).shards[0]["meta"]["physics"]
    assert recorded["early_exit"] is False and recorded["static_new_box_first"] is False
    assert recorded["free_neighbours"] is False


def test_relabel_command_changes_the_recorded_physics_it_is_told_to(collected, tmp_path, monkeypatch, capsys):
    """--physics FIELD=VALUE: the labeller runs the shard's recorded physics with those fields changed,
    the output records them, and a rerun with other changes is refused; bad settings and --add are
    refused before any physics."""
    samples, _ = collected
    data, out = str(tmp_path / "data"), str(tmp_path / "fresh")
    recorded = PhysicsConfig(num_draws=1, settle_time=0.5, rest_after=0.2, rest_speed=0.05)
    Dataset(data).append(samples, COLLECT_CONFIG, {"env": dataclasses.asdict(COLLECT_CONFIG),
                                                   "physics": dataclasses.asdict(recorded)})
    seen = recording_labeller(monkeypatch)
    change = ["--physics", "settle_time=1.0", "rest_after=0.3", "rest_speed=0.02", "skip_floor=false", "free_tiers=1,2"]
    argv = ["relabel", "--data", data, "--out", out, "--draws", "2", *change]
    assert main([*argv, "--json", str(tmp_path / "s.json")]) == 0
    wanted = dataclasses.replace(recorded, num_draws=2, settle_time=1.0, rest_after=0.3, rest_speed=0.02,
                                 skip_floor=False, free_tiers=(1, 2))
    assert seen == [wanted]
    shard = Dataset(out).shards[0]["meta"]
    assert shard["physics"] == json.loads(json.dumps(dataclasses.asdict(wanted)))
    assert shard["relabel"][-1]["physics"] == {"settle_time": 1.0, "rest_after": 0.3, "rest_speed": 0.02,
                                               "skip_floor": False, "free_tiers": [1, 2]}
    assert "c_early_exit" not in shard  # MJX labels
    assert json.load(open(tmp_path / "s.json"))["physics"]["settle_time"] == 1.0
    assert main(argv) == 0 and len(seen) == 1  # a rerun finds every shard written: nothing labelled
    # C labels record what their rollouts ran, and a relabel of them reads it back.
    c_out = str(tmp_path / "c")
    assert main(["relabel", "--data", data, "--out", c_out, "--engine", "c", "--physics", "early_exit=true"]) == 0
    assert Dataset(c_out).shards[0]["meta"]["c_early_exit"] is True and seen[-1].early_exit
    assert main(["relabel", "--data", c_out, "--out", str(tmp_path / "c2"), "--engine", "c"]) == 0
    assert seen[-1].early_exit and Dataset(str(tmp_path / "c2")).shards[0]["meta"]["c_early_exit"] is True
    assert main(["relabel", "--data", c_out, "--out", str(tmp_path / "m"), "--physics", "early_exit=false"]) == 0
    assert "c_early_exit" not in Dataset(str(tmp_path / "m")).shards[0]["meta"] and not seen[-1].early_exit
    seen.clear()
    capsys.readouterr()
    for argv, message in (
        ([*change[:2]], "relabelled with"),  # other changes than the shards in --out had
        (["--physics", "settle=1"], "physics setting 'settle=1' must be FIELD=VALUE with FIELD one of"),
        (["--physics", "num_draws=4"], "(num_draws is --draws)"),
        (["--physics", "settle_time=long"], "settle_time must be a number"),
        (["--physics", "skip_floor=1"], "skip_floor must be true or false"),
        (["--physics", "max_free=2.5"], "max_free must be an integer"),
        (["--physics", "settle_time=9"], "PhysicsConfig.settle_time must be in 0.01..5.0"),
        (["--physics", "settle_time=1.0", "--add"], "--physics changes the physics, and --add pools"),
    ):
        assert main(["relabel", "--data", data, "--out", out, *argv]) == 2, argv
        assert message in capsys.readouterr().err, argv
    assert seen == []  # no labeller was made for any of them
    assert parse_physics_settings(["free_tiers=1,2", "friction=0.4"]) == {"free_tiers": (1, 2), "friction": 0.4}
    assert parse_physics_settings(["free_tiers="]) == {"free_tiers": ()}


def test_relabel_replaces_or_pools_the_stored_draws(collected):
    """Replacing: the fresh labels and K' as they are. Pooling: the stable fraction over K + K' draws,
    on the cells the stored labels simulated; a labeller that simulates other cells is refused."""
    samples, _ = collected
    samples = samples.replace(num_draws=np.full(len(samples), 6, np.int32))  # as if K = 6 were stored
    labeller = ConstantLabeller(COLLECT_LABELLER)
    fresh = labeller.label(None, dataset.states_from_samples(samples, COLLECT_CONFIG), samples.box_dims,
                           samples.box_mass)
    replaced = dataset.relabel(dataset.relabel_key(0), samples, labeller, COLLECT_CONFIG, pairs_per_call=5)
    np.testing.assert_array_equal(replaced.probability, np.asarray(fresh.probability))
    assert np.all(replaced.num_draws == 2)
    np.testing.assert_array_equal(replaced.heightmap, samples.heightmap)
    np.testing.assert_array_equal(replaced.episode, samples.episode)

    pooled = dataset.relabel(dataset.relabel_key(0), samples, labeller, COLLECT_CONFIG, add=True, pairs_per_call=5)
    assert np.all(pooled.num_draws == 8)
    simulated = samples.simulated
    assert simulated.any() and (~simulated & samples.geometric).any()
    np.testing.assert_allclose(pooled.probability[simulated], (6 * samples.probability[simulated] + 2 * 0.5) / 8)
    np.testing.assert_array_equal(pooled.probability[~simulated], samples.probability[~simulated])

    other = samples.replace(simulated=~samples.simulated & samples.geometric)
    with pytest.raises(ValueError, match="simulates other cells"):
        dataset.relabel(dataset.relabel_key(0), other, labeller, COLLECT_CONFIG, add=True)
    with pytest.raises(ValueError, match="pairs_per_call"):
        dataset.relabel(dataset.relabel_key(0), samples, labeller, COLLECT_CONFIG, pairs_per_call=0)
    # Never the key `collect` labels with for the same seed (its first batch's is split(key, 4)[3]).
    for seed in range(4):
        relabel = jax.random.key_data(dataset.relabel_key(seed))
        assert not any(np.array_equal(relabel, jax.random.key_data(k))
                       for k in [jax.random.key(seed), *jax.random.split(jax.random.key(seed), 4)])


def test_relabel_command_rejects_bad_input_before_any_physics(collected, tmp_path, capsys):
    """Exit code 2 and a message naming the problem: --draws below 1, --out the same folder as --data,
    an empty dataset, a shard that does not record the configs it was collected with."""
    samples, _ = collected
    data = str(tmp_path / "data")
    configs = {"env": dataclasses.asdict(COLLECT_CONFIG), "physics": dataclasses.asdict(PhysicsConfig())}
    half = len(samples) // 2
    Dataset(data).append(samples.take(np.arange(half)), COLLECT_CONFIG, configs)
    # The second shard does not record the configs: found before the first is simulated.
    Dataset(data).append(samples.take(np.arange(half, len(samples))), COLLECT_CONFIG, {"policy": "random"})
    os.makedirs(tmp_path / "empty")
    for argv, message in (
        (["--data", data, "--out", str(tmp_path / "a"), "--draws", "0"], "--draws must be >= 1"),
        (["--data", data, "--out", data], "--out must be another folder"),
        (["--data", str(tmp_path / "none"), "--out", str(tmp_path / "b")], "is not a folder"),
        (["--data", str(tmp_path / "empty"), "--out", str(tmp_path / "b")], "holds no samples"),
        (["--data", data, "--out", str(tmp_path / "c")], "does not record the env and physics"),
    ):
        assert main(["relabel", *argv]) == 2
        assert message in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "c" / dataset.INDEX_NAME)


def test_recorded_configs_rebuild_a_shards_configs_and_name_what_is_wrong():
    env, physics = dataclasses.asdict(COLLECT_CONFIG), dataclasses.asdict(PhysicsConfig(num_draws=4))
    meta = json.loads(json.dumps({"env": env, "physics": physics}))  # as the index stores them: lists
    assert recorded_configs(meta, "shard x") == (COLLECT_CONFIG, PhysicsConfig(num_draws=4))
    assert recorded_configs(meta, "shard x", 16)[1] == PhysicsConfig(num_draws=16)
    # A record from before a field existed gets the behaviour its labels ran then.
    old = {**meta, "physics": {k: v for k, v in meta["physics"].items() if k not in RAN_BEFORE_FIELD}}
    assert recorded_configs(old, "shard x")[1] == PhysicsConfig(num_draws=4, **RAN_BEFORE_FIELD)
    # C draws ran whole length until they recorded `c_early_exit` (2026-12-20), whatever `early_exit` says.
    assert meta["physics"]["early_exit"] is True
    for engine in ("c", "mjx+c"):
        assert recorded_configs({**meta, "engine": engine}, "shard x")[1].early_exit is False
        assert recorded_configs({**meta, "engine": engine, "c_early_exit": True}, "shard x")[1].early_exit is True
    assert recorded_configs({**meta, "engine": "mjx"}, "shard x")[1].early_exit is True
    before_engines = {**meta, "relabel": [{"engine": "c"}, {"engine": "mjx", "add": True}]}  # the last replacing: C
    assert recorded_configs(before_engines, "shard x")[1].early_exit is False
    with pytest.raises(ValueError, match=r"shard x does not record the env and physics configs .*\(meta 'env', 'physics'\)"):
        recorded_configs({"env": meta["env"]}, "shard x")
    with pytest.raises(ValueError, match="shard x: its recorded configs do not fit this palletjax's EnvConfig"):
        recorded_configs({**meta, "physics": {**meta["physics"], "solver_of_the_future": 1}}, "shard x")
