"""Citations of the theory page (docs/theory.md §N or §N.M) name sections that exist.

Scans every tracked text file (``git ls-files``: .py, .md, .toml, .ipynb, .xml) for citations
of docs/theory.md and checks each cited section against the page's headings; Markdown links to
the page must resolve to it. Names of documents that users do not have (the old working notes,
the shared folder outside the repository) must not be cited at all. Plain text work only: no
JAX, so it runs in well under a second.
"""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "theory.md"
SUFFIXES = (".py", ".md", ".toml", ".ipynb", ".xml")

_NUM = r"\d+(?:\.\d+)*"
HEADING = re.compile(rf"^#{{2,6}} §({_NUM})\s+(.*)$", re.M)
# "docs/theory.md §5", "``docs/theory.md`` §1, §3, §4", "docs/theory.md §1-§3"
CITATION = re.compile(rf"docs/theory\.md`{{0,2}}\s+(§{_NUM}(?:\s*(?:,|-|–|and|or)\s*§{_NUM})*)")
SECTION = re.compile(rf"§({_NUM})")
RANGE = re.compile(r"§(\d+)\s*[-–]\s*§(\d+)")
LINK = re.compile(r"\]\(([^)\s]*theory\.md(?:#[^)\s]*)?)\)")
# Built from pieces so that this file does not match itself.
FORBIDDEN = re.compile(r"\b" + "THEO" + r"RY\b|\.\./" + "shared\\b|/work/" + "shared")


def headings(theory_text: str) -> dict[str, str]:
    """{section number: heading text} of the theory page, e.g. {"5.3": "Three conventions"}."""
    return {num: title.strip() for num, title in HEADING.findall(theory_text)}


def slug(title: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    kept = "".join(ch for ch in title.lower() if ch.isalnum() or ch in " -_")
    return kept.replace(" ", "-")


def anchors(theory_text: str) -> set[str]:
    """The anchors GitHub gives the page's headings (all levels)."""
    titles = re.findall(r"^#{1,6} (.*)$", theory_text, re.M)
    return {slug(t.strip()) for t in titles}


def cited_sections(text: str) -> list[str]:
    """Every section number that ``text`` cites, ranges §a-§b expanded (in order, repeats kept)."""
    out = []
    for match in CITATION.finditer(text):
        group = match.group(1)
        out.extend(SECTION.findall(group))
        for lo, hi in RANGE.findall(group):
            out.extend(str(k) for k in range(int(lo) + 1, int(hi)))
    return out


def problems(
    text: str, where: str, sections: dict[str, str], page_anchors: set[str], base: Path | None
) -> list[str]:
    """What is wrong with the citations in ``text`` (one line each; empty when all is well).

    where: a name for the messages; base: the folder that relative Markdown links start from
    (None: links are not checked).
    """
    found = []
    for num in cited_sections(text):
        if num not in sections:
            found.append(f"{where}: cites docs/theory.md §{num}, which has no heading there")
    for match in FORBIDDEN.finditer(text):
        found.append(f"{where}: cites {match.group(0)!r}; cite docs/theory.md §N instead")
    if base is not None:
        for target in LINK.findall(text):
            path, _, anchor = target.partition("#")
            if path.startswith(("http:", "https:")):
                continue
            if (base / path).resolve() != PAGE.resolve():
                found.append(f"{where}: link {target!r} does not lead to docs/theory.md")
            elif anchor and anchor not in page_anchors:
                found.append(f"{where}: link {target!r}: no heading of docs/theory.md has it")
    return found


def _text_of(path: Path) -> str:
    """A file's text; for a notebook, its cells' sources and text outputs, cell by cell."""
    raw = path.read_text(encoding="utf-8")
    if path.suffix != ".ipynb":
        return raw
    nb = json.loads(raw)
    parts = []
    for cell in nb.get("cells", []):
        parts.append("".join(cell.get("source", [])))
        for out in cell.get("outputs", []):
            parts.append("".join(out.get("text", [])))
            parts.append("".join(out.get("data", {}).get("text/plain", [])))
    return "\n".join(parts)


def _tracked_files() -> list[Path]:
    try:
        listed = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True
        ).stdout.decode()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: the tracked files are unknown")
    files = [ROOT / name for name in listed.split("\0") if name.endswith(SUFFIXES)]
    return [f for f in files if f.is_file()]


@pytest.fixture(scope="module")
def page():
    text = PAGE.read_text(encoding="utf-8")
    return headings(text), anchors(text)


def test_theory_page_has_sections_1_to_6_in_order(page):
    sections, _ = page
    top = [num for num in sections if "." not in num]
    assert top == ["1", "2", "3", "4", "5", "6"], top
    for num in sections:  # every sub-section belongs to a top-level one
        assert num.split(".")[0] in top, num


def test_every_citation_in_the_repository_exists(page):
    sections, page_anchors = page
    files = _tracked_files()
    found, n_cited = [], 0
    for path in files:
        text = _text_of(path)
        n_cited += len(cited_sections(text))
        base = path.parent if path.suffix in (".md", ".ipynb") else None
        found += problems(text, str(path.relative_to(ROOT)), sections, page_anchors, base)
    assert not found, "\n".join(found)
    # the scan saw the repository: the citations are there (about 70 when this was written)
    assert len(files) > 50 and n_cited >= 50, (len(files), n_cited)


GOOD = [
    "see docs/theory.md §5 and ``docs/theory.md`` §1, §3, §4",
    "values are ours (docs/theory.md §1-§3)",
    "the sound derivation (docs/theory.md §5.4)",
    "[docs/theory.md §6](../docs/theory.md)",
]
CITE = "docs/theory.md §"  # + a number; split so that the repository scan skips these lines
BAD = [
    (CITE + "7", "§7"),
    (CITE + "5.9", "§5.9"),
    (CITE + "1, §8", "§8"),
    ("the " + "THEO" + "RY §5 bound", "cites"),
    ("see " + "THEO" + "RY.md", "cites"),
    ("see ../" + "shared/paper", "cites"),
    ("[the page](theory.md)", "does not lead"),
    ("[the page](../docs/theory.md#no-such-heading)", "no heading"),
]


@pytest.mark.parametrize("text", GOOD)
def test_checker_accepts_good_citations(page, text):
    sections, page_anchors = page
    assert problems(text, "x", sections, page_anchors, ROOT / "tests") == []


@pytest.mark.parametrize(("text", "message"), BAD)
def test_checker_rejects_planted_bad_citations(page, text, message):
    sections, page_anchors = page
    found = problems(text, "x", sections, page_anchors, ROOT / "tests")
    assert found and any(message in f for f in found), found


def test_checker_finds_a_bad_citation_in_a_notebook_copy(tmp_path, page):
    """A planted citation inside a notebook cell of a copy is found by the same scan."""
    sections, page_anchors = page
    nb = json.loads((ROOT / "notebooks" / "bound_check.ipynb").read_text(encoding="utf-8"))
    nb["cells"][0]["source"].append("\nsee " + CITE + "9.1\n")
    copy = tmp_path / "planted.ipynb"
    copy.write_text(json.dumps(nb, ensure_ascii=True), encoding="utf-8")  # § escaped as \u00a7
    found = problems(_text_of(copy), "planted", sections, page_anchors, tmp_path)
    assert any("§9.1" in f for f in found), found


def test_range_citations_check_every_section_in_between():
    assert cited_sections("docs/theory.md §2-§5") == ["2", "5", "3", "4"]
    assert slug("§5.3 Three conventions") == "53-three-conventions"
