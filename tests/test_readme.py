"""The README and the docs say what is true: their Python runs or compiles, their links and commands name files that exist.

- The README's two examples run as written (with a tiny budget in place of the paper's).
- Every Python block of the README and ``docs/`` compiles; the blocks marked with :data:`EXEC_MARK` run on the tiny env.
- Every relative link and picture points to a file that ships (it exists and git does not ignore it), and every
  ``#anchor`` to a heading of its page.
- Every ``python -m sb3_mib.<module>`` and ``python benchmarks/<script>.py`` they mention names a file that exists.
- The README's methods table is the registry, and the README stays under 200 lines.
"""

from __future__ import annotations

import re
import subprocess
from functools import cache
from pathlib import Path

import pytest
from conftest import TinyMultimodalEnv

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
PAGES = [README, *sorted(DOCS.rglob("*.md"))]
MAX_README_LINES = 200
# Put on the line before a ```python block of the docs: the test runs it with ``env`` a TinyMultimodalEnv.
EXEC_MARK = "<!-- test: exec with a tiny env -->"
MAX_EXEC_LEARN_STEPS = 16

FENCED_BLOCK = re.compile(r"^```.*?^```", flags=re.DOTALL | re.MULTILINE)
INLINE_CODE = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", flags=re.MULTILINE)
MODULE_COMMAND = re.compile(r"python -m (sb3_mib(?:\.[A-Za-z_]\w*)+)")
SCRIPT_COMMAND = re.compile(r"(?:python|bash) (benchmarks/\w[\w/-]*\.(?:py|sh))")


@cache
def ignored_by_git(target: Path) -> bool:
    """Whether git ignores ``target``: it lies in this checkout but not in a clone. Outside a git work tree, never."""
    check = subprocess.run(["git", "check-ignore", "-q", target.name], cwd=target.parent, capture_output=True)
    return check.returncode == 0


def shipped(target: Path) -> bool:
    return target.exists() and not ignored_by_git(target)


def name_of(page: Path) -> str:
    return page.relative_to(ROOT).as_posix()


def python_blocks(page: Path = README) -> list[str]:
    return re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.DOTALL)


def marked_blocks(page: Path) -> list[str]:
    return re.findall(re.escape(EXEC_MARK) + r"[ \t]*\n```python\n(.*?)```", page.read_text(), flags=re.DOTALL)


def prose(page: Path) -> str:
    """The page without its code: fenced blocks and inline code spans hold no links or headings."""
    return INLINE_CODE.sub("", FENCED_BLOCK.sub("", page.read_text()))


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.replace("`", "").strip().lower()).replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """The anchors GitHub gives the headings of ``page`` (a repeated heading gets ``-1``, ``-2``, ...)."""
    seen: dict[str, int] = {}
    result = set()
    for heading in HEADING.findall(FENCED_BLOCK.sub("", page.read_text())):
        base = slug(heading)
        count = seen.get(base, 0)
        seen[base] = count + 1
        result.add(base if count == 0 else f"{base}-{count}")
    return result


def relative_links(page: Path) -> list[str]:
    return [target for target in LINK.findall(prose(page)) if not re.match(r"[a-z][a-z0-9+.-]*:", target)]


def all_text() -> str:
    return "\n".join(page.read_text() for page in PAGES)


# --- the README's examples ---------------------------------------------------------------------------------------


def test_readme_has_the_examples():
    blocks = python_blocks()
    assert any('SAC("MIBPolicy", env)' in block for block in blocks)
    assert any("from sb3_mib.registry import make" in block for block in blocks)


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


def test_readme_is_a_front_page():
    lines = README.read_text().splitlines()
    assert len(lines) < MAX_README_LINES, f"README.md has {len(lines)} lines; move the detail to docs/"
    assert "python -m pytest -q -n auto --dist loadgroup --durations=25" in README.read_text(), "CI runs the README's"
    # .ci/run calls exactly the README's test command (the line that installs the test tools), slow tests named.
    (command,) = [line for line in lines if line.startswith("pip install") and "[tests," in line]
    assert command in (README.parent / ".ci" / "run").read_text().splitlines()
    assert "±" not in README.read_text(), "measured figures belong in docs/results.md, with their command"


