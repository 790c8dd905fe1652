"""How well any mask can be expected to score against labels that are themselves noisy.

A cell's physics label is the fraction k / K of K noise draws that stayed stable, and the denoised
label is k / K >= 0.5. Even a mask that knew every cell's true probability of stability p and said
"stable" exactly where p >= 0.5 (the oracle) disagrees with such labels wherever p is near 0.5: with
K = 16 a cell at p = 0.55 is labelled unstable 26 % of the time. The oracle's expected score is,
to within a rounding, the expected ceiling of the IoU measured against these labels: a mask can
beat it on one sample by luck, and in expectation only by another rule than p >= 0.5. The expected
IoU is highest for the rule that says stable where a cell's chance q(p) of being labelled stable is
at least IoU / (1 + IoU) (not 0.5: IoU is not accuracy); on the 58-sample held-out data (K = 16,
8 of 16 counted stable) that is p >= 0.47 under the fitted prior, and it gains 0.00005 IoU.

The true probabilities are unknown; what the labels tell is the histogram of counts k over the
cells, and with it the distribution of p across cells (the prior) only in part: with K = 16 the fine
shape of the prior near 0.5, which decides the ceiling, is barely identified. So two things are
reported, assuming only that a cell's K draws are independent Bernoulli(p) (how the labeller draws
them, `physics.cell_noise`) and that all cells share one prior:
  * bounds: the least and the most any prior on the grid can give whose expected count histogram
    lies, in every bin, within the Wilson score interval of the observed share at a z set so that
    the true prior's histogram is inside with probability `confidence` (Bonferroni over the bins;
    Wilson rather than the normal interval stays sound for the near-empty bins of many draws); a
    linear-fractional program over the prior's weights on a grid of p, solved as a linear program
    (Charnes-Cooper);
  * point: the values under the nonparametric maximum-likelihood prior (EM, Laird 1978), one member
    of that set; it drifts as EM runs on, the bounds do not.
The figures for labels of more draws than the data's (K' > K) are extrapolations, and their bounds
say how little the data pin them down.

Pure NumPy and SciPy (host), on the flat arrays of the feasible cells.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linprog
from scipy.stats import norm


def _binomial_pmf(k: np.ndarray, n: np.ndarray, p: np.ndarray) -> np.ndarray:
    """P(k successes of n | p), broadcast, in log space (no overflow for any n); exact at p = 0 and 1."""
    k, n, p = np.broadcast_arrays(np.asarray(k, np.int64), np.asarray(n, np.int64), np.asarray(p, np.float64))
    log_comb = np.vectorize(lambda a, b: math.lgamma(a + 1) - math.lgamma(b + 1) - math.lgamma(a - b + 1),
                            otypes=[np.float64])(n, k)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_p = np.where(k > 0, k * np.log(p), 0.0)
        log_q = np.where(n - k > 0, (n - k) * np.log1p(-p), 0.0)
        pmf = np.exp(log_comb + log_p + log_q)
    return np.where(np.isfinite(pmf), pmf, 0.0)


def count_histogram(probability: np.ndarray, draws: np.ndarray, where: str = "label_ceiling"
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(U, 2) distinct (K, k) pairs and (U,) how many cells have each, from stable fractions and K.

    Raises ValueError (prefixed by `where`) unless probability and draws are one non-empty shape,
    every probability is finite and in [0, 1], every K >= 1, and probability x K is whole.
    """
    probability, draws = np.asarray(probability, np.float64).ravel(), np.asarray(draws).ravel()
    if probability.shape != draws.shape or probability.size == 0:
        raise ValueError(f"{where}: probability {probability.shape} and draws {draws.shape} must be one "
                         "non-empty shape")
    bad = ~np.isfinite(probability) | (probability < 0) | (probability > 1)
    if bad.any():
        cell = int(np.argmax(bad))
        raise ValueError(f"{where}: probability must be finite and in [0, 1], got {probability[cell]} (cell {cell})")
    if not np.issubdtype(draws.dtype, np.integer) or draws.min() < 1:
        raise ValueError(f"{where}: draws must be whole numbers >= 1, got {draws.dtype} values from {draws.min()}")
    draws = draws.astype(np.int64)
    successes = probability * draws
    rounded = np.round(successes)
    if np.any(np.abs(successes - rounded) > 1e-3):
        worst = int(np.argmax(np.abs(successes - rounded)))
        raise ValueError(f"{where}: probability {probability[worst]} is not a fraction of its draws "
                         f"{draws[worst]} (cell {worst}): probability x draws must be whole")
    return np.unique(np.stack([draws, rounded.astype(np.int64)], axis=-1), axis=0, return_counts=True)


