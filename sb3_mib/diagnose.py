"""``python -m sb3_mib.diagnose MODEL.zip ...``: mechanism evidence for trained models, as a table and figures.

For each model (:mod:`sb3_mib.experiments.mechanism` defines every number):

- compression: how far proprio white noise and a natural-video background move its joint representation (and MIB's
  bottleneck mean), in units of the spread across held-out states;
- modality reliance: the change in Q, and the return, when each sensor is blanked at test time;
- training signals: KL, InfoNCE and its accuracy over training, from the run's result file or ``progress.csv``;
- on the hurdle tasks, progress: how far the robot gets in an episode and how many hurdles it passes, beside a random
  policy's.

A grid run's model (``per_run/<method>/<task>/seed_<s>.zip``) needs nothing else: its result file beside it names
the method, the task, the env options and holds the signals. Any other model needs ``--env`` (and its training
``--env-kwargs``) and, when the zip does not name one of the package's policies, ``--algo``::

    python -m sb3_mib.diagnose benchmarks/results/learning_cpu-medium/per_run/*/*/seed_*.zip -o diagnose
    python -m sb3_mib.diagnose logs/mib_sac/sb3_mib-HurdleCheetahRun-v0_1/best_model.zip \\
        --env sb3_mib/HurdleCheetahRun-v0 --env-kwargs image_size:32 render_quality:"'fast'" \\
        --signals logs/mib_sac/sb3_mib-HurdleCheetahRun-v0_1/progress.csv

Models sharing a label (by default, a grid run's method) are summarised together: mean ± s.e. across them. Writes
``diagnose.md``, ``diagnose.json``, ``compression.png`` and, where signals exist, ``signals.png`` into ``-o``.

``--merge`` reports earlier diagnoses with (or instead of) new ones: a grid that spans sessions or machines is
diagnosed run by run as each finishes, its models need not be kept, and the report of all of them is written later::

    python -m sb3_mib.diagnose --merge diagnose_seed0/diagnose.json diagnose_seed2/diagnose.json -o diagnose

Each model's record names the machine that measured it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_mib.experiments.arguments import check_env_id, parse_key_values
from sb3_mib.experiments.conditions import condition_label
from sb3_mib.experiments.statistics import standard_error, summarize
from sb3_mib.experiments.tables import format_number, markdown


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    parser = argparse.ArgumentParser(prog="python -m sb3_mib.diagnose", description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="*", type=Path, help="saved models (.zip)")
    parser.add_argument(
        "--merge", nargs="+", type=Path, default=[], help="earlier diagnose.json files whose models join the report"
    )
    parser.add_argument("--labels", nargs="+", help="one label per model (default: the grid run's method, or the file)")
    parser.add_argument("--env", help="env id (default: the grid run's task)")
    parser.add_argument("--env-kwargs", nargs="+", default=None, help="the models' env options, rl-zoo3 syntax")
    parser.add_argument("--algo", help="the algorithm that saved the models, an rl-zoo3 --algo (mib_sac, vanilla_sac, ...)")
    parser.add_argument("--states", type=int, default=256, help="held-out states of the rollout (256)")
    parser.add_argument("--noise-stds", nargs="+", type=float, default=[0.05, 0.1, 0.2], help="white-noise levels")
    parser.add_argument("--background", default="noise", help="a video folder (its test split) or 'noise' (offline source)")
    parser.add_argument("--no-background", action="store_true", help="leave the background swap out")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per blanked sensor (0: Q changes only)")
    parser.add_argument("--signals", nargs="+", type=Path, help="one result .json or progress.csv per model")
    parser.add_argument(
        "--progress-episodes", type=int, default=3, help="episodes measuring distance and hurdles passed (0: none)"
    )
    parser.add_argument("--seed", type=int, default=30_000, help="seed of the rollout, the noise and the videos")
    parser.add_argument("--device", default="cpu", help="torch device (cpu)")
    parser.add_argument("-o", "--output", type=Path, default=Path("diagnose"), help="output folder (diagnose/)")
    return parser


def grid_result(model: Path) -> dict[str, Any] | None:
    """The grid's result file beside ``model`` (``seed_<s>.json`` for ``seed_<s>.zip``), or None."""
    path = model.with_suffix(".json")
    return json.loads(path.read_text()) if path.is_file() else None


