"""Markdown tables of estimates: the paper's table, IQM tables, the robustness tables (the paper's Tables 2 and 3)
and the evaluation command's table.

As in rliable, the tables receive estimates (:data:`~sb3_mib.experiments.statistics.Estimate`, from
:mod:`~sb3_mib.experiments.scores` or :func:`~sb3_mib.experiments.statistics.summarize`) and compute nothing:
each cell is written by :func:`mean_se_cell` or :func:`iqm_cell`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from sb3_mib.experiments.conditions import CLEAN, condition_label
from sb3_mib.experiments.statistics import Estimate


def format_number(value: float) -> str:
    """A return as the paper's tables write it: an integer from 100 up, one decimal below (short runs' returns).

    :param value: the number.
    """
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.1f}"


def format_ratio(value: float) -> str:
    """A relative return, to two decimals.

    :param value: the ratio.
    """
    return f"{value:.2f}"


def method_label(method: str) -> str:
    """A method's name in the tables and legends (``mib`` -> ``MIB``); any other name as it is.

    :param method: a name of :data:`sb3_mib.registry.METHODS`, or a label already.
    """
    from sb3_mib.registry import METHODS

    return METHODS[method].label if method in METHODS else method


def _seeds_note(estimate: Estimate, text: str) -> str:
    # A cell over fewer runs than were given (some ratios undefined) says so.
    missing = len(estimate["values"]) - estimate["n"]
    return f"{text} ({estimate['n']} of {len(estimate['values'])} seeds)" if missing else text


def mean_se_cell(estimate: Estimate, ratio: bool = False, missing_se: str | None = None) -> str:
    """``mean ± s.e.``; ``-`` when no run has a value; ``(n of N seeds)`` when some have none.

    :param estimate: the statistics of the cell
    :param ratio: write relative returns (two decimals) instead of returns
    :param missing_se: what stands for a missing s.e. (a single run); None writes the mean alone
    """
    number = format_ratio if ratio else format_number
    if math.isnan(estimate["mean"]):
        return "-"
    if math.isnan(estimate["se"]):
        text = number(estimate["mean"]) if missing_se is None else f"{number(estimate['mean'])} ± {missing_se}"
    else:
        text = f"{number(estimate['mean'])} ± {number(estimate['se'])}"
    return _seeds_note(estimate, text)


def iqm_cell(estimate: Estimate, ratio: bool = False) -> str:
    """``IQM [low, high]`` (the 95% interval); ``-`` when no run has a value; ``(n of N seeds)`` when some have none.

    :param estimate: the statistics of the cell
    :param ratio: write relative returns (two decimals) instead of returns
    """
    number = format_ratio if ratio else format_number
    if math.isnan(estimate["mean"]):
        return "-"
    low, high = estimate["ci"]
    return _seeds_note(estimate, f"{number(estimate['iqm'])} [{number(low)}, {number(high)}]")


def markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A Markdown table.

    :param header: the column headings
    :param rows: the cells, row by row
    """
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join([*lines, *("| " + " | ".join(row) + " |" for row in rows)])


def _task(task: str) -> str:
    return task.removeprefix("sb3_mib/")


def paper_table(
    summary: dict[str, dict[str, Estimate]], methods: Sequence[str], random: dict[str, Estimate] | None = None
) -> str:
    """The paper's table: one row per task, one column per method, final return as mean ± s.e. across seeds.

    :param summary: task -> method -> estimate (:func:`sb3_mib.experiments.scores.final_summary`)
    :param methods: column order
    :param random: task -> the estimate of a random policy's episode returns (an extra column)
    """
    header = ["task", *(method_label(m) for m in methods)] + (["random policy"] if random else [])
    rows = []
    for task, by_method in summary.items():
        row = [_task(task)] + [mean_se_cell(by_method[m]) if m in by_method else "-" for m in methods]
        if random:
            row.append(mean_se_cell(random[task]) if task in random else "-")
        rows.append(row)
    return markdown(header, rows)


