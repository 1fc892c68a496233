"""SAC with the Multimodal Information Bottleneck (You & Liu, Neural Networks; paper Algorithm 1).

``sb3_mib.SAC`` is SB3's SAC whose ``train()`` also minimises the MIB objective when the policy is a
:class:`~sb3_mib.mib.policies.MIBPolicy`. With any other policy (``"MultiInputPolicy"``, ...) it runs
SB3's own ``SAC.train``.

Defaults are the paper's (Table A.1 and the SAC-AE settings it inherits), not SB3's: lr 1e-3, buffer
100K, 1000 random steps, batch 128, Q target EMA 0.01 and encoder EMA 0.05 every 2 gradient steps, actor
and temperature updated every 2 gradient steps, initial temperature 0.1. The two intervals count gradient
steps across ``train()`` calls; with another policy SB3's ``train()`` counts within each call, so its target
interval defaults to SB3's 1 there (see ``target_update_interval``).
"""

from __future__ import annotations

import warnings
from collections import defaultdict
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import torch as th
from stable_baselines3 import SAC as SB3SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.sac.policies import SACPolicy

from sb3_mib import losses
from sb3_mib.augment import random_shift
from sb3_mib.buffers import FrameStackReplayBuffer
from sb3_mib.mib.policies import MIBPolicy, building_for_mib

SelfSAC = TypeVar("SelfSAC", bound="SAC")