def algorithm_for(model: Path, algo: str | None, result: dict[str, Any] | None) -> type:
    """The class to load ``model`` with: ``--algo``'s, the grid run's method's, or the one whose policies hold the
    policy class saved in the zip.

    :raises ValueError: when none of these names one of the package's algorithms
    """
    from sb3_mib import zoo
    from sb3_mib.registry import METHODS

    if algo is not None:
        return zoo.algorithm_class(algo)
    if result is not None:
        return METHODS[result["spec"]["method"]].algorithm
    from stable_baselines3.common.save_util import load_from_zip_file

    data, _, _ = load_from_zip_file(model, load_data=True, device="cpu")
    policy = (data or {}).get("policy_class")
    for name in zoo.ALGORITHMS:
        candidate = zoo.algorithm_class(name)
        if policy in getattr(candidate, "policy_aliases", {}).values():
            return candidate
    raise ValueError(f"{model}: cannot tell which algorithm saved it (policy {policy}); pass --algo mib_sac (or another)")


def diagnose_model(model_path: Path, args: argparse.Namespace, signals: Path | None) -> dict[str, Any]:
    """Every number of one model (:mod:`sb3_mib.experiments.mechanism`)."""
    from sb3_mib.experiments import mechanism
    from sb3_mib.experiments.rollouts import load_for_evaluation

    if not model_path.is_file():
        raise FileNotFoundError(f"no model at {model_path}")
    result = grid_result(model_path)
    env_id = args.env or (result["spec"]["task"] if result else None)
    if env_id is None:
        raise ValueError(f"{model_path} is not a grid run's model: pass --env (and its training --env-kwargs)")
    check_env_id(env_id)
    if args.env_kwargs is not None:
        env_kwargs = parse_key_values(args.env_kwargs)
    else:
        env_kwargs = result["spec"]["env_kwargs"] if result else {}
    model: Any = load_for_evaluation(algorithm_for(model_path, args.algo, result), model_path, args.device)
    background = None if args.no_background else args.background
    states = mechanism.collect_states(model, env_id, env_kwargs, args.states, args.noise_stds, background, args.seed)
    sensors = [*model.policy.image_keys, *model.policy.vector_keys]
    found: dict[str, Any] = {
        "model": str(model_path),
        "env": env_id,
        "env_kwargs": env_kwargs,
        "states": len(states),
        "compression": mechanism.compression(model, states),
        "q_reliance": mechanism.q_reliance(model, states, sensors),
    }
    if args.episodes > 0:
        found["blanked_returns"] = mechanism.blanked_returns(model, env_id, env_kwargs, sensors, args.episodes, args.seed)
    if args.progress_episodes > 0 and "Hurdle" in env_id:

        def act(obs: Any) -> Any:
            return model.predict(obs, deterministic=True)[0]

        found["progress"] = mechanism.hurdle_progress(act, env_id, env_kwargs, args.progress_episodes, args.seed)
    source = signals if signals is not None else (model_path.with_suffix(".json") if result else None)
    if source is not None:
        try:
            found["signals"] = mechanism.signal_curves(mechanism.read_signals(source))
        except ValueError as error:
            if signals is not None:
                raise
            found["signals_missing"] = str(error)
    return found


