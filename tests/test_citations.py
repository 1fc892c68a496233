"""The project cites only what ships with it: every file it names exists, and nothing cites the team's notes.

In the package, the benchmarks and the tests (their comments and docstrings), the YAMLs of ``hyperparams/`` (their
comments), the README and every Markdown page of ``docs/`` and ``benchmarks/``:

- a path of the repository (``docs/...``, ``benchmarks/...``, ``tests/...``, ``hyperparams/...``, ``sb3_mib/...``)
  names a file or folder that exists, and its ``#anchor``, on a Markdown page, a heading of that page;
- a relative Markdown link of a page under ``benchmarks/`` points to a file that exists, and its anchor to a heading
  (``tests/test_readme.py`` checks the README's and ``docs/``'s links and anchors; its GitHub slugs serve here too);
- a file git ignores (a model, a checkpoint) does not ship, though it may lie in this checkout: citing it fails too;
- no text cites ``SPEC.md``, a "SPEC section", or an issue of the project by number: a reader outside has neither.
  Other projects' issues are cited by their URL.
"""

from __future__ import annotations

import ast
import io
import re
import subprocess
import tokenize
from pathlib import Path

import pytest
from test_readme import anchors, ignored_by_git, relative_links, shipped

ROOT = Path(__file__).resolve().parents[1]
TOP_FOLDERS = ("docs", "benchmarks", "tests", "hyperparams", "sb3_mib")
# A repository path: one of the top folders, then path characters, not itself the tail of a longer path or a URL.
REPO_PATH = re.compile(r"(?<![\w./~:-])((?:" + "|".join(TOP_FOLDERS) + r")/[\w./-]*)(#[\w-]+)?")
ENV_ID = re.compile(r"sb3_mib/\w+-v\d+$")  # "sb3_mib/HurdleWalkerWalk-v0" is a Gymnasium id, not a path
# Where the build puts what ships from outside the package (sb3_mib/_build.py): named, never in the checkout.
BUILT_PATHS = {"sb3_mib/hyperparams"}
PLACEHOLDER_START = "<{*["  # "benchmarks/results/learning_<profile>/": the folder before the placeholder must exist
# A command: what follows its script or module, to the end of its code span or line (a trailing backslash continues
# it), is what it reads and writes when one runs it (a grid's models, an output folder), not a citation. The script
# itself is checked.
COMMAND = re.compile(r"\bpython3? (?:-m [\w.]+|[\w./-]+\.py)")
NOTES_CITATION = re.compile(r"\bSPEC(?:\.md|\s+sections?\s*[\d, and]*\d|\s*§\s*\d+)?\b|(?i:\bspec\s+(?:sections?|§))")
ISSUE_CITATION = re.compile(r"\bissues?\s+#?\d+|\bissues?\s+(?:no\.|number)\s*\d+", flags=re.IGNORECASE)


def python_prose(path: Path) -> str:
    """The comments and docstrings of a Python file, one after another."""
    source = path.read_text()
    tokens = tokenize.generate_tokens(io.StringIO(source).readline)
    pieces = [token.string for token in tokens if token.type == tokenize.COMMENT]
    for node in ast.walk(ast.parse(source, str(path))):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            docstring = ast.get_docstring(node, clean=False)
            if docstring:
                pieces.append(docstring)
    return "\n".join(pieces)


def comment_prose(path: Path) -> str:
    """The comments of a YAML or shell file: whatever follows a ``#`` that starts a line or follows a space."""
    return "\n".join(match.group(1) for match in re.finditer(r"(?:^|\s)#(.*)$", path.read_text(), flags=re.MULTILINE))


def cited_files(root: Path) -> dict[Path, str]:
    """Every file whose text is checked, with the text checked: prose of code, comments of configs, whole pages."""
    texts: dict[Path, str] = {}
    for folder in ("sb3_mib", "benchmarks", "tests"):
        for path in sorted((root / folder).rglob("*.py")):
            texts[path] = python_prose(path)
    for path in sorted((root / "benchmarks").glob("*.sh")):
        texts[path] = comment_prose(path)
    for path in sorted((root / "hyperparams").glob("*.yml")):
        texts[path] = comment_prose(path)
    for path in [root / "README.md", *sorted((root / "docs").rglob("*.md")), *sorted((root / "benchmarks").rglob("*.md"))]:
        texts[path] = path.read_text()
    texts.pop(root / "tests" / Path(__file__).name, None)  # this file names what it forbids
    return texts


