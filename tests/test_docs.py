"""The documentation runs and stays true to the code: every Python block of the README and of
``docs/`` executes (with sybil), the API page documents every public name, the architecture page
lists every module, the site's navigation lists every page, and no path the documents name is stale."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
#: the documents whose Python blocks the suite runs (docs/notebooks is the notebooks folder itself)
DOCUMENTS = sorted([ROOT / "README.md", *DOCS.glob("*.md")])
#: a fence's language: "python" blocks run; every other block must say what it is
FENCE_LANGUAGES = {"python", "bash", "text", "json", "mermaid", "toml", "yaml"}

_FENCE = re.compile(r"^( *)(```+|~~~+)(.*)$")


def _fences(text: str):
    """``(line number, language)`` of every opening fence (nested fences are not used here)."""
    inside = None
    for n, line in enumerate(text.splitlines(), 1):
        m = _FENCE.match(line)
        if not m:
            continue
        if inside is None:
            inside = m.group(2)
            yield n, m.group(3).strip().split(" ")[0]
        elif m.group(2).startswith(inside[0]) and len(m.group(2)) >= len(inside) and not m.group(3).strip():
            inside = None


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def test_every_block_says_its_language():
    """A block fenced without a language, or as ``py``, would silently escape execution."""
    bad = [f"{_rel(p)}:{n}: {lang or '(none)'}" for p in DOCUMENTS for n, lang in _fences(p.read_text())
           if lang not in FENCE_LANGUAGES]
    assert not bad, "fence each block as one of " + ", ".join(sorted(FENCE_LANGUAGES)) + ":\n" + "\n".join(bad)


def _with_python() -> list:
    params = []
    for p in DOCUMENTS:
        if any(lang == "python" for _, lang in _fences(p.read_text())):
            # slow: each makes the demo face (a Deformation Transfer) and fits a model, seconds to a minute
            params.append(pytest.param(p, id=_rel(p), marks=[pytest.mark.slow]))
    return params


def test_some_documents_have_python():
    assert {p.values[0].name for p in _with_python()} >= {"README.md", "index.md", "gradients.md"}


@pytest.mark.parametrize("path", _with_python())
def test_python_blocks_run(path: Path, tmp_path, monkeypatch):
    """Every ``python`` block of the document, in order, in one namespace (as a reader would paste
    them), in a fresh working folder."""
    from sybil import Sybil
    from sybil.parsers.markdown import PythonCodeBlockParser

    monkeypatch.chdir(tmp_path)
    document = Sybil(parsers=[PythonCodeBlockParser()]).parse(path)
    examples = list(document.examples())
    assert examples, f"{_rel(path)} has python fences but sybil found no block"
    for example in examples:
        try:
            example.evaluate()
        except Exception as e:  # name the block, not sybil's frame
            raise AssertionError(f"{_rel(path)}, block at line {example.line}: {type(e).__name__}: {e}") from e


def test_api_page_documents_every_public_name():
    import ctjax

    page = (DOCS / "api.md").read_text()
    documented = re.findall(r"^::: ctjax\.(\w+)\s*$", page, re.M)
    public = set(ctjax.__all__) - {"__version__"}
    missing = sorted(public - set(documented))
    extra = sorted(set(documented) - public)
    assert not missing, "add to docs/api.md, in its tier: " + ", ".join(f"'::: ctjax.{n}'" for n in missing)
    assert not extra, f"docs/api.md documents names that are not in ctjax.__all__: {extra}"
    assert len(documented) == len(set(documented)), "docs/api.md documents a name twice"


def _modules() -> list[str]:
    return sorted(str(p.relative_to(ROOT / "ctjax")) for p in (ROOT / "ctjax").glob("_*/*.py")
                  if p.name != "__init__.py")


def test_architecture_lists_every_module():
    """Every ``ctjax/_floor/module.py`` is named on the architecture page (as ```_floor/module.py```),
    and every module it names exists."""
    page = (DOCS / "architecture.md").read_text()
    named = set(re.findall(r"`(_[a-z]+/[a-z_0-9]+\.py)`", page))
    modules = set(_modules())
    assert len(modules) > 40
    missing = sorted(modules - named)
    assert not missing, f"docs/architecture.md does not list {missing}: add a row to its module table"
    stale = sorted(named - modules)
    assert not stale, f"docs/architecture.md names modules that do not exist: {stale}"


def test_architecture_shows_both_methods():
    page = (DOCS / "architecture.md").read_text()
    for needle in ('method="paper"', 'method="ctjax"', "_methods/displacement.py", "_pipelines/ct.py"):
        assert needle in page, needle


_PATH = re.compile(r"\bctjax/(_[a-z]+(?:/[a-z_0-9]+)?\.py)\b")


def test_no_stale_paths():
    """A path ``ctjax/_x/y.py`` named by a document exists (modules move between floors)."""
    stale = [f"{_rel(p)}: ctjax/{m}" for p in DOCUMENTS for m in _PATH.findall(p.read_text())
             if not (ROOT / "ctjax" / m).is_file()]
    for p in (ROOT / "benchmarks" / "README.md", ROOT / "tests" / "README.md"):
        stale += [f"{_rel(p)}: ctjax/{m}" for m in _PATH.findall(p.read_text()) if not (ROOT / "ctjax" / m).is_file()]
    assert not stale, "\n".join(stale)


def test_site_navigation_lists_every_page():
    """mkdocs puts a page left out of ``nav`` on no menu: every page of docs/ is in mkdocs.yml's nav
    (the notebooks too), and every page the nav names exists."""
    config = (ROOT / "mkdocs.yml").read_text()
    nav = config.split("\nnav:\n", 1)[1].split("\n\n", 1)[0]
    named = set(re.findall(r":\s*(\S+\.(?:md|ipynb))\s*$", nav, re.M))
    excluded = set(re.findall(r"^  (\S+\.md)$", config, re.M))
    pages = {p.name for p in DOCS.glob("*.md")} - excluded
    pages |= {f"notebooks/{p.name}" for p in (ROOT / "notebooks").glob("*.ipynb")}
    assert pages - named == set(), f"not in mkdocs.yml's nav: {sorted(pages - named)}"
    assert named - pages == set(), f"mkdocs.yml's nav names missing pages: {sorted(named - pages)}"


def test_readme_is_short_and_keeps_ci_test_command():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 150
    ci = (ROOT / ".ci" / "run").read_text()
    command = "python -m pytest -q -n 2 --dist loadfile tests"
    assert command in ci.splitlines()[-1] or any(line.strip() == command for line in ci.splitlines())
    assert re.search(r"^" + re.escape(command) + r"(\s|$)", readme, re.M), "README's test command differs from CI's"
    assert re.search(r'^pip install "\.\[test\]" && ctjax demo\b', readme, re.M)


def test_no_citation_of_a_file_outside_the_repository():
    """The method's formulas are in docs/method.md; ``METHOD.md`` lies outside the repository, where a
    reader of the code or of the notebooks cannot follow the citation."""
    files = [ROOT / "README.md", *DOCS.glob("*.md"), *(ROOT / "ctjax").rglob("*.py"), *(ROOT / "notebooks").glob("*"),
             *(ROOT / "benchmarks").glob("*.py")]
    files += [p for p in (ROOT / "tests").glob("*") if p.name != Path(__file__).name]
    bad = [_rel(p) for p in files if p.is_file() and "METHOD.md" in p.read_text(errors="replace")]
    assert not bad, f"cite docs/method.md (same section numbers, §1-§6) instead of METHOD.md in: {bad}"
