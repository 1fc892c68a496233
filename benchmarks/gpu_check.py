"""One command for the first GPU at hand: the CUDA tests, both throughput benchmarks at paper settings, the MIB update in
fp32, TF32 and bf16, and a 20K-agent-step MIB training on Hurdle Walker Walk on the fast path, in the fastest of the
three precisions whose equivalence tests pass on this GPU, in at most ``--minutes`` (8).

Everything lands in one folder (at most 8 files, so that a device call brings all of them back):

    summary.json              what ran, for how long, its exit status, the headline figures, the GL renderer, the
                              eager MIB update in fp32 / TF32 / bf16 and the precision the training ran in
    log.txt                   every step's output
    update_throughput.json    eager against compiled gradient steps/s (MIB, Non-Loss)
    training_throughput.json  agent steps/s, {eager, compiled} x {n_envs 1, 8}, and the projected minutes per run
    training_progress.csv     the 20K-step run's SB3 log (train/kl, train/info_nce, ...)
    evaluations.npz           its evaluations (SB3's EvalCallback)
    training_curves.png       its return, KL and InfoNCE curves

On a machine without CUDA it says so and exits with status 0. It needs nothing beyond the project's own
dependencies; a GPU machine without internet whose image holds CUDA PyTorch, numpy, scipy, pandas, matplotlib and
pytest gets the rest as wheels, fetched beforehand where the registries are reachable::

    bash benchmarks/gpu_wheels.sh        # here: 23 MB of wheels into .whl/ (git-ignored)
    # there, from the repository's root, with .whl carried along:
    python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl && export PYTHONPATH=/tmp/site:$PWD
    python3 benchmarks/gpu_check.py --out "$OUT"

Without a GPU, ``--smoke`` runs every step shrunk on the CPU (about 4 minutes on two cores): it checks the script
itself, and its figures measure nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch as th
from stable_baselines3.common.callbacks import BaseCallback

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run from a checkout without installing it (PYTHONPATH may hold only the wheels)
import sb3_mib  # noqa: E402  (registers the env ids, also in SubprocVecEnv's workers, which import this module)
from sb3_mib import hardware  # noqa: E402

BENCHMARKS = ROOT / "benchmarks"
JUNIT = Path("/tmp/gpu_check_precision_tests.xml")  # outside --out: the folder keeps to 8 files


def run_step(name: str, command: list[str], budget: float, deadline: float, log: Path, summary: dict) -> bool:
    """Run one step as a subprocess within its budget and what is left of the whole run; log its output."""
    left = deadline - time.monotonic()
    if left < min(budget, 30):
        summary["steps"][name] = {"status": f"skipped: {left:.0f} s left of the run"}
        return False
    started = time.monotonic()
    with log.open("a") as stream:
        stream.write(f"\n===== {name}: {' '.join(command)}\n")
        stream.flush()
        try:
            completed = subprocess.run(command, stdout=stream, stderr=subprocess.STDOUT, timeout=min(budget, left), cwd=ROOT)
            status = "passed" if completed.returncode == 0 else f"failed (exit {completed.returncode})"
        except subprocess.TimeoutExpired:
            status = f"timed out after {min(budget, left):.0f} s"
    summary["steps"][name] = {"status": status, "seconds": round(time.monotonic() - started, 1)}
    print(f"{name:22s} {status} ({summary['steps'][name]['seconds']} s)", flush=True)
    return status == "passed"


def renderer() -> str:
    """GL_RENDERER of MuJoCo's offscreen context, as an env of ours sees it."""
    import gymnasium as gym

    from sb3_mib.envs.rendering import gl_renderer

    env = gym.make("sb3_mib/HurdleWalkerWalk-v0")
    env.reset(seed=0)
    try:
        return gl_renderer(env.unwrapped.physics)  # type: ignore[attr-defined]
    finally:
        env.close()


class StopAfter(BaseCallback):
    """Ends training after ``seconds``, so that the run leaves its files within the check's time."""

    def __init__(self, seconds: float):
        super().__init__()
        self.deadline = time.monotonic() + seconds

    def _on_step(self) -> bool:
        return time.monotonic() < self.deadline