def merged(
    paths: Sequence[Path],
) -> tuple[list[dict[str, Any]], list[str], list[dict[str, float]] | None, list[str]]:
    """The diagnoses, labels, random-policy episodes and commands held by earlier ``diagnose.json`` files, in order.

    A record from before models named their machine takes its file's.

    :raises FileNotFoundError: for a path that holds no file
    :raises ValueError: for a file that is not a diagnose.json
    """
    diagnoses: list[dict[str, Any]] = []
    labels: list[str] = []
    random: list[dict[str, float]] | None = None
    commands: list[str] = []
    for path in paths:
        if not path.is_file():
            raise FileNotFoundError(f"--merge {path}: no such file (pass the diagnose.json of an earlier run)")
        written = json.loads(path.read_text())
        if not isinstance(written, dict) or not {"labels", "models"} <= set(written):
            raise ValueError(f"--merge {path}: not a diagnose.json (it has no 'labels' and 'models')")
        for diagnosis in written["models"]:
            diagnoses.append({"machine": written.get("machine", "not recorded"), **diagnosis})
        labels += written["labels"]
        random = random or written.get("random_progress")
        commands += [*written.get("sources", []), written.get("command", str(path))]
    return diagnoses, labels, random, list(dict.fromkeys(commands))


def check_comparable(diagnoses: Sequence[dict[str, Any]]) -> None:
    """Refuse a report of diagnoses measured under different perturbations (their tables would not line up).

    :raises ValueError: naming the two models that differ
    """
    first = diagnoses[0]
    for other in diagnoses[1:]:
        if list(other["compression"]) != list(first["compression"]):
            raise ValueError(
                f"{other['model']} was measured under {list(other['compression'])}, {first['model']} under "
                f"{list(first['compression'])}: diagnose both with the same --noise-stds and background"
            )
        if other["states"] != first["states"]:
            raise ValueError(
                f"{other['model']} was measured on {other['states']} states, {first['model']} on {first['states']}: "
                "diagnose both with the same --states"
            )


def by_label(diagnoses: Sequence[dict[str, Any]], labels: Sequence[str]) -> dict[str, list[dict[str, Any]]]:
    """Label -> its models' diagnoses, in the order the labels first appear."""
    grouped: dict[str, list[dict[str, Any]]] = {}
    for label, diagnosis in zip(labels, diagnoses, strict=True):
        grouped.setdefault(label, []).append(diagnosis)
    return grouped


def _mean_se(values: Sequence[float], digits: int = 3) -> str:
    if not values:
        return "-"
    mean, se = float(np.mean(values)), standard_error(values)
    return f"{mean:.{digits}f}" if math.isnan(se) else f"{mean:.{digits}f} ± {se:.{digits}f}"


def progress_table(grouped: dict[str, list[dict[str, Any]]], random: list[dict[str, float]] | None) -> str:
    """Return, distance and hurdles passed per episode, mean ± s.e. across a label's models (each model's mean over
    its episodes), with a random policy's row (mean ± s.e. across its episodes)."""

    def cells(per_model: list[list[dict[str, float]]]) -> list[str]:
        return [_mean_se([float(np.mean([e[key] for e in episodes])) for episodes in per_model], 1) for key in PROGRESS]

    rows = [[label, *cells([d["progress"] for d in ds])] for label, ds in grouped.items() if all("progress" in d for d in ds)]
    if random:
        rows.append(["random policy", *(_mean_se([e[key] for e in random], 1) for key in PROGRESS)])
    return markdown(["method", "return", "distance (m)", "hurdles passed"], rows)


PROGRESS = ("return", "distance", "hurdles")


