"""The README's Python examples run as written (with a tiny budget in place of the paper's)."""

from __future__ import annotations

import re
from pathlib import Path

from conftest import TinyMultimodalEnv

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)


def test_readme_has_the_examples():
    blocks = python_blocks()
    assert any('SAC("MIBPolicy", env)' in block for block in blocks)
    assert any("registry import make" in block for block in blocks)


def test_quick_use_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    block = next(block for block in python_blocks() if 'SAC("MIBPolicy", env)' in block)
    assert "model.learn(100_000" in block
    exec(block.replace("model.learn(100_000", "model.learn(16"), {})
    assert (tmp_path / "mib_walker.zip").is_file()


def test_baselines_by_name_example_runs():
    block = next(block for block in python_blocks() if "registry import make" in block)
    namespace = {"env": TinyMultimodalEnv()}
    exec(block, namespace)
    assert type(namespace["model"]).__name__ == "DrQSAC"
