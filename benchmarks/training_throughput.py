"""End-to-end agent steps per second of MIB training (env steps, renders and updates), eager against compiled,
one env against several in subprocesses, side by side in one run (issue 11).

Paper settings: Hurdle Walker Walk, 84x84 egocentric image, 3 frames, batch 128, the paper's networks, the
frame-once replay buffer (on the GPU when it fits), one gradient step per collected transition
(``gradient_steps=-1``: with ``n_envs`` envs, ``n_envs`` steps per collection). Each variant trains past
``learning_starts`` and a warm-up (which holds the compilation), then is timed over a fixed window of agent steps.

Variants: {eager, compiled} x {n_envs 1, n_envs 8 in SubprocVecEnv}. From each rate the benchmark projects the
minutes one paper run of each task would take (its environment steps over the action repeat, at the measured
rate of Hurdle Walker Walk: the other tasks' envs cost about the same on a CPU renderer, less on a GPU).

Profiles: ``cpu-small`` (a short window, a 5K buffer: the CPU figures) and ``paper`` (the GPU's: 1000 random
steps, a 100K buffer, 2000 timed agent steps).

    MUJOCO_GL=egl python benchmarks/training_throughput.py --profile cpu-small
    python benchmarks/training_throughput.py --profile paper --device cuda

Results go to benchmarks/results/training_throughput_<profile>_<device>.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import stable_baselines3
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import sb3_mib
from sb3_mib.envs.egocentric import TASKS
from sb3_mib.envs.registration import TASK_IDS

# The paper's training lengths in environment steps (SPEC section 4).
PAPER_ENV_STEPS = {
    "HurdleWalkerWalk-v0": 500_000,
    "HurdleWalkerRun-v0": 1_000_000,
    "HurdleCheetahRun-v0": 1_000_000,
    "AntEmpty-v0": 500_000,
}
PROFILES = {
    "cpu-small": {"learning_starts": 256, "buffer_size": 5_000, "warmup": 16, "window": 48},
    "paper": {"learning_starts": 1_000, "buffer_size": 100_000, "warmup": 400, "window": 2_000},
}


class TimedWindow(BaseCallback):
    """Times the agent steps from ``start`` to ``stop`` (counted over all envs), then stops training."""

    def __init__(self, start: int, stop: int):
        super().__init__()
        self.start, self.stop = start, stop
        self.begun: tuple[int, float] | None = None
        self.ended: tuple[int, float] | None = None

    def _now(self) -> float:
        if self.model.device.type == "cuda":
            th.cuda.synchronize()  # twice per run: the updates queued so far belong to their side of the window
        return time.perf_counter()

    def _on_step(self) -> bool:
        if self.begun is None and self.num_timesteps >= self.start:
            self.begun = (self.num_timesteps, self._now())
        if self.num_timesteps >= self.stop:
            self.ended = (self.num_timesteps, self._now())
            return False
        return True

    @property
    def rate(self) -> float:
        assert self.begun is not None and self.ended is not None, "the window was never reached"
        return (self.ended[0] - self.begun[0]) / (self.ended[1] - self.begun[1])


def measure(env_id: str, n_envs: int, compiled: bool, profile: dict, device: str, seed: int) -> dict:
    """Agent steps per second of one variant over the profile's window, and the seconds it took to get there."""
    vec_env_cls = SubprocVecEnv if n_envs > 1 else DummyVecEnv
    env = make_vec_env(env_id, n_envs=n_envs, seed=seed, vec_env_cls=vec_env_cls)
    model = sb3_mib.SAC(
        "MIBPolicy",
        env,
        learning_starts=profile["learning_starts"],
        buffer_size=profile["buffer_size"],
        gradient_steps=-1,
        compile=compiled,
        device=device,
        seed=seed,
    )
    model.set_logger(configure(folder=None, format_strings=[]))
    start = profile["learning_starts"] + profile["warmup"]
    window = TimedWindow(start, start + profile["window"])
    began = time.perf_counter()
    try:
        model.learn(10 * (start + profile["window"]), callback=window)
    finally:
        env.close()
    assert window.begun is not None
    return {
        "agent_steps_per_second": window.rate,
        "timed_agent_steps": window.ended[0] - window.begun[0] if window.ended else 0,
        "seconds_before_window": window.begun[1] - began,  # random steps, the first updates, the compilation
        "replay_storage": getattr(model.replay_buffer, "storage", "host"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", choices=sorted(PROFILES), default="cpu-small")
    parser.add_argument("--env", default="HurdleWalkerWalk-v0", help="the task timed (registered as sb3_mib/<env>)")
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--modes", nargs="+", choices=["eager", "compiled"], default=["eager", "compiled"])
    parser.add_argument("--device", default="auto")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    device = "cuda" if args.device == "auto" and th.cuda.is_available() else ("cpu" if args.device == "auto" else args.device)
    profile = PROFILES[args.profile]

    results: dict[str, dict] = {}
    for mode in args.modes:
        for n_envs in args.n_envs:
            variant = f"{mode}/n_envs={n_envs}"
            results[variant] = measure(f"sb3_mib/{args.env}", n_envs, mode == "compiled", profile, device, args.seed)
            print(
                f"{variant:20s} {results[variant]['agent_steps_per_second']:8.2f} agent steps/s "
                f"({results[variant]['timed_agent_steps']} timed; {results[variant]['seconds_before_window']:.0f} s before)",
                flush=True,
            )
    baseline = results.get("eager/n_envs=1", next(iter(results.values())))["agent_steps_per_second"]
    projections: dict[str, dict[str, float]] = {}
    for variant, result in results.items():
        rate = result["agent_steps_per_second"]
        result["speedup_over_eager_n_envs_1"] = rate / baseline
        projections[variant] = {
            task: env_steps / TASKS[TASK_IDS[task]].action_repeat / rate / 60 for task, env_steps in PAPER_ENV_STEPS.items()
        }
        minutes = ", ".join(f"{task.removesuffix('-v0')} {value:,.0f}" for task, value in projections[variant].items())
        print(f"{variant:20s} {rate / baseline:6.2f}x eager n_envs=1; minutes per paper run: {minutes}")
    target = 400.0
    if device.startswith("cuda"):
        best = max(result["agent_steps_per_second"] for result in results.values())
        print(f"target >= {target:.0f} agent steps/s on the GPU: best {best:.1f}: {'met' if best >= target else 'MISSED'}")
    report = {
        "benchmark": "training_throughput",
        "profile": args.profile,
        "settings": {"env": args.env, "batch_size": 128, "image": "9x84x84", **profile},
        "device": th.cuda.get_device_name(0)
        if device.startswith("cuda")
        else f"cpu ({platform.processor() or platform.machine()}, {th.get_num_threads()} threads)",
        "results": results,
        "projected_minutes_per_paper_run": projections,
        "torch": th.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "numpy": np.__version__,
    }
    output = (
        args.output or Path(__file__).parent / "results" / f"training_throughput_{args.profile}_{device.split(':')[0]}.json"
    )
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2))
    print(f"wrote {output}")


if __name__ == "__main__":
    main()