def fit_prior(likelihood: np.ndarray, counts: np.ndarray, max_iterations: int = 100_000,
              tolerance: float = 1e-10) -> tuple[np.ndarray, dict]:
    """(G,) prior weights on a grid of p: the NPMLE of p's distribution over the cells, by EM until the
    mean log-likelihood per cell gains less than `tolerance` in an iteration; and {iterations,
    log_likelihood, converged} (converged False: `max_iterations` ran out first).

    likelihood: (U, G) P(count u | grid point g); counts: (U,) cells with each count.
    """
    weight = np.full(likelihood.shape[1], 1.0 / likelihood.shape[1])
    share = counts / counts.sum()
    previous, converged = -np.inf, False
    for iteration in range(1, max_iterations + 1):
        mixture = likelihood @ weight  # (U,)
        value = float(share @ np.log(np.maximum(mixture, 1e-300)))
        if value - previous < tolerance:
            converged = True
            break
        previous = value
        weight = weight * (likelihood.T @ (share / np.maximum(mixture, 1e-300)))
    if not converged:  # the weights are one update past `value`: score them
        value = float(share @ np.log(np.maximum(likelihood @ weight, 1e-300)))
    return weight, {"iterations": iteration, "log_likelihood": value * float(counts.sum()), "converged": converged}


def _ratio_bounds(numerator: np.ndarray, denominator: np.ndarray, a_ub: np.ndarray, b_ub: np.ndarray) -> list[float]:
    """[min, max] of (numerator . w) / (denominator . w) over w >= 0, sum w = 1, a_ub w <= b_ub."""
    grid_points = len(numerator)
    # Charnes-Cooper: y = s w with s = 1 / (denominator . w); variables [y (G), s].
    a_ub_cc = np.hstack([a_ub, -b_ub[:, None]])
    a_eq = np.vstack([np.append(np.ones(grid_points), -1.0), np.append(denominator, 0.0)])
    b_eq = np.array([0.0, 1.0])
    bounds = []
    for sign in (1.0, -1.0):
        result = linprog(sign * np.append(numerator, 0.0), A_ub=a_ub_cc, b_ub=np.zeros(len(b_ub)), A_eq=a_eq,
                         b_eq=b_eq, bounds=(0, None), method="highs")
        if result.status == 2:  # infeasible: no prior's histogram is that close to the observed one
            raise ValueError("label_ceiling: no prior on the grid fits the count histogram at this confidence; "
                             "a higher confidence or a finer grid widens the set")
        if not result.success:
            raise RuntimeError(f"label_ceiling: the bound's linear program failed: {result.message}")
        bounds.append(min(max(sign * float(result.fun), 0.0), 1.0))  # a ratio of shares: [0, 1]
    return bounds


def _scores(tp, fp, fn, tn) -> dict:
    return {"iou": float(tp / max(tp + fp + fn, 1e-12)), "precision": float(tp / max(tp + fp, 1e-12)),
            "recall": float(tp / max(tp + fn, 1e-12)), "false_stable_rate": float(fp / max(fp + tn, 1e-12))}


