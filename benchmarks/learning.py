"""The learning benchmark: methods x tasks x seeds, each run evaluated every N environment steps.

    python benchmarks/learning.py --profile cpu-small                   # MIB, Vanilla SAC and CURL, 2 seeds, 2 CPU cores
    python benchmarks/learning.py --profile paper --ray-address auto    # the paper's grid, spread over a Ray cluster
    python benchmarks/learning.py --profile paper --methods mib db_sac --tasks sb3_mib/HurdleWalkerRun-v0 --seeds 0 1

Writes into ``--out`` (default ``benchmarks/results/learning_<profile>/``): ``per_run/<method>/<task>/seed_<s>.json``
(every evaluation's episode returns, the spec, the wall time), ``table.md`` (the paper's table of final returns,
mean ± s.e. across seeds, beside a random policy's; then the IQM with a 95% stratified-bootstrap CI), one
``curves_<task>.png`` per task (mean and 95% band across seeds, x in ENVIRONMENT steps) and ``summary.json``.

Every finished run is then evaluated zero-shot on its final model (kept as ``per_run/.../seed_<s>.zip``): 10
episodes per condition, deterministic actions, the same episode seeds for every run, under proprio white noise at
``--noise-stds`` (0.05, 0.1, 0.2, 0.4; the paper gives none) and natural backgrounds from the test split of
``--video-dir`` (default: the offline procedural source). That gives ``robustness.md`` / ``.json`` (the paper's
Table 2: white noise at ``--table-noise-std``, 0.1, and natural backgrounds, with each one's relative return,
perturbed over clean), ``ablation.md`` / ``.json`` when the grid holds MIB's ablations (Table 3: without and with
noise) and one ``robustness_<task>.png`` per task (return and relative return against the noise level).
A run already written without these results is evaluated from its saved model, not retrained.
Runs already in ``per_run/`` are skipped and a run in flight resumes from its checkpoint in ``checkpoints/`` (saved
after every evaluation), so an interrupted grid is resumed by running the same command again.

Profiles (budgets in ENVIRONMENT steps, agent steps x action repeat, the paper's unit):

``paper``
    The paper's grid (Sec. 5) and hyperparameters (Table A.1): the 4 hurdle tasks, MIB, its 4 ablations and the 4
    baselines, 5 seeds, 500K steps (Walker Walk, Ant) or 1M (Walker Run, Cheetah Run), evaluation every 10K steps
    (our choice: the paper does not give its period) over 10 episodes, 84x84 images rendered as in the paper, batch
    128 (walker) or 512 (cheetah, ant). A GPU job (on Ray, each run reserves one GPU unless ``--gpus-per-run`` says
    otherwise): on 2 CPU cores one run is 1 to 3 days of updates.
``cpu-small``
    MIB, Vanilla SAC and CURL on Hurdle Walker Walk with 2 seeds (sized for MIB and Vanilla SAC to finish in under
    60 minutes on 2 CPU cores, two runs at a time; a CURL run took 66 minutes on a 2-core Xeon Skylake with other
    work sharing the machine part of the time):
    16K environment steps (8K agent steps; the paper uses 500K), evaluation every 4K steps over 10 episodes,
    48x48 images with fast rendering (no shadows, reflections or multisampling), batch 64, every hidden layer
    256 units (the 1024-unit actor, critic, fusion and projection MLPs and the 512-unit proprio encoder), 500
    random steps instead of 1000, a 10K replay buffer (it holds the whole run).
    The models, losses and every other hyperparameter are the paper's. Its numbers show that the methods learn
    and how they compare early in training; they say nothing about the paper's 500K-step numbers.
``cpu-medium``
    The paper's comparison at the largest scale two CPU cores hold: MIB, Vanilla SAC, DrQ and MIB Non-KL (the
    ablation that isolates the bottleneck) on Hurdle Cheetah Run, 5 seeds, 200K environment steps (50K agent steps
    at action repeat 4; the paper's budget is 1M), evaluation every 10K steps over 10 episodes, the paper's 1000
    random steps and 100K replay buffer. What it changes from the paper, all for cost: 32x32 images with fast
    rendering, batch 32 (the paper: 512), every hidden layer 256 units. ``python benchmarks/recipe_cost.py``
    (benchmarks/results/recipe_cost_avx2.json, a 2-core AMD EPYC Zen 3, one torch thread a run, two at a time): MIB
    trains at 21.1 agent steps/s at batch 32 and 32 px, 7.1 at batch 128, 5.4 at batch 64 and 48 px and 2.6 at batch
    128 and 48 px, so only the smallest recipe fits 20 runs in about 10 hours of the machine. The budget is 200K
    steps because a 100K-step pilot of MIB and Vanilla SAC at this recipe ended on a plateau (both between 70 and
    110 from 50K steps on). The zero-shot sweep is the paper's Table 2 at three white-noise levels (0.05, 0.1, 0.2)
    and natural backgrounds. Walker and Ant budgets (100K environment steps, the same agent steps as the cheetah's
    at action repeat 2) are for extending the grid with ``--tasks``. Run it as two streams, one torch thread each
    (docs/benchmarks.md), so that every seed of every method finishes in turn.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_mib.experiments.arguments import parse_key_values
from sb3_mib.experiments.conditions import CLEAN, NATURAL_BACKGROUNDS, condition_label
from sb3_mib.experiments.figures import plot_curves, plot_profiles, plot_robustness
from sb3_mib.experiments.grid import RunSpec, ZeroShot, run_grid
from sb3_mib.experiments.rollouts import random_policy_returns
from sb3_mib.experiments.scores import (
    all_tasks_summary,
    final_scores,
    final_summary,
    improvement_summary,
    robustness_summary,
    seed_scores,
)
from sb3_mib.experiments.statistics import summarize
from sb3_mib.experiments.tables import (
    headline_table,
    improvement_table,
    iqm_table,
    paper_table,
    robustness_table,
    seed_table,
)
from sb3_mib.experiments.zoo_runs import env_folder_name
from sb3_mib.hardware import machine
from sb3_mib.registry import METHODS, merge_kwargs, small_widths

HURDLE_TASKS = (
    "sb3_mib/HurdleWalkerWalk-v0",
    "sb3_mib/HurdleWalkerRun-v0",
    "sb3_mib/HurdleCheetahRun-v0",
    "sb3_mib/AntEmpty-v0",
)
# The paper's nine: MIB, its ablations (Table "ablation"), the baselines (Table "performance").
PAPER_METHODS = (
    "mib", "mib_non_kl", "mib_non_loss", "mib_non_img", "mib_non_prop", "db_sac", "mummi_sac", "drq_sac", "vanilla_sac",
)  # fmt: skip
ABLATIONS = ("mib_non_kl", "mib_non_loss", "mib_non_img", "mib_non_prop")


@dataclasses.dataclass
class Profile:
    """A benchmark's defaults: which runs, how long, and the constructor and env options they share."""

    methods: tuple[str, ...]
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    env_steps: dict[str, int]
    """Budget per task, in environment steps."""
    eval_every: int
    eval_episodes: int
    env_kwargs: dict[str, Any]
    overrides: dict[str, Any]
    """Constructor arguments of every method."""
    task_overrides: dict[str, dict[str, Any]]
    """Per-task constructor arguments (the paper's batch sizes)."""
    gpus_per_run: float = 0.0
    """GPUs each run reserves on Ray (Ray hides the GPUs from a run that reserves none)."""
    zero_shot: ZeroShot = dataclasses.field(default_factory=ZeroShot)
    """The zero-shot evaluation of every finished run (the paper's robustness tests)."""
    hidden: int | None = None
    """Every hidden layer's width (:func:`sb3_mib.registry.small_widths`), or None for the paper's."""


