"""Griffe extension for the API reference: two reStructuredText constructs of the docstrings in Markdown.

The docstrings are reStructuredText-style; mkdocstrings renders them as Markdown, where ``code``
is already code.  Two constructs are not, and this extension rewrites them before rendering:

* a cross-reference role, :meth:`name` (also :class:, :func:, :mod:, ...), becomes the code
  ``name`` (a leading ``~`` keeps only the last dotted part, as Sphinx shows it);
* a simple table (columns framed by lines of ``=``) becomes a Markdown table.

It lives in a dot-folder, which MkDocs does not copy into the site, and is loaded by the python
handler's ``extensions`` option in mkdocs.yml.
"""

from __future__ import annotations

import re

import griffe

_ROLE = re.compile(r":(?:py:)?(?:meth|class|func|attr|mod|exc|data|obj|const):`~?([^`]+)`")
_BORDER = re.compile(r"^(\s*)(=+(?: +=+)+)\s*$")


def _role(match: re.Match) -> str:
    target = match.group(1)
    shown = target.rsplit(".", 1)[-1] if match.group(0).split("`", 1)[1].startswith("~") else target
    return f"``{shown}``"


def _cells(line: str, spans: list[tuple[int, int]]) -> list[str]:
    """Split a table row at the column starts of the border; the last column takes the rest."""
    cells = []
    for k, (start, _end) in enumerate(spans):
        stop = spans[k + 1][0] if k + 1 < len(spans) else len(line)
        cells.append(line[start:stop].strip())
    return cells


def _tables(text: str) -> str:
    lines = text.splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        m = _BORDER.match(lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        border = lines[i]
        spans = [(b.start(), b.end()) for b in re.finditer(r"=+", border)]
        rows: list[list[str]] = []
        header_rows = 0
        j = i + 1
        while j < len(lines) and lines[j].strip():
            if _BORDER.match(lines[j]):
                if j + 1 < len(lines) and lines[j + 1].strip() and not header_rows:
                    header_rows = len(rows)            # a border inside the table closes the header
                    j += 1
                    continue
                break
            rows.append(_cells(lines[j], spans))
            j += 1
        if j >= len(lines) or not _BORDER.match(lines[j]) or not rows:
            out.append(lines[i])                       # not a complete table: leave it as it is
            i += 1
            continue
        header_rows = header_rows or 1
        header = [" ".join(c for c in col if c) for col in zip(*rows[:header_rows])]
        esc = [[c.replace("|", "\\|") for c in r] for r in [header, *rows[header_rows:]]]
        indent = m.group(1)
        out.append(indent + "| " + " | ".join(esc[0]) + " |")
        out.append(indent + "|" + "---|" * len(spans))
        out.extend(indent + "| " + " | ".join(r) + " |" for r in esc[1:])
        i = j + 1
    return "\n".join(out)


class RstDocstrings(griffe.Extension):
    """Rewrites roles and simple tables in every docstring (see the module docstring)."""

    def on_object(self, *, obj: griffe.Object, **kwargs) -> None:  # noqa: ARG002 - griffe hook signature
        if obj.docstring is not None:
            obj.docstring.value = _ROLE.sub(_role, _tables(obj.docstring.value))   # columns before roles
