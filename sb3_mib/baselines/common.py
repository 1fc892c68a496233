"""What the paper's baselines share: per-modality encoders concatenated, the SAC-AE actor/critic, one train loop.

The paper (Appendix "Baseline Implementation") builds Vanilla SAC, DrQ and DB the same way: SAC-AE's conv
encoder for the image and MIB's 2-layer MLP for the proprioception, their codes CONCATENATED (no fusion MLP, no
bottleneck) and fed to SAC-AE's actor and critic, the encoders "optimized by the critic's gradient".

    c_t^i = e_i(o_t^i), c_t^p = e_p(o_t^p)      the same ConvEncoder / VectorEncoder as MIB
    s_t   = [c_t^i, c_t^p]                      :class:`ConcatExtractor`; the actor and Q networks take s_t

:class:`ConcatSAC` is :class:`sb3_mib.SAC`'s update without the MIB loss (the routing of its Non-Loss ablation:
the critic trains the encoders, the actor sees s_t detached, targets by EMA), generalised to DrQ's averaging
(Yarats et al. 2021, Algorithm 1): the target Q is the mean over ``target_augmentations`` (K) random shifts of
the next observation, and the Q loss the mean over ``q_augmentations`` (M) random shifts of the observation.
K = M = 1 is plain SAC-AE-style SAC. Both sets of augmented copies go through the encoders as one batch.

One hook lets a baseline add its representation learning without a second train loop: ``_auxiliary_loss`` (a loss
minimised by ``auxiliary_optimizer`` over ``_auxiliary_params`` from the same forward pass; DB and MuMMI).

What the actor reads is the policy's ``actor_encoder``, as for MIB: by default (``"shared"``) the critic's s_t,
detached as a whole, so that no actor gradient reaches any encoder parameter; with ``"sac_ae"`` (SAC-AE's and
DrQ's code) its own copy of the encoder above the conv trunks, trained by the actor loss, on the tied convs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, GymEnv, Schedule
from torch import nn

from sb3_mib.augment import random_shift
from sb3_mib.encoders import modality_encoders, sac_ae_weight_init
from sb3_mib.mib.policies import SharedEncoderPolicy
from sb3_mib.mib.sac import SAC


class ConcatExtractor(BaseFeaturesExtractor):
    """Per-key encoders whose codes are concatenated: ``s_t = [c_t^i, c_t^p]`` (the baselines' representation).

    :param observation_space: a ``spaces.Dict`` holding at least the keys named below
    :param image_keys: keys of uint8 channel-first images, each encoded by its own :class:`~sb3_mib.encoders.ConvEncoder`
    :param vector_keys: keys of 1-D vectors, each encoded by a :class:`~sb3_mib.encoders.VectorEncoder`
    :param encoder_feature_dim: size of each per-modality code (50); ``features_dim`` is this times the number of keys
    :param vector_hidden_dim: hidden width of the vector encoders (512)
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        image_keys: Sequence[str] = ("image",),
        vector_keys: Sequence[str] = ("proprio",),
        encoder_feature_dim: int = 50,
        vector_hidden_dim: int = 512,
    ):
        encoders = modality_encoders(observation_space, image_keys, vector_keys, encoder_feature_dim, vector_hidden_dim)
        super().__init__(observation_space, encoder_feature_dim * len(encoders))
        self.image_keys, self.vector_keys = tuple(image_keys), tuple(vector_keys)
        self.encoders = encoders
        self.apply(sac_ae_weight_init)

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:  # type: ignore[override]
        """The concatenated codes ``[c_t^i, c_t^p]`` in the order image keys, then vector keys."""
        return th.cat([encoder(observations[key]) for key, encoder in self.encoders.items()], dim=1)


class ConcatPolicy(SharedEncoderPolicy):
    """SAC-AE's actor and critic on concatenated codes; train it with :class:`ConcatSAC` (or a subclass).

    The critic (and its optimizer) owns the encoder; the actor shares it but its optimizer holds only the
    actor's own layers, and :class:`ConcatSAC` feeds it detached features.

    :param features_extractor_class: the encoder class (:class:`ConcatExtractor` or a subclass)
    :param kwargs: :class:`~sb3_mib.mib.policies.SharedEncoderPolicy`'s arguments (``net_arch``, ``image_keys``, ...)
    """

    encoder: ConcatExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = ConcatExtractor,
        **kwargs: Any,
    ):
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )

    @property
    def target_encoder(self) -> ConcatExtractor:
        """The EMA copy of the encoder, used on next observations."""
        return self.critic_target.features_extractor  # type: ignore[return-value]


