"""Vanilla SAC, the paper's baseline without an auxiliary loss (You & Liu, Sec. 5 and Appendix "Baseline Implementation").

"We implement Vanilla SAC by performing the common implementation of SAC [SAC-AE] with one difference that the
agent inputs the concatenation of image representations and proprioceptive representations. Without additional
loss, the image and proprioception encoders are optimized purely by the critic's gradient." The main text adds
that it "directly operates from raw egocentric images and proprioception".

So: :class:`~sb3_mib.baselines.common.ConcatExtractor` (no fusion MLP, no bottleneck), SAC-AE routing (critic
trains the encoders, actor detached), the paper's SAC hyperparameters.

Random shift is OFF by default (``image_pad=0``). SAC-AE's pixel SAC has no augmentation, the paper says "raw"
images, and it introduces augmentation as DrQ's contribution; only its description of MIB's own preprocessing
mentions the shift. The text is not explicit, so ``image_pad=4`` (registry name ``vanilla_sac_shift``) gives
the other reading; the difference from MIB's Non-Loss ablation is then only fusion MLP versus concatenation.
"""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.type_aliases import GymEnv

from sb3_mib.baselines.common import ConcatPolicy, ConcatSAC


class VanillaSAC(ConcatSAC):
    """SAC on concatenated image and proprio codes, encoders trained by the critic alone, no augmentation by default.

    :param policy: the policy (``"ConcatPolicy"``)
    :param env: the training env
    :param image_pad: random-shift padding in pixels (0: raw images, the paper's reading; see the module docstring)
    :param kwargs: :class:`~sb3_mib.baselines.common.ConcatSAC`'s other arguments; K = M = 1 augmented copies
    """

    def __init__(self, policy: str | type[ConcatPolicy], env: GymEnv | str, image_pad: int = 0, **kwargs: Any):
        super().__init__(policy, env, image_pad=image_pad, **kwargs)