PROFILES: dict[str, Profile] = {
    "paper": Profile(
        methods=PAPER_METHODS,
        tasks=HURDLE_TASKS,
        seeds=(0, 1, 2, 3, 4),
        env_steps={
            "sb3_mib/HurdleWalkerWalk-v0": 500_000,
            "sb3_mib/HurdleWalkerRun-v0": 1_000_000,
            "sb3_mib/HurdleCheetahRun-v0": 1_000_000,
            "sb3_mib/AntEmpty-v0": 500_000,
        },
        eval_every=10_000,
        eval_episodes=10,
        env_kwargs={},
        overrides={},
        task_overrides={
            "sb3_mib/HurdleWalkerWalk-v0": {"batch_size": 128},
            "sb3_mib/HurdleWalkerRun-v0": {"batch_size": 128},
            "sb3_mib/HurdleCheetahRun-v0": {"batch_size": 512},
            "sb3_mib/AntEmpty-v0": {"batch_size": 512},
        },
        gpus_per_run=1.0,
    ),
    "cpu-small": Profile(
        methods=("mib", "vanilla_sac", "curl_sac"),
        tasks=("sb3_mib/HurdleWalkerWalk-v0",),
        seeds=(0, 1),
        env_steps={task: 16_000 for task in HURDLE_TASKS},
        eval_every=4_000,
        eval_episodes=10,
        env_kwargs={"image_size": 48, "render_quality": "fast"},
        overrides={"batch_size": 64, "learning_starts": 500, "buffer_size": 10_000},
        task_overrides={},
        hidden=256,
    ),
    "cpu-medium": Profile(
        methods=("mib", "vanilla_sac", "drq_sac", "mib_non_kl"),
        tasks=("sb3_mib/HurdleCheetahRun-v0",),
        seeds=(0, 1, 2, 3, 4),
        env_steps={
            "sb3_mib/HurdleCheetahRun-v0": 200_000,
            "sb3_mib/HurdleWalkerWalk-v0": 100_000,
            "sb3_mib/HurdleWalkerRun-v0": 100_000,
            "sb3_mib/AntEmpty-v0": 100_000,
        },
        eval_every=10_000,
        eval_episodes=10,
        env_kwargs={"image_size": 32, "render_quality": "fast"},
        overrides={"batch_size": 32, "buffer_size": 100_000},
        task_overrides={},
        zero_shot=ZeroShot(noise_stds=(0.05, 0.1, 0.2)),
        hidden=256,
    ),
}


