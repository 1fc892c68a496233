"""The tasks: hurdle walker/cheetah and the Ant corridor as Gymnasium Dict-observation envs.

``register_envs`` is imported eagerly and is cheap; everything that needs mujoco/dm_control
(``make_env``, ``EgocentricEnv``) is imported on first use so that ``import sb3_mib`` stays light.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from sb3_mib.envs.registration import TASK_IDS, register_envs

if TYPE_CHECKING:
    from sb3_mib.envs.egocentric import TASKS, EgocentricEnv, make_env
    from sb3_mib.envs.perturbations import ProprioNoise

_LAZY = {
    "make_env": "sb3_mib.envs.egocentric",
    "EgocentricEnv": "sb3_mib.envs.egocentric",
    "TASKS": "sb3_mib.envs.egocentric",
    "ProprioNoise": "sb3_mib.envs.perturbations",
}

__all__ = ["TASKS", "TASK_IDS", "EgocentricEnv", "ProprioNoise", "make_env", "register_envs"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'sb3_mib.envs' has no attribute {name!r}")
