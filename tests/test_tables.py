"""Safety net of the reports: the files a grid and ``python -m sb3_mib.evaluate`` write stay the same, byte for byte.

The grid's reports are rebuilt from the committed cpu-small results (``per_run/*.json``, the random policy's
returns) by ``benchmarks/learning.py`` itself, which finds every run done and trains nothing; the evaluation
command's files are rebuilt from fixed episode returns and compared with files it wrote before.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "benchmarks" / "results" / "learning_cpu-small"
# What produced the committed folder (its table.md says so).
COMMAND = ["benchmarks/learning.py", "--profile", "cpu-small", "--ray-local", "2"]
MACHINE = "2 CPU cores (Intel(R) Xeon(R) Processor @ 2.00GHz (AVX-512 without bf16)), no GPU"  # the committed report's
GRID_REPORTS = [
    "table.md", "summary.json", "robustness.md", "robustness.json", "ablation.md", "ablation.json",
    "comparison.md", "comparison.json",
]  # fmt: skip
EVALUATION = Path(__file__).resolve().parent / "data" / "evaluation"
ENV_ID = "sb3_mib/HurdleWalkerWalk-v0"


def load_benchmark(folder: Path) -> Any:
    """benchmarks/learning.py as a module whose default output folder is ``folder/results/learning_<profile>``."""
    spec = importlib.util.spec_from_file_location("learning_benchmark_tables", ROOT / "benchmarks" / "learning.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    module.__file__ = str(folder / "learning.py")  # main() puts its results beside its own file
    return module


def test_grid_reports_rebuild_the_committed_files_byte_for_byte(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    from sb3_mib.experiments import grid

    out = tmp_path / "results" / "learning_cpu-small"
    for folder in ("per_run", "random_policy"):
        shutil.copytree(COMMITTED / folder, out / folder)

    def no_training(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("the committed runs are all done: nothing may train")

    monkeypatch.setattr(grid, "run_one", no_training)
    learning = load_benchmark(tmp_path)
    monkeypatch.setattr(learning, "machine", lambda: MACHINE)
    monkeypatch.setattr(sys, "argv", COMMAND)  # the report quotes the command line it was run with
    learning.main()

    compared = [name for name in GRID_REPORTS if (COMMITTED / name).is_file()]
    assert {"table.md", "summary.json", "robustness.md", "robustness.json", "comparison.md"} <= set(compared)
    for name in GRID_REPORTS:
        assert (out / name).is_file() == (COMMITTED / name).is_file(), name
    for name in compared:
        assert (out / name).read_bytes() == (COMMITTED / name).read_bytes(), f"{name} differs from the committed one"
    for png in COMMITTED.glob("*.png"):  # figures are drawn again (not compared: matplotlib's bytes vary)
        assert (out / png.name).stat().st_size > 10_000


def fixed_rows(runs: list[Any], conditions: list[Any], n_episodes: int, **kwargs: Any) -> list[dict[str, Any]]:
    """Episode rows as ``run_evaluation`` gives them, with returns fixed by the run, condition and episode."""
    from sb3_mib.evaluate import CSV_FIELDS

    rows = []
    for r, run in enumerate(runs):
        for c, condition in enumerate(conditions):
            for episode in range(n_episodes):
                value = 100.0 / (1 + c) + 37.25 * r - 3.1 * episode + 0.123456789 * (r + 1) * (episode + 2)
                cells = [run.label, run.algo, run.name, str(run.path), run.seed, condition.name, episode, value, 500 - episode]
                rows.append(dict(zip(CSV_FIELDS, cells, strict=True)))
    return rows


def write_evaluation(folder: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """``python -m sb3_mib.evaluate`` on three MIB models and one SAC model (one seed: no s.e.), fixed returns."""
    from sb3_mib import evaluate

    monkeypatch.chdir(folder)
    models = ["MIB/mib_sac=mib_0.zip", "MIB/mib_sac=mib_1.zip", "MIB/mib_sac=mib_2.zip", "SAC/sac=sac_0.zip"]
    for model in models:
        Path(model.partition("=")[2]).write_bytes(b"")  # only the path is read: the rows are fixed
    monkeypatch.setattr(evaluate, "run_evaluation", lambda env_id, runs, conditions, **kwargs: fixed_rows(runs, conditions, 2))
    monkeypatch.setattr(evaluate, "machine", lambda: MACHINE)  # evaluation.json names its CPU
    argv = ["--env", ENV_ID, "-n", "2", "--noise-stds", "0.1", "-o", "out", "--no-progress", "--bootstrap-reps", "300"]
    evaluate.main([*argv, *(arg for model in models for arg in ("--model", model))])
    return folder / "out"


def test_evaluation_files_are_the_ones_written_before(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    out = write_evaluation(tmp_path, monkeypatch)
    for name in ("evaluation.csv", "evaluation.json", "evaluation.md"):
        assert (out / name).read_bytes() == (EVALUATION / name).read_bytes(), f"{name} differs from tests/data/evaluation"
