"""An interrupted run resumes from its last checkpoint with its replay buffer (ResumableCheckpointCallback)."""

from __future__ import annotations

import copy

import numpy as np
import torch as th
from conftest import TINY_POLICY_KWARGS, TinyMultimodalEnv

from sb3_mib import SAC
from sb3_mib.experiments.callbacks import ResumableCheckpointCallback


def test_checkpoint_keeps_model_and_replay_buffer_and_training_resumes(tmp_path):
    th.set_num_threads(1)
    model = SAC(
        "MIBPolicy", TinyMultimodalEnv(), learning_starts=20, batch_size=8, policy_kwargs=copy.deepcopy(TINY_POLICY_KWARGS)
    )
    model.learn(70, callback=ResumableCheckpointCallback(save_freq=30, save_path=str(tmp_path)))

    assert sorted(p.name for p in tmp_path.glob("rl_model_*.zip")) == ["rl_model_30_steps.zip", "rl_model_60_steps.zip"]
    assert not list(tmp_path.glob("*partial*"))  # the buffer was written whole, then renamed
    # "Interrupted" after step 70: resume from the step-60 checkpoint and the buffer saved with it.
    resumed = SAC.load(tmp_path / "rl_model_60_steps.zip", env=TinyMultimodalEnv())
    resumed.load_replay_buffer(tmp_path / "replay_buffer.pkl")
    assert resumed.num_timesteps == 60
    # SB3 stores a step's transition after the callbacks ran: the checkpoint holds the 59 before it.
    assert resumed.replay_buffer.size() == 59
    indices = np.arange(59)
    saved, current = resumed.replay_buffer._get_samples(indices), model.replay_buffer._get_samples(indices)
    assert th.equal(saved.observations["image"], current.observations["image"])
    assert th.equal(saved.actions, current.actions)

    resumed.learn(30, reset_num_timesteps=False)
    assert resumed.num_timesteps == 90 and resumed.replay_buffer.size() == 89
