"""MuMMI's objective (Chen et al., ICRA 2021, "Multi-Modal Mutual Information Training") on SAC, as a baseline.

MuMMI's representation, as in its official code (``mummi.py``, ``models.py``), with our encoders:

    c_t^m = e_m(o_t^m)                         per-modality encoders (MIB's ConvEncoder / VectorEncoder)
    (mu_m, sigma_m) = expert_m(c_t^m)          an MLP per modality, sigma = softplus + 0.1 ("Embed2prob")
    j_t = sum_m (mu_m / sigma_m) / (sum_m 1 / sigma_m + 0.01)      product-of-experts fusion (MuMMI's "basic" PoE,
                                                                    weights 1/sigma; 0.01 acts as a zero-mean prior)
    L = - sum_m InfoNCE( g(j_t), mu_m )        g: Linear + ReLU ("z2embed"); score h[b, l] = -|| g(j_b) - mu_m[l] ||^2
                                                (the "mse" kernel: it pulls each expert's mean towards the fused code)

SAC's actor and critic take j_t; the critic loss and L train the encoders and the experts (L with its own Adam at
MIB's rate 1e-4); the actor sees j_t detached. Random shift (pad 4) as in MIB's pipeline.

How this differs from MuMMI's original (Dreamer-based, TensorFlow, which the paper ran): there j_t is the input of
a recurrent state-space model whose latent state (trained with a KL to its prior and reward prediction) feeds an
actor-critic learned in imagination, and the InfoNCE contrasts g(latent state) rather than g(j_t) with the
experts. Here there is no world model: SAC on j_t, and the critic's TD loss replaces reward prediction. MuMMI's
per-modality weights of the InfoNCE (0.001 for touch) become one weight per loss, ``contrastive_coef``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from torch import nn
from torch.nn import functional as F

from sb3_mib import losses
from sb3_mib.baselines.common import ConcatExtractor, ConcatPolicy, ConcatSAC
from sb3_mib.encoders import sac_ae_weight_init


class PoEExtractor(BaseFeaturesExtractor):
    """Per-modality encoders and Gaussian experts fused by a product of experts: ``forward`` returns j_t.

    :param observation_space: a ``spaces.Dict`` holding at least the keys named below
    :param image_keys: keys of uint8 channel-first images
    :param vector_keys: keys of 1-D vectors
    :param latent_dim: size of each expert's Gaussian and of j_t (50)
    :param encoder_feature_dim: size of each per-modality code c_t^m (50)
    :param vector_hidden_dim: hidden width of the vector encoders (512)
    :param expert_hidden_dim: hidden width of each expert MLP (1024, as MuMMI's Embed2prob)
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        image_keys: Sequence[str] = ("image",),
        vector_keys: Sequence[str] = ("proprio",),
        latent_dim: int = 50,
        encoder_feature_dim: int = 50,
        vector_hidden_dim: int = 512,
        expert_hidden_dim: int = 1024,
    ):
        super().__init__(observation_space, latent_dim)
        # The per-key encoders and their checks are the concatenation baselines' (their outputs are not concatenated).
        self.codes = ConcatExtractor(observation_space, image_keys, vector_keys, encoder_feature_dim, vector_hidden_dim)
        self.image_keys, self.vector_keys = self.codes.image_keys, self.codes.vector_keys
        self.experts = nn.ModuleDict(
            {
                key: nn.Sequential(
                    nn.Linear(encoder_feature_dim, expert_hidden_dim), nn.ReLU(), nn.Linear(expert_hidden_dim, 2 * latent_dim)
                )
                for key in self.codes.encoders
            }
        )
        self.experts.apply(sac_ae_weight_init)

    def expert_distributions(self, observations: dict[str, th.Tensor]) -> tuple[th.Tensor, th.Tensor]:
        """Means and standard deviations of the per-modality experts, each ``[n_modalities, B, latent_dim]``."""
        means, stds = [], []
        for key, encoder in self.codes.encoders.items():
            mean, pre_std = self.experts[key](encoder(observations[key])).chunk(2, dim=1)
            means.append(mean)
            stds.append(F.softplus(pre_std) + 0.1)
        return th.stack(means), th.stack(stds)

    @staticmethod
    def fuse(means: th.Tensor, stds: th.Tensor) -> th.Tensor:
        """MuMMI's product of experts: the 1/sigma-weighted mean of the experts' means (0.01: a zero-mean prior)."""
        weights = 1.0 / stds
        return (weights * means).sum(dim=0) / (weights.sum(dim=0) + 0.01)

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:  # type: ignore[override]
        """The fused code j_t."""
        return self.fuse(*self.expert_distributions(observations))


