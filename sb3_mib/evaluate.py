"""Zero-shot robustness evaluation (SPEC section 2): ``python -m sb3_mib.evaluate``.

Loads trained models (several methods, several seeds each), runs N episodes per model (10 by default)
on clean observations, under proprioceptive white noise at several standard deviations and with natural
video backgrounds (the test split of a video folder, or the offline procedural ``"noise"`` source), and
writes ``evaluation.csv`` (one row per episode), ``evaluation.json`` (the summary) and ``evaluation.md``.
It prints the Markdown table in the paper's form, mean +- standard error across seeds of each seed's
mean return, and beside it the interquartile mean (IQM) across seeds with a 95% bootstrap confidence
interval (Agarwal et al. 2021, computed here with numpy the way ``rliable`` does, to avoid its heavy
dependencies). Example::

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
import csv
import difflib
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

CLEAN = "clean"
NATURAL_BACKGROUNDS = "natural_backgrounds"
DEFAULT_NOISE_STDS = (0.05, 0.1, 0.2)
CSV_FIELDS = ["method", "algo", "run", "model", "seed", "condition", "episode", "return", "length"]


@dataclass(frozen=True)
class Condition:
    """One evaluation condition: a name and the ``gym.make`` options that apply it.

    :param name: used in file rows and logger keys (``eval/<name>/mean_reward``).
    :param env_kwargs: added to the model's env options (``proprio_noise_std``, ``background``, ...).
    """

    name: str
    env_kwargs: dict[str, Any] = field(default_factory=dict)


def noise_condition_name(std: float) -> str:
    """Name of the white-noise condition of standard deviation ``std`` (``white_noise_0.1``)."""
    return f"white_noise_{std:g}"


def make_conditions(
    noise_stds: Sequence[float] = DEFAULT_NOISE_STDS, background: Any = "noise", clean: bool = True
) -> list[Condition]:
    """The robustness conditions: clean, white noise at each std, natural backgrounds (test split).

    :param noise_stds: standard deviations of the Gaussian noise added to the proprioception (none: no noise condition).
    :param background: a video folder, ``"noise"`` (offline procedural source) or None (no background condition).
    :param clean: include the clean condition.
    :raises ValueError: on a negative std.
    :raises FileNotFoundError: when ``background`` names a folder that does not exist.
    """
    conditions = [Condition(CLEAN)] if clean else []
    for std in noise_stds:
        if not math.isfinite(std) or std <= 0:
            raise ValueError(f"white-noise standard deviations must be finite and > 0, got {std!r}")
        conditions.append(Condition(noise_condition_name(std), {"proprio_noise_std": float(std)}))
    if background is not None:
        if isinstance(background, str | os.PathLike) and str(background) != "noise" and not os.path.isdir(background):
            raise FileNotFoundError(
                f"video folder {str(background)!r} does not exist; pass --video-dir with a folder of videos "
                "(its test split is used), or leave it out for the offline 'noise' background source"
            )
        bg = str(background) if isinstance(background, os.PathLike) else background
        conditions.append(Condition(NATURAL_BACKGROUNDS, {"background": bg, "background_split": "test"}))
    return conditions


# ---------------------------------------------------------------------------------------------------------------------
# Statistics: per-seed scores -> mean +- standard error, IQM with a stratified bootstrap CI (as rliable).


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


def summarize(run_scores: Sequence[float], reps: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Summary of one method under one condition, from each run's (seed's) mean return.

    :param run_scores: one score per run.
    :param reps: bootstrap resamples for the IQM interval.
    :param seed: seed of the bootstrap.
    :return: ``mean``, ``se`` (standard error across runs; NaN for a single run), ``iqm``, ``iqm_ci`` and ``n_runs``.
    """
    scores = np.asarray(run_scores, dtype=np.float64)
    se = float(scores.std(ddof=1) / math.sqrt(len(scores))) if len(scores) > 1 else float("nan")
    return {
        "n_runs": len(scores),
        "mean": float(scores.mean()),
        "se": se,
        "iqm": interquartile_mean(scores),
        "iqm_ci": list(stratified_bootstrap_ci(scores, reps=reps, seed=seed)),
    }


def _fmt(value: float) -> str:
    # Integers as in the paper's tables; a decimal for the small returns of short runs.
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.1f}"


