"""MuMMI's objective (Chen et al., ICRA 2021, "Multi-Modal Mutual Information Training") on SAC, as a baseline.

MuMMI's representation, as in its official code (``mummi.py``, ``models.py``), with our encoders:

    c_t^m = e_m(o_t^m)                         per-modality encoders (MIB's ConvEncoder / VectorEncoder)
    (mu_m, sigma_m) = expert_m(c_t^m)          an MLP per modality, sigma = softplus + 0.1 ("Embed2prob")
    j_t = sum_m (mu_m / sigma_m) / (sum_m 1 / sigma_m + 0.01)      product-of-experts fusion (MuMMI's "basic" PoE,
                                                                    weights 1/sigma; 0.01 acts as a zero-mean prior)
    s_{t+1} = P(j_t, a_t)                      a transition MLP, the one-step stand-in for MuMMI's recurrent latent state
    L = - sum_m InfoNCE( g(s_{t+1}), mu_m(o_{t+1}) )     g: Linear + ReLU ("z2embed"); the mse kernel
          h[b, l] = -|| g(s_{t+1})[b] - mu_m(o_{t+1})[l] ||^2, the B - 1 other next observations as negatives

SAC's actor and critic take j_t; the critic loss and L train the encoders and the experts (L, with P and g, by its
own Adam at MIB's rate 1e-4); the actor loss trains no encoder parameter (it reads j_t detached, or its own copy
of the encoder above the tied convs with ``actor_encoder="sac_ae"``). Random shift (pad 4) as in MIB's pipeline; the keys are
the online experts on the first of the K shifted copies of o_{t+1} that the TD target reads.

Why this task. MuMMI contrasts g(latent state) with the experts of the step the state describes. That state is its
RSSM's posterior: the deterministic part comes from the previous state and action through a GRU, and the stochastic
part, which does see the fused code, is held near the prior p(s_t | s_{t-1}, a_{t-1}) by the KL term (3 free nats),
so the state is mostly a prediction from the past and the action that each expert must agree with. Our first version
contrasted g(j_t) with the mu_m that j_t averages: the query contained its keys, and on Hurdle Walker Walk the
proprio term reached 92-94% accuracy (batch 128, seeds 0 and 1) within 1000 updates, an easy match, since j_t is
computed from its keys. Here the query is a prediction from the current code and the action, as the RSSM's prior (so
P takes a_t), and the keys are the experts of the next observation, which the query has not seen (the same probe:
38-42% after 1000 updates).

Why online keys. In MuMMI the InfoNCE's gradient reaches the experts' means (its world model has no target network):
the mse kernel pulls every modality's expert towards one shared predicted code, the consistency between modalities
that is MuMMI's point. With the EMA target encoder's experts as keys (as MIB's and DB's InfoNCE) the experts would
be trained through the query only; in our probe the task was then learned far more slowly (Hurdle Walker Walk, 1000
updates, seed 0: 7% proprio accuracy against 38%, and the proprio InfoNCE above its chance value log B). The cost:
one more pass of the encoders, forward and backward, over B next observations.

What remains different from MuMMI's original (Dreamer-based, TensorFlow, which the paper ran): no world model. The
prediction is one step from j_t, whose only memory is the frame stack, not a recurrent state over 50-step sequences;
it is deterministic (no stochastic state, no KL to a prior, so none of the posterior's few nats about the current
step); there is no reward prediction (the critic's TD loss stands in for it), and the actor and critic are SAC on
j_t rather than learned in imagination from the latent state. MuMMI's negatives are all B x T steps
of its sequences (neighbouring steps of one episode among them); ours are the minibatch's other transitions. MuMMI's
masks for missing modalities (its flags) are absent, and its per-modality weights of the InfoNCE (0.001 for touch)
become one weight for all, ``contrastive_coef``. Its kernels are "mse" (the one it trains with, kept here) and
"bilinear" (a plain dot product).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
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
    """SAC-AE's actor and critic on the product-of-experts code j_t, plus MuMMI's transform g and a transition P.

    :param observation_space: as :class:`~sb3_mib.baselines.common.ConcatPolicy`
    :param action_space: as :class:`~sb3_mib.baselines.common.ConcatPolicy`
    :param lr_schedule: as :class:`~sb3_mib.baselines.common.ConcatPolicy`
    :param features_extractor_class: the encoder class (:class:`PoEExtractor` or a subclass)
    :param transition_hidden_dim: hidden width of the transition P (200, the width of MuMMI's RSSM)
    :param kwargs: :class:`~sb3_mib.baselines.common.ConcatPolicy`'s other arguments
    """

    encoder: PoEExtractor  # type: ignore[assignment]

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = PoEExtractor,
        transition_hidden_dim: int = 200,
        **kwargs: Any,
    ):
        self.transition_hidden_dim = transition_hidden_dim
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        assert isinstance(self.encoder, PoEExtractor), "features_extractor_class must subclass PoEExtractor"
        latent_dim = self.encoder.features_dim
        # P: the one-step stand-in for the RSSM's prior, s_{t+1} from (j_t, a_t).
        self.transition = nn.Sequential(
            nn.Linear(latent_dim + get_action_dim(self.action_space), self.transition_hidden_dim),
            nn.ReLU(),
            nn.Linear(self.transition_hidden_dim, latent_dim),
        )
        self.joint_transform = nn.Sequential(nn.Linear(latent_dim, latent_dim), nn.ReLU())  # MuMMI's z2embed
        for module in (self.transition, self.joint_transform):
            module.apply(sac_ae_weight_init)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(transition_hidden_dim=self.transition_hidden_dim)
        return data

    def contrastive_queries(self, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """MuMMI's queries ``g(P(j_t, a_t))``, ``[B, latent_dim]``.

        :param features: ``[B, latent_dim]`` the fused codes j_t
        :param actions: ``[B, action_dim]`` the actions taken (scaled to [-1, 1], as the replay buffer holds them)
        """
        return self.joint_transform(self.transition(th.cat([features, actions], dim=1)))

    def representation_parameters(self) -> Iterator[nn.Parameter]:
        """What MuMMI's loss trains: the encoders, the experts, the transition P and the transform g."""
        yield from self.encoder.parameters()
        yield from self.transition.parameters()
        yield from self.joint_transform.parameters()


def mse_scores(queries: th.Tensor, keys: th.Tensor) -> th.Tensor:
    """MuMMI's "mse" kernel: ``h[b, l] = -|| queries[b] - keys[l] ||^2`` as ``[B, B]`` logits."""
    return -th.cdist(queries, keys).pow(2)


class MuMMISAC(ConcatSAC):
    """SAC on MuMMI's product-of-experts code, with MuMMI's InfoNCE between the predicted next state and each expert.

    :param policy: the policy (``"MuMMIPolicy"``)
    :param env: the training env
    :param contrastive_coef: weight of the InfoNCE terms (1, MuMMI's weight for images and depth)
    :param mummi_learning_rate: learning rate of the MuMMI optimizer (Adam; 1e-4, MIB's)
    :param image_pad: random-shift padding in pixels (4)
    :param kwargs: :class:`~sb3_mib.baselines.common.ConcatSAC`'s other arguments
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MuMMIPolicy": MuMMIPolicy}
    engine_policy = MuMMIPolicy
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

    def _make_representation_optimizer(self) -> th.optim.Optimizer:
        return th.optim.Adam(self.policy.representation_parameters(), lr=self.mummi_learning_rate)

    def _representation_loss(
        self,
        features: th.Tensor,
        actions: th.Tensor,
        next_inputs: dict[str, th.Tensor],
        next_target_features: th.Tensor,
        metrics: dict[str, th.Tensor],
    ) -> th.Tensor:
        """``contrastive_coef * sum_m InfoNCE(g(P(j_t, a_t)), mu_m(o_{t+1}))``, mse kernel, first augmented copy."""
        policy = self.policy
        batch = actions.shape[0]
        # The online experts, with gradient: the mse kernel pulls each one towards the shared prediction (MuMMI's point).
        next_means, _ = policy.encoder.expert_distributions({key: value[:batch] for key, value in next_inputs.items()})
        queries = policy.contrastive_queries(features, actions)
        scores = [mse_scores(queries, means) for means in next_means]
        info_nce = th.stack([losses.info_nce_from_scores(score) for score in scores])
        loss = self.contrastive_coef * info_nce.sum()
        for key, value, score in zip(policy.encoder.codes.encoders, info_nce, scores, strict=True):
            metrics[f"mummi_info_nce_{key}"] = value.detach()
            metrics[f"mummi_info_nce_accuracy_{key}"] = losses.contrastive_accuracy(score.detach())
        metrics["mummi_loss"] = loss.detach()
        return loss
