"""``python -m sb3_mib.diagnose`` and :mod:`sb3_mib.experiments.mechanism` on tiny trained models: each number moves
when its perturbation does, and stays at zero when it does not."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from sb3_mib.experiments import mechanism
from sb3_mib.experiments.grid import RunSpec

TASK = "sb3_mib/HurdleCheetahRun-v0"
ENV_KWARGS = {"image_size": 32, "render_quality": "fast", "max_episode_steps": 40}


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """MIB and Vanilla SAC after 30 gradient steps on 32-pixel cheetah frames, saved as a grid run would be."""
    import torch as th

    from sb3_mib.registry import make, small_widths

    folder = tmp_path_factory.mktemp("diagnose")
    threads = th.get_num_threads()
    th.set_num_threads(1)
    saved = {}
    try:
        for method in ("mib", "vanilla_sac"):
            model = make(method, gym.make(TASK, **ENV_KWARGS), seed=0, batch_size=8, learning_starts=10, buffer_size=100,
                         policy_kwargs=small_widths(method, 32))  # fmt: skip
            model.learn(40)
            path = folder / method / "seed_0.zip"
            path.parent.mkdir()
            model.save(path)
            spec = RunSpec(method, TASK, 0, env_steps=160, eval_every=80, env_kwargs=ENV_KWARGS)
            signals = [{"agent_steps": 20, "train/kl": 3.0, "train/info_nce": 2.0}, {"agent_steps": 40, "train/kl": 2.5}]
            path.with_suffix(".json").write_text(json.dumps({"spec": spec.to_dict(), "signals": signals}))
            saved[method] = path
    finally:
        th.set_num_threads(threads)
    return saved


@pytest.fixture(scope="module")
def mib(models: dict[str, Path]):
    from sb3_mib import SAC
    from sb3_mib.experiments.rollouts import load_for_evaluation

    return load_for_evaluation(SAC, models["mib"], "cpu")


def test_shift_is_the_mean_move_over_the_spread():
    before = np.array([[0.0, 0.0], [2.0, 0.0]])  # centroid (1, 0): spread 1
    assert mechanism.shift(before, before) == 0.0
    assert mechanism.shift(before, before + np.array([0.0, 0.5])) == pytest.approx(0.5)
    assert mechanism.shift(before, before[::-1]) == pytest.approx(2.0)  # each state moved onto the other
    with pytest.raises(ValueError, match="spread"):
        mechanism.shift(np.ones((3, 2)), np.ones((3, 2)))


def test_twins_differ_from_their_state_only_where_perturbed(mib):
    states = mechanism.collect_states(mib, TASK, ENV_KWARGS, 45, noise_stds=(0.0, 0.1), background="noise")
    assert len(states) == 45 and states.clean["image"].shape == (45, 9, 32, 32)  # across an episode's end (40 steps)
    noisy, swapped = states.perturbed["white_noise_0.1"], states.perturbed["natural_backgrounds"]
    np.testing.assert_array_equal(noisy["image"], states.clean["image"])
    assert 0.05 < np.std(noisy["proprio"] - states.clean["proprio"]) < 0.15
    np.testing.assert_array_equal(swapped["proprio"], states.clean["proprio"])
    changed = (swapped["image"] != states.clean["image"]).mean()
    assert 0.1 < changed < 0.95  # the sky and floor, not the robot or the hurdles
    found = mechanism.compression(mib, states)
    assert found["white_noise_0"] == {"j": 0.0, "z": 0.0}  # a perturbation of zero moves nothing
    assert found["white_noise_0.1"]["j"] > 0.01 and found["natural_backgrounds"]["j"] > 0.01


def test_larger_noise_moves_the_representation_further(mib):
    states = mechanism.collect_states(mib, TASK, ENV_KWARGS, 30, noise_stds=(0.02, 0.5), background=None)
    found = mechanism.compression(mib, states)
    assert set(found) == {"white_noise_0.02", "white_noise_0.5"}
    assert found["white_noise_0.5"]["z"] > 3 * found["white_noise_0.02"]["z"] > 0


def test_blanking_a_sensor_moves_q_and_blank_sensor_zeroes_only_it(mib):
    states = mechanism.collect_states(mib, TASK, ENV_KWARGS, 20, noise_stds=(), background=None)
    reliance = mechanism.q_reliance(mib, states, ["image", "proprio"])
    assert reliance["image"] > 0 and reliance["proprio"] > 0
    env = mechanism.BlankSensor(gym.make(TASK, **ENV_KWARGS), ["proprio"])
    obs, _ = env.reset(seed=0)
    assert not obs["proprio"].any() and obs["image"].any()
    with pytest.raises(KeyError, match="cannot blank"):
        mechanism.BlankSensor(gym.make(TASK, **ENV_KWARGS), ["wrist_rgb"])


def test_signals_read_from_a_result_file_and_a_progress_csv(tmp_path: Path):
    csv_file = tmp_path / "progress.csv"
    csv_file.write_text("time/total_timesteps,train/kl,rollout/ep_rew_mean\n200,4.0,\n100,5.0,1.5\n")
    curves = mechanism.signal_curves(mechanism.read_signals(csv_file))
    assert curves == {"train/kl": ([100.0, 200.0], [5.0, 4.0]), "rollout/ep_rew_mean": ([100.0], [1.5])}
    (tmp_path / "other.csv").write_text("time/total_timesteps,eval/mean_reward\n100,3.0\n")
    with pytest.raises(ValueError, match=r"progress\.csv"):
        mechanism.read_signals(tmp_path / "other.csv")
    (tmp_path / "run.json").write_text(json.dumps({"spec": {}}))
    with pytest.raises(ValueError, match="no 'signals'"):
        mechanism.read_signals(tmp_path / "run.json")


def test_the_command_reports_grid_models_by_method(models: dict[str, Path], tmp_path: Path):
    from sb3_mib import diagnose

    out = tmp_path / "out"
    paths = [str(models["mib"]), str(models["vanilla_sac"])]
    argv = ["--states", "24", "--episodes", "1", "--noise-stds", "0.1", "--progress-episodes", "1", "-o", str(out)]
    written = diagnose.main([*paths, *argv])
    assert written["labels"] == ["MIB", "Vanilla SAC"]  # from the result files beside the models
    mib, vanilla = written["models"]
    assert set(mib["compression"]["natural_backgrounds"]) == {"j", "z"} and set(vanilla["compression"]["white_noise_0.1"]) == {
        "j"
    }
    assert set(mib["blanked_returns"]) == {"clean", "image", "proprio"}
    assert [list(part) for part in mib["signals"]["train/kl"]] == [[20, 40], [3.0, 2.5]]
    report = (out / "diagnose.md").read_text()
    assert "| MIB | 1 | z |" in report and "| Vanilla SAC | 1 | j |" in report and "relative return, image blanked" in report
    assert (out / "compression.png").stat().st_size > 5_000 and (out / "signals.png").stat().st_size > 5_000
    # Progress on the hurdle task: one episode each (40 agent steps), beside a random policy's.
    assert "## Progress past the hurdles" in report and "| random policy |" in report
    assert len(mib["progress"]) == 1 and len(written["random_progress"]) == 1
    assert json.loads((out / "diagnose.json").read_text())["summary"]["MIB"]["white_noise_0.1"]["z"]["n"] == 1
    from sb3_mib import hardware

    assert written["machine"].startswith(hardware.describe("cpu")) and hardware.describe("cpu") in report
    with pytest.raises(ValueError, match="--env"):
        other = tmp_path / "loose.zip"
        other.write_bytes(models["mib"].read_bytes())
        diagnose.main([str(other), "-o", str(out)])


def test_merge_reports_earlier_diagnoses_with_new_ones(models: dict[str, Path], tmp_path: Path):
    from sb3_mib import diagnose

    quick = ["--states", "16", "--episodes", "0", "--progress-episodes", "0", "--noise-stds", "0.1"]
    first = diagnose.main([str(models["mib"]), *quick, "-o", str(tmp_path / "a")])
    # The merge diagnoses Vanilla SAC now and takes MIB's numbers from the first file, unchanged.
    written = diagnose.main([str(models["vanilla_sac"]), "--merge", str(tmp_path / "a" / "diagnose.json"), *quick,
                             "-o", str(tmp_path / "b")])  # fmt: skip
    assert written["labels"] == ["MIB", "Vanilla SAC"]
    assert written["models"][0]["compression"] == first["models"][0]["compression"]
    assert written["sources"] == [first["command"]]
    report = (tmp_path / "b" / "diagnose.md").read_text()
    assert f"- merged from `{first['command']}`" in report and "| Vanilla SAC | 1 | j |" in report
    # Merging that report with the first again: two MIB models, summarised together.
    again = diagnose.main(["--merge", str(tmp_path / "b" / "diagnose.json"), str(tmp_path / "a" / "diagnose.json"),
                           "-o", str(tmp_path / "c")])  # fmt: skip
    assert again["labels"] == ["MIB", "Vanilla SAC", "MIB"] and again["summary"]["MIB"]["white_noise_0.1"]["z"]["n"] == 2
    assert "| MIB | 2 | z |" in (tmp_path / "c" / "diagnose.md").read_text()
    assert all(d["machine"] == first["machine"] for d in again["models"])
    # A record from before models named their machine takes its file's.
    old = json.loads((tmp_path / "a" / "diagnose.json").read_text())
    old["machine"] = "an older CPU"
    for d in old["models"]:
        del d["machine"]
    (tmp_path / "old.json").write_text(json.dumps(old))
    assert diagnose.merged([tmp_path / "old.json"])[0][0]["machine"] == "an older CPU"
    with pytest.raises(ValueError, match="same --noise-stds"):
        diagnose.main([str(models["mib"]), "--states", "16", "--episodes", "0", "--progress-episodes", "0",
                       "--merge", str(tmp_path / "a" / "diagnose.json"), "-o", str(tmp_path / "d")])  # fmt: skip
    with pytest.raises(FileNotFoundError, match="no such file"):
        diagnose.main(["--merge", str(tmp_path / "missing.json"), "-o", str(tmp_path / "e")])
    with pytest.raises(ValueError, match=r"not a diagnose\.json"):
        diagnose.main(["--merge", str(models["mib"].with_suffix(".json")), "-o", str(tmp_path / "e")])
    with pytest.raises(SystemExit, match="nothing to diagnose"):
        diagnose.main(["-o", str(tmp_path / "e")])


def test_progress_counts_the_hurdles_between_start_and_end_and_refuses_other_tasks():
    # A policy that pushes full forward on every joint, and a random one: the distance is the torso's travel.
    found = mechanism.hurdle_progress("random", TASK, ENV_KWARGS, 2)
    assert len(found) == 2 and all(set(e) == {"return", "distance", "hurdles"} for e in found)
    assert all(abs(e["distance"]) < 5 and e["hurdles"] >= 0 for e in found)  # 40 agent steps: 1.6 s of cheetah time
    with pytest.raises(ValueError, match="rootx"):
        mechanism.hurdle_progress("random", "sb3_mib/AntEmpty-v0", {"image_size": 32, "render_quality": "fast"}, 1)
