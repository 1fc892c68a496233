"""Save and load of sb3_mib.SAC: every module, the MIB optimizer, the targets and the replay buffer round-trip."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch as th
from conftest import TINY_POLICY_KWARGS, TinyMultimodalEnv
from stable_baselines3.common.save_util import load_from_zip_file

from sb3_mib import SAC
from sb3_mib.registry import METHODS

DATA = Path(__file__).parent / "data"


def make_trained(tmp_path, **kwargs) -> SAC:
    model = SAC(
        "MIBPolicy",
        TinyMultimodalEnv(),
        learning_starts=50,
        batch_size=16,
        policy_kwargs=copy.deepcopy(TINY_POLICY_KWARGS),
        seed=1,
        **kwargs,
    )
    return model.learn(90)


def test_parameters_change_during_training(tmp_path):
    model = SAC(
        "MIBPolicy", TinyMultimodalEnv(), learning_starts=30, batch_size=16, policy_kwargs=copy.deepcopy(TINY_POLICY_KWARGS)
    )
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.learn(60)
    after = model.policy.state_dict()
    for prefix in (
        "encoder.",
        "actor.latent_pi",
        "critic.qf0",
        "critic_target.",
        "prediction_head",
        "projection_head",
        "score_weight",
    ):
        keys = [k for k in before if k.startswith(prefix)]
        assert keys and any(not th.equal(before[k], after[k]) for k in keys), prefix


def test_exact_round_trip(tmp_path):
    model = make_trained(tmp_path, kl_coef=3e-4, mib_learning_rate=2e-4, encoder_tau=0.04)
    model.save(tmp_path / "mib.zip")
    loaded = SAC.load(tmp_path / "mib.zip", env=TinyMultimodalEnv())

    assert (loaded.kl_coef, loaded.mib_learning_rate, loaded.encoder_tau) == (3e-4, 2e-4, 0.04)
    saved_state, loaded_state = model.policy.state_dict(), loaded.policy.state_dict()
    assert saved_state.keys() == loaded_state.keys()
    for key in saved_state:
        assert th.equal(saved_state[key], loaded_state[key]), key
    # The MIB optimizer's moments come back too, not a fresh Adam.
    for a, b in zip(
        model.representation_optimizer.state_dict()["state"].values(),
        loaded.representation_optimizer.state_dict()["state"].values(),
        strict=True,
    ):
        assert th.equal(a["exp_avg"], b["exp_avg"]) and th.equal(a["exp_avg_sq"], b["exp_avg_sq"])
    assert th.equal(model.log_ent_coef, loaded.log_ent_coef)

    env = TinyMultimodalEnv()
    obs, _ = env.reset(seed=5)
    batch = {k: np.stack([v] * 3) for k, v in obs.items()}
    assert np.array_equal(model.predict(batch, deterministic=True)[0], loaded.predict(batch, deterministic=True)[0])

    # Training continues from there.
    before = [p.clone() for p in loaded.policy.encoder.parameters()]
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps + 40
    assert any(not th.equal(a, b) for a, b in zip(before, loaded.policy.encoder.parameters(), strict=True))


def test_replay_buffer_saves_and_loads(tmp_path):
    model = make_trained(tmp_path)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = SAC(
        "MIBPolicy", TinyMultimodalEnv(), learning_starts=0, batch_size=16, policy_kwargs=copy.deepcopy(TINY_POLICY_KWARGS)
    )
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    assert loaded.replay_buffer.size() == model.replay_buffer.size()
    indices = np.arange(model.replay_buffer.size())
    saved, restored = model.replay_buffer._get_samples(indices), loaded.replay_buffer._get_samples(indices)
    for key in ("image", "proprio"):
        assert th.equal(saved.observations[key], restored.observations[key])
        assert th.equal(saved.next_observations[key], restored.next_observations[key])
    assert th.equal(saved.actions, restored.actions) and th.equal(saved.rewards, restored.rewards)
    loaded.learn(20)  # and training goes on with the loaded buffer


@pytest.mark.parametrize("name", ["mib", "db_sac"])
def test_models_saved_before_the_engine_still_load(name):
    """Zips written by the code before the engine (commit d81f0e6: ``make(name, TinyMultimodalEnv(), learning_starts=40,
    batch_size=8, seed=0, policy_kwargs=<the tiny ones>, device="cpu").learn(48).save(...)``) load: the weights, and
    the representation optimizer's state under its old name (``mib_optimizer``, ``auxiliary_optimizer``)."""
    path = DATA / f"pre_engine_{name}.zip"
    _, saved, _ = load_from_zip_file(path, device="cpu", load_data=False)
    old_name = "mib_optimizer" if name == "mib" else "auxiliary_optimizer"
    algorithm = METHODS[name].algorithm
    loaded = algorithm.load(path, env=TinyMultimodalEnv(), device="cpu")
    for key, value in saved["policy"].items():
        assert th.equal(loaded.policy.state_dict()[key], value), key
    restored = loaded.representation_optimizer.state_dict()["state"]
    assert restored and restored.keys() == saved[old_name]["state"].keys()
    for index, state in saved[old_name]["state"].items():
        assert all(th.equal(th.as_tensor(restored[index][k]), th.as_tensor(v)) for k, v in state.items()), index
    updates = loaded._n_updates
    loaded.learn(8, reset_num_timesteps=False)  # and it trains on
    assert loaded.num_timesteps == 56 and loaded._n_updates == updates + 8
