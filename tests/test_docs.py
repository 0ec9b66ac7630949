"""The repository stands alone: no reference leaves it, every link to docs/equations.md lands on a heading, and
the functions and tests docs/equations.md names exist."""

from __future__ import annotations

import ast
import re
from functools import cache
from pathlib import Path

import pytest

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]
EQUATIONS = ROOT / "docs" / "equations.md"
#: What a clone holds and a reader follows: the product, its docs, tests, scripts, configs and CI.
SCANNED = ("README.md", "pyproject.toml", "docs", "robustrack", "scripts", "tests", "configs", ".ci")
TEXT_SUFFIXES = {".md", ".py", ".yaml", ".yml", ".toml", ".txt", ""}


def _files() -> list[Path]:
    out = []
    for name in SCANNED:
        p = ROOT / name
        paths = [p] if p.is_file() else sorted(q for q in p.rglob("*") if q.is_file())
        out += [q for q in paths if q.suffix in TEXT_SUFFIXES and "__pycache__" not in q.parts]
    return out


def _slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(md: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    in_code = False
    for line in md.read_text().splitlines():
        in_code ^= line.startswith("```")
        m = None if in_code else re.match(r"#{1,6} (.+)", line)
        if m:
            s = _slug(m.group(1))
            n = seen.get(s, 0)
            seen[s] = n + 1
            out.add(s if n == 0 else f"{s}-{n}")
    return out


def test_no_file_refers_to_a_path_outside_the_repository() -> None:
    """Relative paths that climb out of the clone, and absolute paths of the machine it was written on."""
    bad = []
    outside = ("/work/", "/home/")  # /tmp/ is fine: examples write scratch output there
    for f in _files():
        if f == Path(__file__).resolve():
            continue
        for i, line in enumerate(f.read_text(errors="replace").splitlines(), 1):
            for m in re.finditer(r"(?<![\w.])(?:\.\./)+[\w./-]*", line):
                # As the file means it (relative to itself), or as a reader in the repository's root would.
                if all(not (base / m.group(0)).resolve().is_relative_to(ROOT) for base in (f.parent, ROOT)):
                    bad.append(f"{f.relative_to(ROOT)}:{i}: {m.group(0)}")
            bad += [f"{f.relative_to(ROOT)}:{i}: {p}" for p in outside if p in line]
    assert not bad, "\n".join(bad)


def test_every_link_to_the_equations_lands_on_a_heading() -> None:
    anchors = _anchors(EQUATIONS)
    found, bad = 0, []
    # The bug-injection script holds a broken link on purpose: the bug this test catches.
    for f in (f for f in _files() if f.name != "bug_injection.py"):
        for i, line in enumerate(f.read_text(errors="replace").splitlines(), 1):
            for m in re.finditer(r"equations\.md#([\w-]+)", line):
                found += 1
                if m.group(1) not in anchors:
                    bad.append(f"{f.relative_to(ROOT)}:{i}: #{m.group(1)}")
    assert not bad, f"no such heading in docs/equations.md: {bad}"
    assert found >= 10  # README, docs, configs, docstrings and the report all point there


def test_the_equations_own_links_resolve() -> None:
    """Links from docs/equations.md to its own sections and to the other docs."""
    anchors = _anchors(EQUATIONS)
    for target in re.findall(r"\]\(([^)\s]+)\)", EQUATIONS.read_text()):
        path, _, anchor = target.partition("#")
        doc = EQUATIONS if not path else (EQUATIONS.parent / path)
        assert doc.is_file(), target
        if anchor:
            assert anchor in (anchors if doc == EQUATIONS else _anchors(doc)), target


@cache
def _defined(py: Path) -> set[str]:
    """Top-level functions, classes, assignments and ``Class.method`` names of a module."""
    names = set()
    for node in ast.parse(py.read_text()).body:
        if isinstance(node, ast.FunctionDef | ast.ClassDef):
            names.add(node.name)
        if isinstance(node, ast.ClassDef):
            names |= {f"{node.name}.{n.name}" for n in node.body if isinstance(n, ast.FunctionDef)}
        if isinstance(node, ast.Assign | ast.AnnAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names |= {t.id for t in targets if isinstance(t, ast.Name)}
    return names


def _cited() -> list[tuple[str, str, str]]:
    """(kind, file, name) of every function and test docs/equations.md cites.

    ``file.py:name`` and ``tests/test_x.py::test_name``; in a paragraph's "Code:" list (up to its first test) a bare
    `name` is of the last file named; a bare `test_name` is of the last test file named.
    """
    out = []
    text = EQUATIONS.read_text()
    for para in re.split(r"\n\s*\n|\n\|", text):
        module = tests = None
        in_code = False
        for m in re.finditer(r"Code:|`([^`]+)`", para):
            token = m.group(1)
            if token is None:  # "Code:" opens a list of the named files' functions
                in_code = True
            elif m := re.fullmatch(r"(?:tests/)?(test_\w+\.py)::(test_\w+)", token):
                tests, in_code = m.group(1), False  # a "Code:" list ends where its tests begin
                out.append(("test", tests, m.group(2)))
            elif m := re.fullmatch(r"((?:\w+/)?\w+\.py):(\w+(?:\.\w+)?)", token):
                module = m.group(1)
                out.append(("code", module, m.group(2)))
            elif re.fullmatch(r"test_\w+", token) and tests is not None:
                out.append(("test", tests, token))
            elif in_code and module and re.fullmatch(r"[A-Za-z_]\w*(?:\.\w+)?", token):
                out.append(("code", module, token))
    return out


def test_every_function_and_test_the_equations_cite_exists() -> None:
    cited = _cited()
    assert sum(k == "code" for k, _, _ in cited) > 60 and sum(k == "test" for k, _, _ in cited) > 60
    missing = []
    for kind, file, name in cited:
        py = (ROOT / "tests" / file) if kind == "test" else (ROOT / "robustrack" / file)
        if not py.is_file() or name not in _defined(py):
            missing.append(f"{kind} {file}:{name}")
    assert not missing, f"docs/equations.md cites what does not exist: {missing}"


@pytest.mark.parametrize("row", ["D3", "D4", "D15", "D17", "D18", "D19", "D23", "S10", "S11"])
def test_the_departures_table_has_its_rows(row: str) -> None:
    """The rows the code and the report cite by number are in the table."""
    assert re.search(rf"^\| {row} \|", EQUATIONS.read_text(), re.M), row
