"""What a user reads speaks of the library, never of the project's own history: no work sessions, no
issue numbers of this project, no dated re-measurements, no "before this change". History belongs in
the commit messages. Scanned: the README and every page of docs/, the benchmarks' and tests' READMEs
and result tables, the notebooks (markdown, code comments and strings, outputs), the strings and
docstrings of benchmarks/*.py, every docstring and string of ctjax/, and the tests' docstrings."""

from __future__ import annotations

import ast
import io
import json
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: citations of upstream projects' issues are fine: each URL, exactly
ALLOWED_URLS = (
    "https://github.com/patrick-kidger/lineax/issues/185",
)

#: (pattern, what it is), matched case-insensitively
PATTERNS = [
    (r"\bsessions?\b", "a work session"),
    (r"\bissues?\s*#?\s*\d+", "an issue number"),
    # "#N" where it cites work ("in #12", "(#17)", "#19's"), not where it numbers a part ("teeth #2")
    (r"\b(?:issues?|prs?|pull requests?|fix(?:es|ed)?|close[sd]?|resolve[sd]?|see|after|since|in|per|for|from|of)"
     r"\s+#\d+\b|\(#\d+\)|#\d+'s\b", "an issue or pull-request number"),
    (r"\b20\d\d-\d\d-\d\d\b", "a date (a dated measurement)"),
    (r"\b(?:re-?measured|re-?run for)\b", "a re-measurement"),
    (r"\bbefore (?:this|these|the) (?:change|changes|fix|fixes)\b", "a before/after narrative"),
    (r"\bafter (?:this|these|the) (?:change|changes|fix|fixes)\b", "a before/after narrative"),
    (r"\b(?:these|the) (?:figures|numbers|results|tables?) (?:changed|have changed)\b", "a change narrative"),
    (r"\b(?:as|shown|given|measured|counted) before\b", "a comparison with an earlier state"),
    (r"\bthe (?:earlier|old|previous) (?:table|figures|numbers|code|gate|score|version|default)\b",
     "a comparison with an earlier state"),
    (r"\bfound and fixed\b|\bused to (?:hang|fail|crash)\b", "a change narrative"),
    (r"\bthis (?:pr|commit|branch|round)\b", "a reference to the project's own work"),
]
_COMPILED = [(re.compile(p, re.I), what) for p, what in PATTERNS]
_HASH_NUMBER = _COMPILED[2][0]


def _strip_allowed(text: str) -> str:
    for url in ALLOWED_URLS:
        text = text.replace(url, "")
    return text


def _hits(text: str, literal: bool = False) -> list[str]:
    """The pattern hits of ``text``, line by line; in a string literal of code (a message, a label) a
    ``#N`` may number something of the program's own, so only the other patterns apply there."""
    text = _strip_allowed(text)
    out = []
    for line in text.splitlines():
        for rx, what in _COMPILED:
            if literal and rx is _HASH_NUMBER:
                continue
            m = rx.search(line)
            if m:
                out.append(f"{what}: {m.group(0)!r} in {line.strip()[:140]!r}")
    return out


def _python_strings(source: str, docstrings_only: bool) -> list[tuple[str, bool]]:
    """``(text, is a string literal)``: the docstrings of a module (module, classes, functions), or
    also every other string literal and every comment (what a benchmark prints, what an error says)."""
    tree = ast.parse(source)
    kinds = (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)
    nodes = [n for n in ast.walk(tree) if isinstance(n, kinds)]
    texts = [(ast.get_docstring(n, clean=False) or "", False) for n in nodes]
    if not docstrings_only:
        docs = {id(n.body[0].value) for n in nodes if n.body and isinstance(n.body[0], ast.Expr)}
        texts += [(n.value, True) for n in ast.walk(tree)
                  if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs]
        tokens = tokenize.generate_tokens(io.StringIO(source).readline)
        texts += [(t.string, False) for t in tokens if t.type == tokenize.COMMENT]
    return texts


def _notebook_texts(path: Path) -> list[tuple[str, bool]]:
    texts = []
    for cell in json.loads(path.read_text())["cells"]:
        source = "".join(cell["source"])
        if cell["cell_type"] == "markdown":
            texts.append((source, False))
        elif cell["cell_type"] == "code":
            try:
                texts += _python_strings(source, docstrings_only=False)
            except SyntaxError:  # a cell with IPython syntax: all of it
                texts.append((source, False))
            for output in cell.get("outputs", []):
                text = output.get("text") or output.get("data", {}).get("text/plain") or ""
                texts.append(("".join(text) if isinstance(text, list) else text, True))
    return texts


def _sources() -> list:
    md = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "benchmarks" / "README.md",
          ROOT / "tests" / "README.md", *sorted((ROOT / "benchmarks" / "results").glob("*.md"))]
    kinds = [(p, "text") for p in md]
    kinds += [(p, "notebook") for p in sorted((ROOT / "notebooks").glob("*.ipynb"))]
    kinds += [(p, "strings") for p in sorted((ROOT / "benchmarks").glob("*.py"))]
    kinds += [(p, "strings") for p in sorted((ROOT / "ctjax").rglob("*.py"))]
    kinds += [(p, "docstrings") for p in sorted((ROOT / "tests").glob("*.py")) if p.name != Path(__file__).name]
    return [pytest.param(p, kind, id=str(p.relative_to(ROOT))) for p, kind in kinds]


@pytest.mark.parametrize(("path", "kind"), _sources())
def test_no_project_history(path: Path, kind: str):
    text = path.read_text()
    if kind == "text":
        texts = [(text, False)]
    elif kind == "notebook":
        texts = _notebook_texts(path)
    else:
        texts = _python_strings(text, docstrings_only=kind == "docstrings")
    hits = [h for t, literal in texts for h in _hits(t, literal)]
    assert not hits, f"{path.relative_to(ROOT)} tells the project's history:\n" + "\n".join(hits)


@pytest.mark.parametrize(("text", "caught"), [
    ("(session 4, the machine otherwise idle)", True),
    ("Issue #19's goals", True),
    ("fixed in #12.", True),
    ("re-measured on 2026-12-17", True),
    ("These figures changed: the earlier table counted", True),
    ("as before", True),
    ("a 3x3 map per vertex; colour #ff0000; see notebook 02", False),
    ("after #19's per-vertex confidence was merged", True),
    ("components free no longer fail (#17)", True),
    ("teeth #1, teeth #2 -> teeth (2 components); eyeball_left #1", False),
    ("lineax's bug report (https://github.com/patrick-kidger/lineax/issues/185)", False),
    ("mix:4 (0.2837); single:jawOpen", False),
])
def test_the_patterns(text: str, caught: bool):
    assert bool(_hits(text)) is caught


def test_a_message_may_number_things_but_not_tell_history():
    assert not _hits("triangle #12 has zero area", literal=True)
    assert _hits("fixed in session 4", literal=True)
    assert _hits("the fix of #12", literal=False)
    assert not _hits("the fix of #12", literal=True)  # a message may say "part of #12"
