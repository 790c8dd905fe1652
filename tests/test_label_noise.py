"""The label-noise ceiling: the oracle's expected score against K-draw labels, on populations whose
true probabilities are known, so the exact answer can be written down."""

from __future__ import annotations

import math

import numpy as np
import pytest

from palletjax import label_noise


def _stable_label(p: float, draws: int) -> float:
    """P(k / K >= 0.5) for k ~ Binomial(K, p)."""
    return sum(math.comb(draws, k) * p**k * (1 - p) ** (draws - k) for k in range(math.ceil(draws / 2), draws + 1))


def test_ceiling_matches_the_exact_oracle_score_on_a_known_population():
    """True p in {0.02, 0.6, 0.98} (30 / 20 / 50 %): the oracle says stable on the 0.6 and 0.98 cells.
    Against K = 16 labels it loses the 0.6 cells labelled unstable and the 0.02 cells labelled stable."""
    rng = np.random.default_rng(0)
    cells, draws = 40_000, 16
    truth = rng.choice([0.02, 0.6, 0.98], size=cells, p=[0.3, 0.2, 0.5])
    k = rng.binomial(draws, truth)
    result = label_noise.label_ceiling(k / draws, np.full(cells, draws))

    low, mid, high = _stable_label(0.02, draws), _stable_label(0.6, draws), _stable_label(0.98, draws)
    tp = 0.2 * mid + 0.5 * high
    fp = 0.2 * (1 - mid) + 0.5 * (1 - high)
    fn = 0.3 * low
    exact = tp / (tp + fp + fn)
    assert result["observed"]["iou"] == pytest.approx(exact, abs=0.006)
    assert result["fresh"]["16"]["iou"] == pytest.approx(exact, abs=0.006)
    # Its expected errors per count bin add up to FP + FN, and sit where the noise puts them: a cell
    # labelled 16 of 16 is one the oracle calls stable; most errors are the 0.6 cells' low counts.
    by_count = {row["stable"]: row for row in result["observed_by_count"]}
    assert sum(row["cells"] for row in by_count.values()) == cells and all(row["draws"] == 16 for row in by_count.values())
    assert sum(row["oracle_errors"] for row in by_count.values()) == pytest.approx(cells * (fp + fn), rel=0.06)  # ~2 sd of ~1,150
    assert by_count[16]["oracle_errors"] < 1e-6 * by_count[16]["cells"]
    assert sum(by_count[k]["oracle_errors"] for k in range(5, 8)) > 0.5 * cells * (fp + fn)
    # The priors that fit the histogram hold the true one: the bounds bracket the exact score, and
    # on a population this well separated they are narrow.
    low_bound, high_bound = result["fresh"]["16"]["iou_bounds"]
    assert low_bound <= exact <= high_bound and high_bound - low_bound < 0.05
    fs_exact = 0.2 * (1 - mid) / (0.2 * (1 - mid) + 0.3 * (1 - low))  # FP / (FP + TN); TN: the 0.02 cells
    assert result["fresh"]["16"]["false_stable_rate_bounds"][0] <= fs_exact <= \
        result["fresh"]["16"]["false_stable_rate_bounds"][1]
    # One fresh draw: the paper's single-draw labels.
    tp1, fp1, fn1 = 0.2 * 0.6 + 0.5 * 0.98, 0.2 * 0.4 + 0.5 * 0.02, 0.3 * 0.02
    assert result["fresh"]["1"]["iou"] == pytest.approx(tp1 / (tp1 + fp1 + fn1), abs=0.01)
    # More draws per label: the oracle's score rises towards 1.
    assert result["fresh"]["1"]["iou"] < result["fresh"]["16"]["iou"] < result["fresh"]["256"]["iou"] <= 1.0
    assert result["fresh"]["256"]["iou"] > 0.99
    assert result["ambiguous_fraction"] == pytest.approx(0.2, abs=0.03)
    # Two independent 16-draw labellings disagree where either flips: on the 0.6 cells 2 q (1 - q).
    q = {0.02: low, 0.6: mid, 0.98: high}
    share = {0.02: 0.3, 0.6: 0.2, 0.98: 0.5}
    both = sum(share[p] * q[p] ** 2 for p in q)
    one = sum(share[p] * q[p] * (1 - q[p]) for p in q)
    assert result["between_labellings"]["16"]["iou"] == pytest.approx(both / (both + 2 * one), abs=0.006)
    assert result["between_labellings"]["16"]["agreement"] == pytest.approx(1 - 2 * one, abs=0.006)
    low_bound, high_bound = result["between_labellings"]["16"]["agreement_bounds"]
    assert low_bound <= 1 - 2 * one <= high_bound