def command_arguments(text: str) -> list[range]:
    """Where the arguments of each command in ``text`` stand: to the end of the inline code span the command opens in,
    else to the end of its line and of the lines a trailing backslash joins to it."""
    spans = []
    for command in COMMAND.finditer(text):
        line_start = text.rfind("\n", 0, command.start()) + 1
        if text.count("`", line_start, command.start()) % 2:  # inside `...`, which may wrap onto the next line
            end = text.find("`", command.end())
        else:
            end = command.end()
            while (end := text.find("\n", end)) != -1 and text[end - 1] == "\\":
                end += 1
        spans.append(range(command.end(), len(text) if end == -1 else end))
    return spans


def missing_paths(root: Path, text: str) -> list[str]:
    """The repository paths ``text`` names that do not exist under ``root`` (or whose anchor names no heading)."""
    missing = []
    arguments = command_arguments(text)
    for match in REPO_PATH.finditer(text):
        path, anchor = match.group(1).rstrip("."), (match.group(2) or "")[1:]
        if ENV_ID.match(path) or path.rstrip("/") in BUILT_PATHS or any(match.start() in span for span in arguments):
            continue
        following = text[match.end(1) : match.end(1) + 1]
        if following and following in PLACEHOLDER_START:
            path = path.rpartition("/")[0]
        target = root / path
        if not shipped(target) and not shipped(target.with_name(target.name + ".py")):  # a module: sb3_mib/zoo
            missing.append(f"{match.group(0)}, which is not in the repository")
        elif anchor and target.suffix == ".md" and anchor not in anchors(target):
            missing.append(f"{match.group(0)}, whose page has no such heading")
    return missing


def citation_problems(root: Path) -> list[str]:
    """Everything under ``root`` that cites what the repository does not hold, as ``file: what``."""
    problems = []
    for path, text in cited_files(root).items():
        name = path.relative_to(root).as_posix()
        problems += [f"{name}: names {cited}" for cited in missing_paths(root, text)]
        for pattern in (NOTES_CITATION, ISSUE_CITATION):
            for match in pattern.finditer(text):
                problems.append(f"{name}: cites {match.group(0)!r}; cite the paper's section or table, or a page of docs/")
        if path.suffix == ".md" and path.is_relative_to(root / "benchmarks"):
            for link in relative_links(path):
                linked, _, anchor = link.partition("#")
                target = path.parent / linked if linked else path
                if not shipped(target):
                    problems.append(f"{name}: links to {link}, which is not in the repository")
                elif anchor and target.suffix == ".md" and anchor not in anchors(target):
                    problems.append(f"{name}: links to {link}, a heading its page does not have")
    return problems


def test_the_repository_cites_only_what_it_ships():
    problems = citation_problems(ROOT)
    assert not problems, "citations of what the repository does not hold:\n" + "\n".join(problems)


def test_the_checked_text_holds_paths_to_check():
    texts = cited_files(ROOT)
    assert sum(len(REPO_PATH.findall(text)) for text in texts.values()) >= 50, "the path pattern found too few paths"
    assert ROOT / "hyperparams" / "mib_sac.yml" in texts and ROOT / "sb3_mib" / "registry.py" in texts


