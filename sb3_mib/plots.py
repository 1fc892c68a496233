"""Learning curves from rl-zoo3 runs: ``python -m sb3_mib.plots``.

Mean across seeds with a 95% bootstrap confidence band, x in ENVIRONMENT steps (agent steps x the run's
action repeat, the paper's unit), one line per method, saved as a PNG. The data come from each run
folder (``<log folder>/<algo>/<env>_<id>``): the zoo's ``evaluations.npz`` (``--source eval``, the mean
return of each periodic evaluation), the training episodes' ``*.monitor.csv`` (``--source monitor``), or
:class:`~sb3_mib.callbacks.RobustnessEvalCallback`'s ``robustness_evaluations.npz`` (``--source
robustness``: one panel per condition). Runs are interpolated onto a common grid over the steps all of
them reached. Example::

    python -m sb3_mib.plots --env sb3_mib/HurdleWalkerWalk-v0 -f logs --algo mib_sac sac -o curves.png
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_mib.evaluate import check_env_id, env_folder_name, read_run_config

SOURCES = ("auto", "eval", "monitor", "robustness")


def default_action_repeat(env_id: str) -> int:
    """The task's default action repeat (the paper's), or 1 for an env that is not one of sb3-mib's.

    :param env_id: a registered env id.
    """
    import gymnasium as gym

    task = gym.spec(env_id).kwargs.get("task")
    if not env_id.startswith("sb3_mib/") or task is None:
        return 1
    from sb3_mib.envs.egocentric import TASKS

    return TASKS[task].action_repeat


def run_folders(log_folder: Path, algo: str, env_id: str) -> list[Path]:
    """rl-zoo3 run folders of ``algo`` on ``env_id``, by run id.

    :raises FileNotFoundError: when there is none.
    """
    prefix = f"{env_folder_name(env_id)}_"
    folders = [d for d in (log_folder / algo).glob(f"{prefix}*") if d.is_dir() and d.name[len(prefix) :].isdigit()]
    if not folders:
        raise FileNotFoundError(f"no {algo} run for {env_id} in {str(log_folder / algo)!r} (expected {prefix}<id>/ folders)")
    return sorted(folders, key=lambda d: int(d.name[len(prefix) :]))


def read_monitor_files(run_dir: Path) -> np.ndarray:
    """The finished training episodes of a run's ``*.monitor.csv`` files (SB3's Monitor), in wall-time order.

    Read with the csv module (SB3's ``load_results`` needs pandas, which is not a dependency here).

    :param run_dir: a folder with ``*.monitor.csv`` files (one per training env).
    :return: float array ``(episodes, 3)`` of (return, length in agent steps, wall time).
    :raises FileNotFoundError: when there is no monitor file or no finished episode.
    """
    files = sorted(run_dir.glob("*monitor.csv"))
    if not files:
        raise FileNotFoundError(f"no *.monitor.csv in {str(run_dir)!r}")
    rows = []
    for path in files:
        with path.open() as f:
            f.readline()  # the JSON header line: {"t_start": ..., "env_id": ...}
            rows += [(float(row["r"]), float(row["l"]), float(row["t"])) for row in csv.DictReader(f)]
    if not rows:
        raise FileNotFoundError(f"the monitor files in {str(run_dir)!r} hold no finished episode yet")
    episodes = np.asarray(rows, dtype=np.float64)
    return episodes[np.argsort(episodes[:, 2], kind="stable")]


def load_curves(run_dir: Path, source: str, smooth: int = 1) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """One run's curve(s) in AGENT steps: panel name -> (steps, mean return).

    :param run_dir: an rl-zoo3 run folder.
    :param source: ``"eval"``, ``"monitor"`` or ``"robustness"``.
    :param smooth: for ``"monitor"``, moving-average window in episodes.
    :raises FileNotFoundError: when the run has no such log.
    """
    if source == "eval":
        path = run_dir / "evaluations.npz"
        if not path.is_file():
            raise FileNotFoundError(f"{str(path)!r} not found (train with --eval-freq > 0, or use --source monitor)")
        data = np.load(path)
        return {"return": (data["timesteps"].astype(np.float64), data["results"].mean(axis=1))}
    if source == "robustness":
        path = run_dir / "robustness_evaluations.npz"
        if not path.is_file():
            raise FileNotFoundError(f"{str(path)!r} not found (train with sb3_mib.callbacks.RobustnessEvalCallback)")
        data = np.load(path)
        steps = data["timesteps"].astype(np.float64)
        return {
            key.removeprefix("results_"): (steps, data[key].mean(axis=1)) for key in data.files if key.startswith("results_")
        }
    episodes = read_monitor_files(run_dir)
    steps = np.cumsum(episodes[:, 1])
    returns = episodes[:, 0]
    if smooth > 1:
        kernel = np.ones(min(smooth, len(returns))) / min(smooth, len(returns))
        returns = np.convolve(returns, kernel, mode="valid")
        steps = steps[len(steps) - len(returns) :]
    return {"return": (steps, returns)}


def mean_and_ci(curves: Sequence[tuple[np.ndarray, np.ndarray]], reps: int = 1000, seed: int = 0, points: int = 200) -> dict:
    """Mean across runs and its 95% percentile-bootstrap band, on a grid common to all runs.

    :param curves: (x, y) of each run; x increasing.
    :param reps: bootstrap resamples of the runs.
    :param seed: bootstrap seed.
    :param points: at most this many grid points.
    :return: ``x``, ``mean``, ``low``, ``high`` arrays and ``n_runs``.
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


def collect(
    runs: dict[str, list[Path]], env_id: str, source: str = "auto", smooth: int = 1, action_repeat: int | None = None
) -> tuple[str, dict[str, dict[str, list[tuple[np.ndarray, np.ndarray]]]]]:
    """Every run's curves in ENVIRONMENT steps: panel -> method -> [(x, y) per run].

    :param runs: method label -> run folders (its seeds).
    :param env_id: the env id.
    :param source: see :data:`SOURCES`; ``"auto"`` is ``"eval"`` when every run has ``evaluations.npz``, else ``"monitor"``.
    :param smooth: moving-average window for monitor curves.
    :param action_repeat: override of the runs' action repeat (agent steps -> env steps).
    :return: the source used and the curves.
    """
    if source == "auto":
        every_eval = all((d / "evaluations.npz").is_file() for folders in runs.values() for d in folders)
        source = "eval" if every_eval else "monitor"
    panels: dict[str, dict[str, list[tuple[np.ndarray, np.ndarray]]]] = {}
    for label, folders in runs.items():
        for run_dir in folders:
            env_kwargs, _ = read_run_config(run_dir, env_id)
            repeat = action_repeat or int(env_kwargs.get("action_repeat") or default_action_repeat(env_id))
            for panel, (steps, returns) in load_curves(run_dir, source, smooth).items():
                panels.setdefault(panel, {}).setdefault(label, []).append((steps * repeat, returns))
    return source, panels


def plot(
    panels: dict[str, dict[str, list[tuple[np.ndarray, np.ndarray]]]],
    title: str,
    output: Path,
    reps: int = 1000,
    references: dict[str, float] | None = None,
    xlabel: str = "environment steps",
    ylabels: dict[str, str] | None = None,
    markers: bool = False,
) -> dict[str, dict[str, dict[str, Any]]]:
    """Draw one panel per key of ``panels`` (mean line and 95% band per method) and save the PNG.

    :param references: label -> a return drawn as a dashed horizontal line on every panel (a random policy's)
    :param xlabel: the x axis of every panel
    :param ylabels: panel -> its y axis (default: episode return)
    :param markers: mark each x of the data (a few measured levels rather than a curve)

    :return: panel -> method -> :func:`mean_and_ci` output.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), squeeze=False)
    stats: dict[str, dict[str, dict[str, Any]]] = {}
    for ax, (panel, by_method) in zip(axes[0], panels.items(), strict=True):
        for label, curves in by_method.items():
            band = mean_and_ci(curves, reps=reps)
            stats.setdefault(panel, {})[label] = band
            seeds = f"{band['n_runs']} seed{'s' if band['n_runs'] > 1 else ''}"
            (line,) = ax.plot(band["x"], band["mean"], marker="o" if markers else None, label=f"{label} ({seeds})")
            ax.fill_between(band["x"], band["low"], band["high"], color=line.get_color(), alpha=0.25, linewidth=0)
        for name, value in (references or {}).items():
            ax.axhline(value, color="gray", linestyle="--", linewidth=1, label=name)
        ax.set_xlabel(xlabel)
        ax.set_ylabel((ylabels or {}).get(panel, "episode return"))
        ax.set_title(title if len(panels) == 1 else panel)
        ax.grid(alpha=0.3)
        ax.legend()
    if len(panels) > 1:
        fig.suptitle(title)
    fig.tight_layout()
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=120)
    plt.close(fig)
    return stats


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m sb3_mib.plots``."""
    parser = argparse.ArgumentParser(prog="python -m sb3_mib.plots", description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", required=True, help="env id, e.g. sb3_mib/HurdleWalkerWalk-v0")
    parser.add_argument("-f", "--folder", type=Path, help="rl-zoo3 log folder holding <algo>/<env>_<id>/ runs")
    parser.add_argument("--algo", nargs="+", default=[], help="algorithms to plot from --folder (one line each)")
    parser.add_argument("--run", action="append", default=[], metavar="LABEL=RUN_DIR", help="a run folder; repeat (seeds)")
    parser.add_argument("--source", choices=SOURCES, default="auto", help="evaluations.npz, monitor CSVs or robustness npz")
    parser.add_argument("--smooth", type=int, default=1, help="moving average over this many episodes (monitor source)")
    parser.add_argument("--action-repeat", type=int, help="override the runs' action repeat")
    parser.add_argument("--title", help="plot title (default: the env id)")
    parser.add_argument(
        "--random-episodes",
        type=int,
        default=0,
        metavar="N",
        help="draw a random policy's mean return over N episodes as a dashed line (env options of the first run)",
    )
    parser.add_argument("-o", "--output", type=Path, default=Path("learning_curve.png"), help="PNG file")
    return parser


def main(argv: Sequence[str] | None = None) -> Path:
    """Run the plot command.

    :param argv: arguments without the program name (default: ``sys.argv[1:]``).
    :return: the PNG's path.
    :raises SystemExit: with a one-line message on a bad input.
    """
    args = build_parser().parse_args(argv)
    try:
        check_env_id(args.env)
        runs: dict[str, list[Path]] = {}
        if args.algo and args.folder is None:
            raise ValueError("--algo needs -f/--folder (the rl-zoo3 log folder); or name runs with --run LABEL=RUN_DIR")
        for algo in args.algo:
            runs[algo] = run_folders(args.folder, algo, args.env)
        for spec in args.run:
            label, sep, path = spec.partition("=")
            if not sep or not label or not path:
                raise ValueError(f"--run expects LABEL=RUN_DIR, got {spec!r}")
            if not Path(path).is_dir():
                raise FileNotFoundError(f"run folder {path!r} does not exist")
            runs.setdefault(label, []).append(Path(path))
        if not runs:
            raise ValueError("nothing to plot: pass -f LOG_FOLDER --algo ALGO ..., or --run LABEL=RUN_DIR")
        source, panels = collect(runs, args.env, args.source, args.smooth, args.action_repeat)
        if args.random_episodes < 0:
            raise ValueError(f"--random-episodes must be >= 0, got {args.random_episodes}")
    except (ValueError, FileNotFoundError) as error:
        raise SystemExit(f"sb3_mib.plots: error: {error}") from error
    references = None
    if args.random_episodes:
        from sb3_mib.grid import random_policy_returns

        # What the runs' returns must beat to show that anything was learned.
        env_kwargs, _ = read_run_config(next(iter(runs.values()))[0], args.env)
        random_return = float(np.mean(random_policy_returns(args.env, env_kwargs, args.random_episodes)))
        references = {f"random policy ({args.random_episodes} episodes)": random_return}
        print(f"random policy: mean return {random_return:.1f} over {args.random_episodes} episodes")
    stats = plot(panels, args.title or args.env, args.output, references=references)
    for panel, by_method in stats.items():
        for label, band in by_method.items():
            print(
                f"{panel} {label}: {band['n_runs']} runs, final mean {band['mean'][-1]:.1f} "
                f"[{band['low'][-1]:.1f}, {band['high'][-1]:.1f}] at {band['x'][-1]:.0f} env steps ({source})"
            )
    print(f"Wrote {args.output}")
    return args.output


if __name__ == "__main__":
    main(sys.argv[1:])
