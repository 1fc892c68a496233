"""benchmarks/gpu_check.py on a machine without CUDA: it says so and exits cleanly, writing nothing."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_gpu_check_without_cuda_says_so_and_exits_cleanly(tmp_path):
    environment = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}
    out = tmp_path / "check"
    completed = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "--out", str(out)],
        capture_output=True,
        text=True,
        env=environment,
        timeout=120,
    )
    assert completed.returncode == 0, completed.stderr
    assert "no CUDA device here" in completed.stdout
    assert not out.exists()
