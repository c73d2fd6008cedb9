"""docs/architecture.md says what the tree does: the directions between subsystems are the ones the
C++ tests enforce (cmake/include_directions.cmake), and each equation is where the table puts it."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "architecture.md"
RULES = ROOT / "cmake" / "include_directions.cmake"
INCLUDE = ROOT / "cpp" / "include" / "ehservo"


def _section(title: str) -> list[str]:
    """The table rows (cells) of the doc's section `title`."""
    text = DOC.read_text(encoding="utf-8")
    body = text.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in body.splitlines() if line.startswith("|") and not line.startswith("|---")]
    return [[cell.strip() for cell in row.strip("|").split("|")] for row in rows[1:]]


def _rules() -> dict[str, set[str]]:
    text = RULES.read_text(encoding="utf-8")
    return {m[1]: set(m[2].replace('""', "").split()) for m in re.finditer(r"set\(EHSERVO_MAY_INCLUDE_(\w+)([^)]*)\)", text)}


def _doc_directions() -> dict[str, set[str]]:
    directions = {}
    for folder, _what, may in _section("Subsystems and the directions between them"):
        name = re.match(r"`([^`]+)`", folder)[1]
        sub = "core" if name == "ehservo/" else "umbrella" if name == "ehservo.hpp" else name.rstrip("/")
        directions[sub] = set() if may == "—" else {s.strip() for s in may.split(",")}
    return directions


def test_the_directions_table_is_the_enforced_rules():
    rules = _rules()
    assert set(rules) >= {"core", "plant", "control", "sim", "can", "rt", "config", "umbrella"}
    assert _doc_directions() == rules


def test_every_folder_of_the_library_is_a_subsystem_of_the_rules():
    folders = {p.name for p in INCLUDE.iterdir() if p.is_dir()}
    assert folders == set(_rules()) - {"core", "umbrella"}


def test_control_sees_only_the_controllers_model_of_the_cylinder():
    # The direction, stated once more against the rules themselves.
    assert _rules()["control"] == {"core"}
    assert "control" not in _rules()["plant"]
    assert {"config", "sim", "plant"}.isdisjoint(_rules()["can"])


def _equations(cell: str) -> list[int]:
    numbers = []
    for a, b in re.findall(r"\((\d+)\)(?:–\((\d+)\))?", cell):
        numbers += range(int(a), int(b or a) + 1)
    return numbers


def test_each_equation_is_in_the_headers_the_table_names():
    rows = _section("Where each equation of the paper lives")
    assert len(rows) >= 15
    listed = set()
    for equations, _what, where in rows:
        headers = re.findall(r"`([^`]+\.hpp)`", where)
        assert headers, where
        for n in _equations(equations):
            listed.add(n)
            for header in headers:
                text = (INCLUDE / header).read_text(encoding="utf-8")
                assert re.search(rf"(^|[^\w])\({n}\)", text), f"({n}) is not in {header}"
    # Every equation the code cites is in the table.
    cited = set()
    for path in INCLUDE.rglob("*.hpp"):
        if "config" not in path.parts:
            cited |= {int(n) for n in re.findall(r"(?:eqs?\. |[\s(,–-])\((\d{1,2})\)", path.read_text(encoding="utf-8"))}
    cited -= {0}  # θ̂(0), x1(0), e(0): initial values, not equations
    assert cited - listed == set(), f"cited in the code but missing from docs/architecture.md: {sorted(cited - listed)}"
