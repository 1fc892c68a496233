"""DrQ (Yarats, Kostrikov & Fergus 2021, "Image Augmentation Is All You Need"), on concatenated image and proprio codes.

The paper ran DrQ's official code "with one difference": image embeddings concatenated with proprioceptive
representations from MIB's proprio encoder, "optimized by the critic's gradient" (Appendix "Baseline
Implementation"). DrQ's objective (its Algorithm 1, K = M = 2 as in its DMC experiments):

    y_i = r_i + gamma * (1/K) sum_k [ min_j Q_target_j(f(s'_i, nu'_ik), a'_ik) - alpha log pi(a'_ik | f(s'_i, nu'_ik)) ]
    J_Q = (1/M) sum_m sum_j ( Q_j(f(s_i, nu_im), a_i) - y_i )^2

with f(., nu) a random shift (pad 4, replicate). DrQ's code sums the two augmented Q losses where its paper
averages them; we average (Adam makes the scale immaterial). The actor uses the first augmented observation.

Settings from DrQ's ``config.yaml`` where they differ from the MIB defaults: one EMA rate, 0.01, for the whole
critic target including its encoder (``encoder_tau=0.01``), and Adam's default betas for the temperature. The
rest (lr 1e-3, initial temperature 0.1, actor and target every 2 steps, hidden 1024, log-std in [-10, 2]) is
the same. Batch size is per task, as for MIB (DrQ used 512 on DMC). As in all our baselines, the actor uses
the critic's encoder detached as a whole by default; DrQ's code ties only the conv layers and gives the actor
its own head, which is ``policy_kwargs={"actor_encoder": "sac_ae"}``.
"""

from __future__ import annotations

from typing import Any, ClassVar

from stable_baselines3.common.type_aliases import GymEnv

from sb3_mib.baselines.common import ConcatPolicy, ConcatSAC


class DrQSAC(ConcatSAC):
    """DrQ: SAC with random shift and target/Q averaging over K and M augmentations, on concatenated codes.

    :param policy: the policy (``"ConcatPolicy"``)
    :param env: the training env
    :param target_augmentations: K, augmented next observations averaged in the target (2)
    :param q_augmentations: M, augmented observations averaged in the Q loss (2)
    :param encoder_tau: EMA rate of the target encoder (0.01: DrQ updates the whole critic target at one rate)
    :param kwargs: :class:`~sb3_mib.baselines.common.ConcatSAC`'s other arguments
    """

    temperature_betas: ClassVar[tuple[float, float]] = (0.9, 0.999)  # DrQ: Adam's defaults

    def __init__(
        self,
        policy: str | type[ConcatPolicy],
        env: GymEnv | str,
        target_augmentations: int = 2,
        q_augmentations: int = 2,
        encoder_tau: float = 0.01,
        **kwargs: Any,
    ):
        super().__init__(
            policy,
            env,
            target_augmentations=target_augmentations,
            q_augmentations=q_augmentations,
            encoder_tau=encoder_tau,
            **kwargs,
        )
