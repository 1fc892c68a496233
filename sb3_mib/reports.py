"""A grid's figures, from its run results: learning curves and the return against the noise level.

Each composes the three rooms below it: :mod:`sb3_mib.scores` reads the curves out of the results,
:mod:`sb3_mib.statistics` gives their mean and 95% band across seeds, :mod:`sb3_mib.plots` draws them. The tables
compose the same way (``tables.paper_table(scores.final_summary(results), methods)``), as ``benchmarks/learning.py``
writes them.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_mib.plots import plot
from sb3_mib.scores import learning_curves, noise_sweep_curves
from sb3_mib.statistics import Curve, curve_bands
from sb3_mib.tables import method_label
from sb3_mib.zoo_runs import env_folder_name

if TYPE_CHECKING:
    from sb3_mib.grid import ZeroShot


def _figure(folder: str | Path, prefix: str, task: str) -> Path:
    return Path(folder) / f"{prefix}_{env_folder_name(task).removeprefix('sb3_mib-')}.png"


def _title(task: str, label: str, what: str) -> str:
    return f"{task.removeprefix('sb3_mib/')} ({f'{label}, ' if label else ''}{what})"


def _labelled(by_method: dict[str, list[Curve]], methods: Sequence[str]) -> dict[str, list[Curve]]:
    return {method_label(m): by_method[m] for m in methods if m in by_method}


def plot_curves(
    results: Sequence[dict[str, Any]],
    methods: Sequence[str],
    folder: str | Path,
    prefix: str,
    label: str = "",
    random_returns: dict[str, list[float]] | None = None,
) -> list[Path]:
    """One PNG per task: each method's mean evaluation return and 95% bootstrap band across seeds, x in env steps.

    :param results: run results
    :param methods: the methods to draw, in order
    :param folder: where the PNGs go
    :param prefix: the files' name prefix
    :param label: added to each title (the profile)
    :param random_returns: task -> a random policy's returns, drawn as a dashed line at their mean
    :return: the files written (``folder / f"{prefix}_{task}.png"``)
    """
    written = []
    for task, by_method in learning_curves(results).items():
        bands = curve_bands({"return": _labelled(by_method, methods)})
        episodes = next(len(r["returns"][0]) for r in results if r["spec"]["task"] == task)
        random = (random_returns or {}).get(task)
        references = {"random policy": float(np.mean(random))} if random else None
        output = _figure(folder, prefix, task)
        plot(bands, _title(task, label, f"{episodes} eval episodes"), output, references=references)
        written.append(output)
    return written


def plot_robustness(
    results: Sequence[dict[str, Any]], methods: Sequence[str], folder: str | Path, zero_shot: ZeroShot, label: str = ""
) -> list[Path]:
    """One PNG per task: return against the white-noise level (0 = clean) per method with 95% bands across seeds,
    and beside it the relative return (each seed's perturbed over its clean score).

    :param results: run results, evaluated zero-shot with ``zero_shot``
    :param methods: the methods to draw, in order
    :param folder: where the PNGs go
    :param zero_shot: the zero-shot settings (their noise levels and episodes)
    :param label: added to each title (the profile)
    :return: the files written (``folder / f"robustness_{task}.png"``)
    """
    written = []
    for task, panels in noise_sweep_curves(results, methods, zero_shot.noise_stds).items():
        bands = curve_bands({panel: _labelled(by_method, methods) for panel, by_method in panels.items()})
        output = _figure(folder, "robustness", task)
        title = _title(task, label, f"{zero_shot.episodes} episodes, zero-shot")
        ylabels = {"relative return (perturbed / clean)": "ratio"}
        plot(bands, title, output, xlabel="proprio white-noise std", ylabels=ylabels, markers=True)
        written.append(output)
    return written