def grid_specs(
    profile: Profile,
    methods: Sequence[str],
    tasks: Sequence[str],
    seeds: Sequence[int],
    env_steps: int | None = None,
    eval_every: int | None = None,
    eval_episodes: int | None = None,
    device: str = "auto",
    env_kwargs: dict[str, Any] | None = None,
    params: dict[str, Any] | None = None,
) -> list[RunSpec]:
    """The grid's runs, method-major so a partial grid already compares methods on the first task and seed.

    The ``None`` arguments keep the profile's values.

    :param env_kwargs: env options merged over the profile's and each method's own (``METHODS[m].env_kwargs``)
    :param params: constructor arguments merged over the profile's (nested dicts merge: ``policy_kwargs`` given here
        keeps the profile's widths)
    """
    specs = []
    unknown = [task for task in tasks if task not in profile.env_steps and env_steps is None]
    if unknown:
        raise ValueError(f"the profile has no budget for {unknown}; give one with --env-steps (environment steps)")
    for method in methods:
        for task in tasks:
            overrides = {**profile.overrides, **profile.task_overrides.get(task, {})}
            if profile.hidden is not None:
                overrides["policy_kwargs"] = small_widths(method, profile.hidden)
            overrides = merge_kwargs(overrides, params or {})  # policy_kwargs merge: a probe keeps the small widths
            for seed in seeds:
                specs.append(
                    RunSpec(
                        method,
                        task,
                        seed,
                        env_steps=profile.env_steps[task] if env_steps is None else env_steps,
                        eval_every=profile.eval_every if eval_every is None else eval_every,
                        eval_episodes=profile.eval_episodes if eval_episodes is None else eval_episodes,
                        env_kwargs={**profile.env_kwargs, **METHODS[method].env_kwargs, **(env_kwargs or {})},
                        overrides=overrides,
                        device=device,
                    )
                )
    return specs