class SAC(SB3SAC):
    """Soft Actor-Critic that trains the MIB representation (paper Sec. 4) alongside the agent.

    Every argument of :class:`stable_baselines3.SAC` is accepted (with the paper's defaults), plus:

    :param kl_coef: the paper's alpha, weight of the KL upper bound of I(z_t; c_t^p, c_t^i); 0 is the Non-KL ablation
    :param mib_loss: train the MIB objective; False is the Non-Loss ablation (encoders trained by the critic only)
    :param mib_learning_rate: learning rate of the MIB optimizer (Adam; 1e-4, constant: SB3's ``learning_rate``
        schedule drives the actor, the critic and the temperature only)
    :param encoder_tau: EMA rate of the target encoders and the target projection head (0.05)
    :param actor_update_interval: update the actor and the temperature every this many gradient steps (2)
    :param image_pad: random-shift padding in pixels for image keys (4; 0 turns augmentation off)
    :param target_update_interval: update the target networks every this many gradient steps. Default: 2 (the
        paper's) with sb3-mib's policies (``"MIBPolicy"`` and the baselines'), whose ``train()`` counts gradient
        steps across calls; 1 (SB3's) with other policies, since SB3's ``train()`` counts within each call, where
        any interval acts as 1 at ``gradient_steps=1`` (a warning says so if one is given)

    With ``"MIBPolicy"`` and an env that exposes ``frame_stack`` (all sb3-mib tasks), the replay buffer defaults
    to :class:`~sb3_mib.buffers.FrameStackReplayBuffer`, which stores each frame once (about 5.9x less memory than
    SB3's ``DictReplayBuffer``); pass ``replay_buffer_class=DictReplayBuffer`` to opt out.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {**SB3SAC.policy_aliases, "MIBPolicy": MIBPolicy}
    policy: MIBPolicy  # type: ignore[assignment]
    # The policies this class's own train() trains (subclasses name their own): the frame-once replay buffer is their
    # default, and their step intervals count gradient steps across train() calls.
    frame_once_policies: ClassVar[tuple[type[BasePolicy], ...]] = (MIBPolicy,)
    mib_optimizer: th.optim.Adam | None
    # Views of the policy's parameters, rebuilt by _setup_model: what each optimizer steps and each EMA moves.
    _q_params: list[th.Tensor]
    _q_target_params: list[th.Tensor]
    _encoder_params: list[th.Tensor]
    _encoder_target_params: list[th.Tensor]

    def __init__(
        self,
        policy: str | type[SACPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 100_000,
        learning_starts: int = 1000,
        batch_size: int = 128,
        tau: float = 0.01,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto_0.1",
        target_update_interval: int | None = None,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        kl_coef: float = 1e-4,
        mib_loss: bool = True,
        mib_learning_rate: float = 1e-4,
        encoder_tau: float = 0.05,
        actor_update_interval: int = 2,
        image_pad: int = 4,
        _init_setup_model: bool = True,
    ):
        if kl_coef < 0:
            raise ValueError(f"kl_coef (the paper's alpha) must be >= 0, got {kl_coef}; use 0 for the Non-KL ablation.")
        if not 0.0 < encoder_tau <= 1.0:
            raise ValueError(f"encoder_tau must be in (0, 1], got {encoder_tau}.")
        if image_pad < 0:
            raise ValueError(f"image_pad must be >= 0 pixels, got {image_pad}.")
        if actor_update_interval < 1 or (target_update_interval is not None and target_update_interval < 1):
            raise ValueError("actor_update_interval and target_update_interval must be >= 1.")
        self.kl_coef = kl_coef
        self.mib_loss = mib_loss
        self.mib_learning_rate = mib_learning_rate
        self.encoder_tau = encoder_tau
        self.actor_update_interval = actor_update_interval
        self.image_pad = image_pad
        self.mib_optimizer = None
        # Training metrics summed on the device between two log dumps (see _end_train).
        self._metric_sums: dict[str, th.Tensor] = {}
        self._metric_counts: dict[str, int] = {}
        self._in_train = False
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_update_interval=1 if target_update_interval is None else target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        # This class's own train() (which counts across calls) runs for its policies; SB3's runs for the others.
        counts_across_calls = issubclass(self.policy_class, self.frame_once_policies)
        if target_update_interval is None:
            self.target_update_interval = 2 if counts_across_calls else 1
        elif not counts_across_calls and 0 < self.gradient_steps < target_update_interval:
            warnings.warn(
                f"target_update_interval={target_update_interval} with {self.policy_class.__name__}: SB3's train() counts "
                f"it within each call of gradient_steps={self.gradient_steps}, so targets update at every call. "
                "Raise gradient_steps, or use sb3-mib's policies, whose train() counts across calls.",
                stacklevel=2,
            )
        if _init_setup_model:
            self._setup_model()

    @property
    def is_mib(self) -> bool:
        """Whether this model trains the MIB representation (its policy is a MIBPolicy)."""
        return isinstance(self.policy, MIBPolicy)

    def _choose_replay_buffer(self) -> None:
        """Store each frame once (FrameStackReplayBuffer) when the env says how it stacks its frames."""
        if (
            self.replay_buffer_class is not None
            or self.env is None
            or not issubclass(self.policy_class, self.frame_once_policies)
        ):
            return
        # has_attr, not get_attr in a try: a SubprocVecEnv worker asked for a missing attribute dies (EOFError).
        if not self.env.has_attr("frame_stack"):
            return  # no stacking contract: SB3's DictReplayBuffer stores whole observations
        frame_stacks = self.env.get_attr("frame_stack")
        self.replay_buffer_class = FrameStackReplayBuffer
        self.replay_buffer_kwargs = {"frame_stack": int(frame_stacks[0]), **self.replay_buffer_kwargs}

    def _setup_model(self) -> None:
        self._choose_replay_buffer()
        token = building_for_mib.set(True)
        try:
            super()._setup_model()
        finally:
            building_for_mib.reset(token)
        if not self.is_mib:
            return
        self.mib_optimizer = th.optim.Adam(self.policy.mib_parameters(), lr=self.mib_learning_rate, fused=True)
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            # SAC-AE's temperature optimizer uses beta1 = 0.5.
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1), betas=(0.5, 0.999))
        policy = self.policy
        self._q_params = [p for q in policy.critic.q_networks for p in q.parameters()]
        self._q_target_params = [p for q in policy.critic_target.q_networks for p in q.parameters()]
        self._encoder_params = [*policy.encoder.parameters(), *policy.projection_head.parameters()]
        self._encoder_target_params = [*policy.target_encoder.parameters(), *policy.projection_head_target.parameters()]
        self._critic_params = [p for group in policy.critic.optimizer.param_groups for p in group["params"]]
        self._actor_params = [p for group in policy.actor.optimizer.param_groups for p in group["params"]]
        self._mib_params = list(policy.mib_parameters())

    def _augment(self, observations: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
        # Only the encoder's keys go on (Non-Img must not pay for scaling images it never reads).
        encoder = self.policy.encoder
        images = {key: random_shift(observations[key], self.image_pad) for key in encoder.image_keys}
        return {**{key: observations[key] for key in encoder.vector_keys}, **images}

    def _preprocess(self, observations: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
        return preprocess_obs(observations, self.observation_space, self.policy.normalize_images)  # type: ignore[return-value]

    @staticmethod
    def _step(optimizer: th.optim.Optimizer, params: Sequence[th.Tensor], grads: tuple[th.Tensor, ...]) -> None:
        for param, grad in zip(params, grads, strict=True):
            param.grad = grad
        optimizer.step()

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        if not self.is_mib:
            return super().train(gradient_steps, batch_size)
        policy, actor = self.policy, self.policy.actor
        metrics = self._begin_train()

        for gradient_step in range(gradient_steps):
            step = self._n_updates + gradient_step
            # Sample a minibatch and random-shift its images (DrQ).
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            obs, next_obs = self._augment(data.observations), self._augment(data.next_observations)  # type: ignore[arg-type]
            discounts = data.discounts if data.discounts is not None else self.gamma
            ent_coef = th.exp(self.log_ent_coef.detach()) if self.log_ent_coef is not None else self.ent_coef_tensor

            # Joint representation j_t (Eq. "encoding"), computed once and shared by the critic and MIB losses.
            inputs = self._preprocess(obs)
            joint = policy.encoder(inputs)
            with th.no_grad():
                next_inputs = self._preprocess(next_obs)  # scaled once for both the online and the target encoder
                next_actions, next_log_prob = actor.action_log_prob_from_features(policy.actor_extractor(next_inputs))
                next_joint_target = policy.target_encoder(next_inputs)
                next_q = policy.q_values(next_joint_target, next_actions, target=True).min(dim=1, keepdim=True).values
                target_q = data.rewards + (1 - data.dones) * discounts * (next_q - ent_coef * next_log_prob.reshape(-1, 1))
            # SAC-AE's critic loss: the sum of both Q networks' MSE; it trains the Q networks and the encoders up to j_t.
            critic_loss = (policy.q_values(joint, data.actions) - target_q).pow(2).mean(dim=0).sum()
            metrics["critic_loss"].append(critic_loss.detach())

            mib_loss = self._mib_loss(joint, data.actions, next_joint_target, metrics) if self.mib_loss else None
            self._update_critic(critic_loss, mib_loss, self.mib_optimizer, self._mib_params)

            # Actor and temperature (no gradient into the critic's encoder); EMA of the targets at the paper's two rates.
            self._update_actor_and_targets(step, joint, inputs, ent_coef, metrics)

        self._end_train(gradient_steps, metrics)

    # The steps of train() that MIB and the concatenation baselines (sb3_mib.baselines.common) share.

    def _begin_train(self) -> dict[str, list[th.Tensor]]:
        """Training mode and SB3's learning-rate schedule (actor, critic, temperature); returns the metric store."""
        self._in_train = True  # SB3's code below reads the logger: that must not read the pending metrics
        self.policy.set_training_mode(True)
        optimizers: list[th.optim.Optimizer] = [self.policy.actor.optimizer, self.policy.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        return defaultdict(list)

    def _update_critic(
        self,
        critic_loss: th.Tensor,
        auxiliary_loss: th.Tensor | None = None,
        auxiliary_optimizer: th.optim.Optimizer | None = None,
        auxiliary_params: Sequence[th.Tensor] | None = None,
    ) -> None:
        """Step the critic's optimizer on the critic loss and, when given, a second optimizer on a representation
        loss. Both gradients are taken from the same forward pass before either step, so each Adam gets its own
        loss's gradient (CURL's and SAC-AE's separate encoder updates)."""
        if auxiliary_loss is None:
            self._step(self.policy.critic.optimizer, self._critic_params, th.autograd.grad(critic_loss, self._critic_params))
            return
        assert auxiliary_optimizer is not None and auxiliary_params is not None
        critic_grads = th.autograd.grad(critic_loss, self._critic_params, retain_graph=True)
        auxiliary_grads = th.autograd.grad(auxiliary_loss, auxiliary_params)
        self._step(self.policy.critic.optimizer, self._critic_params, critic_grads)
        self._step(auxiliary_optimizer, auxiliary_params, auxiliary_grads)

    def _update_actor_and_targets(
        self,
        step: int,
        features: th.Tensor,
        inputs: dict[str, th.Tensor],
        ent_coef: th.Tensor,
        metrics: dict[str, list[th.Tensor]],
    ) -> None:
        """Every ``actor_update_interval`` steps the actor and temperature; every ``target_update_interval`` steps the
        EMA of the Q networks and the encoders.

        The Q networks judge the actor's actions on the critic's ``features``, detached; the actor reads the same
        features (``actor_encoder="shared"``) or its own copy of the encoder on ``inputs``, whose conv trunks are
        read detached (``"sac_ae"``). Either way no actor gradient reaches the critic's encoder.
        """
        if step % self.actor_update_interval == 0:
            q_features = features.detach()
            shared = self.policy.actor_encoder == "shared"
            actor_features = q_features if shared else self.policy.actor_extractor(inputs)
            self._update_actor_and_temperature(actor_features, q_features, ent_coef, metrics)
        if step % self.target_update_interval == 0:
            with th.no_grad():  # target <- target + tau (online - target): one fused kernel per list, no Python loop
                th._foreach_lerp_(self._q_target_params, self._q_params, self.tau)
                th._foreach_lerp_(self._encoder_target_params, self._encoder_params, self.encoder_tau)

    def _end_train(self, gradient_steps: int, metrics: dict[str, list[th.Tensor]]) -> None:
        """Count the updates and add the metrics to running sums kept on the device: no gradient step waits for it.

        The sums are recorded in SB3's logger (as means, one device-to-host transfer for all of them) when the logger
        is next used: when SB3 dumps its logs, when an evaluation callback logs, or when a user reads
        ``model.logger.name_to_value``. ``train/<name>`` is then the mean over every gradient step since.
        """
        self._n_updates += gradient_steps
        self._logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for name, values in metrics.items():
            self._metric_sums[name] = self._metric_sums.get(name, 0) + th.stack(values).float().sum()
            self._metric_counts[name] = self._metric_counts.get(name, 0) + len(values)
        self._in_train = False

    def _record_metrics(self) -> None:
        """Record the means of the pending metric sums in SB3's logger (one transfer) and start new sums."""
        if not self._metric_sums:
            return
        names = list(self._metric_sums)
        means = th.stack([self._metric_sums[name] / self._metric_counts[name] for name in names]).cpu().numpy()
        self._metric_sums, self._metric_counts = {}, {}
        for name, value in zip(names, means, strict=True):
            self._logger.record(f"train/{name}", float(value))

    @property
    def logger(self) -> Logger:
        """SB3's logger, holding the training metrics still pending on the device (recorded on this access, except
        from inside ``train()``, where reading them would make every gradient step wait for the device)."""
        if not self._in_train:
            self._record_metrics()
        return self._logger

    def _mib_loss(
        self, joint: th.Tensor, actions: th.Tensor, next_joint_target: th.Tensor, metrics: dict[str, list[th.Tensor]]
    ) -> th.Tensor:
        """The MIB objective of Eq. "loss" on one minibatch; records its terms in ``metrics``."""
        policy = self.policy
        mean, std = policy.encoder.bottleneck(joint)
        z = mean + std * th.randn_like(std)  # reparameterisation trick
        with th.no_grad():
            next_mean, next_std = policy.target_encoder.bottleneck(next_joint_target)
            keys = policy.projection_head_target(next_mean + next_std * th.randn_like(next_std))
        queries = policy.projection_head(policy.prediction_head(th.cat([z, actions], dim=1)))
        scores = losses.bilinear_scores(queries, keys, policy.score_weight)
        kl = losses.kl_to_standard_normal(mean, std)
        info_nce = losses.info_nce_from_scores(scores)
        loss = losses.mib_objective(kl, info_nce, self.kl_coef)
        metrics["kl"].append(kl.detach().mean())
        metrics["info_nce"].append(info_nce.detach())
        metrics["mib_loss"].append(loss.detach())
        metrics["info_nce_accuracy"].append(losses.contrastive_accuracy(scores.detach()))
        return loss

    def _update_actor_and_temperature(
        self, actor_features: th.Tensor, q_features: th.Tensor, ent_coef: th.Tensor, metrics: dict[str, list[th.Tensor]]
    ) -> None:
        policy = self.policy
        actions_pi, log_prob = policy.actor.action_log_prob_from_features(actor_features)
        log_prob = log_prob.reshape(-1, 1)
        min_q_pi = policy.q_values(q_features, actions_pi).min(dim=1, keepdim=True).values
        actor_loss = (ent_coef * log_prob - min_q_pi).mean()
        self._step(policy.actor.optimizer, self._actor_params, th.autograd.grad(actor_loss, self._actor_params))
        metrics["actor_loss"].append(actor_loss.detach())
        metrics["ent_coef"].append(ent_coef)
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            assert isinstance(self.target_entropy, float)
            ent_coef_loss = -(self.log_ent_coef * (log_prob.detach() + self.target_entropy)).mean()
            self.ent_coef_optimizer.zero_grad(set_to_none=True)
            ent_coef_loss.backward()
            self.ent_coef_optimizer.step()
            metrics["ent_coef_loss"].append(ent_coef_loss.detach())

    def learn(
        self: SelfSAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "SAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfSAC:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _excluded_save_params(self) -> list[str]:
        # The parameter lists are views of the policy, rebuilt by _setup_model.
        derived = ["_q_params", "_q_target_params", "_encoder_params", "_encoder_target_params", "_critic_params"]
        metrics = ["_metric_sums", "_metric_counts", "_in_train"]
        return [*super()._excluded_save_params(), *derived, "_actor_params", "_mib_params", *metrics]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        if self.mib_optimizer is not None:
            state_dicts.append("mib_optimizer")
        return state_dicts, variables


MIBSAC = SAC