@pytest.fixture
def tiny_repository(tmp_path: Path) -> Path:
    """A repository of one page, one module, one YAML and one benchmark report, every citation in it sound."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "page.md").write_text("# Page\n\n## The defaults\n\nSee `sb3_mib/mod.py`.\n")
    (tmp_path / "README.md").write_text("Read [the page](docs/page.md#the-defaults).\n")
    (tmp_path / "sb3_mib").mkdir()
    (tmp_path / "sb3_mib" / "mod.py").write_text(
        '"""The defaults (docs/page.md#the-defaults) on sb3_mib/HurdleWalkerWalk-v0, as in the TINY_SPEC below."""\n'
    )
    (tmp_path / "hyperparams").mkdir()
    (tmp_path / "hyperparams" / "algo.yml").write_text("# As docs/page.md says.\nkey: 1\n")
    (tmp_path / "benchmarks" / "results" / "run").mkdir(parents=True)
    (tmp_path / "benchmarks" / "results" / "run" / "table.md").write_text("![curves](curves.png)\n")
    (tmp_path / "benchmarks" / "results" / "run" / "curves.png").write_bytes(b"")
    return tmp_path


def test_a_sound_repository_passes(tiny_repository: Path):
    assert citation_problems(tiny_repository) == []


def test_what_a_command_reads_or_writes_is_not_a_citation(tiny_repository: Path):
    page = tiny_repository / "docs" / "page.md"
    page.write_text(
        "# Page\n\n## The defaults\n\n"
        "`python -m sb3_mib.diagnose benchmarks/results/grid/per_run/*.zip -o\n  benchmarks/results/grid/out`"
        " reads a grid's models; docs/gone.md is cited.\n\n"
        "    python benchmarks/run.py --write tests/made.pt \\\n        --plots docs/made/\n    see tests/gone.py\n"
    )
    problems = citation_problems(tiny_repository)
    assert sorted(problem.split(" names ")[1].split(",")[0] for problem in problems) == [
        "benchmarks/run.py",
        "docs/gone.md",
        "tests/gone.py",
    ], problems


def test_a_file_git_ignores_does_not_ship_though_it_lies_in_the_checkout(tiny_repository: Path):
    subprocess.run(["git", "init", "-q"], cwd=tiny_repository, check=True)
    (tiny_repository / ".gitignore").write_text("*.zip\n")
    (tiny_repository / "benchmarks" / "results" / "run" / "seed_0.zip").write_bytes(b"")
    (tiny_repository / "docs" / "page.md").write_text(
        "# Page\n\n## The defaults\n\nIts model: benchmarks/results/run/seed_0.zip\n"
    )
    problems = citation_problems(tiny_repository)
    assert [problem.split(" names ")[1] for problem in problems] == [
        "benchmarks/results/run/seed_0.zip, which is not in the repository"
    ], problems
    (tiny_repository / ".gitignore").write_text("")
    ignored_by_git.cache_clear()
    assert citation_problems(tiny_repository) == []


@pytest.mark.parametrize(
    ("path", "text", "reported"),
    [
        ("sb3_mib/mod.py", '"""See docs/gone.md."""\n', "docs/gone.md"),
        ("sb3_mib/mod.py", "# the defaults (docs/page.md#the-default)\n", "#the-default, whose page has no such"),
        ("sb3_mib/mod.py", '"""The tasks (SPEC section 1)."""\n', "SPEC section 1"),
        ("sb3_mib/mod.py", "x = 1  # the name before issue 25\n", "issue 25"),
        ("hyperparams/algo.yml", "# MIB's settings (SPEC.md).\nkey: 1\n", "SPEC.md"),
        ("hyperparams/algo.yml", "# see benchmarks/gone.py\nkey: 1\n", "benchmarks/gone.py"),
        ("docs/page.md", "# Page\n\nWhat issue 19 added: `tests/test_gone.py`.\n", "tests/test_gone.py"),
        ("docs/page.md", "# Page\n\nWhat Issue #19 added.\n", "Issue #19"),
        ("benchmarks/results/run/table.md", "![curves](robustness.png)\n", "robustness.png"),
        ("benchmarks/results/run/table.md", "[the page](../../../docs/page.md#defaults)\n", "#defaults, a heading"),
        ("docs/page.md", "# Page\n\n`python benchmarks/gone.py -o docs/` runs it.\n", "benchmarks/gone.py"),
    ],
)
def test_a_citation_of_what_is_not_there_is_reported(tiny_repository: Path, path: str, text: str, reported: str):
    (tiny_repository / path).write_text(text)
    problems = citation_problems(tiny_repository)
    assert any(reported in problem and problem.startswith(path) for problem in problems), problems
