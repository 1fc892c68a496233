"""Agent steps per second of every task: the Gymnasium env vs a raw dm_control loop vs SubprocVecEnv.

For each task and render quality (``paper``, ``fast``) this measures, in one run:

- ``env``: ``gym.make(id, render_quality=q)`` stepped with random actions (one agent step = the
  action repeat's control steps + one egocentric render);
- ``raw``: the same dm_env (same model, hurdles, action repeat) stepped directly and rendered with
  ``physics.render(H, W, camera_id=...)``, i.e. the same physics steps and renders with no wrapper;
- ``subproc``: SB3's ``SubprocVecEnv`` with 2 workers (agent steps of both workers per second).

It prints ``env/raw`` (the wrapper's cost; target >= 0.9) and ``subproc/env`` and writes everything to
JSON. Usage::

    MUJOCO_GL=egl python benchmarks/env_throughput.py --steps 100 [--tasks HurdleWalkerWalk-v0 ...] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import sb3_mib  # noqa: F401  (registers the ids)
from sb3_mib.envs.egocentric import TASKS
from sb3_mib.envs.registration import TASK_IDS

DEFAULT_TASKS = ("HurdleWalkerWalk-v0", "HurdleWalkerRun-v0", "HurdleCheetahRun-v0", "AntEmpty-v0")
FAST_FLAGS = {"shadow": False, "reflection": False, "skybox": False}


def bench_env(env_id: str, quality: str, steps: int, image_size: int, seed: int = 0) -> float:
    """Agent steps per second of the Gymnasium env (reset excluded, episode ends included)."""
    env = gym.make(env_id, render_quality=quality, image_size=image_size)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def bench_raw(env_id: str, quality: str, steps: int, image_size: int, seed: int = 0) -> float:
    """Agent steps per second of a plain dm_control loop doing the same physics steps and renders."""
    spec = TASKS[TASK_IDS[env_id]]
    dm_env = spec.builder(spec.hurdles)
    physics = dm_env.physics
    if quality == "fast":
        physics.model.vis.quality.offsamples = 0  # before the first render creates the GL context
    overrides = FAST_FLAGS if quality == "fast" else None
    option = None
    if spec.geom_groups_on:
        from dm_control.mujoco.wrapper import MjvOption

        option = MjvOption()
        for group in spec.geom_groups_on:
            option.geomgroup[group] = 1
    rng = np.random.default_rng(seed)
    act_spec = dm_env.action_spec()
    actions = rng.uniform(act_spec.minimum, act_spec.maximum, size=(steps, *act_spec.shape)).astype(np.float32)
    dm_env.reset()
    physics.render(image_size, image_size, camera_id=spec.camera, scene_option=option, render_flag_overrides=overrides)
    start = time.perf_counter()
    for action in actions:
        for _ in range(spec.action_repeat):
            timestep = dm_env.step(action)
            if timestep.last():
                break
        physics.render(image_size, image_size, camera_id=spec.camera, scene_option=option, render_flag_overrides=overrides)
        if timestep.last():
            dm_env.reset()
    elapsed = time.perf_counter() - start
    dm_env.close()
    return steps / elapsed


def bench_subproc(env_id: str, quality: str, steps: int, image_size: int, n_envs: int = 2, seed: int = 0) -> float:
    """Agent steps per second (all workers together) of SB3's SubprocVecEnv; auto-resets included."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    vec = make_vec_env(
        env_id,
        n_envs=n_envs,
        seed=seed,
        vec_env_cls=SubprocVecEnv,
        env_kwargs={"render_quality": quality, "image_size": image_size},
    )
    vec.reset()
    rng = np.random.default_rng(seed)
    low, high = vec.action_space.low, vec.action_space.high
    n_calls = max(1, steps // n_envs)
    actions = rng.uniform(low, high, size=(n_calls, n_envs, *low.shape)).astype(np.float32)
    start = time.perf_counter()
    for action in actions:
        vec.step(action)
    elapsed = time.perf_counter() - start
    vec.close()
    return n_calls * n_envs / elapsed


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print a table and write the JSON.

    :param argv: command-line arguments (None: ``sys.argv``).
    :return: the results written to JSON.
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=60, help="agent steps per measurement (default: 60)")
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS), help="env ids without the sb3_mib/ namespace")
    parser.add_argument("--qualities", nargs="+", default=["paper", "fast"], choices=["paper", "fast"])
    parser.add_argument("--no-subproc", action="store_true", help="skip the SubprocVecEnv measurement")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "env_throughput.json")
    args = parser.parse_args(argv)

    results: dict[str, Any] = {
        "steps": args.steps,
        "image_size": args.image_size,
        "unit": "agent steps per second (one agent step = action_repeat control steps + 1 egocentric render)",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "MUJOCO_GL": os.environ.get("MUJOCO_GL")},
        "tasks": {},
    }
    header = f"{'task':<22} {'quality':<6} {'raw':>8} {'env':>8} {'env/raw':>8} {'subproc2':>9} {'sub/env':>8}"
    print(header)
    print("-" * len(header))
    for name in args.tasks:
        env_id = f"sb3_mib/{name}"
        for quality in args.qualities:
            # Raw first, then env, then raw again: the mean of the two raw runs evens out slow drifts.
            raw_a = bench_raw(env_id, quality, args.steps, args.image_size)
            env_sps = bench_env(env_id, quality, args.steps, args.image_size)
            raw_b = bench_raw(env_id, quality, args.steps, args.image_size)
            raw = (raw_a + raw_b) / 2
            sub = None if args.no_subproc else bench_subproc(env_id, quality, args.steps, args.image_size)
            row = {"raw_sps": raw, "env_sps": env_sps, "env_over_raw": env_sps / raw, "subproc2_sps": sub}
            row["subproc_over_env"] = None if sub is None else sub / env_sps
            results["tasks"].setdefault(name, {})[quality] = row
            sub_txt = "-" if sub is None else f"{sub:9.1f}"
            ratio_txt = "-" if sub is None else f"{sub / env_sps:8.2f}"
            print(
                f"{name:<22} {quality:<6} {raw:8.1f} {env_sps:8.1f} {env_sps / raw:8.2f} {sub_txt:>9} {ratio_txt:>8}",
                flush=True,
            )
    for name, rows in results["tasks"].items():
        if "paper" in rows and "fast" in rows:
            rows["fast_over_paper_env"] = rows["fast"]["env_sps"] / rows["paper"]["env_sps"]
            print(f"{name}: fast/paper = {rows['fast_over_paper_env']:.1f}x")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
