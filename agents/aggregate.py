"""Scores aggregated over seeds with interval estimates, in numpy: the IQM with stratified bootstrap
confidence intervals as rliable computes them (Agarwal et al., NeurIPS 2021), and a band over seeds
for learning curves.

A score is one run's test mean in one task (here a traffic mode). The IQM (interquartile mean) is
the mean of the middle half of all (run, task) scores: with n scores, floor(n/4) are cut from each
end, as `scipy.stats.trim_mean(x, 0.25)` does and rliable uses. Its interval is the percentile
interval of the IQM over bootstrap replicates that resample the runs with replacement within each
task (stratified), so that every replicate keeps each task's number of runs.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

# Student t quantiles t_{0.975, df} for df = 1..30; above 30, the normal 1.96 (within 2% of t).
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)


def iqm(scores, axis: int | None = None) -> np.ndarray | float:
    """Interquartile mean: the mean of the scores left after cutting floor(n/4) from each end (of `axis`)."""
    x = np.asarray(scores, dtype=float)
    if axis is None:
        x, axis = x.reshape(-1), 0
    n = x.shape[axis]
    if n == 0:
        raise ValueError("the IQM of no scores is undefined")
    cut = int(0.25 * n)
    return np.sort(x, axis=axis).take(range(cut, n - cut), axis=axis).mean(axis=axis)


def bootstrap_iqms(scores_by_task: Sequence[Sequence[float]], reps: int = 2000, seed: int = 0) -> np.ndarray:
    """IQMs of `reps` stratified bootstrap replicates: each task's runs resampled with replacement."""
    rng = np.random.default_rng(seed)
    tasks = [np.asarray(t, dtype=float) for t in scores_by_task if len(t)]
    if not tasks:
        raise ValueError("no scores to bootstrap")
    replicates = np.concatenate([t[rng.integers(len(t), size=(reps, len(t)))] for t in tasks], axis=1)
    return iqm(replicates, axis=1)


def iqm_ci(scores_by_task: Sequence[Sequence[float]], level: float = 0.95, reps: int = 2000,
           seed: int = 0) -> tuple[float, float, float]:
    """(IQM of all scores, lower, upper): the percentile interval of the stratified bootstrap at `level`."""
    point = float(iqm(np.concatenate([np.asarray(t, dtype=float) for t in scores_by_task])))
    lo, hi = np.quantile(bootstrap_iqms(scores_by_task, reps, seed), [(1 - level) / 2, (1 + level) / 2])
    return point, float(lo), float(hi)


def mean_band(curves) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, lower, upper) over seeds of curves shaped (seeds, points): the mean ± the Student t 95%
    half-width, t_{0.975, n-1}·sd/√n. With one seed there is no interval: lower = upper = mean."""
    y = np.asarray(curves, dtype=float)
    mean = y.mean(axis=0)
    n = y.shape[0]
    if n < 2:
        return mean, mean.copy(), mean.copy()
    t = _T975[n - 2] if n - 1 <= len(_T975) else 1.96
    half = t * y.std(axis=0, ddof=1) / np.sqrt(n)
    return mean, mean - half, mean + half


def paired_difference(scores, reference, level: float = 0.95, reps: int = 10_000,
                      seed: int = 0) -> tuple[float, float, float]:
    """(mean, lower, upper) of the per-episode differences scores − reference, taken on the same episodes,
    with the percentile interval of a bootstrap that resamples the episodes."""
    diff = np.asarray(scores, dtype=float) - np.asarray(reference, dtype=float)
    if diff.size == 0:
        raise ValueError("no paired episodes")
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(diff.size, size=(reps, diff.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(diff.mean()), float(lo), float(hi)