class MuMMIPolicy(ConcatPolicy):
    """SAC-AE's actor and critic on the product-of-experts code j_t, plus MuMMI's transform g of j_t.

    :param observation_space: as :class:`~sb3_mib.baselines.common.ConcatPolicy`
    :param action_space: as :class:`~sb3_mib.baselines.common.ConcatPolicy`
    :param lr_schedule: as :class:`~sb3_mib.baselines.common.ConcatPolicy`
    :param features_extractor_class: the encoder class (:class:`PoEExtractor` or a subclass)
    :param kwargs: :class:`~sb3_mib.baselines.common.ConcatPolicy`'s other arguments
    """

    encoder: PoEExtractor  # type: ignore[assignment]

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = PoEExtractor,
        **kwargs: Any,
    ):
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        assert isinstance(self.encoder, PoEExtractor), "features_extractor_class must subclass PoEExtractor"
        latent_dim = self.encoder.features_dim
        self.joint_transform = nn.Sequential(nn.Linear(latent_dim, latent_dim), nn.ReLU())  # MuMMI's z2embed
        self.joint_transform.apply(sac_ae_weight_init)

    def mummi_parameters(self) -> Iterator[nn.Parameter]:
        """What MuMMI's loss trains: the encoders, the experts and the transform g."""
        yield from self.encoder.parameters()
        yield from self.joint_transform.parameters()


def mse_scores(queries: th.Tensor, keys: th.Tensor) -> th.Tensor:
    """MuMMI's "mse" kernel: ``h[b, l] = -|| queries[b] - keys[l] ||^2`` as ``[B, B]`` logits."""
    return -th.cdist(queries, keys).pow(2)


class MuMMISAC(ConcatSAC):
    """SAC on MuMMI's product-of-experts code, with MuMMI's InfoNCE between the joint and each modality's expert.

    :param policy: the policy (``"MuMMIPolicy"``)
    :param env: the training env
    :param contrastive_coef: weight of the InfoNCE terms (1, MuMMI's weight for images and depth)
    :param mummi_learning_rate: learning rate of the MuMMI optimizer (Adam; 1e-4, MIB's)
    :param image_pad: random-shift padding in pixels (4)
    :param kwargs: :class:`~sb3_mib.baselines.common.ConcatSAC`'s other arguments
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MuMMIPolicy": MuMMIPolicy}
    policy: MuMMIPolicy  # type: ignore[assignment]

    def __init__(
        self,
        policy: str | type[MuMMIPolicy],
        env: GymEnv | str,
        contrastive_coef: float = 1.0,
        mummi_learning_rate: float = 1e-4,
        image_pad: int = 4,
        **kwargs: Any,
    ):
        if contrastive_coef < 0:
            raise ValueError(f"contrastive_coef must be >= 0, got {contrastive_coef}.")
        self.contrastive_coef = contrastive_coef
        self.mummi_learning_rate = mummi_learning_rate
        super().__init__(policy, env, image_pad=image_pad, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        if not isinstance(self.policy, MuMMIPolicy):
            raise ValueError(f"MuMMISAC trains a MuMMIPolicy (policy='MuMMIPolicy'); got {type(self.policy).__name__}.")
        self._auxiliary_params = list(self.policy.mummi_parameters())
        self.auxiliary_optimizer = th.optim.Adam(self._auxiliary_params, lr=self.mummi_learning_rate)
        self._expert_means: th.Tensor | None = None

    def _encode(self, inputs: dict[str, th.Tensor]) -> th.Tensor:
        # One pass through the encoders gives both j_t (for the critic) and the experts' means (for the InfoNCE).
        means, stds = self.policy.encoder.expert_distributions(inputs)
        self._expert_means = means
        return self.policy.encoder.fuse(means, stds)

    def _auxiliary_loss(
        self, features: th.Tensor, actions: th.Tensor, next_inputs: dict[str, th.Tensor], metrics: dict[str, list[th.Tensor]]
    ) -> th.Tensor:
        """``contrastive_coef * sum_m InfoNCE(g(j_t), mu_m)`` with the mse kernel, on the first augmented copy."""
        assert self._expert_means is not None, "_encode runs before _auxiliary_loss"
        means = self._expert_means[:, : features.shape[0]]
        queries = self.policy.joint_transform(features)
        info_nce = th.stack([losses.info_nce_from_scores(mse_scores(queries, mean)) for mean in means])
        loss = self.contrastive_coef * info_nce.sum()
        for key, value in zip(self.policy.encoder.codes.encoders, info_nce, strict=True):
            metrics[f"mummi_info_nce_{key}"].append(value.detach())
        metrics["mummi_loss"].append(loss.detach())
        self._expert_means = None
        return loss

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_expert_means"]
