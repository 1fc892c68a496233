"""Gymnasium registration of the tasks; imports nothing heavy (entry points are strings)."""

from __future__ import annotations

import gymnasium as gym

NAMESPACE = "sb3_mib"

# env id -> the task name that `sb3_mib.envs.egocentric.make_env` builds.
TASK_IDS = {
    f"{NAMESPACE}/HurdleWalkerWalk-v0": "hurdle_walker_walk",
    f"{NAMESPACE}/HurdleWalkerRun-v0": "hurdle_walker_run",
    f"{NAMESPACE}/HurdleCheetahRun-v0": "hurdle_cheetah_run",
    f"{NAMESPACE}/AntEmpty-v0": "ant_empty",
    f"{NAMESPACE}/WalkerWalk-v0": "walker_walk",
    f"{NAMESPACE}/WalkerRun-v0": "walker_run",
    f"{NAMESPACE}/CheetahRun-v0": "cheetah_run",
}


def register_envs() -> None:
    """Register the ``sb3_mib/...`` env ids with Gymnasium (idempotent, cheap).

    No ``max_episode_steps`` is registered: the episode length is fixed in control steps by the
    underlying dm_env's time limit (1000; Ant 999), which ends the episode with ``truncated=True`` at
    ``ceil(control steps / action_repeat)`` agent steps for any ``action_repeat`` the user picks.
    """
    for env_id, task in TASK_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point="sb3_mib.envs.egocentric:make_env", kwargs={"task": task})


def default_action_repeat(env_id: str) -> int:
    """The task's default action repeat (the paper's), or 1 for an env that is not one of sb3-mib's.

    :param env_id: a registered env id.
    """
    task = gym.spec(env_id).kwargs.get("task")
    if not env_id.startswith(f"{NAMESPACE}/") or task is None:
        return 1
    from sb3_mib.envs.egocentric import TASKS  # mujoco and dm_control: only when asked

    return TASKS[task].action_repeat
