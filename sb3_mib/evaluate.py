"""Zero-shot robustness evaluation (paper Sec. 5.3): ``python -m sb3_mib.evaluate``.

Loads trained models (several methods, several seeds each), runs N episodes per model (10 by default)
on clean observations, under proprioceptive white noise at several standard deviations and with natural
video backgrounds (the test split of a video folder, or the offline procedural ``"noise"`` source), and
writes ``evaluation.csv`` (one row per episode), ``evaluation.json`` (the summary) and ``evaluation.md``.
It prints the Markdown table in the paper's form, mean +- standard error across seeds of each seed's
mean return, and beside it the interquartile mean (IQM) across seeds with a 95% bootstrap confidence
interval (Agarwal et al. 2021, computed by :mod:`sb3_mib.experiments.statistics` with numpy the way ``rliable`` does,
to avoid its heavy dependencies). Example::

    python -m sb3_mib.evaluate --env sb3_mib/HurdleWalkerWalk-v0 -f logs --algo mib_sac sac \\
        --noise-stds 0.05 0.1 0.2 --video-dir ~/videos/driving_car -o results/hurdle_walker_walk

Models are named either as rl-zoo3 run folders (``-f LOG_FOLDER --algo ALGO ...``: every run of that
env) or one by one (``--model [LABEL/]ALGO=PATH``, PATH a ``.zip`` or a run folder). A run folder also
gives the env options the model was trained with (``args.yml``/``config.yml``, as ``rl_zoo3.enjoy``
reads them); ``--env-kwargs`` overrides them. Every model meets the same sequence of episodes
(the eval env is seeded once with ``--seed``), so methods are compared on the same hurdle layouts.
"""

from __future__ import annotations

import argparse
import difflib
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from sb3_mib.experiments.arguments import check_env_id, parse_key_values
from sb3_mib.experiments.conditions import DEFAULT_NOISE_STDS, make_conditions
from sb3_mib.experiments.evaluation import (
    CSV_FIELDS,
    file_statistics,
    known_algorithms,
    run_evaluation,
    summarize_rows,
    write_outputs,
)
from sb3_mib.experiments.statistics import Estimate
from sb3_mib.experiments.tables import evaluation_table
from sb3_mib.experiments.zoo_runs import ModelRun, find_runs, read_run_config, resolve_model_path
from sb3_mib.hardware import machine

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm


def algorithms() -> dict[str, type[BaseAlgorithm]]:
    """rl-zoo3's algorithms with sb3-mib's registered (``mib_sac``, ``sac``, ``tqc``, ...)."""
    try:
        from sb3_mib.zoo import register

        register()
        from rl_zoo3.utils import ALGOS

        return dict(ALGOS)
    except ImportError:  # rl-zoo3 is an optional dependency
        return known_algorithms()


def parse_model_spec(spec: str, env_id: str, known_algos: Sequence[str], load_best: bool = False) -> ModelRun:
    """Parse ``--model [LABEL/]ALGO=PATH``.

    :param spec: e.g. ``mib_sac=logs/mib_sac/sb3_mib-HurdleWalkerWalk-v0_1`` or ``Non-KL/mib_sac=runs/nonkl_s0.zip``.
    :param env_id: the env id.
    :param known_algos: the algorithm names that can load a model.
    :param load_best: in a run folder, take ``best_model.zip``.
    """
    name, sep, path_str = spec.partition("=")
    if not sep or not name or not path_str:
        raise ValueError(f"--model expects [LABEL/]ALGO=PATH, got {spec!r}")
    label, _, algo = name.rpartition("/")
    check_algo(algo, known_algos)
    path = Path(path_str).expanduser()
    model_path = resolve_model_path(path, env_id, load_best)
    run_dir = path if path.is_dir() else model_path.parent
    env_kwargs, seed = read_run_config(run_dir, env_id)
    return ModelRun(label or algo, algo, model_path, env_kwargs, seed)


