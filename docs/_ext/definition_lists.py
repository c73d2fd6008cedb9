"""A griffe extension for `make docs`: the definition lists of ehservo's free-form docstrings, as Markdown.

The docstrings write a list of terms the way reStructuredText does, each term on its own line and its
definition indented under it, or a term and its definition in columns, continued under the definition:

    window                                  tracking    x1d and every controller's x1
        The last ... seconds                error       every controller's e with the
        of the samples ...                              funnel of the primary controller

Markdown reads either as one run-on paragraph. This rewrites them as definition lists (the `def_list`
extension) before mkdocstrings renders the docstring; everything else is left as it is, lists (`*`, `-`,
`1.`) and indented code blocks (after a blank line) included. Only the site's copy changes: the
docstrings in python/ehservo stay as they are.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

LIST_ITEM = re.compile(r"\s*(?:[*+-]|\d+[.)])\s")
COLUMNS = re.compile(r"(\S.*?) {2,}(\S.*)")  # a term, two spaces or more, its definition


def _term(line: str) -> bool:
    return bool(line.strip()) and not line[0].isspace() and not LIST_ITEM.match(line)


def _continued(line: str) -> bool:
    return line.startswith("  ") and not LIST_ITEM.match(line)


def _definition(term: str, body: list[str]) -> str:
    return f"{term}\n:   " + "\n    ".join(line.strip() for line in body)


def _split(lines: list[str]) -> list[tuple[str, list[str]]] | None:
    """The lines as (term, the lines indented under it), or None if they are not all that."""
    if not lines or not _term(lines[0]) or not all(_term(x) or _continued(x) for x in lines):
        return None
    entries: list[tuple[str, list[str]]] = []
    for line in lines:
        if _term(line):
            entries.append((line, []))
        else:
            entries[-1][1].append(line)
    return entries


def _columns(lines: list[str]) -> str | None:
    """Rows of a term and its definition in columns (two rows at least), as a definition list."""
    entries = _split(lines)
    rows = [COLUMNS.fullmatch(term) for term, _ in entries or []]
    if len(rows) < 2 or not all(rows):
        return None
    return "\n\n".join(_definition(m[1], [m[2], *body]) for m, (_, body) in zip(rows, entries))


def _dedent(lines: list[str]) -> list[str]:
    indent = min(len(x) - len(x.lstrip()) for x in lines)
    return [x[indent:] for x in lines]


def _render(paragraph: str) -> str | None:
    """A paragraph that is a definition list, as Markdown; None for any other paragraph. Terms in columns, or
    each term on its line with its definition indented under it; a term whose definition is itself in
    columns (a label over a table) becomes a paragraph of its own above that list, and so does a label over
    a list indented under it."""
    lines = paragraph.split("\n")
    columns = _columns(lines)
    if columns is not None:
        return columns
    if _term(lines[0]) and len(lines) > 1 and LIST_ITEM.match(lines[1]) and lines[1][0].isspace() \
            and all(x.startswith(" ") for x in lines[1:]):
        return lines[0] + "\n\n" + "\n".join(_dedent(lines[1:]))  # a label over a list indented under it
    entries = _split(lines)
    if entries is None or not all(body for _, body in entries):
        return None
    parts = []
    for term, body in entries:
        nested = _columns(_dedent(body))
        parts.append(f"{term}\n\n{nested}" if nested is not None else _definition(term, body))
    return "\n\n".join(parts)


def definition_lists(text: str) -> str:
    out = []
    fenced = False
    for paragraph in re.split(r"\n[ \t]*\n", text):
        rendered = None if fenced else _render(paragraph)
        fenced ^= sum(line.lstrip().startswith("```") for line in paragraph.split("\n")) % 2 == 1
        out.append(paragraph if rendered is None else rendered)
    return "\n\n".join(out)


class DefinitionLists(griffe.Extension):
    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = definition_lists(obj.docstring.value)