def random_reference(folder: Path, spec: RunSpec) -> list[float]:
    """A random policy's returns on the spec's task and env options, computed once per grid folder.

    :return: ``spec.eval_episodes`` episode returns
    """
    path = folder / "random_policy" / f"{env_folder_name(spec.task)}.json"
    key = {"task": spec.task, "env_kwargs": spec.env_kwargs, "episodes": spec.eval_episodes}
    if path.is_file() and json.loads(path.read_text())["key"] == json.loads(json.dumps(key)):
        return json.loads(path.read_text())["returns"]
    returns = random_policy_returns(spec.task, spec.env_kwargs, spec.eval_episodes)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"key": key, "returns": returns, "machine": machine()}, indent=1))
    return returns


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--profile", choices=sorted(PROFILES), default="cpu-small", help="budgets and grid (cpu-small)")
    parser.add_argument("--methods", nargs="+", choices=sorted(METHODS), help="override the profile's methods")
    parser.add_argument("--tasks", nargs="+", help="override the profile's tasks (env ids)")
    parser.add_argument("--seeds", nargs="+", type=int, help="override the profile's seeds")
    parser.add_argument("--env-steps", type=int, help="override the budget, in ENVIRONMENT steps")
    parser.add_argument("--eval-every", type=int, help="override the evaluation period, in environment steps")
    parser.add_argument("--eval-episodes", type=int, help="override the episodes per evaluation (10)")
    parser.add_argument("--env-kwargs", nargs="+", default=[], help="env options over the profile's (max_episode_steps:100)")
    parser.add_argument("--params", nargs="+", default=[], help="constructor arguments over the profile's (batch_size:32)")
    parser.add_argument("--out", type=Path, help="grid folder (benchmarks/results/learning_<profile>/)")
    parser.add_argument("--device", default="auto", help="torch device of every run (auto)")
    ray = parser.add_mutually_exclusive_group()
    ray.add_argument("--ray-address", help="run on this Ray cluster, one Ray task per run ('auto': this machine's)")
    ray.add_argument("--ray-local", type=int, metavar="N", help="start a local Ray with N CPUs and run there")
    parser.add_argument("--cpus-per-run", type=float, default=1.0, help="CPUs Ray reserves per run (1)")
    parser.add_argument(
        "--threads", type=int, metavar="N",
        help="torch threads of the runs in this process (default: torch's, OMP_NUM_THREADS or one per core); give 1 "
        "when two grids share the cores, or their threads oversubscribe them (Ray's runs take --cpus-per-run)",
    )  # fmt: skip
    parser.add_argument(
        "--gpus-per-run",
        type=float,
        help="GPUs Ray reserves per run (the profile's: paper 1, cpu-small 0; 0 with --device cpu)",
    )
    parser.add_argument("--overwrite", action="store_true", help="rerun runs whose result is already written")
    parser.add_argument(
        "--report-only", action="store_true",
        help="train nothing: write the reports of the runs of this grid already in per_run/ (a grid in progress, "
        "or one whose streams each reported on their own runs)",
    )  # fmt: skip
    parser.add_argument(
        "--checkpoints",
        action=argparse.BooleanOptionalAction,
        help="per-run checkpoints after every evaluation, for resuming (default: on, off with --ray-address)",
    )
    parser.add_argument("--progress", action="store_true", help="SB3's progress bar for in-process runs")
    zero_shot = parser.add_argument_group("zero-shot evaluation of every finished run (the paper's Tables 2 and 3)")
    zero_shot.add_argument("--zero-shot", action=argparse.BooleanOptionalAction, default=True, help="on by default")
    zero_shot.add_argument("--noise-stds", nargs="+", type=float, help="proprio white-noise levels (0.05 0.1 0.2 0.4)")
    zero_shot.add_argument("--table-noise-std", type=float, help="the level the tables report, one of --noise-stds (0.1)")
    zero_shot.add_argument("--video-dir", help="natural backgrounds: a folder of videos, its test split (offline source)")
    zero_shot.add_argument("--zero-shot-episodes", type=int, help="episodes per condition (10)")
    return parser