def markdown_table(summary: dict[str, dict[str, dict[str, Any]]], conditions: Sequence[str]) -> str:
    """The paper's table (mean +- standard error across seeds) with the IQM [95% CI] beside each condition.

    :param summary: method -> condition -> :func:`summarize` output.
    :param conditions: condition names, in column order.
    """
    header = ["method", "seeds"]
    for name in conditions:
        header += [f"{name} (mean ± s.e.)", f"{name} IQM [95% CI]"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method, by_condition in summary.items():
        n_runs = max(stats["n_runs"] for stats in by_condition.values())
        cells = [method, str(n_runs)]
        for name in conditions:
            stats = by_condition.get(name)
            if stats is None:
                cells += ["-", "-"]
                continue
            se = "-" if math.isnan(stats["se"]) else _fmt(stats["se"])
            low, high = stats["iqm_ci"]
            cells += [f"{_fmt(stats['mean'])} ± {se}", f"{_fmt(stats['iqm'])} [{_fmt(low)}, {_fmt(high)}]"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------------------
# Models: where they are, how they were trained, how to load them.


@dataclass
class ModelRun:
    """One trained model to evaluate.

    :param label: the method's name in the table (several runs share it: the seeds).
    :param algo: the rl-zoo3 algorithm name that loads it (``mib_sac``, ``sac``, ...).
    :param path: the ``.zip`` file.
    :param env_kwargs: the env options it was trained with (from its run folder, if any).
    :param seed: the training seed, when the run folder records it.
    """

    label: str
    algo: str
    path: Path
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    seed: int | None = None

    @property
    def name(self) -> str:
        """A short name: the rl-zoo3 run folder's (``sb3_mib-HurdleWalkerWalk-v0_3``), else the file's stem."""
        in_run_folder = self.path.name == "best_model.zip" or (self.path.parent / self.path.stem).is_dir()
        return self.path.parent.name if in_run_folder else self.path.stem


def env_folder_name(env_id: str) -> str:
    """rl-zoo3's folder name of an env id (``sb3_mib/HurdleWalkerWalk-v0`` -> ``sb3_mib-HurdleWalkerWalk-v0``)."""
    return env_id.replace("/", "-")


def read_run_config(run_dir: Path, env_id: str) -> tuple[dict[str, Any], int | None]:
    """Env options and seed of an rl-zoo3 run folder, read as ``rl_zoo3.enjoy`` does.

    :param run_dir: ``<log folder>/<algo>/<env>_<id>``.
    :param env_id: the env id (names the config sub-folder).
    :return: (env_kwargs, seed); ``({}, None)`` when the folder has no config.
    """
    import yaml

    params_dir = run_dir / env_folder_name(env_id)
    env_kwargs: dict[str, Any] = {}
    seed = None
    config_file = params_dir / "config.yml"
    if config_file.is_file():
        config = dict(yaml.load(config_file.read_text(), Loader=yaml.UnsafeLoader))
        env_kwargs.update(config.get("env_kwargs") or {})
    args_file = params_dir / "args.yml"
    if args_file.is_file():
        args = dict(yaml.load(args_file.read_text(), Loader=yaml.UnsafeLoader))
        if args.get("env_kwargs") is not None:
            env_kwargs = dict(args["env_kwargs"])  # the command line's, as enjoy does
        seed = args.get("seed")
    return env_kwargs, seed


def algorithms() -> dict[str, type[BaseAlgorithm]]:
    """rl-zoo3's algorithms with sb3-mib's registered (``mib_sac``, ``sac``, ``tqc``, ...)."""
    try:
        from sb3_mib.zoo import register

        register()
        from rl_zoo3.utils import ALGOS

        return dict(ALGOS)
    except ImportError:  # rl-zoo3 is an optional dependency
        from stable_baselines3 import SAC as SB3SAC

        from sb3_mib.mib.sac import SAC

        return {"mib_sac": SAC, "sac": SB3SAC}


def check_env_id(env_id: str) -> None:
    """Raise a ValueError naming the closest registered id when ``env_id`` is unknown.

    :param env_id: a Gymnasium env id.
    """
    import gymnasium as gym

    import sb3_mib  # noqa: F401  (registers the sb3_mib/... ids)

    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=3)
        ours = sorted(name for name in gym.registry if name.startswith("sb3_mib/"))
        raise ValueError(f"unknown task {env_id!r}; did you mean {close or ours}? (sb3-mib's tasks: {ours})")


def resolve_model_path(path: Path, env_id: str, load_best: bool = False) -> Path:
    """The ``.zip`` of a model given as a file or an rl-zoo3 run folder.

    :param path: a ``.zip`` file or a run folder.
    :param env_id: the env id (the run folder's final model is ``<env>.zip``).
    :param load_best: in a run folder, take ``best_model.zip`` (saved by the zoo's EvalCallback).
    :raises FileNotFoundError: when there is no such model.
    """
    if path.is_dir():
        candidate = path / ("best_model.zip" if load_best else f"{env_folder_name(env_id)}.zip")
        if not candidate.is_file():
            raise FileNotFoundError(f"no model {candidate.name!r} in run folder {str(path)!r} (trained on another env?)")
        return candidate
    if path.suffix != ".zip" and path.with_suffix(".zip").is_file():
        path = path.with_suffix(".zip")
    if not path.is_file():
        raise FileNotFoundError(f"model file {str(path)!r} does not exist")
    return path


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


def find_runs(log_folder: Path, algo: str, env_id: str, load_best: bool = False) -> list[ModelRun]:
    """All rl-zoo3 runs of ``algo`` on ``env_id`` in ``log_folder`` (``<log>/<algo>/<env>_<id>``), by run id.

    :raises FileNotFoundError: when there is none.
    """
    prefix = f"{env_folder_name(env_id)}_"
    algo_dir = log_folder / algo
    run_dirs = [d for d in algo_dir.glob(f"{prefix}*") if d.is_dir() and d.name[len(prefix) :].split("_")[0].isdigit()]
    run_dirs.sort(key=lambda d: int(d.name[len(prefix) :].split("_")[0]))
    runs = []
    for run_dir in run_dirs:
        try:
            model_path = resolve_model_path(run_dir, env_id, load_best)
        except FileNotFoundError:
            continue  # a run that was interrupted before saving
        env_kwargs, seed = read_run_config(run_dir, env_id)
        runs.append(ModelRun(algo, algo, model_path, env_kwargs, seed))
    if not runs:
        raise FileNotFoundError(f"no trained {algo} model for {env_id} in {str(algo_dir)!r} (expected {prefix}<id>/ folders)")
    return runs


def load_for_evaluation(algo_class: type[BaseAlgorithm], path: str | Path, device: str = "auto") -> BaseAlgorithm:
    """Load a saved model to act with, as ``rl_zoo3.enjoy`` does: no memory for a replay buffer that is never
    filled (an off-policy model gets a 1-transition one), and schedules pickled by another Python need not load.

    :param algo_class: the algorithm class that saved it.
    :param path: the ``.zip`` file.
    :param device: torch device.
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    kwargs: dict[str, Any] = {"buffer_size": 1} if issubclass(algo_class, OffPolicyAlgorithm) else {}
    custom_objects = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0}
    return algo_class.load(path, device=device, custom_objects=custom_objects, **kwargs)


def evaluate_model(
    model: Any,
    env_id: str,
    env_kwargs: dict[str, Any],
    n_episodes: int,
    seed: int,
    deterministic: bool = True,
    on_episode: Callable[[], None] | None = None,
) -> tuple[list[float], list[int]]:
    """Run ``n_episodes`` episodes of ``model`` on ``gym.make(env_id, **env_kwargs)`` with SB3's ``evaluate_policy``.

    :param model: a loaded SB3 model.
    :param env_id: the env id.
    :param env_kwargs: options of the env (training options plus the condition's).
    :param n_episodes: number of episodes.
    :param seed: seed of the eval env (the same for every model: the same episodes).
    :param deterministic: use the policy's deterministic action.
    :param on_episode: called after each finished episode (progress bar).
    :return: episode returns and lengths (in agent steps).
    """
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    env = make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=env_kwargs)
    if env.observation_space != model.observation_space:
        env.close()
        raise ValueError(
            f"the model expects observations {model.observation_space} but {env_id} with {env_kwargs} gives "
            f"{env.observation_space}; pass the training options with --env-kwargs (e.g. image_size:48)"
        )

    def callback(locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        if on_episode is not None and locals_["done"] and "episode" in locals_["info"]:
            on_episode()

    try:
        returns, lengths = evaluate_policy(
            model, env, n_eval_episodes=n_episodes, deterministic=deterministic, return_episode_rewards=True, callback=callback
        )
    finally:
        env.close()
    return list(map(float, returns)), list(map(int, lengths))  # type: ignore[arg-type]


def run_evaluation(
    env_id: str,
    runs: Sequence[ModelRun],
    conditions: Sequence[Condition],
    n_episodes: int = 10,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
    deterministic: bool = True,
    device: str = "auto",
    progress: bool = True,
    algos: dict[str, type[BaseAlgorithm]] | None = None,
) -> list[dict[str, Any]]:
    """Evaluate every model under every condition.

    :param env_id: the env id.
    :param runs: the models.
    :param conditions: the conditions (:func:`make_conditions`).
    :param n_episodes: episodes per model and condition.
    :param seed: eval env seed.
    :param env_kwargs: env options that override each run's recorded ones (e.g. ``image_size``).
    :param deterministic: deterministic actions.
    :param device: torch device.
    :param progress: show a progress bar (tqdm), one tick per episode.
    :param algos: algorithm name -> class (default: :func:`algorithms`).
    :return: one row per episode: method, algo, run, model (its path), seed, condition, episode, return, length.
    """
    from tqdm.auto import tqdm

    algos = algos if algos is not None else algorithms()
    rows: list[dict[str, Any]] = []
    with tqdm(total=len(runs) * len(conditions) * n_episodes, disable=not progress, unit="episode") as bar:
        for run in runs:
            model = load_for_evaluation(algos[run.algo], run.path, device)
            for condition in conditions:
                bar.set_description(f"{run.label} {run.name} {condition.name}")
                kwargs = {**run.env_kwargs, **(env_kwargs or {}), **condition.env_kwargs}
                try:
                    returns, lengths = evaluate_model(
                        model, env_id, kwargs, n_episodes, seed, deterministic, lambda: bar.update(1)
                    )
                except ValueError as error:
                    raise ValueError(f"{run.path}: {error}") from error
                for episode, (ret, length) in enumerate(zip(returns, lengths, strict=True)):
                    rows.append(
                        {
                            "method": run.label,
                            "algo": run.algo,
                            "run": run.name,
                            "model": str(run.path),
                            "seed": run.seed,
                            "condition": condition.name,
                            "episode": episode,
                            "return": ret,
                            "length": length,
                        }
                    )
    return rows


def summarize_rows(rows: Sequence[dict[str, Any]], reps: int = 2000, seed: int = 0) -> dict[str, dict[str, dict[str, Any]]]:
    """method -> condition -> :func:`summarize` of the runs' mean returns.

    :param rows: :func:`run_evaluation` output.
    :param reps: bootstrap resamples.
    :param seed: bootstrap seed.
    """
    per_run: dict[str, dict[str, dict[str, list[float]]]] = {}
    for row in rows:
        per_run.setdefault(row["method"], {}).setdefault(row["condition"], {}).setdefault(row["model"], []).append(
            row["return"]
        )
    return {
        method: {
            condition: summarize([float(np.mean(returns)) for returns in by_run.values()], reps=reps, seed=seed)
            for condition, by_run in by_condition.items()
        }
        for method, by_condition in per_run.items()
    }


def write_outputs(
    output_dir: Path,
    rows: Sequence[dict[str, Any]],
    summary: dict[str, Any],
    table: str,
    metadata: dict[str, Any],
) -> dict[str, Path]:
    """Write ``evaluation.csv``, ``evaluation.json`` and ``evaluation.md`` into ``output_dir``.

    :return: name -> path of the files written.
    """
    output_dir.mkdir(parents=True, exist_ok=True)
    paths = {"csv": output_dir / "evaluation.csv", "json": output_dir / "evaluation.json", "md": output_dir / "evaluation.md"}
    with paths["csv"].open("w", newline="") as f:
        writer = csv.DictWriter(
            f, fieldnames=["method", "algo", "run", "model", "seed", "condition", "episode", "return", "length"]
        )
        writer.writeheader()
        writer.writerows(rows)
    paths["json"].write_text(json.dumps({**metadata, "summary": summary}, indent=2, default=str))
    paths["md"].write_text(table + "\n")
    return paths


def parse_key_values(values: Sequence[str], option: str = "--env-kwargs") -> dict[str, Any]:
    """Parse ``key:value`` pairs the way rl-zoo3's ``StoreDict`` does (the value is a Python expression).

    :param values: the pairs
    :param option: the command-line option they came from (for the error)
    :raises ValueError: for an item without ``:``
    """
    result: dict[str, Any] = {}
    for item in values:
        key, sep, value = item.partition(":")
        if not sep:
            raise ValueError(f"{option} expects key:value, got {item!r}")
        result[key] = eval(value)
    return result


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


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the evaluation command.

    :param argv: arguments without the program name (default: ``sys.argv[1:]``).
    :return: the summary (method -> condition -> statistics).
    :raises SystemExit: with a one-line message on a bad input (unknown method or task, missing model or video folder).
    """
    args = build_parser().parse_args(argv)
    try:
        return _main(args)
    except (ValueError, FileNotFoundError) as error:
        raise SystemExit(f"sb3_mib.evaluate: error: {error}") from error


def _main(args: argparse.Namespace) -> dict[str, Any]:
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
    table = markdown_table(summary, [c.name for c in conditions])
    metadata = {
        "env": args.env,
        "n_episodes": args.n_episodes,
        "seed": args.seed,
        "deterministic": not args.stochastic,
        "conditions": [asdict(c) for c in conditions],
        "runs": [{**asdict(run), "path": str(run.path), "name": run.name} for run in runs],
        "statistics": "mean ± standard error across runs of each run's mean return; IQM across runs with a "
        f"95% percentile bootstrap CI ({args.bootstrap_reps} resamples of runs, as rliable)",
    }
    paths = write_outputs(args.output_dir, rows, summary, table, metadata)
    print(f"\n{args.env}: {args.n_episodes} episodes per model and condition; mean ± s.e. across seeds, IQM [95% CI]\n")
    print(table)
    print(f"\nWrote {', '.join(str(p) for p in paths.values())}")
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