def _repeat(tensor: th.Tensor, copies: int) -> th.Tensor:
    return tensor if copies == 1 else tensor.repeat(copies, *([1] * (tensor.dim() - 1)))


class ConcatSAC(SAC):
    """SAC-AE-style SAC on :class:`ConcatPolicy`, with DrQ's K/M averaging as an option; no auxiliary loss here.

    Defaults are the paper's SAC settings (those of :class:`sb3_mib.SAC`); the MIB arguments (``kl_coef``, ...)
    do not exist here. Subclasses add a representation loss through :meth:`_auxiliary_loss`.

    :param target_augmentations: K, the number of random shifts of the next observation whose targets are averaged
    :param q_augmentations: M, the number of random shifts of the observation whose Q losses are averaged
    :param image_pad: random-shift padding in pixels for image keys (0 turns augmentation off)
    :param encoder_tau: EMA rate of the target encoder
    :param actor_update_interval: update the actor and the temperature every this many gradient steps

    The other arguments are :class:`stable_baselines3.SAC`'s.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"ConcatPolicy": ConcatPolicy}
    frame_once_policies: ClassVar[tuple[type[BasePolicy], ...]] = (ConcatPolicy,)
    policy: ConcatPolicy  # type: ignore[assignment]
    # Adam betas of the temperature: SAC-AE's (beta1 = 0.5); DrQ keeps Adam's defaults.
    temperature_betas: ClassVar[tuple[float, float]] = (0.5, 0.999)

    def __init__(
        self,
        policy: str | type[ConcatPolicy],
        env: GymEnv | str,
        image_pad: int = 0,
        target_augmentations: int = 1,
        q_augmentations: int = 1,
        **kwargs: Any,
    ):
        if target_augmentations < 1 or q_augmentations < 1:
            raise ValueError(
                "target_augmentations (K) and q_augmentations (M) must be >= 1, "
                f"got {target_augmentations} and {q_augmentations}."
            )
        mib_arguments = sorted({"kl_coef", "mib_loss", "mib_learning_rate"} & set(kwargs))
        if mib_arguments:
            raise TypeError(f"{type(self).__name__} has no MIB objective: {', '.join(mib_arguments)} do not apply here.")
        self.target_augmentations = target_augmentations
        self.q_augmentations = q_augmentations
        # sb3_mib.SAC's constructor (the paper's SAC defaults), its MIB objective off.
        super().__init__(policy, env, image_pad=image_pad, mib_loss=False, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()  # SB3's setup (sb3_mib.SAC adds nothing for a non-MIB policy)
        if not isinstance(self.policy, ConcatPolicy):
            raise ValueError(
                f"{type(self).__name__} trains a ConcatPolicy (policy='ConcatPolicy'); got {type(self.policy).__name__}."
            )
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1), betas=self.temperature_betas)
        policy = self.policy
        self._q_params = [p for q in policy.critic.q_networks for p in q.parameters()]
        self._q_target_params = [p for q in policy.critic_target.q_networks for p in q.parameters()]
        self._encoder_params = list(policy.encoder.parameters())
        self._encoder_target_params = list(policy.target_encoder.parameters())
        self._critic_params = [p for group in policy.critic.optimizer.param_groups for p in group["params"]]
        self._actor_params = [p for group in policy.actor.optimizer.param_groups for p in group["params"]]
        # Set by subclasses with a representation loss (see _auxiliary_loss).
        self.auxiliary_optimizer: th.optim.Optimizer | None = None
        self._auxiliary_params: list[nn.Parameter] = []

    def _augmented(self, observations: dict[str, th.Tensor], copies: int) -> dict[str, th.Tensor]:
        """``copies`` independently random-shifted copies of the batch, stacked along the batch axis, then scaled."""
        stacked = {key: _repeat(value, copies) for key, value in observations.items()}
        for key in self.policy.encoder.image_keys:
            stacked[key] = random_shift(stacked[key], self.image_pad)
        return self._preprocess(stacked)

    def _target_q(
        self,
        next_inputs: dict[str, th.Tensor],
        rewards: th.Tensor,
        dones: th.Tensor,
        discounts: th.Tensor | float,
        ent_coef: th.Tensor,
        next_features: tuple[th.Tensor, th.Tensor] | None = None,
    ) -> th.Tensor:
        """The soft TD target averaged over the K augmented copies in ``next_inputs`` (DrQ's Eq. for y); ``[B, 1]``.

        :param next_features: the actor's and the target encoder's features of ``next_inputs``, when already computed
        """
        policy = self.policy
        with th.no_grad():
            if next_features is None:
                next_features = (policy.actor_extractor(next_inputs), policy.target_encoder(next_inputs))
            actor_features, target_features = next_features
            next_actions, next_log_prob = policy.actor.action_log_prob_from_features(actor_features)
            next_q = policy.q_values(target_features, next_actions, target=True).min(dim=1, keepdim=True).values
            next_v = (next_q - ent_coef * next_log_prob.reshape(-1, 1)).view(self.target_augmentations, -1, 1).mean(dim=0)
            return rewards + (1 - dones) * discounts * next_v

    def _next_actor_features(self, next_inputs: dict[str, th.Tensor]) -> tuple[th.Tensor, Any]:
        """The actor's features of the next observations for the TD target (no gradient), and what the auxiliary loss
        may reuse of that forward pass (``next_online`` of :meth:`_auxiliary_loss`; None here)."""
        with th.no_grad():
            return self.policy.actor_extractor(next_inputs), None

    def _auxiliary_loss(
        self,
        features: th.Tensor,
        actions: th.Tensor,
        next_inputs: dict[str, th.Tensor],
        metrics: dict[str, th.Tensor],
        next_target_features: th.Tensor | None = None,
        next_online: Any = None,
    ) -> th.Tensor | None:
        """A representation loss that ``auxiliary_optimizer`` minimises over ``_auxiliary_params``; None: none.

        :param features: the first augmented copy's online features (with gradient)
        :param actions: the minibatch's actions
        :param next_inputs: the K augmented, preprocessed copies of the next observations, stacked
        :param metrics: where to put the step's loss terms to log (name -> 0-d tensor)
        :param next_target_features: the target encoder's features of ``next_inputs``, when the step computed them
        :param next_online: what :meth:`_next_actor_features` kept of its forward pass, when the step ran it
        """
        return None

    def _update(self, data: DictReplayBufferSamples, update_actor: bool, update_targets: bool) -> dict[str, th.Tensor]:
        """One gradient step: DrQ's averaged critic loss, the auxiliary loss if any, the actor, the targets."""
        policy = self.policy
        metrics: dict[str, th.Tensor] = {}
        n_q = self.q_augmentations
        discounts = data.discounts if data.discounts is not None else self.gamma
        ent_coef = th.exp(self.log_ent_coef.detach()) if self.log_ent_coef is not None else self.ent_coef_tensor

        next_inputs = self._augmented(data.next_observations, self.target_augmentations)  # type: ignore[arg-type]
        # The next observations go through each encoder once, for the TD target and the auxiliary loss alike.
        with th.no_grad():
            next_target_features = policy.target_encoder(next_inputs)
        next_actor_features, next_online = self._next_actor_features(next_inputs)
        next_features = (next_actor_features, next_target_features)
        target_q = self._target_q(next_inputs, data.rewards, data.dones, discounts, ent_coef, next_features)
        # M augmented copies of the observation in one batch; the first copy also feeds the actor.
        inputs = self._augmented(data.observations, n_q)  # type: ignore[arg-type]
        features = policy.encoder(inputs)
        current_q = policy.q_values(features, _repeat(data.actions, n_q))
        # SAC-AE's critic loss (sum over the Q networks of their MSE), averaged over the M copies (DrQ).
        critic_loss = (current_q - _repeat(target_q, n_q)).pow(2).mean(dim=0).sum()
        metrics["critic_loss"] = critic_loss.detach()
        batch = data.actions.shape[0]
        first = features[:batch]

        auxiliary = self._auxiliary_loss(first, data.actions, next_inputs, metrics, next_target_features, next_online)
        self._update_critic(critic_loss, auxiliary, self._auxiliary_params)
        first_inputs = {key: value[:batch] for key, value in inputs.items()}
        self._update_actor_and_targets(update_actor, update_targets, first, first_inputs, ent_coef, metrics)
        return metrics

    def _optimizers(self) -> dict[str, th.optim.Optimizer]:
        optimizers = super()._optimizers()
        if self.auxiliary_optimizer is not None:
            optimizers["representation"] = self.auxiliary_optimizer
        return optimizers

    def _excluded_save_params(self) -> list[str]:
        # The MIB arguments sb3_mib.SAC sets are meaningless here; __init__ sets them again on load.
        return [*super()._excluded_save_params(), "kl_coef", "mib_learning_rate", "_auxiliary_params"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        if self.auxiliary_optimizer is not None:
            state_dicts.append("auxiliary_optimizer")
        return state_dicts, variables
