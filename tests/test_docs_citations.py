"""Every citation of docs/streamvln_facts.md names one of its sections, and no pointer to a document outside the
repository (the old reference notes, the design notes), to an issue number or to a principle number is left."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FACTS = ROOT / "docs" / "streamvln_facts.md"
SCANNED = ["streamvln_jax", "docs", "tools", "tests", "configs", "launch", "README.md"]
SUFFIXES = {".py", ".md", ".yaml", ".yml", ".sh", ".toml"}
VENDORED = ROOT / "tests" / "data"  # tokenizer vocabularies and checkpoint fixtures, not prose
# `docs/streamvln_facts.md, "A", "B"`; a title may be wrapped over lines, also across "#" comment lines.
CITATION = re.compile(r'streamvln_facts\.md,\s+((?:"[^"]+"(?:,\s*)?)+)')
# The old notes' name in capitals only ("reference" is an ordinary word: reference path, reference modules); spelt
# in two pieces so that grepping the tree for it finds nothing, this file included.
OLD_NOTES = "REF" + "ERENCE"
FORBIDDEN = re.compile(rf"(?-i:{OLD_NOTES})|DESIGN\.md|\bissue [0-9]|\bprinciple [0-9]|Part I+ \N{{SECTION SIGN}}", re.IGNORECASE)


def _files():
    for name in SCANNED:
        path = ROOT / name
        paths = [path] if path.is_file() else sorted(path.rglob("*"))
        for p in paths:
            if p.is_file() and p.suffix in SUFFIXES and VENDORED not in p.parents and p != Path(__file__).resolve():
                yield p


def _titles() -> set[str]:
    return set(re.findall(r"^## (.+)$", FACTS.read_text(encoding="utf-8"), re.MULTILINE))


def test_every_citation_names_a_section():
    titles = _titles()
    assert {"Actions", "Camera, pose and intrinsics"} <= titles  # titles other docs were told to use
    unknown = []
    for p in _files():
        if p == FACTS:
            continue
        for m in CITATION.finditer(p.read_text(encoding="utf-8", errors="replace")):
            for raw in re.findall(r'"([^"]+)"', m.group(1)):
                name = " ".join(raw.replace("#", " ").split())
                if name not in titles and not name.startswith("<"):
                    unknown.append(f"{p.relative_to(ROOT)}: {name!r}")
    assert not unknown, "citations of sections that docs/streamvln_facts.md does not have:\n" + "\n".join(unknown)


def test_no_pointers_outside_the_repository():
    found = []
    for p in _files():
        for i, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if FORBIDDEN.search(line):
                found.append(f"{p.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not found, "pointers to documents, issues or principles outside the repository:\n" + "\n".join(found)
