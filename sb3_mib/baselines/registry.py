"""The paper's contenders by name: MIB, its four ablations (Table "ablation") and the baselines (Table "performance").

A grid script builds any of them the same way::

    from sb3_mib.baselines.registry import make
    model = make("drq_sac", env, batch_size=128, seed=0)   # or "mib_non_kl", "vanilla_sac", ...

Names: ``mib``, ``mib_non_kl``, ``mib_non_loss``, ``mib_non_img``, ``mib_non_prop`` (sb3_mib.SAC),
``vanilla_sac``, ``vanilla_sac_shift``, ``drq_sac``, ``db_sac``, ``mummi_sac`` (sb3_mib.baselines), and beyond the
paper ``mib_four_sensors``: MIB on colour and depth images, proprioception and touch (the tasks' ``sensors=``).

``CONTENDERS[name]`` holds the algorithm class, the constructor arguments that make it that contender, the
paper's label, the rl-zoo3 algorithm that trains and loads it (the ablations are ``mib_sac`` runs with one
switch changed, e.g. ``-params kl_coef:0.0``) and the env options it needs (``env_kwargs``; only
``mib_four_sensors`` has any).
"""

from __future__ import annotations

import copy
from typing import Any, NamedTuple

from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.type_aliases import GymEnv

from sb3_mib.baselines.db_sac import DBSAC
from sb3_mib.baselines.drq_sac import DrQSAC
from sb3_mib.baselines.mummi_sac import MuMMISAC
from sb3_mib.baselines.vanilla_sac import VanillaSAC
from sb3_mib.mib.sac import SAC

FOUR_SENSOR_IMAGES = ("image", "depth")
FOUR_SENSOR_VECTORS = ("proprio", "touch")


class Contender(NamedTuple):
    """One method of the comparison."""

    algorithm: type[BaseAlgorithm]
    """The algorithm class."""
    kwargs: dict[str, Any]
    """Constructor arguments that make this contender (``policy`` included); copied by :func:`make`."""
    label: str
    """The name in the paper's tables."""
    zoo_algo: str
    """The rl-zoo3 ``--algo`` that trains and loads it."""
    env_kwargs: dict[str, Any] = {}
    """Env options the contender needs beyond the task's defaults (``mib_four_sensors``: the four sensors), merged
    into a grid's by ``benchmarks/learning.py``; with rl-zoo3, pass them as ``--env-kwargs``."""


CONTENDERS: dict[str, Contender] = {
    "mib": Contender(SAC, {"policy": "MIBPolicy"}, "MIB", "mib_sac"),
    "mib_non_kl": Contender(SAC, {"policy": "MIBPolicy", "kl_coef": 0.0}, "Non-KL", "mib_sac"),
    "mib_non_loss": Contender(SAC, {"policy": "MIBPolicy", "mib_loss": False}, "Non-Loss", "mib_sac"),
    "mib_non_img": Contender(SAC, {"policy": "MIBPolicy", "policy_kwargs": {"image_keys": ()}}, "Non-Img", "mib_sac"),
    "mib_non_prop": Contender(SAC, {"policy": "MIBPolicy", "policy_kwargs": {"vector_keys": ()}}, "Non-Prop", "mib_sac"),
    # The paper's future work (issue 19): MIB on colour and depth images, proprioception and the feet's touch.
    "mib_four_sensors": Contender(
        SAC,
        {"policy": "MIBPolicy", "policy_kwargs": {"image_keys": FOUR_SENSOR_IMAGES, "vector_keys": FOUR_SENSOR_VECTORS}},
        "MIB (4 sensors)",
        "mib_sac",
        {"sensors": (*FOUR_SENSOR_IMAGES, *FOUR_SENSOR_VECTORS)},
    ),
    "vanilla_sac": Contender(VanillaSAC, {"policy": "ConcatPolicy"}, "Vanilla SAC", "vanilla_sac"),
    # The other reading of the paper's Vanilla SAC: the same, with MIB's random shift (see vanilla_sac.py).
    "vanilla_sac_shift": Contender(
        VanillaSAC, {"policy": "ConcatPolicy", "image_pad": 4}, "Vanilla SAC (shift)", "vanilla_sac"
    ),
    "drq_sac": Contender(DrQSAC, {"policy": "ConcatPolicy"}, "DrQ", "drq_sac"),
    "db_sac": Contender(DBSAC, {"policy": "DBPolicy"}, "DB", "db_sac"),
    "mummi_sac": Contender(MuMMISAC, {"policy": "MuMMIPolicy"}, "MuMMI (SAC)", "mummi_sac"),
}


def _merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``overrides``, merging nested dicts (``policy_kwargs``, ``features_extractor_kwargs``)."""
    merged = copy.deepcopy(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def contender_kwargs(name: str, **overrides: Any) -> tuple[type[BaseAlgorithm], dict[str, Any]]:
    """The algorithm class of ``name`` and its constructor arguments with ``overrides`` merged in.

    The contender's own switches win over ``overrides`` (``make("mib_non_kl", env, kl_coef=1e-4)`` is refused),
    and nested dicts merge, so shared ``policy_kwargs`` (``net_arch``, ...) keep e.g. Non-Img's ``image_keys=()``.

    :param name: a key of :data:`CONTENDERS`
    :param overrides: constructor arguments shared by the grid (batch size, seed, policy_kwargs, ...)
    :raises KeyError: for an unknown name, listing the known ones
    :raises ValueError: when an override changes one of the contender's switches
    """
    if name not in CONTENDERS:
        raise KeyError(f"Unknown contender {name!r}; known: {sorted(CONTENDERS)}")
    contender = CONTENDERS[name]
    kwargs = _merge(overrides, contender.kwargs)
    clash = _merge(contender.kwargs, overrides)
    if clash != kwargs:
        raise ValueError(f"The overrides change what makes {name!r} that contender ({contender.kwargs}): {overrides}")
    return contender.algorithm, kwargs


def make(name: str, env: GymEnv | str, **overrides: Any) -> BaseAlgorithm:
    """Build the contender ``name`` on ``env`` (see :func:`contender_kwargs` for ``overrides``).

    :param name: a key of :data:`CONTENDERS`
    :param env: the training env
    :param overrides: further constructor arguments
    """
    algorithm, kwargs = contender_kwargs(name, **overrides)
    return algorithm(env=env, **kwargs)
