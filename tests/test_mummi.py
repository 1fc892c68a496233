"""MuMMI on SAC: the contrastive task (predicted next state against each next expert), its accuracy, save/load."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
import torch as th
from conftest import TinyMultimodalEnv

from sb3_mib import losses
from sb3_mib.baselines import MuMMIPolicy, MuMMISAC
from sb3_mib.baselines.mummi_sac import mse_scores

ACCURACY_BATCH = 128
KEYS = ("image", "proprio")
TINY_MUMMI_POLICY_KWARGS = {
    "net_arch": [32, 32],
    "transition_hidden_dim": 32,
    "features_extractor_kwargs": {"encoder_feature_dim": 8, "vector_hidden_dim": 32, "latent_dim": 8, "expert_hidden_dim": 32},
}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_mummi(learning_starts: int = 300, **kwargs) -> MuMMISAC:
    kwargs.setdefault("policy_kwargs", TINY_MUMMI_POLICY_KWARGS)
    model = MuMMISAC("MuMMIPolicy", TinyMultimodalEnv(), learning_starts=learning_starts, seed=0, **kwargs)
    model.learn(learning_starts)  # fills the replay buffer, no update yet
    return model


def batch_inputs(model: MuMMISAC, batch_size: int = ACCURACY_BATCH) -> tuple[dict, th.Tensor, dict]:
    """One minibatch as train() feeds the hooks: shifted, preprocessed observations, actions, next observations."""
    data = model.replay_buffer.sample(batch_size)  # type: ignore[union-attr]
    inputs = model._shifted_inputs(data.observations, model.q_augmentations)  # type: ignore[arg-type]
    next_inputs = model._shifted_inputs(data.next_observations, model.target_augmentations)  # type: ignore[arg-type]
    return inputs, data.actions, next_inputs


def mummi_loss(model: MuMMISAC, features: th.Tensor, actions: th.Tensor, next_inputs: dict, metrics: dict) -> th.Tensor:
    """The algorithm's own MuMMI loss (its ``_representation_loss`` hook), given what train() gives it."""
    with th.no_grad():
        next_target_features = model.policy.target_encoder(next_inputs)
    return model._representation_loss(features, actions, next_inputs, next_target_features, metrics)


def contrastive_accuracy(model: MuMMISAC, batches: int = 4) -> dict[str, float]:
    """Mean InfoNCE accuracy per modality at batch 128, through the algorithm's own loss, without updating."""
    accuracy: dict[str, list[float]] = defaultdict(list)
    state = np.random.get_state()
    np.random.seed(7)  # the same minibatches at every measurement
    with th.no_grad():
        for _ in range(batches):
            inputs, actions, next_inputs = batch_inputs(model)
            metrics: dict[str, th.Tensor] = {}
            mummi_loss(model, model.policy.encoder(inputs), actions, next_inputs, metrics)
            for key in KEYS:
                accuracy[key].append(float(metrics[f"mummi_info_nce_accuracy_{key}"]))
    np.random.set_state(state)
    return {key: float(np.mean(values)) for key, values in accuracy.items()}


def test_contrastive_task_starts_unsolved_and_is_learned():
    model = make_mummi(batch_size=64, mummi_learning_rate=1e-3)
    before = contrastive_accuracy(model)
    # Chance is 1/128: the query g(P(j_t, a_t)) is not computed from its keys mu_m(o_{t+1}), so untrained it matches none.
    assert max(before.values()) < 0.1, before
    model.train(gradient_steps=200, batch_size=64)
    after = contrastive_accuracy(model)
    # The proprio expert of o_{t+1} is predictable from (o_t, a_t) in TinyMultimodalEnv (velocity = 0.2 a_t).
    assert after["proprio"] > before["proprio"] + 0.15, (before, after)  # seeds 0-7: +0.21 to +0.60
    values = model.logger.name_to_value
    for key in KEYS:  # logged beside the losses, as train/mummi_info_nce_accuracy_<key>
        assert 0.0 <= values[f"train/mummi_info_nce_accuracy_{key}"] <= 1.0
        assert np.isfinite(values[f"train/mummi_info_nce_{key}"])
    assert values["train/mummi_info_nce_accuracy_proprio"] > 0.1  # at the training batch, 64: chance 1/64


def test_loss_contrasts_the_predicted_next_state_with_the_next_observations_experts():
    model = make_mummi(learning_starts=100, contrastive_coef=0.5)
    policy = model.policy
    inputs, actions, next_inputs = batch_inputs(model, batch_size=32)
    features = model.policy.encoder(inputs)
    metrics: dict[str, th.Tensor] = {}
    loss = mummi_loss(model, features, actions, next_inputs, metrics)
    # By hand: queries g(P(j_t, a_t)); keys the online experts' means on the first shifted copy of o_{t+1}.
    queries = policy.joint_transform(policy.transition(th.cat([features, actions], dim=1)))
    next_means, _ = policy.encoder.expert_distributions({key: value[:32] for key, value in next_inputs.items()})
    scores = [mse_scores(queries, means) for means in next_means]
    expected = 0.5 * sum(losses.info_nce_from_scores(score) for score in scores)
    assert th.allclose(loss, expected, atol=1e-5)
    for key, score in zip(KEYS, scores, strict=True):
        assert float(metrics[f"mummi_info_nce_accuracy_{key}"]) == pytest.approx(float(losses.contrastive_accuracy(score)))
    # The keys carry gradient, as in MuMMI: with the query detached, the loss still moves each expert's mean.
    detached = mummi_loss(model, features.detach(), actions, next_inputs, {})
    output_biases = [policy.encoder.experts[key][2].bias for key in KEYS]  # [mean, pre-std] of each expert
    for key, grad in zip(KEYS, th.autograd.grad(detached, output_biases), strict=True):
        assert grad[: policy.encoder.features_dim].abs().sum() > 0, key


def test_save_and_load_keep_the_transition(tmp_path):
    kwargs = {**TINY_MUMMI_POLICY_KWARGS, "transition_hidden_dim": 16}
    model = make_mummi(learning_starts=100, policy_kwargs=kwargs, batch_size=32)
    model.train(gradient_steps=5, batch_size=32)
    model.save(tmp_path / "mummi.zip")
    loaded = MuMMISAC.load(tmp_path / "mummi.zip", env=TinyMultimodalEnv())
    assert isinstance(loaded.policy, MuMMIPolicy) and loaded.policy.transition_hidden_dim == 16
    assert loaded.policy.transition[0].out_features == 16
    saved, restored = model.policy.state_dict(), loaded.policy.state_dict()
    assert saved.keys() == restored.keys() and any(name.startswith("transition.") for name in saved)
    assert all(th.equal(saved[name], restored[name]) for name in saved)
    # The policy alone round-trips too (SB3's BasePolicy.save/load rebuild it from its constructor parameters).
    model.policy.save(tmp_path / "policy.pth")
    policy = MuMMIPolicy.load(tmp_path / "policy.pth")
    assert policy.transition_hidden_dim == 16 and policy.state_dict().keys() == saved.keys()
    assert all(th.equal(saved[name], value) for name, value in policy.state_dict().items())
    # The same minibatch gives the same MuMMI loss before and after the round trip.
    inputs, actions, next_inputs = batch_inputs(model, batch_size=32)
    with th.no_grad():
        original = mummi_loss(model, model.policy.encoder(inputs), actions, next_inputs, {})
        reloaded = mummi_loss(loaded, loaded.policy.encoder(inputs), actions, next_inputs, {})
    assert th.equal(original, reloaded)