def test_binomial_pmf_edges_and_large_draw_counts():
    """Exact at p = 0 and 1 and at k = 0 and n, and no overflow where comb(n, k) exceeds a float."""
    pmf = label_noise._binomial_pmf
    assert pmf(0, 16, 0.0) == 1.0 and pmf(3, 16, 0.0) == 0.0 and pmf(16, 16, 1.0) == 1.0 and pmf(15, 16, 1.0) == 0.0
    assert pmf(5, 16, 0.3) == pytest.approx(math.comb(16, 5) * 0.3**5 * 0.7**11, rel=1e-9)
    big = pmf(np.arange(2001), 2000, 0.5)
    assert np.all(np.isfinite(big)) and big.sum() == pytest.approx(1.0, abs=1e-9)
    assert big[1000] == pytest.approx(math.sqrt(2 / (math.pi * 2000)), rel=1e-3)


def test_ceiling_is_one_when_no_cell_is_ambiguous():
    """Every cell certain (p of 0 or 1): the labels are exact and the oracle matches them."""
    probability = np.array([0.0] * 300 + [1.0] * 700)
    result = label_noise.label_ceiling(probability, np.full(1000, 16))
    assert result["observed"]["iou"] == pytest.approx(1.0, abs=1e-6)
    assert result["observed"]["false_stable_rate"] == pytest.approx(0.0, abs=1e-6)


def test_ceiling_handles_mixed_draw_counts():
    """Cells with K = 8 and K = 32 from one population: one prior, each cell its own likelihood."""
    rng = np.random.default_rng(1)
    truth = rng.choice([0.05, 0.95], size=6000)
    draws = rng.choice([8, 32], size=6000)
    k = rng.binomial(draws, truth)
    result = label_noise.label_ceiling(k / draws, draws)
    assert result["draws"] == [8, 32]
    # Against the given labels: the oracle is right on a cell unless its label flipped, P(k / K on
    # the wrong side of 0.5), which for K = 8 is P(k <= 3 | 0.95) and P(k >= 4 | 0.05).
    flip8, flip32 = 1 - _stable_label(0.95, 8), 1 - _stable_label(0.95, 32)
    flips = 0.5 * (0.5 * (flip8 + _stable_label(0.05, 8)) + 0.5 * (flip32 + _stable_label(0.05, 32)))
    stable_share = 0.5
    assert 1 - result["observed"]["iou"] == pytest.approx(flips / stable_share, abs=0.004)
    assert result["fresh"]["1"]["iou"] == pytest.approx(0.95 * 0.5 / (0.5 + 0.05 * 0.5), abs=0.01)


@pytest.mark.parametrize("probability, draws, field", [
    (np.array([0.0, 1.0]), np.array([1, 1]), "draws must be >= 2 on every cell"),
    (np.array([0.5, 1.5]), np.array([16, 16]), r"probability must be finite and in \[0, 1\], got 1.5"),
    (np.array([0.5, np.nan]), np.array([16, 16]), r"probability must be finite and in \[0, 1\], got nan"),
    (np.array([0.5]), np.array([16, 16]), "must be one non-empty shape"),
    (np.array([0.5, 0.5]), np.array([16.0, 16.0]), "draws must be whole numbers"),
    (np.array([0.3, 1.0]), np.array([16, 16]), "not a fraction of its draws"),
])
@pytest.mark.parametrize("function", ["label_ceiling", "split_half"])
def test_ceiling_and_split_half_reject_bad_input(probability, draws, field, function):
    """Bad input is a ValueError naming what is wrong (split_half skipped an impossible cell but
    counted it, before it checked)."""
    if function == "split_half" and "on every cell" in field:
        field = "one draw count K >= 2"
    with pytest.raises(ValueError, match=f"{function}: .*{field}"):
        getattr(label_noise, function)(probability, draws)


