"""What a CPU learning recipe costs: agent steps per second of MIB training (env steps, renders and updates) on Hurdle
Cheetah Run at a few image sizes and batch sizes, each run in its own process with one torch thread, two at a time
(as a grid's two streams share 2 cores). The figures behind the ``cpu-medium`` profile of ``benchmarks/learning.py``.

    MUJOCO_GL=egl python benchmarks/recipe_cost.py                          # 32px/b32, 32px/b128, 48px/b64, 48px/b128
    MUJOCO_GL=egl python benchmarks/recipe_cost.py --recipes 32:32 64:32 --method vanilla_sac
    MUJOCO_GL=egl python benchmarks/recipe_cost.py --recipes 32:32:fp32 32:32:bf16  # one recipe in two precisions

A recipe is SIZE:BATCH, or SIZE:BATCH:PRECISION (``fp32``, ``bf16``, ``auto``; without one, the method's default,
fp32); the recipes run two at a time in the order given, so a pair is timed side by side.

Each process fills 300 agent steps (200 random), then times 400 more with one gradient step each
(``initial_burst=False``: no first burst of paper-size updates), 256-unit layers (the profile's). Results go to
``benchmarks/results/recipe_cost_<cpu>.json`` with the CPU named. Time it with nothing else running.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

TASK = "sb3_mib/HurdleCheetahRun-v0"
FILL, TIMED = 300, 400


def one(method: str, size: int, batch: int, precision: str | None = None) -> float:
    """Agent steps per second of one recipe, in this process (one torch thread)."""
    import gymnasium as gym
    import torch as th
    from stable_baselines3.common.monitor import Monitor

    import sb3_mib  # noqa: F401  (registers the tasks)
    from sb3_mib.registry import make, small_widths

    th.set_num_threads(1)
    env = Monitor(gym.make(TASK, image_size=size, render_quality="fast"))
    extra = {} if precision is None else {"precision": precision}
    model = make(method, env, seed=0, batch_size=batch, learning_starts=200, buffer_size=5000,
                 policy_kwargs=small_widths(method), initial_burst=False, **extra)  # fmt: skip
    model.learn(FILL)
    start = time.perf_counter()
    model.learn(TIMED, reset_num_timesteps=False)
    return TIMED / (time.perf_counter() - start)


def name(recipe: str) -> str:
    """``32:32:bf16`` -> ``32px batch 32 bf16``."""
    size, batch, *precision = recipe.split(":")
    return " ".join([f"{size}px batch {batch}", *precision])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--recipes", nargs="+", default=["32:32", "32:128", "48:64", "48:128"], help="SIZE:BATCH[:PRECISION]")
    parser.add_argument("--method", default="mib", help="a registry name (mib)")
    parser.add_argument("--output", type=Path, help="JSON file (benchmarks/results/recipe_cost_<cpu>.json)")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # a recipe, in a child process
    args = parser.parse_args()
    for recipe in args.recipes:
        parts = recipe.split(":")
        if (
            len(parts) not in (2, 3)
            or not all(p.isdigit() for p in parts[:2])
            or parts[2:] not in ([], ["fp32"], ["bf16"], ["auto"])
        ):
            raise SystemExit(f"--recipes {recipe}: expected SIZE:BATCH or SIZE:BATCH:PRECISION (fp32, bf16, auto)")
    if args.one:
        size, batch, *precision = args.one.split(":")
        print(json.dumps(one(args.method, int(size), int(batch), *precision)))
        return
    from sb3_mib import hardware

    rates = {}
    for pair in (args.recipes[i : i + 2] for i in range(0, len(args.recipes), 2)):
        children = {
            recipe: subprocess.Popen(
                [sys.executable, __file__, "--method", args.method, "--one", recipe], stdout=subprocess.PIPE, text=True
            )
            for recipe in pair
        }
        for recipe, child in children.items():
            out, _ = child.communicate()
            if child.returncode:
                raise SystemExit(f"the {recipe} run failed (exit {child.returncode})")
            rates[recipe] = float(out.strip().splitlines()[-1])
            print(f"{args.method} {name(recipe)}: {rates[recipe]:.1f} agent steps/s", flush=True)
    cpu = hardware.cpu()
    result = {
        "benchmark": "recipe_cost",
        "task": TASK,
        "method": args.method,
        "cpu": f"{hardware.describe('cpu')}, {hardware.cpu_model_id() or 'model not reported'}",
        "setting": "one torch thread per process, two processes at a time, 256-unit layers, fast rendering, "
        f"{TIMED} timed agent steps after {FILL}",
        "agent_steps_per_second": {name(r).replace(" ", "_").replace("_batch_", "_batch"): v for r, v in rates.items()},
    }
    output = args.output or Path(__file__).parent / "results" / f"recipe_cost_{cpu.isa.lower()}.json"
    output.write_text(json.dumps(result, indent=1) + "\n")
    print(f"Wrote {output}")


if __name__ == "__main__":
    main()
