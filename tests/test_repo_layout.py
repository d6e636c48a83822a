"""The repository's house rules that a refactor could silently break: the docs stand alone (no
reference to files, issues or code outside the repository), the package root holds only the core
and subpackages, no two public classes or functions share a name across modules, and no test
module imports another."""

from __future__ import annotations

import collections
import importlib
import inspect
import pkgutil
import re
from pathlib import Path

import pytest

import halo_jax

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".py", ".md", ".toml", ".txt", ".cfg", ".ini", ".html", ".js", ".css", ".sh", ".yml", ".yaml"}
SKIP_DIRS = {".git", ".venv", "results", "__pycache__", ".pytest_cache", ".hypothesis", "node_modules", "img"}

# Each pattern is a reference to something a reader of the repository cannot open. The "#N"
# pattern is checked only in prose (Markdown and Python comments), where it would mean an issue.
OUTSIDE_REFERENCES = {
    "a design document outside the repository": re.compile(r"\bDESIGN\.md\b|\bSTYLE\.md\b"),
    "an issue by number": re.compile(r"(?i)\b(?:issue|issues|PR|pull request)\s*#?\d+\b"),
    "an issue as the source of a choice": re.compile(r"(?i)\b(?:the|this|that|an|our)\s+issue(?:'s)?\b|\bissue's\b"),
    "someone's code outside the repository": re.compile(r"(?i)\bauthors['\u2019]\s+code\b|\bthe authors\b"),
    "a path on the development machine": re.compile(r"/work/"),
}
ISSUE_HASH = re.compile(r"(?:^|[\s(\[,;])#\d{1,5}\b(?![0-9a-fA-F])")


def _text_files():
    for path in sorted(ROOT.rglob("*")):
        rel = path.relative_to(ROOT)
        if any(part in SKIP_DIRS or part.endswith(".egg-info") for part in rel.parts[:-1]):
            continue
        if path.is_file() and (path.suffix in TEXT_SUFFIXES or path.name == "Makefile"):
            if path != Path(__file__).resolve():
                yield rel, path


def _prose(rel: Path, text: str) -> str:
    """Markdown as is; for Python, only its comments (strings may hold '#24' legitimately)."""
    if rel.suffix == ".md":
        return text
    if rel.suffix == ".py":
        return "\n".join(line.split("#", 1)[1] if "#" in line else "" for line in text.splitlines())
    return ""


def test_no_file_refers_outside_the_repository():
    found, files = [], list(_text_files())
    assert len(files) > 100 and any(rel.parts[0] == "docs" for rel, _ in files)  # the walk found the repo
    for rel, path in files:
        text = path.read_text(encoding="utf-8", errors="replace")
        for what, pattern in OUTSIDE_REFERENCES.items():
            for m in pattern.finditer(text):
                line = text.count("\n", 0, m.start()) + 1
                found.append(f"{rel}:{line}: {what}: {m.group(0)!r}")
        for m in ISSUE_HASH.finditer(_prose(rel, text)):
            found.append(f"{rel}: an issue by number in prose: {m.group(0).strip()!r}")
    assert not found, "\n".join(found)


@pytest.mark.parametrize("text,caught", [
    ("see DESIGN.md for the frames", True), ("fixed in issue 12", True), ("(issue #3)", True),
    ("default 1.5: the issue", True), ("as in the authors' code", True), ("/work/shared/x", True),
    ("the paper's default; ours: 0.5", False), ("a known XLA:CPU slowdown", False),
])
def test_reference_patterns_catch_what_they_should(text, caught):
    assert any(p.search(text) for p in OUTSIDE_REFERENCES.values()) is caught


def test_issue_numbers_in_prose_are_caught_but_strings_and_colours_are_not():
    def hit(name, text):
        return bool(ISSUE_HASH.search(_prose(Path(name), text)))

    assert hit("a.md", "as discussed in #7") and hit("a.py", "x = 1  # see #7")
    assert not hit("a.py", 'title = "best #24"') and not hit("a.css", "color: #444;")


# The core modules that may sit at the package root; everything else lives in a subpackage.
CORE_MODULES = {"__init__", "_lazy", "cli", "errors", "export", "geometry", "io", "losses", "metrics",
                "preferences", "robots"}


def test_package_root_holds_only_the_core_and_subpackages():
    root = Path(halo_jax.__file__).parent
    modules = {p.stem for p in root.glob("*.py")}
    assert modules - CORE_MODULES == set()
    packages = {p.parent.name for p in root.glob("*/__init__.py")}
    assert {"bench", "viz", "sim", "nn", "data", "benchmark", "commands", "training", "robot"} <= packages


# Every command module implements the same two-function protocol of `halo_jax.cli`.
COMMAND_PROTOCOL = {"register", "run"}


def test_no_two_public_classes_or_functions_share_a_name():
    where = collections.defaultdict(list)
    for info in pkgutil.walk_packages(halo_jax.__path__, "halo_jax."):
        mod = importlib.import_module(info.name)
        for name, obj in vars(mod).items():
            if name.startswith("_") or not (inspect.isclass(obj) or inspect.isfunction(obj)):
                continue
            if getattr(obj, "__module__", None) != mod.__name__:
                continue  # imported, not defined here
            if name in COMMAND_PROTOCOL and mod.__name__.startswith("halo_jax.commands."):
                continue
            where[name].append(mod.__name__)
    shared = {n: ms for n, ms in where.items() if len(ms) > 1}
    assert not shared, shared


def _test_module_imports(source: str, test_modules: set[str]) -> list[str]:
    """The test modules (and conftest) that `source` imports, at any depth of its code (a script
    in a string, run by a subprocess, is not code here)."""
    import ast

    found = []
    for node in ast.walk(ast.parse(source)):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
            [node.module or ""] if isinstance(node, ast.ImportFrom) else []
        found += [n for n in names if n.split(".")[0] in test_modules | {"conftest"}]
    return found


def test_test_modules_never_import_each_other():
    """What test modules share lives in conftest.py's fixtures (tests/README.md): a module that
    imported another would run that module's top level too, and break when it is renamed."""
    tests = ROOT / "tests"
    modules = {p.stem for p in tests.rglob("test_*.py")}
    # The check itself, on a known case: a function-level import is caught, a script string is not.
    src = "def f():\n    from test_a import X\nS = 'from test_b import Y'\nimport numpy\nimport conftest\n"
    assert sorted(_test_module_imports(src, {"test_a", "test_b"})) == ["conftest", "test_a"]
    found = {str(p.relative_to(ROOT)): got for p in sorted(tests.rglob("*.py"))
             if (got := _test_module_imports(p.read_text(), modules))}
    assert not found, found