def report(
    grouped: dict[str, list[dict[str, Any]]],
    command: str,
    machine: str,
    random: list[dict[str, float]] | None = None,
    sources: Sequence[str] = (),
) -> str:
    """diagnose.md: the compression table, the reliance table, each cell mean ± s.e. across a label's models.

    :param sources: the commands that measured merged diagnoses (``--merge``), listed under the command
    """
    first = next(iter(grouped.values()))[0]
    perturbations = list(first["compression"])
    rows = []
    for label, diagnoses in grouped.items():
        for kind in ("j", "z"):
            if all(kind in d["compression"][p] for d in diagnoses for p in perturbations):
                cells = [_mean_se([d["compression"][p][kind] for d in diagnoses]) for p in perturbations]
                rows.append([label, str(len(diagnoses)), kind, *cells])
    compression = markdown(["method", "models", "representation", *map(condition_label, perturbations)], rows)
    sensors = list(dict.fromkeys(s for diagnoses in grouped.values() for d in diagnoses for s in d["q_reliance"]))
    header = ["method", *(f"Q change, {s} blanked" for s in sensors)]
    with_returns = all("blanked_returns" in d for diagnoses in grouped.values() for d in diagnoses)
    if with_returns:
        header += ["return, clean", *(f"relative return, {s} blanked" for s in sensors)]
    rows = []
    for label, diagnoses in grouped.items():
        row = [label, *(_mean_se([d["q_reliance"][s] for d in diagnoses if s in d["q_reliance"]]) for s in sensors)]
        if with_returns:
            clean = [float(np.mean(d["blanked_returns"]["clean"])) for d in diagnoses]
            se = standard_error(clean)
            row.append(format_number(float(np.mean(clean))) + ("" if math.isnan(se) else f" ± {format_number(se)}"))
            for sensor in sensors:
                ratios = [
                    float(np.mean(d["blanked_returns"][sensor])) / c
                    for d, c in zip(diagnoses, clean, strict=True)
                    if sensor in d["blanked_returns"] and c > 0
                ]
                row.append(_mean_se(ratios))
        rows.append(row)
    reliance = markdown(header, rows)
    return (
        f"# Mechanism diagnostics\n\nProduced by `{command}` (measured on {machine}) on {first['states']} held-out states per "
        "model (a rollout of the model itself, deterministic actions). Cells are mean ± s.e. across a method's models.\n\n"
        + "".join(f"- merged from `{source}`\n" for source in sources)
        + ("\n" if sources else "")
        + "## Compression\n\nHow far each perturbation moves the representation of a state, in units of the mean "
        "distance of the states' representations from their centroid (0: the perturbation is ignored). `j` is what "
        "the actor and critic read (MIB's j_t, a baseline's concatenated codes), `z` MIB's bottleneck mean.\n\n"
        f"{compression}\n\n## Modality reliance\n\nEach sensor blanked (zeros): the mean |change| of Q at the clean "
        "action over the spread (std) of Q across states, and the return with that sensor blanked at every step "
        "over the clean return.\n\n"
        f"{reliance}\n"
        + (
            "\n## Progress past the hurdles\n\nEpisodes of the deterministic policy (the same reset seeds for every "
            "model): the return, the torso's forward travel and the hurdles between its start and its end. A return "
            "earned by pushing against the first tall hurdle shows here as a short distance.\n\n"
            f"{progress_table(grouped, random)}\n"
            if any("progress" in d for ds in grouped.values() for d in ds)
            else ""
        )
    )


