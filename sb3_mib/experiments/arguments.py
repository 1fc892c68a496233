"""Helpers of the command lines (``python -m sb3_mib.evaluate``, ``python -m sb3_mib.plots``, the benchmarks)."""

from __future__ import annotations

import difflib
from collections.abc import Sequence
from typing import Any


def parse_key_values(values: Sequence[str], option: str = "--env-kwargs") -> dict[str, Any]:
    """Parse ``key:value`` pairs the way rl-zoo3's ``StoreDict`` does (the value is a Python expression), except that
    a bare word is taken as a string: ``precision:bf16`` as ``precision:"'bf16'"``.

    :param values: the pairs
    :param option: the command-line option they came from (for the error)
    :raises ValueError: for an item without ``:``
    """
    result: dict[str, Any] = {}
    for item in values:
        key, sep, value = item.partition(":")
        if not sep:
            raise ValueError(f"{option} expects key:value, got {item!r}")
        result[key] = value if value.isidentifier() and value not in {"True", "False", "None"} else eval(value)
    return result


def check_env_id(env_id: str) -> None:
    """Raise a ValueError naming the closest registered id when ``env_id`` is unknown.

    :param env_id: a Gymnasium env id.
    """
    import gymnasium as gym  # the sb3_mib/... ids are registered: importing this module imported sb3_mib

    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=3)
        ours = sorted(name for name in gym.registry if name.startswith("sb3_mib/"))
        raise ValueError(f"unknown task {env_id!r}; did you mean {close or ours}? (sb3-mib's tasks: {ours})")
