"""``python -m sb3_mib.evaluate``: statistics against hand-computed values, the table, two saved models, errors."""

from __future__ import annotations

import copy
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_POLICY_KWARGS
from stable_baselines3.common.env_util import make_vec_env

from sb3_mib import evaluate
from sb3_mib.experiments.conditions import make_conditions
from sb3_mib.experiments.statistics import interquartile_mean, stratified_bootstrap_ci, summarize
from sb3_mib.experiments.tables import evaluation_table
from sb3_mib.experiments.zoo_runs import ModelRun

ENV_ID = "sb3_mib/HurdleWalkerWalk-v0"
ENV_KWARGS = {"image_size": 32, "render_quality": "fast", "max_episode_steps": 8}


def test_interquartile_mean_and_bootstrap_by_hand():
    # 8 scores: the IQM drops the lowest 2 (-50, 1) and the highest 2 (6, 100) -> mean(2, 3, 4, 5).
    assert interquartile_mean(np.array([100.0, 1, 2, 3, 4, 5, 6, -50])) == 3.5
    # 5 scores: int(0.25 * 5) = 1 dropped at each end (scipy.stats.trim_mean's rule).
    assert interquartile_mean(np.array([0.0, 10, 20, 30, 1000])) == 20.0
    low, high = stratified_bootstrap_ci(np.array([1.0, 2, 3, 4, 5, 6, 7, 8]), reps=500)
    assert 1 <= low < 4.5 < high <= 8
    # Identical runs: the interval collapses onto the value.
    assert stratified_bootstrap_ci(np.full((4, 2), 3.0), reps=50) == (3.0, 3.0)


def test_summarize_and_evaluation_table():
    stats = summarize([900.0, 920.0, 940.0, 960.0, 980.0], reps=200)
    assert stats["mean"] == 940.0 and stats["n"] == 5
    assert math.isclose(stats["se"], np.std([900, 920, 940, 960, 980], ddof=1) / math.sqrt(5))
    assert stats["iqm"] == 940.0
    single = summarize([12.5], reps=10)
    assert math.isnan(single["se"]) and single["ci"] == [12.5, 12.5]
    table = evaluation_table({"MIB": {"clean": stats, "white_noise_0.1": single}}, ["clean", "white_noise_0.1"])
    header, rule, row = table.splitlines()
    assert header.startswith("| method | seeds | clean (mean ± s.e.) | clean IQM [95% CI] |")
    assert rule.count("---") == 6
    assert row.startswith(f"| MIB | 5 | 940 ± {stats['se']:.1f} | 940 [")
    assert row.endswith("| 12.5 ± - | 12.5 [12.5, 12.5] |")


def test_conditions():
    names = [c.name for c in make_conditions((0.05, 0.2), "noise")]
    assert names == ["clean", "white_noise_0.05", "white_noise_0.2", "natural_backgrounds"]
    background = make_conditions((), "noise")[-1]
    assert background.env_kwargs == {"background": "noise", "background_split": "test"}  # unseen videos
    with pytest.raises(ValueError, match="> 0"):
        make_conditions((-0.1,))


