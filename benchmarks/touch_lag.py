"""Does ``obs["touch"]`` describe the returned state, or the state one physics substep earlier?

MuJoCo computes touch, an acceleration-stage sensor, in the forward pass at the start of a physics step, before it
integrates; dm_control's suite step then refreshes positions and contacts at the new state (``mj_step1``) but not the
sensors of the acceleration stage. This script measures the consequence on each task (docs/tasks.md, "Touch lags
one physics substep on the walker and the cheetah").

For every task it makes the env with only vector sensors (``sensors=("proprio", "touch")``: no rendering), calls
``reset(seed=0)`` and ``action_space.seed(0)`` and takes ``--steps`` agent steps with ``action_space.sample()``.
``physics.step`` is wrapped so that it advances one substep at a time and keeps a copy of ``mjData`` before each
(the suite's walker calls ``physics.step(10)`` once per control step). After every agent step, per foot (the body of
each touch sensor's site), it compares whether the reading is > 0 ("on") with:

1. whether the foot body is in a contact of the returned state (``physics.data.contact``);
2. whether it is in a contact of the state one substep earlier (the copy kept before the last substep);
3. the touch that ``mj_forward`` computes on that copy: are the readings exactly equal?

and, in a fourth column, whether they equal ``mj_forward``'s touch on a copy of the returned state, and how far
they are from the touch that ``mj_forward`` computes from the returned state alone, in a fresh ``mjData`` (the
constraint solver then starts cold, without the last step's warm start). Columns 1 and 2 count the agent steps where
some foot disagrees. An unwrapped twin env replays the same actions alongside, to check that stepping one substep at
a time leaves the trajectory bit for bit unchanged. 150 steps take about 15 s on one CPU thread.

Usage::

    MUJOCO_GL=egl python benchmarks/touch_lag.py [--steps 150] [--seed 0] [--tasks HurdleCheetahRun-v0 ...] [--out PATH]

Prints a markdown table and writes ``benchmarks/results/touch_lag.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
from collections.abc import Callable
from importlib.metadata import version
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import mujoco
import numpy as np

import sb3_mib  # noqa: F401  (registers the ids)
from sb3_mib.envs.sensors import touch_observation

DEFAULT_TASKS = ("HurdleCheetahRun-v0", "HurdleWalkerWalk-v0", "AntEmpty-v0")
SENSORS = ("proprio", "touch")  # touch without any camera: nothing is rendered
RESULTS = Path(__file__).parent / "results" / "touch_lag.json"


class SubstepRecorder:
    """Wraps ``physics.step`` to advance one substep at a time, keeping a copy of ``mjData`` before each.

    :param physics: the env's dm_control ``Physics`` (suite or composer).
    """

    def __init__(self, physics: Any):
        self.physics = physics
        self.before_last: mujoco.MjData | None = None  # the data just before the latest substep
        self._step: Callable[[int], None] = physics.step
        physics.step = self.step  # an instance attribute shadows the method for the dm_env's calls

    def step(self, nstep: int = 1) -> None:
        """``physics.step(nstep)``, as ``nstep`` single steps (the same computations, see the twin check)."""
        for _ in range(nstep):
            # Before the substep, mjData holds this state's positions and contacts (dm_control's mj_step1).
            self.before_last = copy.copy(self.physics.data.ptr)
            self._step(1)


def foot_bodies(model: mujoco.MjModel, sensor_ids: np.ndarray) -> np.ndarray:
    """The body that each touch sensor's site is on (the foot)."""
    return model.site_bodyid[model.sensor_objid[sensor_ids]]


def feet_in_contact(model: mujoco.MjModel, data: mujoco.MjData, bodies: np.ndarray) -> np.ndarray:
    """Per foot: does any of ``data``'s contacts involve a geom of that body (force or not)?"""
    contact = data.contact
    touching = np.concatenate([model.geom_bodyid[contact.geom1], model.geom_bodyid[contact.geom2]])
    return np.isin(bodies, touching)


def forward_touch(model: mujoco.MjModel, data: mujoco.MjData, addresses: np.ndarray, cold: bool = False) -> np.ndarray:
    """The touch readings that ``mj_forward`` computes on a copy of ``data`` (``data`` is left alone).

    :param cold: copy only the state and the controls (``mjSTATE_INTEGRATION`` but the warm start) into a fresh
        ``mjData``, so that the constraint solver starts from zero acceleration rather than from the last step's.
    """
    if cold:
        scratch = mujoco.MjData(model)
        signature = int(mujoco.mjtState.mjSTATE_INTEGRATION) & ~int(mujoco.mjtState.mjSTATE_WARMSTART)
        state = np.empty(mujoco.mj_stateSize(model, signature))
        mujoco.mj_getState(model, data, state, signature)
        mujoco.mj_setState(model, scratch, state, signature)
    else:
        scratch = copy.copy(data)  # all of mjData, the solver's warm start included
    mujoco.mj_forward(model, scratch)
    return scratch.sensordata[addresses].copy()


def relative_difference(readings: np.ndarray, reference: np.ndarray) -> float | None:
    """max |a - b| / b over the feet whose reference is > 0; None when some foot is on in one and off in the other."""
    if np.any((readings > 0) != (reference > 0)):
        return None
    on = reference > 0
    return float(np.max(np.abs(readings[on] - reference[on]) / reference[on], initial=0.0))


