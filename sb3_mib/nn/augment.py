"""Random shift (DrQ, Yarats et al. 2021): pad by replication, then crop back at a random integer offset."""

from __future__ import annotations

import torch as th


def random_shift(images: th.Tensor, pad: int = 4, generator: th.Generator | None = None) -> th.Tensor:
    """Shift each image of the batch by an independent random integer offset in ``[-pad, pad]`` on both axes.

    Equivalent to DrQ's replicate-pad by ``pad`` and random crop back to ``H x W``: replication padding is
    the same as clamping the source indices, so no padded copy is made. All stacked frames (channels) of a
    sample move together.

    :param images: ``[B, C, H, W]`` batch of any dtype (uint8 stays uint8)
    :param pad: the largest shift in pixels (4 in the paper); 0 returns ``images`` unchanged
    :param generator: optional torch generator for reproducible shifts
    :return: a new ``[B, C, H, W]`` tensor of the same dtype
    """
    if pad == 0:
        return images
    batch, channels, height, width = images.shape
    offsets = th.randint(-pad, pad + 1, (batch, 2), device=images.device, generator=generator)
    rows = (th.arange(height, device=images.device) + offsets[:, :1]).clamp_(0, height - 1)  # [B, H]
    cols = (th.arange(width, device=images.device) + offsets[:, 1:]).clamp_(0, width - 1)  # [B, W]
    index = (rows[:, :, None] * width + cols[:, None, :]).view(batch, 1, height * width).expand(-1, channels, -1)
    return images.flatten(2).gather(2, index).view_as(images)
