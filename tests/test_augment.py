"""Random shift equals DrQ's replicate-pad-and-crop."""

from __future__ import annotations

import torch as th
from torch.nn import functional as F

from sb3_mib.nn.augment import random_shift


def test_random_shift_matches_pad_and_crop():
    images = th.randint(0, 256, (6, 9, 12, 12), dtype=th.uint8)
    shifted = random_shift(images, pad=4, generator=th.Generator().manual_seed(0))
    offsets = th.randint(-4, 5, (6, 2), generator=th.Generator().manual_seed(0)) + 4
    padded = F.pad(images.float(), (4, 4, 4, 4), mode="replicate").to(th.uint8)
    expected = th.stack([padded[b, :, r : r + 12, c : c + 12] for b, (r, c) in enumerate(offsets.tolist())])
    assert shifted.dtype == th.uint8
    assert th.equal(shifted, expected)
    # Not the identity: at least one sample moved.
    assert not th.equal(shifted, images)


def test_random_shift_moves_all_frames_together_and_zero_pad_is_identity():
    frame = th.randint(0, 256, (4, 3, 10, 10), dtype=th.uint8)
    stack = frame.repeat(1, 3, 1, 1)
    shifted = random_shift(stack, pad=2)
    assert th.equal(shifted[:, :3], shifted[:, 3:6]) and th.equal(shifted[:, :3], shifted[:, 6:])
    assert random_shift(stack, pad=0) is stack