@pytest.fixture(scope="module")
def two_models(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two untrained MIB models (two "seeds") on the real hurdle walker, saved as .zip files."""
    import sb3_mib

    folder = tmp_path_factory.mktemp("models")
    paths = []
    for seed in (0, 1):
        env = make_vec_env(ENV_ID, n_envs=1, seed=seed, env_kwargs=ENV_KWARGS)
        model = sb3_mib.SAC("MIBPolicy", env, buffer_size=100, policy_kwargs=copy.deepcopy(TINY_POLICY_KWARGS), seed=seed)
        paths.append(folder / f"mib_seed{seed}.zip")
        model.save(paths[-1])
        env.close()
    return paths


def test_evaluate_two_models_writes_table_csv_and_json(two_models: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture):
    out = tmp_path / "eval"
    argv = ["--env", ENV_ID, "-n", "2", "--noise-stds", "0.1", "-o", str(out), "--bootstrap-reps", "200"]
    argv += ["--env-kwargs", "image_size:32", "render_quality:'fast'", "max_episode_steps:8"]
    argv += [arg for path in two_models for arg in ("--model", f"MIB/mib_sac={path}")]
    summary = evaluate.main(argv)

    printed = capsys.readouterr()
    assert "| MIB | 2 |" in printed.out and "natural_backgrounds IQM [95% CI]" in printed.out
    assert "episode" in printed.err  # the progress bar
    assert set(summary["MIB"]) == {"clean", "white_noise_0.1", "natural_backgrounds"}
    with (out / "evaluation.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 3 * 2  # models x conditions x episodes
    assert {row["length"] for row in rows} == {"8"}
    # The clean mean is the mean over seeds of each seed's mean return.
    clean = [float(r["return"]) for r in rows if r["condition"] == "clean"]
    per_seed = [np.mean(clean[:2]), np.mean(clean[2:])]
    assert math.isclose(summary["MIB"]["clean"]["mean"], float(np.mean(per_seed)))
    assert math.isclose(summary["MIB"]["clean"]["se"], float(np.std(per_seed, ddof=1) / math.sqrt(2)))
    report = json.loads((out / "evaluation.json").read_text())
    assert report["summary"]["MIB"]["clean"]["n_runs"] == 2
    assert report["conditions"][1]["env_kwargs"] == {"proprio_noise_std": 0.1}
    assert (out / "evaluation.md").read_text().startswith("| method |")


def test_evaluation_is_reproducible(two_models: list[Path]):
    """The eval env is seeded once per (model, condition): evaluating a model twice gives the same returns."""
    run = ModelRun("MIB", "mib_sac", two_models[0])
    first = evaluate.run_evaluation(ENV_ID, [run], make_conditions((), None), 2, env_kwargs=ENV_KWARGS, progress=False)
    again = evaluate.run_evaluation(ENV_ID, [run], make_conditions((), None), 2, env_kwargs=ENV_KWARGS, progress=False)
    assert [r["return"] for r in first] == [r["return"] for r in again]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--model", "mib_sca=x.zip"], "unknown method 'mib_sca'; did you mean 'mib_sac'?"),
        (["--model", "mib_sac=does/not/exist.zip"], "model file 'does/not/exist.zip' does not exist"),
        (["--model", "mib_sac"], r"--model expects \[LABEL/\]ALGO=PATH"),
        (["--model", "mib_sac=m.zip", "--video-dir", "no/such/videos"], "video folder 'no/such/videos' does not exist"),
        (["--algo", "mib_sac"], "--algo needs -f/--folder"),
        ([], "no model to evaluate"),
    ],
)
def test_bad_inputs(argv: list[str], message: str, tmp_path: Path):
    with pytest.raises(SystemExit, match=message):
        evaluate.main(["--env", ENV_ID, "-o", str(tmp_path), *argv])


def test_model_and_env_options_that_do_not_match(two_models: list[Path], tmp_path: Path):
    # Trained at 32x32; evaluated without --env-kwargs the env gives 84x84 images.
    with pytest.raises(SystemExit, match=r"mib_seed0.zip: the model expects observations .* pass the training options"):
        evaluate.main(["--env", ENV_ID, "--model", f"mib_sac={two_models[0]}", "-o", str(tmp_path), "--no-progress"])


def test_unknown_task_and_empty_log_folder(tmp_path: Path):
    with pytest.raises(SystemExit, match="unknown task 'sb3_mib/HurdleWalkerWalks-v0'; did you mean"):
        evaluate.main(["--env", "sb3_mib/HurdleWalkerWalks-v0", "--model", "mib_sac=m.zip"])
    with pytest.raises(SystemExit, match="no trained mib_sac model"):
        evaluate.main(["--env", ENV_ID, "-f", str(tmp_path), "--algo", "mib_sac"])


def test_video_folder_backgrounds_use_its_test_split(two_models: list[Path], tmp_path: Path):
    from sb3_mib.envs.videos import write_synthetic_videos

    videos = tmp_path / "videos"
    write_synthetic_videos(videos, n_videos=2, n_frames=8, size=(32, 32), n_frame_folders=1)
    out = tmp_path / "eval"
    argv = ["--env", ENV_ID, "-n", "1", "--noise-stds", "--video-dir", str(videos), "-o", str(out), "--no-progress"]
    argv += [
        "--env-kwargs",
        "image_size:32",
        "render_quality:'fast'",
        "max_episode_steps:4",
        "--model",
        f"mib_sac={two_models[0]}",
    ]
    summary = evaluate.main(argv)
    assert set(summary["mib_sac"]) == {"clean", "natural_backgrounds"}
    report = json.loads((out / "evaluation.json").read_text())
    assert report["conditions"][-1]["env_kwargs"] == {"background": str(videos), "background_split": "test"}
