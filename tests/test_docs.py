"""The repository's citations of its equations notes resolve: no tracked file points outside the repository
(the private ``shared`` folder a user never has), and every "docs/equations.md, section N" or "note N"
cited anywhere in the tree is a heading of docs/equations.md."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
EQUATIONS = ROOT / "docs" / "equations.md"
OUTSIDE = "shared" + "/"  # spelled apart so that this file does not cite it

# "<doc>, note 8", "<doc>, notes 2 and 3", "<doc>, section 4.2" and the Markdown link "[<doc>](<doc>) section
# 5.2", <doc> = docs/equations.md
CITATION = re.compile(r"docs/equations\.md(?:\]\(docs/equations\.md\))?,?\s+(notes?|sections?)\s+"
                      r"(\d+(?:\.\d+)*(?:\s*(?:,|and|-)\s*\d+(?:\.\d+)*)*)")
# inside docs/equations.md: "(note 8)", "notes 1 and 3" (its "section N" may be the paper's or firmware.md's)
LOCAL = re.compile(r"\b(notes?)\s+(\d+(?:\.\d+)*(?:\s*(?:,|and|-)\s*\d+(?:\.\d+)*)*)")
SECTION = re.compile(r"^#{2,4}\s+(\d+(?:\.\d+)*)\.?\s", re.M)
NOTE = re.compile(r"^#{2,4}\s+Note\s+(\d+)\.", re.M)


def tracked_texts() -> dict[str, str]:
    """Every file git tracks, as text (binary files left out)."""
    names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    out = {}
    for name in filter(None, names.decode().split("\0")):
        path = ROOT / name
        if not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data:
            continue
        out[name] = data.decode("utf-8", errors="replace")
    return out


def numbers(spec: str) -> list[str]:
    """"2 and 3" -> ['2', '3']; "1-3" -> ['1', '2', '3'] (whole numbers); "4.2" -> ['4.2']."""
    out = []
    for part in re.split(r"\s*(?:,|and)\s*", spec.strip()):
        if "-" in part:
            lo, hi = (int(x) for x in part.split("-"))
            out += [str(n) for n in range(lo, hi + 1)]
        elif part:
            out.append(part)
    return out


def citations(text: str, pattern: re.Pattern = CITATION) -> set[tuple[str, str]]:
    """The (kind, number) pairs cited in ``text``: kind 'note' or 'section'."""
    found = set()
    for m in pattern.finditer(text):
        kind = "note" if m.group(1).startswith("note") else "section"
        found |= {(kind, n) for n in numbers(m.group(2))}
    return found


def headings(doc: str) -> set[tuple[str, str]]:
    return {("section", n) for n in SECTION.findall(doc)} | {("note", n) for n in NOTE.findall(doc)}


def missing(cited: set[tuple[str, str]], doc: str) -> set[tuple[str, str]]:
    return cited - headings(doc)


def test_no_tracked_file_cites_the_private_folder():
    texts = tracked_texts()
    assert "README.md" in texts and "emulator/hrg_emulator/plant.py" in texts  # the listing is the tree
    hits = [f"{name}:{i}" for name, text in texts.items()
            for i, line in enumerate(text.splitlines(), 1) if OUTSIDE in line]
    assert hits == []


def test_every_cited_section_and_note_exists():
    doc = EQUATIONS.read_text()
    cited = {}
    for name, text in tracked_texts().items():
        for c in citations(text):
            cited.setdefault(c, []).append(name)
    # the tree does cite it (so an empty match would be a broken pattern, not a pass)
    assert {("note", "4"), ("note", "8"), ("section", "4")} <= set(cited)
    gone = missing(set(cited), doc)
    assert not gone, {c: cited[c] for c in gone}


def test_equations_md_cites_only_its_own_notes():
    doc = EQUATIONS.read_text()
    local = citations(doc, LOCAL)
    assert ("note", "8") in local
    assert not missing(local, doc)


def test_the_numbered_notes_and_sections_run_without_gaps():
    doc = EQUATIONS.read_text()
    notes = sorted(int(n) for n in NOTE.findall(doc))
    top = [int(n) for n in SECTION.findall(doc) if "." not in n]
    assert notes == list(range(1, len(notes) + 1)) and len(notes) >= 8
    assert top == list(range(1, len(top) + 1)) and len(top) >= 5


DOC = "docs/equations" + ".md"  # spelled apart: these made-up citations are not the tree's


@pytest.mark.parametrize("text, absent", [
    (f"see {DOC}, note 99", {("note", "99")}),
    (f"{DOC}, notes 2 and 98", {("note", "98")}),
    (f"({DOC}, section 4.9)", {("section", "4.9")}),
    (f"[{DOC}]({DOC}) section 97's figure", {("section", "97")}),
    (f"{DOC},\nnotes 1-3", set()),
])
def test_the_check_finds_a_missing_citation(text, absent):
    assert missing(citations(text), EQUATIONS.read_text()) == absent


def test_the_bus_figures_of_section_5_are_the_dbc_s():
    """Section 5.3's frame times and frame sizes: what ``hrg_wire.busload`` computes for the DBC's frames."""
    import cantools

    from hrg_wire import busload

    doc = " ".join(EQUATIONS.read_text().split())
    m = re.search(r"a (\d+)-byte frame takes ([\d.]+) µs and a (\d+)-byte one ([\d.]+) µs", doc)
    sizes = re.search(r"with the (\d+)-byte pickoff and (\d+)-byte forcer", doc)
    assert m and sizes
    for n, us in ((m.group(1), m.group(2)), (m.group(3), m.group(4))):
        assert busload.frame_time_s(int(n), 1e6, 5e6) * 1e6 == pytest.approx(float(us), abs=0.05)
    db = cantools.database.load_file(str(ROOT / "dbc" / "hrg.dbc"))
    got = db.get_message_by_name("HRG_PICKOFF").length, db.get_message_by_name("HRG_FORCER").length
    assert got == (int(sizes.group(1)), int(sizes.group(2)))
    total = sum(busload.frame_time_s(n, 1e6, 5e6) for n in got)
    assert re.search(rf"{round(total * 1e6)} µs a cycle, {round(total * 2e3 * 100)} % of a 2 kHz cycle and "
                     rf"{round(total * 4e3 * 100)} % of a 4 kHz one", doc)