def zero_shot_settings(profile: Profile, args: argparse.Namespace) -> ZeroShot | None:
    """The profile's zero-shot evaluation with the command line's changes, or None (``--no-zero-shot``)."""
    if not args.zero_shot:
        return None
    changes: dict[str, Any] = {}
    if args.noise_stds is not None:
        changes["noise_stds"] = tuple(args.noise_stds)
        if args.table_noise_std is None and profile.zero_shot.table_std not in changes["noise_stds"]:
            changes["table_std"] = changes["noise_stds"][len(changes["noise_stds"]) // 2]
    if args.table_noise_std is not None:
        changes["table_std"] = args.table_noise_std
    if args.video_dir is not None:
        changes["background"] = str(Path(args.video_dir).expanduser().resolve())
    if args.zero_shot_episodes is not None:
        changes["episodes"] = args.zero_shot_episodes
    return dataclasses.replace(profile.zero_shot, **changes)


def robustness_reports(
    out: Path, results: Sequence[dict[str, Any]], methods: Sequence[str], zero_shot: ZeroShot, profile: str, command: str
) -> dict[str, Any]:
    """Write robustness.md/.json (Table 2), ablation.md/.json (Table 3, when the grid holds ablations) and the
    robustness curves; return what summary.json records of them."""
    background = "the offline procedural source" if zero_shot.background == "noise" else f"videos of {zero_shot.background}"
    about = (
        f"Produced by `{command}`. Every run's final model, evaluated zero-shot (it never trained on a perturbation): "
        f"{zero_shot.episodes} episodes per condition, deterministic actions, the same episode seeds (eval env seed "
        f"{zero_shot.seed}) for every method and seed. Natural backgrounds: the test split of {background}. Cells are "
        "mean ± standard error across seeds of each seed's mean return; *relative* is each seed's perturbed score "
        "over its clean score, mean ± s.e. across seeds (what a perturbation costs, whatever the clean return)."
    )
    table2 = [CLEAN, zero_shot.table_condition, NATURAL_BACKGROUNDS]
    written: dict[str, Any] = {}
    reports = {"robustness": (f"Zero-shot robustness (the paper's Table 2), profile `{profile}`", list(methods), table2)}
    ablations = [m for m in ABLATIONS if m in methods]
    if "mib" in methods and ablations:
        title = f"MIB's ablations with and without noise (the paper's Table 3), profile `{profile}`"
        reports["ablation"] = (title, ["mib", *ablations], [CLEAN, zero_shot.table_condition])
    plots = plot_robustness(results, methods, out, zero_shot, profile)
    figures = {"robustness": "".join(f"\n![robustness]({path.name})\n" for path in plots)}
    noise = condition_label(zero_shot.table_condition)
    for name, (title, columns, conditions) in reports.items():
        summary = robustness_summary(results, columns, conditions)
        table = robustness_table(summary, conditions)
        (out / f"{name}.md").write_text(f"# {title}\n\n{about} Noise column: {noise}.\n\n{table}\n{figures.get(name, '')}")
        where = {"machine": machine(), "run_cpus": run_cpus(results)}  # the writer's CPU, and the runs' own
        (out / f"{name}.json").write_text(json.dumps({"zero_shot": zero_shot.key(), "summary": summary, **where}, indent=1))
        written[name] = summary
    return written


def comparison_report(
    out: Path,
    results: Sequence[dict[str, Any]],
    methods: Sequence[str],
    zero_shot: ZeroShot | None,
    profile: str,
    command: str,
) -> dict[str, Any]:
    """Write comparison.md/.json: the statistics rliable recommends for few runs (Agarwal et al., NeurIPS 2021) beside
    every seed's number: P(MIB > X) for final and relative zero-shot returns, IQM learning curves with 95% bands and
    performance profiles. The reference is the grid's first method (MIB in every profile).

    :return: what comparison.json holds
    """
    reference = methods[0]
    conditions = [c.name for c in zero_shot.conditions()] if zero_shot else []
    perturbed = [c for c in conditions if c != CLEAN]
    improvements = improvement_summary(results, reference, methods, conditions)
    shown = [zero_shot.table_condition, NATURAL_BACKGROUNDS] if zero_shot else []
    robustness = robustness_summary(results, methods, [CLEAN, *shown]) if zero_shot else {}
    headline = headline_table(final_summary(results), robustness, improvements, reference, methods, shown)
    per_seed = seed_scores(results, conditions)
    curves = plot_curves(results, methods, out, "iqm_curves", profile, estimator="iqm")
    profiles = plot_profiles(results, methods, out, profile)
    figures = "".join(f"![{name}]({path.name})\n" for name, paths in (("IQM curves", curves), ("profiles", profiles))
                      for path in paths)  # fmt: skip
    report = (
        f"# Comparison with {methods_label(methods[:1])}, profile `{profile}`\n\n"
        f"Produced by `{command}`. P({methods_label(methods[:1])} > X) is the probability that a run of "
        f"{methods_label(methods[:1])} scores above a run of X (Mann-Whitney, ties count one half), with its 95% "
        "independent stratified-bootstrap interval (Agarwal et al., NeurIPS 2021, Sec. 4.3); 0.5 is no difference. "
        "The relative columns compare each seed's zero-shot return under a perturbation over its own clean return, "
        "so they ask which method loses less.\n\n"
        "At a glance: the final return's IQM across seeds with its 95% stratified-bootstrap interval, each perturbed "
        "return over the same seed's clean one (IQM [95% interval]), and P("
        f"{methods_label(methods[:1])} > X) for each:\n\n{headline}\n\nEvery perturbation:\n\n"
        f"{improvement_table(improvements, reference, ['final', *perturbed])}\n\n"
        "The IQM learning curves (interquartile mean across seeds at each evaluation, 95% bootstrap band) and the "
        "performance profiles (the fraction of runs whose final return exceeds each threshold tau, 95% band):\n\n"
        f"{figures}\nEvery seed's number (final: the last evaluation's mean return; the zero-shot columns: the mean "
        "return of the final model's zero-shot episodes, and relative: over the same seed's clean one):\n\n"
        f"{seed_table(per_seed, methods)}\n"
    )
    (out / "comparison.md").write_text(report)
    written = {
        "reference": reference,
        "improvement": improvements,
        "per_seed": per_seed,
        "machine": machine(),  # what wrote the report; each run's own CPU is in its per-run file's segments
        "run_cpus": run_cpus(results),
    }
    (out / "comparison.json").write_text(json.dumps(written, indent=1))
    return written


def run_cpus(results: Sequence[dict[str, Any]]) -> list[str]:
    """The CPUs the runs trained on, from their per-run ``segments`` ("not recorded" for runs older than them)."""
    found = {
        f"{segment['cpu']}, {segment['cpu_model']}" if segment.get("cpu_model") else segment["cpu"]
        for result in results
        for segment in result.get("segments", [{"cpu": "not recorded"}])
    }
    return sorted(found)


def methods_label(methods: Sequence[str]) -> str:
    """The methods' labels, joined (``mib`` -> ``MIB``)."""
    from sb3_mib.experiments.tables import method_label

    return ", ".join(method_label(m) for m in methods)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the grid and write its table, curves and summary.

    :param argv: arguments without the program name (default: ``sys.argv[1:]``)
    :return: the summary written to ``summary.json``
    """
    args = build_parser().parse_args(argv)
    if args.threads is not None:
        if args.threads < 1:
            raise SystemExit(f"--threads must be >= 1, got {args.threads}")
        import torch as th

        th.set_num_threads(args.threads)
    profile = PROFILES[args.profile]
    methods, tasks = tuple(args.methods or profile.methods), tuple(args.tasks or profile.tasks)
    specs = grid_specs(
        profile, methods, tasks, tuple(args.seeds if args.seeds is not None else profile.seeds),
        args.env_steps, args.eval_every, args.eval_episodes, args.device,
        env_kwargs=parse_key_values(args.env_kwargs), params=parse_key_values(args.params, "--params"),
    )  # fmt: skip
    gpus_per_run = args.gpus_per_run
    if gpus_per_run is None:
        gpus_per_run = 0.0 if args.device == "cpu" else profile.gpus_per_run
    out = args.out or Path(__file__).parent / "results" / f"learning_{args.profile}"
    if args.report_only:
        if args.overwrite:
            raise SystemExit("--report-only trains nothing, so it cannot --overwrite")
        finished = [spec for spec in specs if (out / spec.relative_path).is_file()]
        if not finished:
            raise SystemExit(f"--report-only: none of these {len(specs)} runs is finished in {out / 'per_run'}")
        print(f"--report-only: {len(finished)} of {len(specs)} runs finished in {out}; reporting on those")
        specs = finished
        methods = tuple(method for method in methods if any(spec.method == method for spec in specs))
    zero_shot = zero_shot_settings(profile, args)
    results = run_grid(
        specs, out, args.ray_address, args.ray_local, args.cpus_per_run,
        gpus_per_run, args.overwrite, args.progress,
        checkpoints=args.checkpoints, zero_shot=zero_shot,
    )  # fmt: skip
    random_returns = {task: random_reference(out, spec) for task, spec in {s.task: s for s in specs}.items()}

    command = shlex.join(["python", "benchmarks/learning.py", *(sys.argv[1:] if argv is None else argv)])
    finals = final_summary(results)
    table = paper_table(finals, methods, {task: summarize(returns) for task, returns in random_returns.items()})
    iqm = iqm_table(finals, methods, all_tasks_summary(results, methods))
    curves = plot_curves(results, methods, out, "curves", args.profile, random_returns)
    seeds_per_cell = min(len(seeds) for by_method in final_scores(results).values() for seeds in by_method.values())
    few_seeds = ""
    if seeds_per_cell == 1:
        few_seeds = " (one seed per cell: the interval is that seed's score)"
    elif seeds_per_cell < 5:
        few_seeds = (
            f" (with {seeds_per_cell} seeds per cell the interval is little more than the range of the seeds; "
            "rliable's intervals need 5 or more)"
        )
    span = max(r["finished"] for r in results) - min(r["started"] for r in results)
    threads = "/".join(sorted({str(r["torch_threads"]) for r in results}))
    budgets = ", ".join(f"{t.removeprefix('sb3_mib/')} {s.env_steps:,}" for t, s in {s.task: s for s in specs}.items())
    report = (
        f"# Learning benchmark, profile `{args.profile}`\n\n"
        f"Produced by `{command}` (this report written on {machine()}); "
        f"the grid's {len(results)} runs took {span / 60:.1f} min from the first start to the last end, counting "
        "any time between the invocations of a grid extended or resumed later; "
        f"{sum(r['train_seconds'] for r in results) / 60:.1f} min of run time, "
        f"{threads} torch thread{'' if threads == '1' else 's'} per run. "
        f"Settings: see the `{args.profile}` profile in benchmarks/learning.py.\n\n"
        f"Final return (the last evaluation: {specs[0].eval_episodes} episode{'s' if specs[0].eval_episodes > 1 else ''}, "
        "deterministic actions) after "
        f"{budgets} ENVIRONMENT steps, mean ± standard error across seeds; the random policy's column is "
        "mean ± s.e. across its episodes.\n\n"
        f"{table}\n\nIQM of the final returns, with a 95% stratified-bootstrap confidence interval{few_seeds}:\n\n"
        f"{iqm}\n\n" + "".join(f"![learning curves]({path.name})\n" for path in curves)
    )
    robustness = robustness_reports(out, results, methods, zero_shot, args.profile, command) if zero_shot else {}
    if robustness:
        report += "\nZero-shot robustness: [robustness.md](robustness.md)" + (
            ", MIB's ablations: [ablation.md](ablation.md)\n" if "ablation" in robustness else "\n"
        )
    comparison_report(out, results, methods, zero_shot, args.profile, command)
    report += "\nP(improvement), IQM curves, performance profiles and every seed's number: [comparison.md](comparison.md)\n"
    (out / "table.md").write_text(report)
    summary = {
        "profile": args.profile,
        "command": command,
        "grid_seconds": span,
        "run_seconds": {str(RunSpec(**r["spec"]).relative_path): r["train_seconds"] for r in results},
        "final_returns": {str(RunSpec(**r["spec"]).relative_path): sum(r["returns"][-1]) / len(r["returns"][-1])
                          for r in results},
        "random_policy_returns": random_returns,
        "zero_shot": zero_shot.key() if zero_shot else None,
        "machine": machine(),
        "run_cpus": run_cpus(results),
    }  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(report)
    return summary


if __name__ == "__main__":
    main()
