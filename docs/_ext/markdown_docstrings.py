"""Render the Markdown conventions of the package's docstrings in autodoc's reStructuredText.

The env's class docstring follows Gymnasium's layout: ``## Description`` headings and pipe
tables, which reStructuredText reads as line blocks. Prose also writes norms and absolute
values as ``|dq|``, which reStructuredText reads as a substitution reference. This extension
rewrites a docstring's lines before autodoc parses them:

- a Markdown heading (``## Rewards``) becomes a ``.. rubric::``;
- a pipe table (a header row, a ``|---|`` row, body rows) becomes a ``.. list-table::``, its
  ```code``` cells literals; a row with more cells than the header (an unescaped ``|`` in
  its text) gets the extra cells back in its last one;
- a ``|`` elsewhere is escaped, except in literals, literal blocks, doctests and simple tables.
"""

from __future__ import annotations

import re
from typing import Any

_HEADING = re.compile(r"^(\s*)#{1,6}\s+(\S.*?)\s*#*\s*$")
_SEPARATOR = re.compile(r"^\s*\|?\s*:?-{3,}:?\s*(\|\s*:?-{3,}:?\s*)*\|?\s*$")
_MARKDOWN_CODE = re.compile(r"(?<![`:\w\\])`([^`\n]+)`(?![`_\w])")
_INLINE_LITERAL = re.compile(r"``.+?``")
_SIMPLE_TABLE_BORDER = re.compile(r"^\s*=+( +=+)+\s*$")


def _split_row(line: str) -> list[str]:
    """The cells of a Markdown table row, unstripped (``\\|`` is a pipe inside a cell)."""
    body = line.strip()
    body = body[1:] if body.startswith("|") else body
    body = body[:-1] if body.endswith("|") and not body.endswith("\\|") else body
    return [cell.replace("\\|", "|") for cell in re.split(r"(?<!\\)\|", body)]


def escape_pipes(text: str) -> str:
    """``text`` with every ``|`` outside inline literals escaped for reStructuredText."""
    parts, last = [], 0
    for match in _INLINE_LITERAL.finditer(text):
        parts.append(text[last:match.start()].replace("|", "\\|"))
        parts.append(match.group(0))
        last = match.end()
    parts.append(text[last:].replace("|", "\\|"))
    return "".join(parts)


_LIST_MARKER = re.compile(r"^([-*+•]|\d+[.)]|[a-zA-Z][.)])(\s|$)")


def _cell(text: str) -> str:
    text = escape_pipes(_MARKDOWN_CODE.sub(r"``\1``", text))
    if _LIST_MARKER.match(text):  # "-" alone is a unit, not a bullet list
        text = "\\" + text
    return text or "\\ "


def _widths(rows: list[list[str]]) -> list[int]:
    """Relative column widths: a column's mean cell length, at least its longest word and its
    header (plus a margin) so that they do not break, within [10, 30]; the widest column up
    to 60."""
    n = len(rows[0])
    means = [sum(len(row[c]) for row in rows) / len(rows) for c in range(n)]
    words = [max(len(word) for row in rows for word in row[c].split() or [""]) for c in range(n)]
    widest = means.index(max(means))
    return [round(min(max(means[c], words[c] + 1, len(rows[0][c]) + 4, 10.0),
                      60.0 if c == widest else 30.0)) for c in range(n)]


def _table(rows: list[str], indent: str) -> list[str]:
    width = len(_split_row(rows[0]))
    table = []
    for row in [rows[0], *rows[2:]]:
        cells = _split_row(row)
        if len(cells) > width:  # a pipe inside the last cell's text
            cells = cells[: width - 1] + ["|".join(cells[width - 1:])]
        table.append([cell.strip() for cell in cells] + [""] * (width - len(cells)))
    out = [f"{indent}.. list-table::", f"{indent}   :header-rows: 1",
           f"{indent}   :widths: {' '.join(map(str, _widths(table)))}", ""]
    for cells in table:
        out.append(f"{indent}   * - {_cell(cells[0])}")
        out.extend(f"{indent}     - {_cell(cell)}" for cell in cells[1:])
    out.append("")
    return out


def convert(lines: list[str]) -> list[str]:
    """The docstring's lines with its Markdown headings, tables and pipes in reStructuredText."""
    out: list[str] = []
    literal_indent: int | None = None  # inside a literal block opened by "::"
    in_simple_table = False
    doctest = False
    i = 0
    while i < len(lines):
        line = lines[i]
        stripped = line.strip()
        indent = len(line) - len(line.lstrip())
        if literal_indent is not None:
            if stripped and indent <= literal_indent:
                literal_indent = None
            else:
                out.append(line)
                i += 1
                continue
        if doctest:
            doctest = bool(stripped)
            out.append(line)
            i += 1
            continue
        if stripped.startswith(">>>"):
            doctest = True
            out.append(line)
            i += 1
            continue
        if _SIMPLE_TABLE_BORDER.match(line):
            # a simple table's columns are positional: its cells are left as written. It
            # ends at a border followed by a blank line (the border below its header is not)
            ends = i + 1 == len(lines) or not lines[i + 1].strip()
            in_simple_table = not ends if in_simple_table else True
            out.append(line)
            i += 1
            continue
        if in_simple_table:
            out.append(line)
            i += 1
            continue
        heading = _HEADING.match(line)
        if heading:
            if out and out[-1].strip():
                out.append("")
            out.extend([f"{heading.group(1)}.. rubric:: {heading.group(2)}", ""])
            i += 1
            continue
        if stripped.startswith("|") and i + 1 < len(lines) and _SEPARATOR.match(lines[i + 1]):
            j = i + 2
            while j < len(lines) and lines[j].strip().startswith("|"):
                j += 1
            if out and out[-1].strip():
                out.append("")
            out.extend(_table(lines[i:j], line[:indent]))
            i = j
            continue
        out.append(escape_pipes(line))
        if stripped.endswith("::") and not stripped.startswith(".. ") or \
                stripped.startswith((".. code-block::", ".. code::")):
            literal_indent = indent
        i += 1
    return out


def _process(app: Any, what: str, name: str, obj: Any, options: Any, lines: list[str]) -> None:
    lines[:] = convert(lines)


def setup(app: Any) -> dict[str, Any]:
    app.connect("autodoc-process-docstring", _process)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
