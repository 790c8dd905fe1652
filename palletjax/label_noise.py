"""How well any mask can score against labels that are themselves noisy: the label-noise ceiling.

A cell's physics label is the fraction k / K of K noise draws that stayed stable, and the denoised
label is k / K >= 0.5. Even a mask that knew every cell's true probability of stability p and said
"stable" exactly where p >= 0.5 (the oracle) disagrees with such labels wherever p is near 0.5: with
K = 16 a cell at p = 0.55 is labelled unstable 40 % of the time. The oracle's expected score is the
ceiling of every IoU measured against these labels.

The true probabilities are unknown; what is known is the histogram of counts k over the cells. The
distribution of p across cells (the prior) is estimated from it by nonparametric maximum likelihood
(EM over a grid of p values, Laird 1978: the prior that makes the observed counts most likely), and
each cell's posterior P(p >= 0.5 | k, K) then gives the oracle's expected confusion counts. It needs
K >= 2 draws a cell: single draws tell only the mean of p, not how it spreads over the cells. The
estimate rests on one assumption: a cell's K draws are independent Bernoulli(p), which is how the
labeller draws them (`physics.cell_noise`). It says nothing of a model's error beyond the labels.

Pure NumPy (host), on the flat arrays of the feasible cells.
"""

from __future__ import annotations

import math

import numpy as np


def _binomial_pmf(k: np.ndarray, n: np.ndarray, p: np.ndarray) -> np.ndarray:
    """P(k successes of n | p), broadcast; exact for the small n of label draws."""
    k, n, p = np.broadcast_arrays(np.asarray(k, np.int64), np.asarray(n, np.int64), np.asarray(p, np.float64))
    comb = np.vectorize(math.comb, otypes=[np.float64])(n, k)
    with np.errstate(divide="ignore", invalid="ignore"):
        pmf = comb * np.where(k > 0, p, 1.0) ** k * np.where(n - k > 0, 1.0 - p, 1.0) ** (n - k)
    return np.where((p == 0.0) & (k > 0) | (p == 1.0) & (k < n), 0.0, pmf)


def fit_prior(successes: np.ndarray, draws: np.ndarray, grid_points: int = 201, iterations: int = 3000):
    """(G,) grid of p in [0, 1] and (G,) prior weights: the NPMLE of p's distribution over the cells.

    successes, draws: (C,) int, each cell's stable draws k and its draw count K (K may vary by cell).
    """
    pairs, counts = np.unique(np.stack([draws, successes], axis=-1), axis=0, return_counts=True)
    grid = np.linspace(0.0, 1.0, grid_points)
    likelihood = _binomial_pmf(pairs[:, 1, None], pairs[:, 0, None], grid[None])  # (U, G)
    weight = np.full(grid_points, 1.0 / grid_points)
    for _ in range(iterations):
        posterior = likelihood * weight
        posterior /= posterior.sum(axis=1, keepdims=True)
        weight = (counts[:, None] * posterior).sum(axis=0) / counts.sum()
    return grid, weight


def _scores(tp: float, fp: float, fn: float, tn: float) -> dict:
    return {"iou": tp / max(tp + fp + fn, 1e-12), "precision": tp / max(tp + fp, 1e-12),
            "recall": tp / max(tp + fn, 1e-12), "false_stable_rate": fp / max(fp + tn, 1e-12)}


def label_ceiling(probability: np.ndarray, draws: np.ndarray, fresh_draws: tuple[int, ...] = (1, 16, 64, 256),
                  threshold: float = 0.5, grid_points: int = 201, iterations: int = 3000) -> dict:
    """The oracle's expected scores against these labels and against fresh ones of K' draws.

    probability: (C,) float, each feasible cell's stable fraction k / K; draws: (C,) int, its K.
    The oracle says stable where the true p >= threshold; a label is stable where k / K >= threshold.
    Returns {"observed": scores against the given labels, "fresh": {K': scores against labels of K'
    new draws}, "between_labellings": {K': IoU and cell agreement of two independent labellings of K'
    draws each}, "ambiguous_fraction": prior mass with p in [0.2, 0.8]}; scores are IoU, precision,
    recall and false-stable rate of the stable class, as `mask_model.finalize_metrics` defines them.
    """
    probability, draws = np.asarray(probability, np.float64).ravel(), np.asarray(draws).ravel()
    if probability.shape != draws.shape or probability.size == 0:
        raise ValueError(f"label_ceiling: probability {probability.shape} and draws {draws.shape} must be one "
                         "non-empty shape")
    if np.any(draws < 2) or np.any((probability < 0) | (probability > 1)):
        # One draw per cell tells only the mean of p over the cells, not how p is spread: no ceiling.
        raise ValueError(f"label_ceiling: draws must be >= 2 on every cell (got {int(draws.min())}) and "
                         "probability in [0, 1]")
    successes = np.round(probability * draws).astype(np.int64)
    grid, weight = fit_prior(successes, draws, grid_points, iterations)
    oracle = grid >= threshold  # (G,)
    pairs, counts = np.unique(np.stack([draws, successes], axis=-1), axis=0, return_counts=True)
    posterior = _binomial_pmf(pairs[:, 1, None], pairs[:, 0, None], grid[None]) * weight
    posterior /= posterior.sum(axis=1, keepdims=True)  # (U, G): p given a cell's (K, k)
    says_stable = posterior @ oracle  # (U,) P(p >= threshold | k, K)
    labelled = pairs[:, 1] >= threshold * pairs[:, 0] - 1e-9
    observed = _scores(
        tp=float(np.sum(counts * says_stable * labelled)), fp=float(np.sum(counts * says_stable * ~labelled)),
        fn=float(np.sum(counts * (1 - says_stable) * labelled)), tn=float(np.sum(counts * (1 - says_stable) * ~labelled)))
    total = probability.size * weight  # (G,) expected cells at each p
    fresh = {}
    for k_draws in fresh_draws:
        k = np.arange(k_draws + 1)
        # P(a fresh K'-draw label says stable | p), (G,)
        stable_label = _binomial_pmf(k[:, None], k_draws, grid[None])[k >= threshold * k_draws - 1e-9].sum(axis=0)
        fresh[str(k_draws)] = _scores(
            tp=float(np.sum(total * oracle * stable_label)), fp=float(np.sum(total * oracle * (1 - stable_label))),
            fn=float(np.sum(total * ~oracle * stable_label)), tn=float(np.sum(total * ~oracle * (1 - stable_label))))
    # Two independent labellings of K' draws each, against each other (no oracle): what a second,
    # fresh labelling of the same cells should measure.
    between = {}
    for k_draws in fresh_draws:
        k = np.arange(k_draws + 1)
        q = _binomial_pmf(k[:, None], k_draws, grid[None])[k >= threshold * k_draws - 1e-9].sum(axis=0)
        both, one = float(np.sum(total * q * q)), float(np.sum(total * q * (1 - q)))
        between[str(k_draws)] = {"iou": both / max(both + 2 * one, 1e-12),
                                 "agreement": 1.0 - 2 * one / max(float(total.sum()), 1e-12)}
    return {"observed": observed, "fresh": fresh, "between_labellings": between, "cells": int(probability.size),
            "draws": sorted(set(draws.tolist())), "threshold": threshold,
            "ambiguous_fraction": float(weight[(grid >= 0.2) & (grid <= 0.8)].sum())}