def iqm_table(
    summary: dict[str, dict[str, Estimate]], methods: Sequence[str], all_tasks: dict[str, Estimate] | None = None
) -> str:
    """IQM of the final scores with a 95% stratified-bootstrap CI, per task and over all tasks (rliable's method).

    :param summary: task -> method -> estimate (:func:`sb3_mib.experiments.scores.final_summary`)
    :param methods: column order
    :param all_tasks: method -> the estimate over every task (:func:`sb3_mib.experiments.scores.all_tasks_summary`); its row is
        written for a grid of several tasks, ``-`` for a method it lacks
    """
    rows = [
        [_task(task)] + [iqm_cell(by_method[m]) if m in by_method else "-" for m in methods]
        for task, by_method in summary.items()
    ]
    if len(summary) > 1:
        rows.append(["all tasks"] + [iqm_cell(all_tasks[m]) if all_tasks and m in all_tasks else "-" for m in methods])
    return markdown(["task", *(method_label(m) for m in methods)], rows)


def robustness_table(summary: dict[str, dict[str, dict[str, Estimate]]], conditions: Sequence[str]) -> str:
    """Two Markdown tables of :func:`sb3_mib.experiments.scores.robustness_summary`, one row per task and method: mean ± s.e.
    across seeds of each condition and of each perturbed condition's relative return (perturbed / clean, the seeds'
    ratios), then the same columns as IQMs with their 95% stratified-bootstrap CIs. A ratio a seed lacks (clean
    score not positive) is left out, and the cell says over how many seeds it is.

    :param summary: task -> method -> condition -> estimate (with ``relative`` for each perturbed condition)
    :param conditions: condition names, :data:`sb3_mib.experiments.conditions.CLEAN` first
    """
    perturbed = [c for c in conditions if c != CLEAN]
    header = [
        "task",
        "method",
        *(condition_label(c) for c in conditions),
        *(f"relative, {condition_label(c)}" for c in perturbed),
    ]

    def rows(cell: Callable[..., str]) -> list[list[str]]:
        return [
            [_task(task), method_label(method)]
            + [cell(cells[c]) for c in conditions]
            + [cell(cells[c]["relative"], ratio=True) for c in perturbed]
            for task, by_method in summary.items()
            for method, cells in by_method.items()
        ]

    means, iqms = markdown(header, rows(mean_se_cell)), markdown(header, rows(iqm_cell))
    return f"{means}\n\nIQM across seeds, with its 95% stratified-bootstrap confidence interval:\n\n{iqms}"


def improvement_cell(estimate: Estimate) -> str:
    """``P [low, high]``: a probability of improvement and its 95% interval, to two decimals; ``-`` without runs.

    :param estimate: :func:`sb3_mib.experiments.statistics.improvement`'s ``p`` and ``ci``
    """
    if math.isnan(estimate["p"]):
        return "-"
    low, high = estimate["ci"]
    return f"{estimate['p']:.2f} [{low:.2f}, {high:.2f}]"


def improvement_table(summary: dict[str, dict[str, dict[str, Estimate]]], reference: str, scores: Sequence[str]) -> str:
    """P(reference > X) for each other method X: one row per task and method, one column per score.

    :param summary: :func:`sb3_mib.experiments.scores.improvement_summary`
    :param reference: the method compared with the others (its label heads the table)
    :param scores: ``"final"`` and the perturbed conditions, in column order
    """
    ours = method_label(reference)
    header = ["task", "X", *(f"P({ours} > X), {'final return' if s == 'final' else 'relative, ' + condition_label(s)}"
                             for s in scores)]  # fmt: skip
    rows = [
        [_task(task), method_label(method), *(improvement_cell(cells[s]) if s in cells else "-" for s in scores)]
        for task, by_method in summary.items()
        for method, cells in by_method.items()
    ]
    return markdown(header, rows)


