"""Statistics of scores, numpy only: mean and standard error, the IQM with a stratified-bootstrap CI, relative
returns, and the mean and 95% band of learning curves.

As in rliable (Agarwal et al. 2021, ``rliable/metrics.py``), the estimators are functions of a score array, one
score per run (``(runs,)``) or per run and task (``(runs, tasks)``); they are computed here with numpy the way
rliable does, to avoid its heavy dependencies. :func:`summarize` gives every report's statistics dict, one schema
(:data:`Estimate`) for the tables, the grid's JSON and ``python -m sb3_mib.evaluate``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

Estimate = dict[str, Any]
"""What :func:`summarize` gives: ``values`` (every run's score, as given, rows of a matrix), ``n`` (the runs whose
scores are all finite: the ones the statistics cover), ``mean``, ``se`` (standard error across those runs; NaN for
fewer than two), ``iqm`` and ``ci`` (the IQM's percentile-bootstrap interval, ``[low, high]``)."""

Curve = tuple[np.ndarray, np.ndarray]
"""One run's curve: x (increasing) and y."""

Band = dict[str, Any]
"""What :func:`mean_and_ci` gives: the ``x`` grid, the ``mean`` curve, its band ``low`` and ``high`` (arrays) and
``n_runs``."""


def interquartile_mean(scores: np.ndarray) -> float:
    """Mean of the middle 50% of all scores (``scipy.stats.trim_mean(scores, 0.25)``, rliable's IQM).

    :param scores: any shape; all values are pooled.
    """
    values = np.sort(np.asarray(scores, dtype=np.float64).reshape(-1))
    cut = int(0.25 * len(values))
    return float(values[cut : len(values) - cut].mean())


def stratified_bootstrap_ci(
    scores: np.ndarray,
    statistic: Callable[[np.ndarray], float] = interquartile_mean,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of ``statistic``, resampling runs within each task (rliable's method).

    :param scores: ``(n_runs,)`` or ``(n_runs, n_tasks)`` scores, one per run (a run's mean return).
    :param statistic: maps a resampled score matrix to a number (default: the IQM).
    :param reps: bootstrap resamples.
    :param confidence: coverage of the interval.
    :param seed: seed of the resampling.
    :return: (lower, upper).
    """
    matrix = np.asarray(scores, dtype=np.float64)
    matrix = matrix.reshape(len(matrix), -1)
    n_runs, n_tasks = matrix.shape
    rng = np.random.default_rng(seed)
    # Each task (column) resamples its own runs: the "stratified" bootstrap.
    rows = rng.integers(0, n_runs, size=(reps, n_runs, n_tasks))
    estimates = np.array([statistic(np.take_along_axis(matrix, rows[i], axis=0)) for i in range(reps)])
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(estimates, [alpha, 1.0 - alpha])
    return float(low), float(high)


def standard_error(values: Sequence[float] | np.ndarray) -> float:
    """Standard error of the mean across runs (sample standard deviation over the square root of their number).

    :param values: one value per run.
    :return: NaN for fewer than two values.
    """
    array = np.asarray(values, dtype=np.float64)
    return float(array.std(ddof=1) / math.sqrt(len(array))) if len(array) > 1 else math.nan


def summarize(scores: Sequence[float] | Sequence[Sequence[float]] | np.ndarray, reps: int = 2000, seed: int = 0) -> Estimate:
    """The statistics of one method's scores across runs (:data:`Estimate`).

    A run with a score that is not finite (a relative return whose clean score is not positive) is left out of the
    statistics and kept in ``values``, so that a report can say over how many runs a cell is.

    :param scores: ``(runs,)``, one score per run (a seed's mean return), or ``(runs, tasks)``: then the mean and
        the IQM pool every task's scores, the standard error is across the runs' means over tasks, and the interval
        resamples runs within each task.
    :param reps: bootstrap resamples for the IQM interval.
    :param seed: seed of the bootstrap.
    """
    matrix = np.asarray(scores, dtype=np.float64)
    values = matrix.tolist()
    matrix = matrix.reshape(len(matrix), -1)
    finite = matrix[np.isfinite(matrix).all(axis=1)]
    estimate: Estimate = {"values": values, "n": len(finite)}
    if len(finite) == 0:
        return {**estimate, "mean": math.nan, "se": math.nan, "iqm": math.nan, "ci": [math.nan, math.nan]}
    return {
        **estimate,
        "mean": float(finite.reshape(-1).mean()),
        "se": standard_error(finite.mean(axis=1)),
        "iqm": interquartile_mean(finite),
        "ci": list(stratified_bootstrap_ci(finite, reps=reps, seed=seed)),
    }


def relative_returns(perturbed: Sequence[float], clean: Sequence[float]) -> list[float]:
    """Each seed's perturbed score over its clean score (NaN where the clean score is not positive).

    Both come from the same zero-shot episodes, so the ratio isolates what the perturbation costs; it is what
    "more robust" means when methods differ in clean return.

    :param perturbed: each seed's score under the perturbation.
    :param clean: the same seeds' clean scores, in the same order.
    """
    return [p / c if c > 0 else math.nan for p, c in zip(perturbed, clean, strict=True)]


def mean_and_ci(curves: Sequence[Curve], reps: int = 1000, seed: int = 0, points: int = 200) -> Band:
    """Mean across runs and its 95% percentile-bootstrap band, on a grid common to all runs.

    :param curves: (x, y) of each run; x increasing.
    :param reps: bootstrap resamples of the runs.
    :param seed: bootstrap seed.
    :param points: at most this many grid points.
    :return: ``x``, ``mean``, ``low``, ``high`` arrays and ``n_runs``.
    :raises ValueError: when the runs share no x range.
    """
    start = max(float(x[0]) for x, _ in curves)
    stop = min(float(x[-1]) for x, _ in curves)
    if stop < start:
        raise ValueError(f"the runs share no step range (one ends at {stop:g} before another starts at {start:g})")
    grid = np.unique(np.concatenate([x[(x >= start) & (x <= stop)] for x, _ in curves]))
    if len(grid) > points:
        grid = np.linspace(start, stop, points)
    values = np.stack([np.interp(grid, x, y) for x, y in curves])  # (runs, points)
    mean = values.mean(axis=0)
    if len(values) == 1:
        return {"x": grid, "mean": mean, "low": mean, "high": mean, "n_runs": 1}
    rng = np.random.default_rng(seed)
    resampled = values[rng.integers(0, len(values), size=(reps, len(values)))].mean(axis=1)  # (reps, points)
    low, high = np.quantile(resampled, [0.025, 0.975], axis=0)
    return {"x": grid, "mean": mean, "low": low, "high": high, "n_runs": len(values)}


def curve_bands(panels: dict[str, dict[str, list[Curve]]], reps: int = 1000) -> dict[str, dict[str, Band]]:
    """:func:`mean_and_ci` of every method's runs in every panel: what :func:`sb3_mib.experiments.figures.plot` draws.

    :param panels: panel -> method label -> each run's curve.
    :param reps: bootstrap resamples of the runs.
    :return: panel -> method label -> band.
    """
    return {
        panel: {label: mean_and_ci(curves, reps=reps) for label, curves in by_label.items()}
        for panel, by_label in panels.items()
    }
