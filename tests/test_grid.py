"""The learning benchmark (benchmarks/learning.py on sb3_mib.experiments.grid): a tiny grid in one process and on local Ray."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import shutil
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import registered

from sb3_mib.experiments import grid
from sb3_mib.experiments.callbacks import RunCheckpoint
from sb3_mib.experiments.grid import RunSpec, ZeroShot, run_grid, run_one
from sb3_mib.experiments.scores import (
    all_tasks_summary,
    final_scores,
    final_summary,
    improvement_summary,
    robustness_summary,
    seed_scores,
)
from sb3_mib.experiments.statistics import relative_returns, summarize
from sb3_mib.experiments.tables import improvement_table, iqm_table, paper_table, robustness_table, seed_table

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "learning.py"
TASK = "sb3_mib/HurdleWalkerWalk-v0"
# Real hurdle walker, 32x32 images, 10-step episodes; 40 environment steps = 20 agent steps, evaluated at 0, 20, 40.
TINY_GRID = [
    "--methods", "mib", "vanilla_sac", "--seeds", "0", "1", "--env-steps", "40", "--eval-every", "20",
    "--eval-episodes", "2", "--env-kwargs", "image_size:32", "max_episode_steps:10",
    "--params", "batch_size:8", "learning_starts:10", "buffer_size:100", "--device", "cpu",
    "--zero-shot-episodes", "2",
]  # fmt: skip
CONDITIONS = ["clean", "white_noise_0.05", "white_noise_0.1", "white_noise_0.2", "white_noise_0.4", "natural_backgrounds"]


def load_benchmark():
    spec = importlib.util.spec_from_file_location("learning_benchmark", BENCHMARK)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def local_grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch as th

    out = tmp_path_factory.mktemp("grid")
    threads = th.get_num_threads()
    th.set_num_threads(1)  # as each run on Ray: the Ray test compares the returns, and reductions depend on threads
    try:
        load_benchmark().main(["--profile", "cpu-small", *TINY_GRID, "--out", str(out)])
    finally:
        th.set_num_threads(threads)
    return out


def result_files(out: Path) -> list[Path]:
    return sorted((out / "per_run").rglob("seed_*.json"))


def test_local_grid_writes_runs_tables_and_curves(local_grid: Path):
    files = result_files(local_grid)
    assert [f.relative_to(local_grid / "per_run").as_posix() for f in files] == [
        f"{method}/sb3_mib-HurdleWalkerWalk-v0/seed_{seed}.json" for method in ("mib", "vanilla_sac") for seed in (0, 1)
    ]
    for path in files:
        result = json.loads(path.read_text())
        assert result["env_steps"] == [0, 20, 40]  # environment steps: agent steps x the walker's action repeat 2
        assert result["agent_steps"] == 20
        assert np.asarray(result["returns"]).shape == (3, 2)
        assert result["spec"]["env_kwargs"] == {"image_size": 32, "render_quality": "fast", "max_episode_steps": 10}
        assert result["spec"]["overrides"]["batch_size"] == 8
    report = (local_grid / "table.md").read_text()
    assert "profile `cpu-small`" in report and "| HurdleWalkerWalk-v0 |" in report
    assert "| task | MIB | Vanilla SAC | random policy |" in report
    assert (local_grid / "curves_HurdleWalkerWalk-v0.png").stat().st_size > 10_000
    summary = json.loads((local_grid / "summary.json").read_text())
    assert len(summary["final_returns"]) == 4 and len(summary["random_policy_returns"][TASK]) == 2
    robustness = json.loads((local_grid / "robustness.json").read_text())
    for written in (summary, robustness):  # every results file names the CPU that wrote it and the runs' CPUs
        assert written["machine"] == load_benchmark().machine() and written["run_cpus"]
    comparison = (local_grid / "comparison.md").read_text()
    assert "| HurdleWalkerWalk-v0 | Vanilla SAC |" in comparison and "| seed 0 | seed 1 |" in comparison
    for figure in ("iqm_curves", "profiles"):
        assert (local_grid / f"{figure}_HurdleWalkerWalk-v0.png").stat().st_size > 10_000


def test_rerunning_the_grid_skips_finished_runs_and_refuses_a_changed_spec(local_grid: Path, capsys):
    before = {path: path.stat().st_mtime_ns for path in result_files(local_grid)}
    # The device is not part of a run's identity: the same grid on another device is still done.
    load_benchmark().main(["--profile", "cpu-small", *TINY_GRID, "--device", "cuda:0", "--out", str(local_grid)])
    assert "4 of 4 runs already done" in capsys.readouterr().out
    assert {path: path.stat().st_mtime_ns for path in result_files(local_grid)} == before
    with pytest.raises(ValueError, match="different spec"):
        load_benchmark().main(["--profile", "cpu-small", *TINY_GRID, "--eval-episodes", "1", "--out", str(local_grid)])


def test_the_grid_sets_its_torch_threads_when_told(local_grid: Path):
    """``--threads 1``: two grids on one machine without OMP_NUM_THREADS in their environment do not oversubscribe."""
    import torch as th

    threads = th.get_num_threads()
    th.set_num_threads(2)
    try:
        load_benchmark().main(["--profile", "cpu-small", *TINY_GRID, "--threads", "1", "--out", str(local_grid)])
        assert th.get_num_threads() == 1
    finally:
        th.set_num_threads(threads)
    with pytest.raises(SystemExit, match="--threads must be >= 1"):
        load_benchmark().main(["--profile", "cpu-small", *TINY_GRID, "--threads", "0", "--out", str(local_grid)])


def test_grid_on_local_ray_matches_the_local_runs(local_grid: Path, tmp_path: Path):
    """MIB's half of the grid with --ray-local 2: one Ray task per run (one per worker), and the same seeds give the
    same returns."""
    import ray
    import torch as th

    try:
        if not th.cuda.is_available():  # a GPU grid on a cluster without GPUs is refused, not left waiting forever
            with pytest.raises(ValueError, match="no GPU"):
                run_grid([RunSpec("mib", TASK, 0, 20, 10)], tmp_path / "gpu", ray_local=2, gpus_per_run=1.0)
        mib_only = [*TINY_GRID, "--methods", "mib"]
        load_benchmark().main(["--profile", "cpu-small", *mib_only, "--out", str(tmp_path), "--ray-local", "2"])
        assert ray.is_initialized() and ray.cluster_resources()["CPU"] == 2
    finally:
        ray.shutdown()
    ray_files = result_files(tmp_path)
    local_files = [path for path in result_files(local_grid) if path.relative_to(local_grid).parts[1] == "mib"]
    assert len(ray_files) == len(local_files) == 2
    assert [f.relative_to(tmp_path) for f in ray_files] == [f.relative_to(local_grid) for f in local_files]
    for ray_file, local_file in zip(ray_files, local_files, strict=True):
        on_ray, local = json.loads(ray_file.read_text()), json.loads(local_file.read_text())
        assert on_ray["spec"] == local["spec"] and on_ray["env_steps"] == local["env_steps"]
        np.testing.assert_allclose(on_ray["returns"], local["returns"], rtol=1e-4)
        for condition in CONDITIONS:  # the final model travelled back from the worker and was evaluated there
            np.testing.assert_allclose(
                on_ray["zero_shot"]["returns"][condition], local["zero_shot"]["returns"][condition], rtol=1e-4
            )
        assert ray_file.with_suffix(".zip").stat().st_size > 10_000


def test_every_run_is_evaluated_zero_shot_and_reported(local_grid: Path):
    for path in result_files(local_grid):
        zero_shot = json.loads(path.read_text())["zero_shot"]
        assert zero_shot["key"] == {"noise_stds": [0.05, 0.1, 0.2, 0.4], "background": "noise", "episodes": 2, "seed": 20_000}
        assert list(zero_shot["returns"]) == CONDITIONS
        assert all(len(returns) == 2 for returns in zero_shot["returns"].values())
        assert path.with_suffix(".zip").is_file()  # the final model, kept for later evaluations
    lines = (local_grid / "robustness.md").read_text().splitlines()
    header = next(line for line in lines if line.startswith("| task | method |"))
    assert header == (
        "| task | method | clean | white noise std 0.1 | natural backgrounds | relative, white noise std 0.1 | "
        "relative, natural backgrounds |"
    )
    assert sum(line.startswith("| HurdleWalkerWalk-v0 | ") for line in lines) == 4  # 2 methods, means then IQMs
    saved = json.loads((local_grid / "robustness.json").read_text())["summary"][TASK]
    mib = json.loads((local_grid / "per_run/mib/sb3_mib-HurdleWalkerWalk-v0/seed_0.json").read_text())["zero_shot"]
    assert saved["mib"]["clean"]["values"][0] == pytest.approx(np.mean(mib["returns"]["clean"]))
    assert (local_grid / "robustness_HurdleWalkerWalk-v0.png").stat().st_size > 10_000
    assert not (local_grid / "ablation.md").exists()  # no ablation in this grid
    assert "[robustness.md](robustness.md)" in (local_grid / "table.md").read_text()


def test_resumed_grids_reuse_zero_shot_results_and_evaluate_missing_ones_without_retraining(
    local_grid: Path, tmp_path: Path, monkeypatch
):
    shutil.copytree(local_grid, tmp_path, dirs_exist_ok=True)
    first = tmp_path / "per_run/mib/sb3_mib-HurdleWalkerWalk-v0/seed_0.json"
    original = json.loads(first.read_text())
    stripped = {key: value for key, value in original.items() if key != "zero_shot"}  # as a run of an older grid
    first.write_text(json.dumps(stripped))

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    evaluated = []
    monkeypatch.setattr(grid, "run_one", no_training)
    real_zero_shot = grid.zero_shot_returns
    monkeypatch.setattr(grid, "zero_shot_returns", lambda *args: evaluated.append(args[1]) or real_zero_shot(*args))
    load_benchmark().main(["--profile", "cpu-small", *TINY_GRID, "--out", str(tmp_path)])
    assert [spec.relative_path for spec in evaluated] == [Path("per_run/mib/sb3_mib-HurdleWalkerWalk-v0/seed_0.json")]
    restored = json.loads(first.read_text())["zero_shot"]
    for condition in CONDITIONS:  # the saved model, evaluated again on the same episodes, acts as it did
        np.testing.assert_allclose(restored["returns"][condition], original["zero_shot"]["returns"][condition], rtol=1e-4)

    # Other zero-shot settings: every run is evaluated again from its model; a run without one is refused.
    load_benchmark().main(["--profile", "cpu-small", *TINY_GRID, "--noise-stds", "0.3", "--out", str(tmp_path)])
    assert len(evaluated) == 5
    assert list(json.loads(first.read_text())["zero_shot"]["returns"]) == ["clean", "white_noise_0.3", "natural_backgrounds"]
    first.with_suffix(".zip").unlink()
    with pytest.raises(ValueError, match="no saved final model"):
        load_benchmark().main(["--profile", "cpu-small", *TINY_GRID, "--out", str(tmp_path)])


def test_report_only_reports_the_finished_runs_and_trains_nothing(local_grid: Path, tmp_path: Path, monkeypatch, capsys):
    """A grid in progress: its streams each reported on their own runs, and --report-only reports on all of them."""
    shutil.copytree(local_grid, tmp_path, dirs_exist_ok=True)
    for seed in (0, 1):  # Vanilla SAC not yet run, MIB's seed 1 still in flight
        (tmp_path / f"per_run/vanilla_sac/sb3_mib-HurdleWalkerWalk-v0/seed_{seed}.json").unlink()
    (tmp_path / "per_run/mib/sb3_mib-HurdleWalkerWalk-v0/seed_1.json").unlink()
    (tmp_path / "table.md").unlink()

    def no_training(*args, **kwargs):
        raise AssertionError("--report-only trained a run")

    monkeypatch.setattr(grid, "run_one", no_training)
    monkeypatch.setattr(grid, "zero_shot_returns", no_training)
    load_benchmark().main(["--profile", "cpu-small", *TINY_GRID, "--report-only", "--out", str(tmp_path)])
    assert "1 of 4 runs finished" in capsys.readouterr().out
    assert len(result_files(tmp_path)) == 1
    report = (tmp_path / "table.md").read_text()
    assert "| task | MIB | random policy |" in report and "Vanilla SAC" not in report  # a method without runs is left out
    assert json.loads((tmp_path / "summary.json").read_text())["final_returns"].keys() == {
        "per_run/mib/sb3_mib-HurdleWalkerWalk-v0/seed_0.json"
    }
    (tmp_path / "per_run/mib/sb3_mib-HurdleWalkerWalk-v0/seed_0.json").unlink()
    with pytest.raises(SystemExit, match="none of these 4 runs is finished"):
        load_benchmark().main(["--profile", "cpu-small", *TINY_GRID, "--report-only", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="cannot --overwrite"):
        load_benchmark().main(["--profile", "cpu-small", *TINY_GRID, "--report-only", "--overwrite", "--out", str(tmp_path)])


def zero_shot_result(method: str, seed: int, scores: dict[str, float]) -> dict:
    result = fake_result(method, TASK, seed, [scores["clean"]] * 2)
    result["zero_shot"] = {
        "key": {},
        "returns": {condition: [score - 1.0, score + 1.0] for condition, score in scores.items()},
    }
    return result


def results_by_hand() -> list[dict]:
    """Two MIB seeds and one Vanilla SAC seed with round zero-shot scores, for the tables checked by hand."""
    noise, backgrounds = "white_noise_0.1", "natural_backgrounds"
    return [
        zero_shot_result("mib", 0, {"clean": 100.0, noise: 80.0, backgrounds: 50.0}),
        zero_shot_result("mib", 1, {"clean": 200.0, noise: 120.0, backgrounds: 200.0}),
        zero_shot_result("vanilla_sac", 0, {"clean": 50.0, noise: 45.0, backgrounds: 0.0}),
    ]


def test_robustness_tables_and_relative_returns_by_hand(tmp_path: Path):
    noise, backgrounds = "white_noise_0.1", "natural_backgrounds"
    results = results_by_hand()
    assert relative_returns([80.0, 120.0], [100.0, 200.0]) == [0.8, 0.6]
    assert math.isnan(relative_returns([1.0], [0.0])[0])  # no ratio of a run that scores nothing clean
    conditions = ["clean", noise, backgrounds]
    summary = robustness_summary(results, ["mib", "vanilla_sac", "drq_sac"], conditions, reps=200)
    mib = summary[TASK]["mib"]
    assert mib["clean"]["mean"] == 150.0 and mib["clean"]["se"] == pytest.approx(50.0)  # std (ddof 1) 70.7 / sqrt 2
    assert mib[noise]["relative"]["values"] == pytest.approx([0.8, 0.6])
    assert mib[noise]["relative"]["mean"] == pytest.approx(0.7) and mib[noise]["relative"]["se"] == pytest.approx(0.1)
    assert mib[backgrounds]["relative"]["mean"] == pytest.approx(0.75)  # (0.5 + 1.0) / 2
    assert "drq_sac" not in summary[TASK]  # not in the results
    lines = robustness_table(summary, conditions).splitlines()
    assert lines[2] == "| HurdleWalkerWalk-v0 | MIB | 150 ± 50.0 | 100 ± 20.0 | 125 ± 75.0 | 0.70 ± 0.10 | 0.75 ± 0.25 |"
    assert lines[3] == "| HurdleWalkerWalk-v0 | Vanilla SAC | 50.0 | 45.0 | 0.0 | 0.90 | 0.00 |"
    iqm_rows = [line for line in lines[4:] if line.startswith("| HurdleWalkerWalk-v0 | MIB |")]
    assert iqm_rows[0].startswith("| HurdleWalkerWalk-v0 | MIB | 150 [100, 200] |")  # IQM of 2 seeds: their mean
    assert iqm_rows[0].endswith("| 0.70 [0.60, 0.80] | 0.75 [0.50, 1.00] |")  # the ratios' IQMs too

    # A seed that scores nothing clean has no ratio: the cell is over the other seeds, and says so.
    with_zero = [*results, zero_shot_result("vanilla_sac", 1, {"clean": 0.0, noise: 3.0, backgrounds: 1.0})]
    cells = robustness_summary(with_zero, ["vanilla_sac"], conditions, reps=200)[TASK]["vanilla_sac"]
    assert cells[noise]["relative"]["n"] == 1 and cells[noise]["relative"]["mean"] == pytest.approx(0.9)
    row = robustness_table({TASK: {"vanilla_sac": cells}}, conditions).splitlines()[2]
    assert row.endswith("| 0.90 (1 of 2 seeds) | 0.00 (1 of 2 seeds) |")

    # Table 3 appears when the grid holds MIB's ablations; its columns are without and with noise.
    results.append(zero_shot_result("mib_non_kl", 0, {"clean": 10.0, noise: 5.0, backgrounds: 1.0}))
    learning = load_benchmark()
    zero_shot = ZeroShot(noise_stds=(0.1,), table_std=0.1, episodes=2)
    learning.robustness_reports(tmp_path, results, ["mib", "mib_non_kl", "vanilla_sac"], zero_shot, "test", "cmd")
    ablation = (tmp_path / "ablation.md").read_text().splitlines()
    assert "| task | method | clean | white noise std 0.1 | relative, white noise std 0.1 |" in ablation
    assert "| HurdleWalkerWalk-v0 | Non-KL | 10.0 | 5.0 | 0.50 |" in ablation
    assert not any("Vanilla SAC" in line for line in ablation)
    table2 = json.loads((tmp_path / "robustness.json").read_text())["summary"][TASK]
    assert set(table2) == {"mib", "mib_non_kl", "vanilla_sac"}


def test_comparison_report_by_hand(tmp_path: Path):
    noise, backgrounds = "white_noise_0.1", "natural_backgrounds"
    results = [*results_by_hand(), zero_shot_result("vanilla_sac", 1, {"clean": 150.0, noise: 75.0, backgrounds: 150.0})]
    conditions = ["clean", noise, backgrounds]
    cells = improvement_summary(results, "mib", ["mib", "vanilla_sac"], conditions, reps=200)[TASK]["vanilla_sac"]
    # Relative under noise: MIB 0.8, 0.6 against Vanilla 0.9, 0.5: pairs 0.8>0.5, 0.6>0.5 win, the other two lose.
    assert cells[noise]["p"] == 0.5 and cells[noise]["n"] == [2, 2]
    # Backgrounds: MIB 0.5, 1.0 against 0.0, 1.0: two wins and one tie of four pairs. Final: 100, 200 against 50, 150.
    assert cells[backgrounds]["p"] == pytest.approx(2.5 / 4) and cells["final"]["p"] == pytest.approx(3 / 4)
    assert set(cells) == {"final", noise, backgrounds}
    per_seed = seed_scores(results, conditions)[TASK]
    assert per_seed["mib"]["final"] == {0: 100.0, 1: 200.0} and per_seed["vanilla_sac"][backgrounds] == {0: 0.0, 1: 150.0}
    assert per_seed["mib"][f"relative, {noise}"] == pytest.approx({0: 0.8, 1: 0.6})
    table = improvement_table({TASK: {"vanilla_sac": cells}}, "mib", ["final", noise]).splitlines()
    assert table[0] == "| task | X | P(MIB > X), final return | P(MIB > X), relative, white noise std 0.1 |"
    assert table[2].startswith("| HurdleWalkerWalk-v0 | Vanilla SAC | 0.75 [") and table[2].count("| 0.50 [") == 1
    rows = seed_table({TASK: per_seed}, ["mib", "vanilla_sac"]).splitlines()
    assert rows[0] == "| task | method | score | seed 0 | seed 1 |"
    assert "| HurdleWalkerWalk-v0 | MIB | relative, white noise std 0.1 | 0.80 | 0.60 |" in rows
    assert "| HurdleWalkerWalk-v0 | Vanilla SAC | natural backgrounds | 0.0 | 150 |" in rows

    learning = load_benchmark()
    zero_shot = ZeroShot(noise_stds=(0.1,), table_std=0.1, episodes=2)
    written = learning.comparison_report(tmp_path, results, ["mib", "vanilla_sac"], zero_shot, "test", "cmd")
    assert written["improvement"][TASK]["vanilla_sac"][noise]["p"] == 0.5
    report = (tmp_path / "comparison.md").read_text().splitlines()
    # The headline: final IQM (two seeds: their mean), relative returns' IQMs, and P(MIB > X) beside each.
    assert ("| task | method | seeds | final return, IQM | P(MIB > X), final | relative, white noise std 0.1, IQM | "
            "P(MIB > X), relative, white noise std 0.1 | relative, natural backgrounds, IQM | "
            "P(MIB > X), relative, natural backgrounds |") in report  # fmt: skip

    def headline_cells(start: str) -> list[str]:
        row = next(line for line in report if line.startswith(start))
        return [cell.strip().split(" [")[0] for cell in row.strip("|").split("|")][4:]

    assert headline_cells("| HurdleWalkerWalk-v0 | MIB | 2 | 150 [") == ["-", "0.70", "-", "0.75", "-"]  # no P of itself
    assert headline_cells("| HurdleWalkerWalk-v0 | Vanilla SAC | 2 | 100 [") == ["0.75", "0.70", "0.50", "0.50", "0.62"]
    comparison = json.loads((tmp_path / "comparison.json").read_text())
    assert comparison["reference"] == "mib" and comparison["run_cpus"] == ["not recorded"]  # the fakes have no segments
    assert comparison["machine"] == learning.machine()


def fake_result(method: str, task: str, seed: int, final_returns: list[float]) -> dict:
    spec = RunSpec(method, task, seed, env_steps=20, eval_every=10)
    return {"spec": spec.to_dict(), "env_steps": [0, 10, 20], "returns": [[0.0, 0.0], [1.0, 1.0], final_returns]}


def test_final_scores_are_the_last_evaluation_means_in_seed_order():
    results = [fake_result("mib", TASK, 1, [30.0, 50.0]), fake_result("mib", TASK, 0, [10.0, 20.0])]
    assert final_scores(results) == {TASK: {"mib": [15.0, 40.0]}}


def test_paper_table_is_mean_and_standard_error_across_seeds():
    results = [fake_result("mib", TASK, seed, [score, score]) for seed, score in enumerate([100.0, 200.0, 300.0])]
    results.append(fake_result("vanilla_sac", TASK, 0, [7.0, 9.0]))
    table = paper_table(final_summary(results), ["mib", "vanilla_sac", "drq_sac"], {TASK: summarize([1.0, 3.0])})
    se = 100.0 / math.sqrt(3)  # std (ddof=1) of 100, 200, 300 is 100
    assert table.splitlines()[0] == "| task | MIB | Vanilla SAC | DrQ | random policy |"
    assert table.splitlines()[2] == f"| HurdleWalkerWalk-v0 | 200 ± {se:.1f} | 8.0 | - | 2.0 ± 1.0 |"


def test_iqm_table_pools_tasks_with_a_stratified_bootstrap():
    other = "sb3_mib/HurdleWalkerRun-v0"
    results = [fake_result("mib", TASK, s, [v, v]) for s, v in enumerate([0.0, 10.0, 20.0, 1000.0])]
    results += [fake_result("mib", other, s, [v, v]) for s, v in enumerate([5.0, 15.0, 25.0, 35.0])]
    lines = iqm_table(final_summary(results, reps=200), ["mib"], all_tasks_summary(results, ["mib"], reps=200)).splitlines()
    # IQM drops the lowest and highest quarter: (10 + 20) / 2 on the first task, whatever the outlier.
    assert lines[2].startswith("| HurdleWalkerWalk-v0 | 15.0 [")
    # All 8 runs pooled: the middle four are 10, 15, 20, 25.
    assert lines[4].startswith("| all tasks | 17.5 [")


def test_bad_grid_arguments_get_clear_errors(tmp_path: Path):
    for env_steps, eval_every in [(2, 1), (30, 20), (30, 3)]:  # the walker's action repeat is 2
        with pytest.raises(ValueError, match="last evaluation is the end of training"):
            run_one(RunSpec("mib", TASK, 0, env_steps=env_steps, eval_every=eval_every))
    spec = RunSpec("mib", TASK, 0, env_steps=20, eval_every=10)
    with pytest.raises(ValueError, match="twice"):
        run_grid([spec, spec], tmp_path)
    with pytest.raises(ValueError, match="not both"):
        run_grid([spec], tmp_path, ray_address="auto", ray_local=2)
    unrecordable = dataclasses.replace(spec, seed=1, overrides={"policy_kwargs": {"activation_fn": object}})
    with pytest.raises(ValueError, match="records the spec as JSON"):
        run_grid([spec, unrecordable], tmp_path)  # refused before the first run trains
    assert not (tmp_path / "per_run").exists()
    learning = load_benchmark()
    with pytest.raises(ValueError, match="--env-steps"):
        learning.grid_specs(learning.PROFILES["cpu-small"], ["mib"], ["sb3_mib/WalkerRun-v0"], [0])


TINY_SPEC = RunSpec(
    "mib", TASK, 0, env_steps=40, eval_every=20, eval_episodes=1,
    env_kwargs={"image_size": 32, "render_quality": "fast", "max_episode_steps": 10},
    overrides={"batch_size": 8, "learning_starts": 5, "buffer_size": 100}, device="cpu",
)  # fmt: skip


def interrupt_after_first_checkpoint(spec: RunSpec, checkpoints: Path, monkeypatch) -> None:
    """Run ``spec`` until the machine goes away, right after the checkpoint at 20 environment steps."""
    save = RunCheckpoint._on_step

    def save_then_interrupt(self):
        save(self)
        if self.num_timesteps >= 10:
            raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(RunCheckpoint, "_on_step", save_then_interrupt)
        with pytest.raises(KeyboardInterrupt):
            run_one(spec, checkpoint_dir=checkpoints)


def test_an_interrupted_run_resumes_from_its_last_checkpoint(tmp_path: Path, monkeypatch):
    spec = TINY_SPEC
    checkpoints = tmp_path / "checkpoint"
    assert RunCheckpoint.latest(checkpoints) is None
    interrupt_after_first_checkpoint(spec, checkpoints, monkeypatch)
    found = RunCheckpoint.latest(checkpoints)
    assert found is not None
    path, saved = found
    assert path == checkpoints / "current" and [p.name for p in checkpoints.iterdir()] == ["current"]
    assert saved["timesteps"] == [0, 10] and saved["agent_steps"] == 10 and saved["spec"] == spec.identity()
    assert sorted(p.name for p in path.iterdir()) == sorted([RunCheckpoint.MODEL, RunCheckpoint.BUFFER, RunCheckpoint.STATE])

    other = dataclasses.replace(spec, overrides={**spec.overrides, "batch_size": 16})
    with pytest.raises(ValueError, match=r"checkpoint .* different spec"):
        run_one(other, checkpoint_dir=checkpoints)
    # Interrupted mid-swap (current/ moved aside, next/ half written): the previous one is found, not the half one.
    os.replace(path, checkpoints / "previous")
    (checkpoints / "next").mkdir()
    (checkpoints / "next" / RunCheckpoint.STATE).write_text(json.dumps({**saved, "agent_steps": 99}))
    assert RunCheckpoint.latest(checkpoints) == (checkpoints / "previous", saved)

    result = run_one(spec, checkpoint_dir=checkpoints)
    assert result["resumed_from"] == 10 and result["agent_steps"] == 20
    assert result["env_steps"] == [0, 20, 40]  # one evaluation per point: the start is not evaluated again
    assert result["returns"][:2] == saved["results"]
    assert result["train_seconds"] > saved["seconds"]
    assert not checkpoints.exists()  # a finished run leaves no checkpoint behind
    # Each stretch says where it ran: the first as the checkpoint saved it, the resumed one to the end.
    from sb3_mib import hardware

    first, resumed = result["segments"]
    assert first == saved["segments"][0] and (first["from_agent_step"], first["agent_steps"]) == (0, 10)
    assert (resumed["from_agent_step"], resumed["agent_steps"]) == (10, 20) and resumed["seconds"] > 0
    for segment in (first, resumed):
        assert segment["cpu"] == hardware.describe("cpu") and segment["precision"] == "fp32"
        assert segment["cpu_model"] == hardware.cpu_model_id()
        assert segment["torch_threads"] == th.get_num_threads()
    # The training signals of both stretches: the checkpoint's rows first, then the resumed ones, in step order.
    steps = [row["agent_steps"] for row in result["signals"]]
    assert result["signals"][: len(saved["signals"])] == saved["signals"] and steps == sorted(steps)
    assert any(step > 10 for step in steps) and all(
        "train/info_nce" in row and "train/kl" in row for row in result["signals"] if row["agent_steps"] > 5
    )


def test_paper_profile_is_the_specs_grid():
    learning = load_benchmark()
    specs = learning.grid_specs(learning.PROFILES["paper"], learning.PAPER_METHODS, learning.HURDLE_TASKS, range(5))
    assert len(specs) == 9 * 4 * 5
    # The paper's Table 1 and Table A.1: budgets in ENVIRONMENT steps, the batch sizes, 84x84 paper rendering.
    expected = {
        "sb3_mib/HurdleWalkerWalk-v0": (500_000, 128),
        "sb3_mib/HurdleWalkerRun-v0": (1_000_000, 128),
        "sb3_mib/HurdleCheetahRun-v0": (1_000_000, 512),
        "sb3_mib/AntEmpty-v0": (500_000, 512),
    }
    for spec in specs:
        assert (spec.env_steps, spec.overrides["batch_size"]) == expected[spec.task]
        assert spec.env_kwargs == {} and spec.eval_episodes == 10
        spec.check()
    # No env options: the task's defaults, which are the paper's 84x84 frames and rendering.
    env = gym.make("sb3_mib/HurdleWalkerWalk-v0")
    assert env.observation_space["image"].shape == (9, 84, 84) and env.unwrapped.render_quality == "paper"
    env.close()
    assert learning.PROFILES["paper"].gpus_per_run == 1.0
    assert {spec.method for spec in specs} == {
        "mib", "mib_non_kl", "mib_non_loss", "mib_non_img", "mib_non_prop", "db_sac", "mummi_sac", "drq_sac", "vanilla_sac",
    }  # fmt: skip


@pytest.mark.parametrize("method", ["mib", "mib_non_img", *registered("baselines")])
@pytest.mark.parametrize(("profile", "batch_size"), [("cpu-small", 64), ("cpu-medium", 32)])
def test_cpu_profiles_build_every_method_with_256_unit_layers(method, profile, batch_size):
    from conftest import TinyMultimodalEnv
    from torch import nn

    from sb3_mib.registry import make

    learning = load_benchmark()
    (spec,) = learning.grid_specs(learning.PROFILES[profile], [method], [TASK], [0])
    model = make(method, TinyMultimodalEnv(), **spec.overrides)
    widths = {m.out_features for m in model.policy.modules() if isinstance(m, nn.Linear)}
    assert 256 in widths and max(widths) == 256 and model.batch_size == batch_size
    paper = learning.grid_specs(learning.PROFILES["paper"], [method], [TASK], [0])[0]
    assert "policy_kwargs" not in paper.overrides  # the paper's widths
    # --params merges into the profile's policy_kwargs (a probe of one extractor option keeps the small widths).
    probe = {"policy_kwargs": {"features_extractor_kwargs": {"std_shift": 0.0}}}
    (probed,) = learning.grid_specs(learning.PROFILES[profile], [method], [TASK], [0], params=probe)
    extractor_kwargs = probed.overrides["policy_kwargs"]["features_extractor_kwargs"]
    assert extractor_kwargs["std_shift"] == 0.0 and extractor_kwargs["vector_hidden_dim"] == 256


def test_a_zero_shot_failure_in_a_run_keeps_the_trained_model_and_is_evaluated_again(tmp_path: Path, monkeypatch):
    real_zero_shot = grid.zero_shot_returns
    calls = []

    def fails_in_the_run(*args):
        calls.append(args[1])
        if len(calls) == 1:  # as a Ray worker without the driver's video folder
            raise FileNotFoundError("video folder '/data/videos' does not exist")
        return real_zero_shot(*args)

    monkeypatch.setattr(grid, "zero_shot_returns", fails_in_the_run)
    logs = []
    (result,) = run_grid([TINY_SPEC], tmp_path, zero_shot=ZeroShot(noise_stds=(0.1,), episodes=1), log=logs.append)
    assert len(calls) == 2 and any("zero-shot evaluation failed in the run (FileNotFoundError" in line for line in logs)
    assert list(result["zero_shot"]["returns"]) == ["clean", "white_noise_0.1", "natural_backgrounds"]
    assert "zero_shot_error" not in result and (tmp_path / TINY_SPEC.relative_path).with_suffix(".zip").is_file()


def test_grid_settles_stale_checkpoints_before_any_run_and_overwrite_drops_them(tmp_path: Path, monkeypatch):
    stale = tmp_path / "checkpoints" / TINY_SPEC.relative_path.with_suffix("")
    interrupt_after_first_checkpoint(TINY_SPEC, stale, monkeypatch)
    changed = dataclasses.replace(TINY_SPEC, overrides={**TINY_SPEC.overrides, "batch_size": 16})
    untouched = dataclasses.replace(TINY_SPEC, seed=1)
    with pytest.raises(ValueError, match=r"checkpoint .* different spec"):
        run_grid([untouched, changed], tmp_path)
    assert not (tmp_path / "per_run").exists()  # refused before the first run trained

    (result,) = run_grid([changed], tmp_path, overwrite=True)
    assert result["resumed_from"] == 0 and result["spec"]["overrides"]["batch_size"] == 16
    assert not stale.exists()  # removed once the result was written
    # A rerun of a finished run with overwrite trains it again from scratch.
    (again,) = run_grid([changed], tmp_path, overwrite=True)
    assert again["started"] > result["finished"]


def test_a_swap_interrupted_after_next_was_written_is_finished_on_resume(tmp_path: Path):
    def checkpoint(name: str, agent_steps: int) -> None:
        (tmp_path / name).mkdir()
        for file in (RunCheckpoint.MODEL, RunCheckpoint.BUFFER):
            (tmp_path / name / file).write_text(name)
        (tmp_path / name / RunCheckpoint.STATE).write_text(json.dumps({"agent_steps": agent_steps}))

    checkpoint("current", 10)
    checkpoint("next", 20)  # complete: its state is written last
    path, state = RunCheckpoint.latest(tmp_path)
    assert (path.name, state["agent_steps"]) == ("next", 20)
    assert RunCheckpoint.settle(tmp_path, path) == tmp_path / "current"
    assert [p.name for p in tmp_path.iterdir()] == ["current"]
    assert (tmp_path / "current" / RunCheckpoint.MODEL).read_text() == "next"