def worst(a: float | None, b: float | None) -> float | None:
    """The larger relative difference, None (on/off differs) above all."""
    return None if a is None or b is None else max(a, b)


def measure(env_id: str, steps: int, seed: int) -> dict[str, Any]:
    """Run one task and count, over ``steps`` agent steps, how its touch compares with each state (see the docstring)."""
    env = gym.make(env_id, sensors=SENSORS)
    twin = gym.make(env_id, sensors=SENSORS)  # unwrapped physics.step: the reference trajectory
    base = env.unwrapped
    physics = base.physics
    model = physics.model.ptr
    sensor_ids = np.asarray([physics.model.name2id(name, "sensor") for name in base.task_spec.touch_sensors])
    addresses = base._touch_addresses
    bodies = foot_bodies(model, sensor_ids)
    recorder = SubstepRecorder(physics)

    env.reset(seed=seed)
    twin.reset(seed=seed)
    env.action_space.seed(seed)
    counts = {
        "disagrees_returned_contacts": 0,
        "disagrees_earlier_contacts": 0,
        "earlier_contact_reading_zero": 0,  # of those: a contact one substep earlier that carries no force
        "equals_earlier_forward": 0,
        "equals_returned_forward": 0,
    }
    max_rel_returned_cold: float | None = 0.0
    for _ in range(steps):
        action = env.action_space.sample()
        obs, *_ = env.step(action)
        twin_obs, *_ = twin.step(action)
        assert all(np.array_equal(obs[key], twin_obs[key]) for key in SENSORS), (
            f"{env_id}: the substep wrapper changed the run"
        )
        forces = base.touch_forces().copy()
        assert np.array_equal(obs["touch"], touch_observation(forces))  # the observation is these readings
        on = forces > 0
        earlier = recorder.before_last
        assert earlier is not None
        on_earlier_contacts = feet_in_contact(model, earlier, bodies)
        counts["disagrees_returned_contacts"] += bool(np.any(on != feet_in_contact(model, physics.data.ptr, bodies)))
        counts["disagrees_earlier_contacts"] += bool(np.any(on != on_earlier_contacts))
        counts["earlier_contact_reading_zero"] += bool(np.any(on_earlier_contacts & ~on))
        counts["equals_earlier_forward"] += bool(np.array_equal(forces, forward_touch(model, earlier, addresses)))
        returned = forward_touch(model, physics.data.ptr, addresses)
        counts["equals_returned_forward"] += bool(np.array_equal(forces, returned))
        cold = forward_touch(model, physics.data.ptr, addresses, cold=True)
        max_rel_returned_cold = worst(max_rel_returned_cold, relative_difference(forces, cold))
    timestep = float(physics.model.opt.timestep)
    result = {
        "steps": steps,
        **counts,
        # None: some foot on/off differs from the cold recomputation at the returned state.
        "max_relative_difference_returned_cold_forward": max_rel_returned_cold,
        "physics_timestep_s": timestep,
        "substeps_per_control_step": round(base.control_dt / timestep),
        "action_repeat": base.action_repeat,
    }
    env.close()  # frees the physics: read it before
    twin.close()
    return result


def markdown_table(results: dict[str, dict[str, Any]]) -> str:
    """The docs/tasks.md table, plus a column for the readings against ``mj_forward`` at the returned state."""
    lines = [
        "| task | disagrees with the returned state's contacts | with the contacts one substep earlier "
        "| readings equal to `mj_forward`'s touch one substep earlier "
        "| equal to `mj_forward`'s touch at the returned state; from that state alone, cold |",
        "|---|---|---|---|---|",
    ]
    for name, r in results.items():
        n = r["steps"]
        earlier = f"{r['disagrees_earlier_contacts']}"
        if r["earlier_contact_reading_zero"]:
            earlier += f" ({r['earlier_contact_reading_zero']} with a contact that carries no force)"
        cold = r["max_relative_difference_returned_cold_forward"]
        cold_text = "on/off differs" if cold is None else f"within {cold:.3%}"
        lines.append(
            f"| {name.removesuffix('-v0')} | {r['disagrees_returned_contacts']} of {n} steps | {earlier} "
            f"| {r['equals_earlier_forward']} of {n} | {r['equals_returned_forward']} of {n}; {cold_text} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Measure every task, print the markdown table and write the JSON.

    :param argv: command-line arguments (None: ``sys.argv``).
    :return: the results written to JSON.
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=150, help="agent steps per task (default: 150)")
    parser.add_argument("--seed", type=int, default=0, help="reset(seed=) and action_space.seed() (default: 0)")
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS), help="env ids without the sb3_mib/ namespace")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)

    tasks = {name: measure(f"sb3_mib/{name}", args.steps, args.seed) for name in args.tasks}
    results: dict[str, Any] = {
        "steps": args.steps,
        "seed": args.seed,
        "sensors": list(SENSORS),
        "actions": "env.action_space.sample() after action_space.seed(seed)",
        "on": "touch reading > 0 N; a foot is in contact when any contact of data.contact involves its body",
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "mujoco": mujoco.__version__,
            "dm_control": version("dm_control"),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
        },
        "tasks": tasks,
    }
    print(markdown_table(tasks))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