def plot_compression(grouped: dict[str, list[dict[str, Any]]], output: Path) -> None:
    """Grouped bars: each perturbation's shift of ``j`` per label, with the s.e. across its models."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    perturbations = list(next(iter(grouped.values()))[0]["compression"])
    width = 0.8 / len(grouped)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(perturbations)), 4))
    for i, (label, diagnoses) in enumerate(grouped.items()):
        values = [[d["compression"][p]["j"] for d in diagnoses] for p in perturbations]
        means = [float(np.mean(v)) for v in values]
        errors = [0.0 if len(v) < 2 else standard_error(v) for v in values]
        ax.bar(np.arange(len(perturbations)) + i * width, means, width, yerr=errors, label=f"{label} ({len(diagnoses)})")
    ax.set_xticks(np.arange(len(perturbations)) + width * (len(grouped) - 1) / 2)
    ax.set_xticklabels([condition_label(p) for p in perturbations])
    ax.set_ylabel("shift of j / spread across states")
    ax.set_title("How far unseen perturbations move the representation")
    ax.grid(alpha=0.3, axis="y")
    ax.legend()
    fig.tight_layout()
    fig.savefig(output, dpi=120)
    plt.close(fig)


def plot_signals(grouped: dict[str, list[dict[str, Any]]], output: Path) -> bool:
    """One panel per training signal, one line per model (a colour per label); False when no model has signals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(dict.fromkeys(k for ds in grouped.values() for d in ds for k in d.get("signals", {})))
    if not keys:
        return False
    fig, axes = plt.subplots(1, len(keys), figsize=(4.5 * len(keys), 3.6), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, key in zip(axes[0], keys, strict=True):
        for i, (label, diagnoses) in enumerate(grouped.items()):
            drawn = False
            for d in diagnoses:
                if key in d.get("signals", {}):
                    steps, values = d["signals"][key]
                    ax.plot(steps, values, color=colours[i % len(colours)], alpha=0.7, label=None if drawn else label)
                    drawn = True
        ax.set_title(key)
        ax.set_xlabel("agent steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(output, dpi=120)
    plt.close(fig)
    return True


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Diagnose the models and write the report.

    :param argv: arguments without the program name (default: ``sys.argv[1:]``)
    :return: what diagnose.json holds: ``models`` (each model's numbers) and ``summary`` (label -> the estimates)
    """
    args = build_parser().parse_args(argv)
    if not args.models and not args.merge:
        raise SystemExit("nothing to diagnose: pass saved models (.zip) or --merge earlier diagnose.json files")
    if args.labels is not None and len(args.labels) != len(args.models):
        raise SystemExit(f"--labels gives {len(args.labels)} labels for {len(args.models)} models")
    if args.signals is not None and len(args.signals) != len(args.models):
        raise SystemExit(f"--signals gives {len(args.signals)} files for {len(args.models)} models")
    if args.states < 2:
        raise SystemExit(f"--states must be at least 2 (the spread is measured across states), got {args.states}")
    from sb3_mib import hardware
    from sb3_mib.experiments.tables import method_label

    cpu_model = hardware.cpu_model_id() or "model not reported"
    threads = hardware.torch_threads()
    here = f"{hardware.describe('cpu')}, {cpu_model}, {threads} torch thread{'' if threads == 1 else 's'}"
    diagnoses, labels, random, sources = merged(args.merge)
    for i, model in enumerate(args.models):
        diagnosis = {**diagnose_model(model, args, args.signals[i] if args.signals else None), "machine": here}
        result = grid_result(model)
        labels.append(args.labels[i] if args.labels else method_label(result["spec"]["method"]) if result else model.stem)
        diagnoses.append(diagnosis)
        print(f"{model}: compression {diagnosis['compression']}, Q change {diagnosis['q_reliance']}", flush=True)
    check_comparable(diagnoses)
    grouped = by_label(diagnoses, labels)
    measured = [d for d in diagnoses if "progress" in d]
    if measured and random is None:
        from sb3_mib.experiments import mechanism

        first = measured[0]
        random = mechanism.hurdle_progress("random", first["env"], first["env_kwargs"], args.progress_episodes, args.seed)
    args.output.mkdir(parents=True, exist_ok=True)
    command = " ".join(["python -m sb3_mib.diagnose", *(sys.argv[1:] if argv is None else argv)])
    machine = "; ".join(dict.fromkeys(d["machine"] for d in diagnoses))
    (args.output / "diagnose.md").write_text(report(grouped, command, machine, random, sources))
    plot_compression(grouped, args.output / "compression.png")
    plot_signals(grouped, args.output / "signals.png")
    summary = {
        label: {
            p: {kind: summarize([d["compression"][p][kind] for d in ds], reps=500) for kind in ds[0]["compression"][p]}
            for p in ds[0]["compression"]
        }
        for label, ds in grouped.items()
    }
    written = {
        "command": command,
        "machine": machine,
        "labels": labels,
        "models": diagnoses,
        "summary": summary,
        "random_progress": random,
        "sources": sources,
    }
    (args.output / "diagnose.json").write_text(json.dumps(written, indent=1))
    print((args.output / "diagnose.md").read_text())
    return written


if __name__ == "__main__":
    main()