def headline_table(
    finals: dict[str, dict[str, Estimate]],
    robustness: dict[str, dict[str, dict[str, Estimate]]],
    improvements: dict[str, dict[str, dict[str, Estimate]]],
    reference: str,
    methods: Sequence[str],
    conditions: Sequence[str],
) -> str:
    """The grid's result in one table: per task and method, the seeds, the final return's IQM [95% CI] and, for each
    perturbed condition, the relative return's IQM [95% CI]; beside each, P(reference > the method) with its interval
    (``-`` on the reference's own row).

    :param finals: :func:`sb3_mib.experiments.scores.final_summary`
    :param robustness: :func:`sb3_mib.experiments.scores.robustness_summary` ({} without zero-shot results)
    :param improvements: :func:`sb3_mib.experiments.scores.improvement_summary`
    :param reference: the method the others are compared with
    :param methods: row order
    :param conditions: the perturbed conditions to show, in column order
    """
    ours = method_label(reference)
    header = ["task", "method", "seeds", "final return, IQM", f"P({ours} > X), final"]
    for condition in conditions:
        header += [f"relative, {condition_label(condition)}, IQM", f"P({ours} > X), relative, {condition_label(condition)}"]
    rows = []
    for task, by_method in finals.items():
        for method in methods:
            if method not in by_method:
                continue
            p = improvements.get(task, {}).get(method, {})
            row = [_task(task), method_label(method), str(by_method[method]["n"]), iqm_cell(by_method[method])]
            row.append(improvement_cell(p["final"]) if "final" in p else "-")
            for condition in conditions:
                cell = robustness.get(task, {}).get(method, {}).get(condition)
                row.append(iqm_cell(cell["relative"], ratio=True) if cell else "-")
                row.append(improvement_cell(p[condition]) if condition in p else "-")
            rows.append(row)
    return markdown(header, rows)


def seed_table(per_seed: dict[str, dict[str, dict[str, dict[int, float]]]], methods: Sequence[str]) -> str:
    """Every seed's number: one row per task, method and score, one column per seed (the data, no estimate).

    :param per_seed: :func:`sb3_mib.experiments.scores.seed_scores` (task -> method -> score -> seed -> value); a
        score whose name starts with ``relative`` is written as a ratio
    :param methods: row order
    """
    seeds = sorted({seed for by_method in per_seed.values() for by_score in by_method.values()
                    for values in by_score.values() for seed in values})  # fmt: skip
    rows = []
    for task, by_method in per_seed.items():
        for method in methods:
            for score, values in by_method.get(method, {}).items():
                relative, condition = score.startswith("relative, "), score.removeprefix("relative, ")
                number = format_ratio if relative else format_number
                label = score if score == "final" else ("relative, " if relative else "") + condition_label(condition)
                cells = [number(values[seed]) if seed in values else "-" for seed in seeds]
                rows.append([_task(task), method_label(method), label, *cells])
    return markdown(["task", "method", "score", *(f"seed {seed}" for seed in seeds)], rows)


def evaluation_table(summary: dict[str, dict[str, Estimate]], conditions: Sequence[str]) -> str:
    """The evaluation command's table: per method, mean ± s.e. across seeds and the IQM [95% CI] of each condition.

    A method with one seed has ``± -`` for its s.e.

    :param summary: method -> condition -> estimate
    :param conditions: condition names, in column order
    """
    header = ["method", "seeds"]
    for name in conditions:
        header += [f"{name} (mean ± s.e.)", f"{name} IQM [95% CI]"]
    rows = []
    for method, by_condition in summary.items():
        row = [method, str(max(estimate["n"] for estimate in by_condition.values()))]
        for name in conditions:
            estimate = by_condition.get(name)
            row += ["-", "-"] if estimate is None else [mean_se_cell(estimate, missing_se="-"), iqm_cell(estimate)]
        rows.append(row)
    return markdown(header, rows)
