"""What a gradient step hands a method's representation loss: :class:`StepBatch`.

The engine draws the step's views once (DrQ's M shifted copies of o_t, K of o_{t+1}; the counts live in the engine
only), encodes them once, and passes them all, so that a method's loss, whether it predicts the next step (MIB, DB,
MuMMI) or contrasts two views of the same step (CURL), needs no change to the engine's signature.
"""

from __future__ import annotations

from typing import NamedTuple

import torch as th

__all__ = ["StepBatch"]


class StepBatch(NamedTuple):
    """Every view of one gradient step's minibatch of B transitions (o_t, a_t, r_t, d_t, o_{t+1})."""

    observations: dict[str, th.Tensor]
    """The minibatch's observations as the buffer returns them (unshifted, unscaled): for a method's own views."""
    inputs: dict[str, th.Tensor]
    """The M random-shifted, preprocessed copies of o_t, stacked along the batch (``[M * B, ...]``)."""
    features: th.Tensor
    """The online encoder's features of ``inputs`` (``[M * B, D]``), with gradient: the critic's representation."""
    next_inputs: dict[str, th.Tensor]
    """The K random-shifted, preprocessed copies of o_{t+1}, stacked along the batch (``[K * B, ...]``)."""
    next_target_features: th.Tensor
    """The target encoder's features of ``next_inputs`` (``[K * B, D]``), without gradient."""
    actions: th.Tensor
    """``[B, action_dim]``, scaled to [-1, 1] as the buffer holds them."""
    rewards: th.Tensor
    """``[B, 1]``."""
    dones: th.Tensor
    """``[B, 1]``."""

    @property
    def batch_size(self) -> int:
        """B, the number of transitions."""
        return self.actions.shape[0]

    @property
    def first_features(self) -> th.Tensor:
        """The features of the first shifted copy of o_t (``[B, D]``): what the actor reads."""
        return self.features[: self.batch_size]

    def first_next_inputs(self) -> dict[str, th.Tensor]:
        """The first shifted copy of o_{t+1} (``[B, ...]`` per key): the one the TD target's first copy reads."""
        return {key: value[: self.batch_size] for key, value in self.next_inputs.items()}
