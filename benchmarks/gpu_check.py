"""One command for the first GPU at hand: the CUDA tests, both throughput benchmarks at paper settings, TF32 on
against off, and a 20K-agent-step MIB training on Hurdle Walker Walk on the fast path, in at most ``--minutes`` (8).

Everything lands in one folder (at most 8 files, so that a device call brings all of them back):

    summary.json              what ran, for how long, its exit status, the headline figures, the GL renderer, TF32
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

ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS = ROOT / "benchmarks"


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

    import sb3_mib  # noqa: F401
    from sb3_mib.envs.rendering import gl_renderer

    env = gym.make("sb3_mib/HurdleWalkerWalk-v0")
    env.reset(seed=0)
    try:
        return gl_renderer(env.unwrapped.physics)  # type: ignore[attr-defined]
    finally:
        env.close()


def train(out: Path, agent_steps: int, n_envs: int) -> None:
    """The fast-path MIB run: compiled, n_envs envs in subprocesses, one gradient step per transition."""
    import numpy as np
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import SubprocVecEnv

    import sb3_mib

    env = make_vec_env("sb3_mib/HurdleWalkerWalk-v0", n_envs=n_envs, seed=0, vec_env_cls=SubprocVecEnv)
    eval_env = make_vec_env("sb3_mib/HurdleWalkerWalk-v0", n_envs=1, seed=1000)
    model = sb3_mib.SAC("MIBPolicy", env, gradient_steps=-1, compile=True, seed=0)
    model.set_logger(configure(str(out / "train_log"), ["csv"]))
    evaluate = EvalCallback(
        eval_env, eval_freq=max(agent_steps // 4 // n_envs, 1), n_eval_episodes=3, log_path=str(out / "eval")
    )
    started = time.perf_counter()
    model.learn(agent_steps, callback=evaluate, log_interval=1)
    print(f"trained {agent_steps} agent steps in {time.perf_counter() - started:.0f} s")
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
    figure.suptitle(f"MIB, Hurdle Walker Walk, fast path on {th.cuda.get_device_name(0)}")
    figure.tight_layout()
    figure.savefig(out / "training_curves.png", dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=BENCHMARKS / "results" / "gpu_check")
    parser.add_argument("--minutes", type=float, default=8.0, help="the whole run's limit")
    parser.add_argument("--train-steps", type=int, default=20_000, help="agent steps of the fast-path training")
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--train-only", action="store_true", help=argparse.SUPPRESS)  # the training step's subprocess
    args = parser.parse_args()
    if not th.cuda.is_available():
        print(f"gpu_check: no CUDA device here (torch {th.__version__}, CUDA {th.version.cuda}): nothing to check.")
        print("Run it on a GPU machine (see this script's docstring for one without internet).")
        return
    os.environ.setdefault("MUJOCO_GL", "egl")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.train_only:
        train(args.out, args.train_steps, args.n_envs)
        return

    deadline = time.monotonic() + 60 * args.minutes
    log = args.out / "log.txt"
    log.write_text("")
    python = sys.executable
    summary: dict = {
        "gpu": th.cuda.get_device_name(0),
        "torch": th.__version__,
        "cuda": th.version.cuda,
        "tf32_defaults": {"matmul": th.backends.cuda.matmul.allow_tf32, "cudnn": th.backends.cudnn.allow_tf32},
        "steps": {},
    }
    try:
        summary["gl_renderer"] = renderer()
    except Exception as error:  # reported, not fatal: the benchmarks say how slow a software renderer makes them
        summary["gl_renderer"] = f"unavailable: {error!r}"
    print(f"gpu_check on {summary['gpu']}, torch {summary['torch']}, GL renderer {summary['gl_renderer']}", flush=True)

    scratch = args.out / "tf32.json"
    steps = [
        ("cuda_tests", [python, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_cuda.py"], 120),
        (
            "update_throughput",
            [
                *(python, "benchmarks/update_throughput.py", "--compile", "--device", "cuda", "--methods", "mib,mib_non_loss"),
                *("--steps", "50", "--rounds", "3", "--output", str(args.out / "update_throughput.json")),
            ],
            150,
        ),
        (
            "training_throughput",
            [
                *(python, "benchmarks/training_throughput.py", "--profile", "paper", "--device", "cuda"),
                *("--output", str(args.out / "training_throughput.json")),
            ],
            210,
        ),
        (
            "fast_path_training",
            [
                *(python, __file__, "--train-only", "--out", str(args.out), "--train-steps", str(args.train_steps)),
                *("--n-envs", str(args.n_envs)),
            ],
            180,
        ),
    ]
    for name, command, budget in steps:
        run_step(name, command, budget, deadline, log, summary)
    # TF32 (PyTorch's defaults: convolutions on, matmuls off): the eager MIB update with both on against both off.
    tf32: dict[str, float] = {}
    for setting in ("off", "on"):
        command = [python, "benchmarks/update_throughput.py", "--device", "cuda", "--steps", "50", "--rounds", "3"]
        if run_step(f"tf32_{setting}", [*command, "--tf32", setting, "--output", str(scratch)], 60, deadline, log, summary):
            tf32[setting] = json.loads(scratch.read_text())["steps_per_second"]["a_mib"]
    scratch.unlink(missing_ok=True)
    if len(tf32) == 2:
        summary["tf32_eager_mib_steps_per_second"] = {**tf32, "on_over_off": tf32["on"] / tf32["off"]}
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