def test_label_noise_script_measures_two_labellings_and_predicts_them(tmp_path):
    """Two independent 16-draw labellings of the same samples (true p known): the script matches the
    samples by identity, measures their agreement, and the ceiling model's prediction lands near it."""
    import json

    from conftest import load_experiment
    from palletjax import dataset
    from test_mask_model import SCENE_CONFIG, hand_built_scenes

    samples = dataset.deduplicate(hand_built_scenes(48, seed=7))  # a repeated scene would be stored once
    rng = np.random.default_rng(2)
    cells = samples.geometric
    truth = np.where(cells, rng.choice([0.03, 0.4, 0.65, 0.97], size=cells.shape, p=[0.35, 0.08, 0.08, 0.49]), 0.0)
    first = samples.replace(probability=(rng.binomial(16, truth) / 16).astype(np.float32),
                            num_draws=np.full(len(samples), 16))
    second = samples.replace(probability=(rng.binomial(16, truth) / 16).astype(np.float32),
                             num_draws=np.full(len(samples), 16))
    pooled = second.replace(probability=((16 * second.probability + rng.binomial(48, truth)) / 64).astype(np.float32),
                            num_draws=np.full(len(samples), 64))
    folders = {}
    for name, part in (("data", first), ("fresh", second.take(np.arange(len(samples))[::-1])), ("pooled", pooled)):
        folders[name] = str(tmp_path / name)
        dataset.Dataset(folders[name]).append(part, SCENE_CONFIG)

    script = load_experiment("label_noise")
    out = str(tmp_path / "label_noise.json")
    assert script.main(["--data", folders["data"], "--fresh", folders["fresh"], "--pooled", folders["pooled"],
                        "--out", out]) == 0
    report = json.load(open(out))
    a, b = first.probability[cells] >= 0.5, second.probability[cells] >= 0.5  # the fresh folder was reversed
    assert report["samples"] == len(samples) > 30
    assert report["measured"]["geometric"]["iou"] == pytest.approx(np.sum(a & b) / np.sum(a | b))
    predicted = report["predicted"]["data"]["between_labellings"]["16"]
    assert predicted["iou"] == pytest.approx(report["measured"]["geometric"]["iou"], abs=0.03)
    assert predicted["agreement"] == pytest.approx(report["measured"]["geometric"]["agreement"], abs=0.02)
    assert report["pooled"]["draws"] == [64]
    assert report["pooled"]["ceiling"]["observed"]["iou"] > report["predicted"]["data"]["observed"]["iou"]


def test_split_half_measures_two_half_labellings_exactly():
    """Cells at known p with K = 16 draws: the two 8-draw halves of a cell are two independent 8-draw
    labellings, so the split-half agreement converges on the exact two-labelling figure; it is also
    what `label_ceiling` predicts for K' = 8 (which 16-draw counts identify)."""
    rng = np.random.default_rng(4)
    truth = rng.choice([0.1, 0.45, 0.7, 0.99], size=60_000, p=[0.3, 0.1, 0.1, 0.5])
    k = rng.binomial(16, truth)
    measured = label_noise.split_half(k / 16, np.full(len(k), 16))
    q = {p: _stable_label(p, 8) for p in (0.1, 0.45, 0.7, 0.99)}
    share = {0.1: 0.3, 0.45: 0.1, 0.7: 0.1, 0.99: 0.5}
    both = sum(share[p] * q[p] ** 2 for p in q)
    one = sum(share[p] * q[p] * (1 - q[p]) for p in q)
    assert measured["half_draws"] == 8
    assert measured["agreement"] == pytest.approx(1 - 2 * one, abs=0.004)
    assert measured["iou"] == pytest.approx(both / (both + 2 * one), abs=0.005)
    predicted = label_noise.label_ceiling(k / 16, np.full(len(k), 16), fresh_draws=(8,))["between_labellings"]["8"]
    assert predicted["agreement"] == pytest.approx(measured["agreement"], abs=1e-3)
    with pytest.raises(ValueError, match="one draw count"):
        label_noise.split_half(np.array([0.5, 0.5]), np.array([16, 8]))
