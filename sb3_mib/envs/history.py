"""A history of the vector sensors (``vector_history=T`` of ``gym.make``): the "time-series" of the seed paper's future work.

The images come with a frame stack (``frame_stack``); :class:`VectorHistory` gives a vector sensor the same: its
last T readings, ``(T, d)`` float32, oldest first, filled with the first reading at reset (as the image stack is).
The transformer fusion (:class:`~sb3_mib.nn.fusion.TransformerFusion`) reads one token per step; the MLP fusion reads
the history flattened. Wrapped outside :class:`~sb3_mib.envs.perturbations.ProprioNoise`, so each reading keeps the
noise it was drawn with.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class VectorHistory(gym.ObservationWrapper):
    """``obs[key]`` of each of ``keys`` becomes its last ``steps`` readings, ``(steps, d)``, oldest first.

    :param env: an env with a ``spaces.Dict`` observation holding 1-D Boxes under ``keys``
    :param steps: readings kept (>= 1; 1 gives ``(1, d)``)
    :param keys: the vector sensors to keep a history of
    """

    def __init__(self, env: gym.Env, steps: int, keys: Sequence[str] = ("proprio",)):
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, spaces.Dict):
            raise ValueError(f"VectorHistory needs a Dict observation space, got {space}")
        if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
            raise ValueError(f"vector_history must be an integer >= 1, got {steps!r}")
        self.steps, self.keys = int(steps), tuple(keys)
        if not self.keys:
            raise ValueError(
                f"vector_history needs a vector sensor to keep a history of; the observation has {sorted(space.spaces)}. "
                "Add proprio or touch to sensors=, or leave vector_history at 1"
            )
        histories = {}
        for key in self.keys:
            box = space.spaces.get(key)
            if box is None:
                raise ValueError(
                    f"the observation has no vector sensor {key!r} to keep a history of (it has {sorted(space.spaces)}); "
                    "add one to sensors=, or leave vector_history at 1"
                )
            if not isinstance(box, spaces.Box) or len(box.shape) != 1:
                raise ValueError(f"VectorHistory needs 1-D vector sensors; {key!r} is {box}")
            shape = (self.steps, *box.shape)
            low, high = np.broadcast_to(box.low, shape), np.broadcast_to(box.high, shape)
            histories[key] = spaces.Box(low, high, dtype=box.dtype)  # type: ignore[arg-type]
        self.observation_space = spaces.Dict({**space.spaces, **histories})
        self._histories: dict[str, np.ndarray] = {}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        self._histories = {}  # the next observation fills each history
        return super().reset(seed=seed, options=options)

    def observation(self, observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        observation = dict(observation)
        for key in self.keys:
            reading = observation[key]
            history = self._histories.get(key)
            if history is None:
                history = self._histories[key] = np.repeat(reading[None], self.steps, axis=0)
            else:
                history[:-1] = history[1:]
                history[-1] = reading
            observation[key] = history.copy()
        return observation