def train(out: Path, agent_steps: int, n_envs: int, seconds: float, smoke: bool = False, precision: str = "auto") -> None:
    """The fast-path MIB run: compiled, n_envs envs in subprocesses, one gradient step per transition, for
    ``agent_steps`` or ``seconds``, whichever ends first (``smoke``: eager, 100 random steps, small images, so that
    a CPU gets through it), in ``precision``: ``fp32``, ``tf32`` (fp32 with TF32 matmuls and convolutions), ``bf16`` or
    ``auto`` (bf16 where the device runs it natively: :func:`sb3_mib.hardware.resolve_precision`)."""
    import numpy as np
    from stable_baselines3.common.callbacks import CallbackList, EvalCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import SubprocVecEnv

    env_kwargs = {"image_size": 48, "render_quality": "fast"} if smoke else {}
    env = make_vec_env("sb3_mib/HurdleWalkerWalk-v0", n_envs=n_envs, seed=0, vec_env_cls=SubprocVecEnv, env_kwargs=env_kwargs)
    eval_env = make_vec_env("sb3_mib/HurdleWalkerWalk-v0", n_envs=1, seed=1000, env_kwargs=env_kwargs)
    settings = {"compile": False, "learning_starts": 100, "batch_size": 32} if smoke else {"compile": True}
    hardware.set_tf32(precision == "tf32")
    settings["precision"] = "fp32" if precision == "tf32" else precision
    model = sb3_mib.SAC("MIBPolicy", env, gradient_steps=-1, seed=0, **settings)
    model.set_logger(configure(str(out / "train_log"), ["csv"]))
    evaluate = EvalCallback(
        eval_env, eval_freq=max(agent_steps // 4 // n_envs, 1), n_eval_episodes=3, log_path=str(out / "eval")
    )
    started = time.perf_counter()
    model.learn(agent_steps, callback=CallbackList([evaluate, StopAfter(seconds)]), log_interval=1)
    print(f"trained {model.num_timesteps} of {agent_steps} agent steps in {time.perf_counter() - started:.0f} s")
    env.close()
    eval_env.close()
    os.replace(out / "train_log" / "progress.csv", out / "training_progress.csv")
    os.replace(out / "eval" / "evaluations.npz", out / "evaluations.npz")
    for folder in ("train_log", "eval"):
        for leftover in (out / folder).iterdir():
            leftover.unlink()
        (out / folder).rmdir()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    progress = pd.read_csv(out / "training_progress.csv")
    evaluations = np.load(out / "evaluations.npz")
    figure, axes = plt.subplots(1, 3, figsize=(13, 3.5))
    axes[0].plot(evaluations["timesteps"] * 2, evaluations["results"].mean(axis=1), marker="o")  # action repeat 2
    axes[0].set(title="return (3 evaluation episodes)", xlabel="environment steps")
    for axis, name in zip(axes[1:], ("train/kl", "train/info_nce"), strict=True):
        if name in progress:
            axis.plot(progress["time/total_timesteps"] * 2, progress[name])
        axis.set(title=name, xlabel="environment steps")
    where = hardware.describe("cuda") if hardware.cuda() is not None else "cpu (smoke test)"
    figure.suptitle(f"MIB, Hurdle Walker Walk, fast path on {where}, {precision}")
    figure.tight_layout()
    figure.savefig(out / "training_curves.png", dpi=110)


def plan(args: argparse.Namespace, python: str, device: str) -> list[tuple[str, list[str], float]]:
    """The steps: (name, command, seconds allowed). ``--smoke`` shrinks every one to check the script on a CPU."""
    smoke = args.smoke
    timing = ["--steps", "1", "--rounds", "1"] if smoke else ["--steps", "50", "--rounds", "3"]
    methods = "mib" if smoke else "mib,mib_non_loss"
    throughput = ["--profile", "cpu-small", "--n-envs", "2", "--modes", "eager"] if smoke else ["--profile", "paper"]
    steps: list[tuple[str, list[str], float]] = [
        (
            "cuda_tests",
            [python, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_cuda.py", "-k", "not _losses_and_gradients"],
            160,
        ),
        (
            "training_throughput",
            [
                *(python, "benchmarks/training_throughput.py", "--device", device, *throughput),
                *("--output", str(args.out / "training_throughput.json")),
            ],
            150,
        ),
        (
            "update_throughput",
            [
                *(python, "benchmarks/update_throughput.py", "--compile", "--device", device, "--methods", methods),
                *timing,
                *("--output", str(args.out / "update_throughput.json")),
            ],
            90,
        ),
    ]
    # The eager MIB update in fp32 (TF32 off), TF32 (PyTorch's default is convolutions on, matmuls off: both on here)
    # and bf16 (TF32 off); then the equivalence tests of bf16 and of TF32 against fp32 on this GPU.
    precision = [python, "benchmarks/update_throughput.py", "--device", device, *timing, "--methods", "mib"]
    for setting, precisions in (("off", ["fp32", "bf16"]), ("on", ["fp32"])):
        output = args.out / f"precision_tf32_{setting}.json"
        steps.append(
            (
                f"precision_tf32_{setting}",
                [*precision, "--precision", *precisions, "--tf32", setting, "--output", str(output)],
                45,
            )
        )
    test = [python, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_cuda.py", "-k", "_losses_and_gradients"]
    steps.append(("precision_equivalence_tests", [*test, f"--junitxml={JUNIT}"], 90))
    steps.append(
        (
            "fast_path_training",
            [
                *(python, __file__, "--train-only", "--out", str(args.out), "--train-steps", str(args.train_steps)),
                *("--n-envs", str(args.n_envs), *(["--smoke"] if smoke else [])),
            ],
            120,
        )
    )
    return steps


def equivalence_results() -> dict[str, bool]:
    """Whether every bf16 and every TF32 equivalence test passed (and at least one ran), from pytest's JUnit XML."""
    import xml.etree.ElementTree as ElementTree

    if not JUNIT.exists():
        return {"bf16": False, "tf32": False}
    cases = list(ElementTree.parse(JUNIT).iter("testcase"))
    results = {}
    for name in ("bf16", "tf32"):
        mine = [case for case in cases if f"test_{name}_" in case.get("name", "")]
        results[name] = bool(mine) and not any(case.find(tag) is not None for case in mine for tag in ("failure", "error"))
    return results


def fastest_passing_precision(out: Path, summary: dict) -> str:
    """The eager MIB update's steps/s in fp32, TF32 and bf16 (into ``summary``; their files removed, so that the
    folder keeps to 8 files), and the fastest of them whose equivalence tests passed (fp32 is the reference)."""
    speeds = {}
    for setting, names in (("off", {"fp32": "mib/fp32/eager", "bf16": "mib/bf16/eager"}), ("on", {"tf32": "mib/fp32/eager"})):
        path = out / f"precision_tf32_{setting}.json"
        if path.exists():
            measured = json.loads(path.read_text())["steps_per_second"]
            speeds.update({precision: measured[variant] for precision, variant in names.items() if variant in measured})
            path.unlink()
    passed = {"fp32": True, **equivalence_results()}
    eligible = [precision for precision in speeds if passed.get(precision)]
    chosen = max(eligible, key=speeds.__getitem__) if eligible else "fp32"
    summary["precision_eager_mib_steps_per_second"] = speeds
    summary["precision_equivalence_passed"] = passed
    summary["training_precision"] = chosen
    print(f"eager MIB update, steps/s: {speeds}; equivalence tests passed: {passed}; training in {chosen}", flush=True)
    return chosen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=BENCHMARKS / "results" / "gpu_check")
    parser.add_argument("--minutes", type=float, default=8.0, help="the whole run's limit")
    parser.add_argument("--train-steps", type=int, default=20_000, help="agent steps of the fast-path training")
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--train-seconds", type=float, default=120.0, help=argparse.SUPPRESS)
    parser.add_argument(
        "--smoke", action="store_true", help="without CUDA, every step shrunk: checks this script, measures nothing"
    )
    parser.add_argument("--train-only", action="store_true", help=argparse.SUPPRESS)  # the training step's subprocess
    parser.add_argument("--precision", default="auto", help=argparse.SUPPRESS)  # the training step's precision
    args = parser.parse_args()
    if hardware.cuda() is None and not args.smoke:
        print(f"gpu_check: no CUDA device here (torch {th.__version__}, CUDA {th.version.cuda}): nothing to check.")
        print("Run it on a GPU machine (see this script's docstring for one without internet).")
        return
    device = hardware.default_device()
    os.environ.setdefault("MUJOCO_GL", "egl")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.train_only:
        train(args.out, args.train_steps, args.n_envs, args.train_seconds, smoke=args.smoke, precision=args.precision)
        return

    deadline = time.monotonic() + 60 * args.minutes
    log = args.out / "log.txt"
    log.write_text("")
    summary: dict = {
        "device": hardware.describe(device) if device == "cuda" else "cpu (--smoke: these figures measure nothing)",
        "torch": th.__version__,
        "cuda": th.version.cuda,
        "tf32_defaults": hardware.tf32_enabled(),
        "steps": {},
    }
    try:
        summary["gl_renderer"] = renderer()
    except Exception as error:  # reported, not fatal: the benchmarks say how slow a software renderer makes them
        summary["gl_renderer"] = f"unavailable: {error!r}"
    print(f"gpu_check on {summary['device']}, torch {summary['torch']}, GL renderer {summary['gl_renderer']}", flush=True)

    for name, command, budget in plan(args, sys.executable, device):
        if name == "fast_path_training":  # trains for what is left, less the time to write its files
            chosen = fastest_passing_precision(args.out, summary)
            command = [*command, "--train-seconds", f"{max(deadline - time.monotonic() - 40, 10):.0f}", "--precision", chosen]
        run_step(name, command, budget, deadline, log, summary)
    for name in ("update_throughput", "training_throughput"):
        path = args.out / f"{name}.json"
        if path.exists():
            report = json.loads(path.read_text())
            summary[name] = report.get("speedups") or {
                variant: result["agent_steps_per_second"] for variant, result in report.get("results", {}).items()
            }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