def test_readme_methods_table_is_the_registry():
    from sb3_mib.registry import METHODS

    rows = re.findall(r"^\| \[`(\w+)`\]\(([^)]+)\) \| (.+?) \| `(\w+)` \| (.+?) \|$", README.read_text(), re.MULTILINE)
    assert sorted(row[0] for row in rows) == sorted(METHODS)
    for name, page, class_cell, zoo_algo, paper_row in rows:
        method = METHODS[name]
        assert page.startswith("docs/methods/"), name
        assert method.algorithm_path.partition(":")[2] in class_cell, name
        assert zoo_algo == method.zoo_algo, name
        assert paper_row.startswith(method.label), name


# --- every page: code, links, commands ---------------------------------------------------------------------------


def test_the_docs_pages_exist():
    names = {name_of(page) for page in PAGES}
    for expected in ("results", "performance", "tasks", "architecture", "usage", "benchmarks", "development"):
        assert f"docs/{expected}.md" in names
    for method in ("mib", "vanilla_sac", "drq_sac", "db_sac", "mummi_sac", "curl_sac"):
        assert f"docs/methods/{method}.md" in names


DOC_BLOCKS = [(name_of(page), index, block) for page in PAGES for index, block in enumerate(python_blocks(page))]


@pytest.mark.parametrize(("page", "index", "block"), DOC_BLOCKS, ids=[f"{page}:{index}" for page, index, _ in DOC_BLOCKS])
def test_python_block_compiles(page, index, block):
    compile(block, f"{page} (python block {index})", "exec")


def test_there_are_python_blocks_to_check():
    assert len(DOC_BLOCKS) >= 10
    assert any(page.startswith("docs/methods/") for page, _, _ in DOC_BLOCKS)


MARKED = [(name_of(page), block) for page in PAGES for block in marked_blocks(page)]


@pytest.mark.parametrize(("page", "block"), MARKED, ids=[f"{page}:{index}" for index, (page, _) in enumerate(MARKED)])
def test_marked_block_runs_on_the_tiny_env(page, block, tmp_path, monkeypatch):
    for budget in re.findall(r"\.learn\(\s*([\d_]+)", block):
        assert int(budget) <= MAX_EXEC_LEARN_STEPS, f"{page}: a block the tests run trains at most 16 steps"
    monkeypatch.chdir(tmp_path)
    namespace = {"env": TinyMultimodalEnv(size=24)}  # conv maps of 5 x 5: room for the transformer's 4 x 4 cells
    exec(compile(block, page, "exec"), namespace)


def test_some_blocks_are_marked_to_run():
    assert MARKED, f"no docs block carries {EXEC_MARK!r}"


def test_relative_links_point_to_files_that_exist():
    missing = []
    count = 0
    for page in PAGES:
        for target in relative_links(page):
            path = target.partition("#")[0]
            if not path:
                continue  # an anchor on the same page: test_anchors_name_headings
            count += 1
            if not shipped(page.parent / path):
                missing.append(f"{name_of(page)} -> {target}")
    assert count >= 30, "the link pattern found too few links to check"
    assert not missing, "links to nothing:\n" + "\n".join(missing)


def test_anchors_name_headings():
    broken = []
    for page in PAGES:
        for target in relative_links(page):
            path, _, anchor = target.partition("#")
            if not anchor:
                continue
            linked = (page.parent / path) if path else page
            if linked.suffix == ".md" and linked.is_file() and anchor not in anchors(linked):
                broken.append(f"{name_of(page)} -> {target}")
    assert not broken, "anchors that name no heading:\n" + "\n".join(broken)


def test_slug_follows_github():
    assert slug("Mixed precision (bf16)") == "mixed-precision-bf16"
    assert slug("The main job: `python -m sb3_mib.quickstart`") == "the-main-job-python--m-sb3_mibquickstart"


def test_commands_name_modules_that_exist():
    modules = set(MODULE_COMMAND.findall(all_text()))
    assert {"sb3_mib.quickstart", "sb3_mib.evaluate", "sb3_mib.plots", "sb3_mib.info"} <= modules
    missing = []
    for module in sorted(modules):
        path = ROOT.joinpath(*module.split("."))
        if not (path.with_suffix(".py").is_file() or (path / "__main__.py").is_file()):
            missing.append(module)
    assert not missing, f"python -m names modules that do not exist: {missing}"


def test_commands_name_scripts_that_exist():
    scripts = set(SCRIPT_COMMAND.findall(all_text()))
    assert {"benchmarks/learning.py", "benchmarks/update_throughput.py"} <= scripts
    missing = sorted(script for script in scripts if not (ROOT / script).is_file())
    assert not missing, f"commands name scripts that do not exist: {missing}"