def check_algo(algo: str, known_algos: Sequence[str]) -> None:
    """Raise a ValueError when ``algo`` cannot load models.

    :param algo: an rl-zoo3 algorithm name.
    :param known_algos: the names that can.
    """
    if algo not in known_algos:
        close = difflib.get_close_matches(algo, list(known_algos), n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ValueError(f"unknown method {algo!r}; {hint}choose one of {sorted(known_algos)}")


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m sb3_mib.evaluate``."""
    parser = argparse.ArgumentParser(prog="python -m sb3_mib.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", required=True, help="env id, e.g. sb3_mib/HurdleWalkerWalk-v0")
    parser.add_argument("-f", "--folder", type=Path, help="rl-zoo3 log folder: evaluate every run of each --algo")
    parser.add_argument("--algo", nargs="+", default=[], help="algorithms whose runs in --folder are evaluated")
    parser.add_argument(
        "--model", action="append", default=[], metavar="[LABEL/]ALGO=PATH", help="a model (.zip or run folder); repeat"
    )
    parser.add_argument("--load-best", action="store_true", help="take best_model.zip from run folders")
    parser.add_argument("-n", "--n-episodes", type=int, default=10, help="episodes per model and condition (10)")
    parser.add_argument(
        "--noise-stds", type=float, nargs="*", default=list(DEFAULT_NOISE_STDS), help="white-noise std levels (none: skip)"
    )
    parser.add_argument("--video-dir", help="folder of natural videos (its test split); default: offline 'noise' source")
    parser.add_argument("--no-background", action="store_true", help="skip the natural-backgrounds condition")
    parser.add_argument("--env-kwargs", nargs="+", default=[], help="override env options, rl-zoo3 syntax: key:value")
    parser.add_argument("--seed", type=int, default=0, help="eval env seed (same episodes for every model)")
    parser.add_argument("--stochastic", action="store_true", help="sample actions instead of the deterministic policy")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--bootstrap-reps", type=int, default=2000, help="bootstrap resamples of the IQM CI")
    parser.add_argument("-o", "--output-dir", type=Path, default=Path("evaluation"), help="where the CSV/JSON/MD go")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def main(argv: Sequence[str] | None = None) -> dict[str, dict[str, Estimate]]:
    """Run the evaluation command.

    :param argv: arguments without the program name (default: ``sys.argv[1:]``).
    :return: the summary (method -> condition -> :data:`sb3_mib.experiments.statistics.Estimate`).
    :raises SystemExit: with a one-line message on a bad input (unknown method or task, missing model or video folder).
    """
    args = build_parser().parse_args(argv)
    try:
        return _main(args)
    except (ValueError, FileNotFoundError) as error:
        raise SystemExit(f"sb3_mib.evaluate: error: {error}") from error


def _main(args: argparse.Namespace) -> dict[str, dict[str, Estimate]]:
    if args.n_episodes < 1:
        raise ValueError(f"--n-episodes must be >= 1, got {args.n_episodes}")
    check_env_id(args.env)
    conditions = make_conditions(args.noise_stds, None if args.no_background else (args.video_dir or "noise"))
    env_kwargs = parse_key_values(args.env_kwargs)
    algos = algorithms()
    runs: list[ModelRun] = []
    if args.algo and args.folder is None:
        raise ValueError("--algo needs -f/--folder (the rl-zoo3 log folder); or name models with --model ALGO=PATH")
    for algo in args.algo:
        check_algo(algo, list(algos))
        runs += find_runs(args.folder, algo, args.env, args.load_best)
    runs += [parse_model_spec(spec, args.env, list(algos), args.load_best) for spec in args.model]
    if not runs:
        raise ValueError("no model to evaluate: pass -f LOG_FOLDER --algo ALGO ..., or --model ALGO=PATH")

    rows = run_evaluation(
        args.env,
        runs,
        conditions,
        n_episodes=args.n_episodes,
        seed=args.seed,
        env_kwargs=env_kwargs,
        deterministic=not args.stochastic,
        device=args.device,
        progress=not args.no_progress,
        algos=algos,
    )
    summary = summarize_rows(rows, reps=args.bootstrap_reps, seed=args.seed)
    table = evaluation_table(summary, [c.name for c in conditions])
    metadata = {
        "env": args.env,
        "n_episodes": args.n_episodes,
        "seed": args.seed,
        "deterministic": not args.stochastic,
        "conditions": [asdict(c) for c in conditions],
        "runs": [{**asdict(run), "path": str(run.path), "name": run.name} for run in runs],
        "statistics": "mean ± standard error across runs of each run's mean return; IQM across runs with a "
        f"95% percentile bootstrap CI ({args.bootstrap_reps} resamples of runs, as rliable)",
        "machine": machine(),
    }
    paths = write_outputs(args.output_dir, rows, summary, table, metadata)
    print(f"\n{args.env}: {args.n_episodes} episodes per model and condition; mean ± s.e. across seeds, IQM [95% CI]\n")
    print(table)
    print(f"\nWrote {', '.join(str(p) for p in paths.values())}")
    return summary


__all__ = ["CSV_FIELDS", "file_statistics", "main", "run_evaluation", "summarize_rows", "write_outputs"]

if __name__ == "__main__":
    main(sys.argv[1:])