def split_half(probability: np.ndarray, draws: np.ndarray, threshold: float = 0.5) -> dict:
    """Two labellings measured from one: each cell's K draws split at random into two halves of K // 2.

    Given k stable draws of K, the stable draws in one half are hypergeometric, so the expected
    agreement and stable-class IoU of the two half-labellings (k_half / (K // 2) >= threshold) follow
    from the counts exactly, with no prior: a measured check of `label_ceiling`'s
    `between_labellings` at K' = K // 2, though not an independent one: K-draw counts fix this
    figure exactly, so every prior that fits them agrees with it. Cells with an odd K leave one draw out of both halves.
    Returns {"half_draws", "iou", "agreement", "cells"} (expectations over the random splits).
    """
    pairs, counts = count_histogram(probability, draws, "split_half")
    both_sum = either_sum = agree_sum = 0.0
    halves = sorted({int(k) // 2 for k in pairs[:, 0]})
    if len(halves) != 1 or halves[0] < 1:
        raise ValueError(f"split_half: the cells need one draw count K >= 2 (halves of {halves})")
    half = halves[0]
    for (k_draws, k), count in zip(pairs, counts):
        k_draws, k = int(k_draws), int(k)
        # Odd K: the halves take 2 * half of the K draws; the left-out draw is stable with odds k / K.
        options = [(k_draws, k, 1.0)] if k_draws == 2 * half else [
            (2 * half, k - 1, k / k_draws), (2 * half, k, 1 - k / k_draws)]
        for pool, stable, weight in options:
            if stable < 0 or stable > pool:
                continue
            j = np.arange(max(0, stable - half), min(half, stable) + 1)
            pmf = np.array([math.comb(stable, a) * math.comb(pool - stable, half - a) for a in j], np.float64)
            pmf /= math.comb(pool, half)
            first = j >= threshold * half - 1e-9
            second = (stable - j) >= threshold * half - 1e-9
            both_sum += count * weight * float(pmf @ (first & second))
            either_sum += count * weight * float(pmf @ (first | second))
            agree_sum += count * weight * float(pmf @ (first == second))
    return {"half_draws": half, "iou": both_sum / max(either_sum, 1e-12), "agreement": agree_sum / counts.sum(),
            "cells": int(counts.sum())}


def label_ceiling(probability: np.ndarray, draws: np.ndarray, fresh_draws: tuple[int, ...] = (1, 16, 64, 256),
                  threshold: float = 0.5, confidence: float = 0.95, grid_points: int = 201) -> dict:
    """The oracle's expected scores against labels of K' draws, and two K'-draw labellings' agreement.

    probability: (C,) float, each feasible cell's stable fraction k / K; draws: (C,) int, its K (>= 2).
    The oracle says stable where the true p >= threshold; a label is stable where k / K >= threshold.
    Returns {"fresh": {K': oracle against labels of K' fresh draws: IoU, precision, recall,
    false-stable rate (as `mask_model.finalize_metrics`) under the NPMLE prior, and "iou_bounds",
    "false_stable_rate_bounds" over the priors that fit}, "between_labellings": {K': two independent
    labellings of K' draws each against each other: "iou", "agreement" and their bounds},
    "observed": the oracle against the given labels themselves (NPMLE posterior of each cell),
    "observed_by_count": per (K, k) bin of the labels, its cells and the oracle's expected errors there,
    "ambiguous_fraction": NPMLE prior mass with p in [0.2, 0.8], "fit": EM's iterations and
    log-likelihood, and the inputs' sizes}.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"label_ceiling: confidence must be in (0, 1), got {confidence}")
    pairs, counts = count_histogram(probability, draws)  # checks shapes and ranges
    if pairs[:, 0].min() < 2:  # one draw per cell tells only the mean of p over the cells, not how it spreads
        raise ValueError(f"label_ceiling: draws must be >= 2 on every cell, got {int(pairs[:, 0].min())}")
    probability, draws = np.asarray(probability, np.float64).ravel(), np.asarray(draws).ravel()
    grid = np.linspace(0.0, 1.0, grid_points)
    likelihood = _binomial_pmf(pairs[:, 1, None], pairs[:, 0, None], grid[None])  # (U, G)
    weight, fit = fit_prior(likelihood, counts)
    oracle = (grid >= threshold).astype(np.float64)  # (G,)

    # The priors that fit: every (K, k) bin's expected count within z standard errors of its count,
    # over every bin of every K present (a bin no cell fell in is a constraint too).
    present = np.unique(pairs[:, 0])
    every = np.array([(k, j) for k in present for j in range(int(k) + 1)], np.int64)
    observed_count = {(int(a), int(b)): int(c) for (a, b), c in zip(pairs, counts)}
    bins = np.array([observed_count.get((int(a), int(b)), 0) for a, b in every], np.float64)
    z = float(norm.ppf(1.0 - (1.0 - confidence) / (2 * len(every))))
    cells_with = {int(k): int(counts[pairs[:, 0] == k].sum()) for k in present}
    total = np.array([cells_with[int(k)] for k in every[:, 0]], np.float64)
    expected = total[:, None] * _binomial_pmf(every[:, 1, None], every[:, 0, None], grid[None])  # (bins, G)
    # The Wilson score interval of each bin's share, as counts.
    centre = (bins + z * z / 2) / (total + z * z)
    half_width = z / (total + z * z) * np.sqrt(bins * (total - bins) / total + z * z / 4)
    a_ub = np.vstack([expected, -expected])
    b_ub = np.concatenate([total * (centre + half_width), -total * np.maximum(centre - half_width, 0.0)])

    def stable_label(k_draws: int) -> np.ndarray:  # (G,) P(a K'-draw label says stable | p)
        k = np.arange(k_draws + 1)
        return _binomial_pmf(k[:, None], k_draws, grid[None])[k >= threshold * k_draws - 1e-9].sum(axis=0)

    fresh, between = {}, {}
    for k_draws in fresh_draws:
        q = stable_label(k_draws)
        tp, fp, fn, tn = oracle * q, oracle * (1 - q), (1 - oracle) * q, (1 - oracle) * (1 - q)
        fresh[str(k_draws)] = {**_scores(weight @ tp, weight @ fp, weight @ fn, weight @ tn),
                               "iou_bounds": _ratio_bounds(tp, tp + fp + fn, a_ub, b_ub),
                               "false_stable_rate_bounds": _ratio_bounds(fp, fp + tn, a_ub, b_ub)}
        both, one = q * q, q * (1 - q)
        agreement = _ratio_bounds(1 - 2 * one, np.ones_like(q), a_ub, b_ub)
        between[str(k_draws)] = {"iou": float(weight @ both / max(weight @ (both + 2 * one), 1e-12)),
                                 "agreement": float(1 - 2 * weight @ one),
                                 "iou_bounds": _ratio_bounds(both, both + 2 * one, a_ub, b_ub),
                                 "agreement_bounds": agreement}

    # Against the given labels: each cell's posterior under the NPMLE prior.
    posterior = likelihood * weight
    posterior /= np.maximum(posterior.sum(axis=1, keepdims=True), 1e-300)
    says_stable = posterior @ oracle  # (U,)
    labelled = pairs[:, 1] >= threshold * pairs[:, 0] - 1e-9
    observed = _scores(np.sum(counts * says_stable * labelled), np.sum(counts * says_stable * ~labelled),
                       np.sum(counts * (1 - says_stable) * labelled), np.sum(counts * (1 - says_stable) * ~labelled))
    # Where the oracle's expected errors against these labels fall: per (K, k) bin of the counts.
    errors = counts * np.where(labelled, 1 - says_stable, says_stable)
    by_count = [{"draws": int(a), "stable": int(b), "cells": int(c), "oracle_errors": float(e)}
                for (a, b), c, e in zip(pairs, counts, errors)]
    return {"observed": observed, "observed_by_count": by_count, "fresh": fresh, "between_labellings": between,
            "cells": int(probability.size),
            "draws": sorted(set(draws.tolist())), "threshold": threshold, "confidence": confidence, "z": z,
            "ambiguous_fraction": float(weight[(grid >= 0.2) & (grid <= 0.8)].sum()), "fit": fit}
