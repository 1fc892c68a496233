"""RobustnessEvalCallback and ProgressCSVCallback: conditions, logger keys in CSV and TensorBoard, the npz log."""

from __future__ import annotations

import copy
import csv
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_POLICY_KWARGS
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

import sb3_mib
from sb3_mib.envs import ProprioNoise
from sb3_mib.experiments.callbacks import ProgressCSVCallback, RobustnessEvalCallback

ENV_ID = "sb3_mib/HurdleWalkerWalk-v0"
ENV_KWARGS = {"image_size": 32, "render_quality": "fast", "max_episode_steps": 10}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_model(monitor_dir: str | None = None) -> sb3_mib.SAC:
    env = make_vec_env(ENV_ID, n_envs=1, seed=0, env_kwargs=ENV_KWARGS, monitor_dir=monitor_dir)
    policy_kwargs = copy.deepcopy(TINY_POLICY_KWARGS)
    return sb3_mib.SAC("MIBPolicy", env, batch_size=16, learning_starts=20, buffer_size=200, policy_kwargs=policy_kwargs)


def test_robustness_eval_logs_every_condition_to_csv_and_tensorboard(tmp_path: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = tiny_model()
    model.set_logger(configure(str(tmp_path / "log"), ["csv", "tensorboard"]))
    callback = RobustnessEvalCallback(eval_freq=20, n_eval_episodes=1, noise_stds=(0.1,), log_path=str(tmp_path), verbose=0)
    model.learn(40, callback=callback)

    # The eval envs copy the training env's options and add the condition's.
    assert callback.env_id == ENV_ID and callback.env_kwargs == ENV_KWARGS
    noisy = callback.eval_envs["white_noise_0.1"].envs[0]
    assert isinstance(noisy.unwrapped, sb3_mib.envs.EgocentricEnv)
    assert noisy.get_wrapper_attr("std") == 0.1 and any(isinstance(w, ProprioNoise) for w in _wrappers(noisy))
    assert callback.eval_envs["natural_backgrounds"].envs[0].unwrapped.video_source is not None
    assert callback.eval_envs["clean"].envs[0].unwrapped.video_source is None

    conditions = ("clean", "white_noise_0.1", "natural_backgrounds")
    keys = {f"eval/{c}/{m}" for c in conditions for m in ("mean_reward", "std_reward")}
    with (tmp_path / "log" / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert keys | {"eval/env_steps", "train/kl", "train/info_nce", "train/mib_loss"} <= set(rows[0])
    assert [float(r["eval/env_steps"]) for r in rows if r["eval/env_steps"]] == [40.0, 80.0]  # agent steps x action repeat 2

    (event_file,) = (tmp_path / "log").glob("events.out.tfevents.*")
    events = EventAccumulator(str(event_file))
    events.Reload()
    scalars = set(events.Tags()["scalars"])
    assert keys | {"train/kl", "train/info_nce", "train/info_nce_accuracy"} <= scalars
    assert [e.step for e in events.Scalars("eval/clean/mean_reward")] == [20, 40]
    info_nce = [e.value for e in events.Scalars("train/info_nce")]
    assert info_nce and np.all(np.isfinite(info_nce))

    saved = np.load(tmp_path / "robustness_evaluations.npz")
    assert list(saved["timesteps"]) == [20, 40] and list(saved["env_steps"]) == [40, 80]
    assert saved["results_clean"].shape == (2, 1)
    assert callback.last_mean_rewards.keys() == set(conditions)
    # What `python -m sb3_mib.plots --source robustness` draws: one panel per condition.
    from sb3_mib.experiments.zoo_runs import load_curves

    curves = load_curves(tmp_path, "robustness")
    assert set(curves) == set(conditions) and list(curves["clean"][0]) == [20, 40]


def _wrappers(env):
    while hasattr(env, "env"):
        yield env
        env = env.env


def test_custom_conditions_and_errors():
    callback = RobustnessEvalCallback(conditions={"clean": {}, "loud": {"proprio_noise_std": 1.0}}, verbose=0)
    assert [(c.name, c.env_kwargs) for c in callback.conditions] == [("clean", {}), ("loud", {"proprio_noise_std": 1.0})]
    with pytest.raises(ValueError, match="at least one condition"):
        RobustnessEvalCallback(conditions={})
    with pytest.raises(ValueError, match=">= 1"):
        RobustnessEvalCallback(eval_freq=0)
    with pytest.raises(FileNotFoundError, match="video folder 'no/videos' does not exist"):
        RobustnessEvalCallback(background="no/videos")


def test_progress_csv_callback_writes_beside_the_monitor_file(tmp_path: Path):
    model = tiny_model(monitor_dir=str(tmp_path / "run"))
    callback = ProgressCSVCallback()
    model.learn(30, callback=callback, log_interval=1)
    callback.on_training_end()  # a second call (as rl-zoo3 makes) is harmless
    with (tmp_path / "run" / "progress.csv").open() as f:
        header = next(csv.reader(f))
    assert {"train/kl", "train/info_nce", "rollout/ep_rew_mean"} <= set(header)
