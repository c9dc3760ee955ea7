"""Griffe extension for the API reference: the reStructuredText constructs of the docstrings in Markdown.

The docstrings are numpy-style (sections ``Parameters``, ``Returns``, … that mkdocstrings renders as
tables) with reStructuredText inline markup; mkdocstrings renders the text as Markdown, where ``code``
is already code.  These constructs are not, and this extension rewrites them before rendering:

* a cross-reference role, :meth:`name` (also :class:, :func:, :mod:, ...), becomes the code
  ``name`` (a leading ``~`` keeps only the last dotted part, as Sphinx shows it);
* a simple table (columns framed by lines of ``=``) becomes a Markdown table;
* a literal block (a paragraph ending in ``::`` and the indented block after it) becomes a fenced
  code block (the ``::`` is dropped, or becomes ``:`` after text);
* a code span that is a formula, such as ``Δ̂_Θ``, ``u = Ψ̂(z, ν)`` or ``ẋ_p = f_p(x_p, u_p)`` (Greek
  letters, accents, ‖ ‖, super- and subscripts, and no identifier longer than a few letters),
  becomes inline math, typeset by KaTeX like the pages' formulas.

It lives in a dot-folder, which MkDocs does not copy into the site, and is loaded by the python
handler's ``extensions`` option in mkdocs.yml.
"""

from __future__ import annotations

import re
import unicodedata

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


def _literal_blocks(text: str) -> str:
    """``Text::`` (or a lone ``::``), a blank line and an indented block: the block fenced as code."""
    lines = text.splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        ln = lines[i]
        if ln.rstrip().endswith("::") and i + 2 < len(lines) and not lines[i + 1].strip() and lines[i + 2][:1] in " \t":
            head = ln.rstrip()[:-2].rstrip()
            indent = len(ln) - len(ln.lstrip())
            j = i + 2
            block: list[str] = []
            while j < len(lines) and (not lines[j].strip() or len(lines[j]) - len(lines[j].lstrip()) > indent):
                block.append(lines[j])
                j += 1
            while block and not block[-1].strip():
                block.pop()
            body = "\n".join(block)
            pad = min(len(b) - len(b.lstrip()) for b in block if b.strip())
            lang = "python" if re.search(r"^\s*(import |from |\w+ = |\w+\(|\[)", body, re.M) else "text"
            if head.strip():
                out += [head + ":", ""]
            out += [" " * indent + "```" + lang, *(" " * indent + b[pad:] for b in block), " " * indent + "```", ""]
            i = j
            continue
        out.append(ln)
        i += 1
    return "\n".join(out)


_GREEK = {"α": "alpha", "β": "beta", "γ": "gamma", "δ": "delta", "ε": "varepsilon", "ζ": "zeta", "η": "eta",
          "θ": "theta", "κ": "kappa", "λ": "lambda", "μ": "mu", "ν": "nu", "ξ": "xi", "π": "pi", "ρ": "rho",
          "σ": "sigma", "τ": "tau", "φ": "varphi", "χ": "chi", "ψ": "psi", "ω": "omega", "Γ": "Gamma",
          "Δ": "Delta", "Θ": "Theta", "Λ": "Lambda", "Π": "Pi", "Σ": "Sigma", "Φ": "Phi", "Ψ": "Psi", "Ω": "Omega"}
_ACCENT = {"\u0302": "hat", "\u0303": "tilde", "\u0304": "bar", "\u0305": "bar", "\u0307": "dot", "\u0308": "ddot"}
_SYMBOL = {"‖": "\\|", "−": "-", "·": "\\cdot ", "×": "\\times ", "∘": "\\circ ", "≤": "\\le ", "≥": "\\ge ",
           "≈": "\\approx ", "≠": "\\neq ", "→": "\\to ", "↦": "\\mapsto ", "∈": "\\in ", "…": "\\dots ",
           "⊙": "\\odot ", "∂": "\\partial ", "∞": "\\infty ", "±": "\\pm ", "⁺": "+", "½": "\\tfrac12 ",
           "√": "\\sqrt "}
_SUP = dict(zip("⁰¹²³⁴⁵⁶⁷⁸⁹⁻ᵀ⁽⁾ⁿʳ", "0123456789-T()nr"))
_SUB = dict(zip("₀₁₂₃₄₅₆₇₈₉₊₋ₖᵢⱼ", "0123456789+-kij"))
#: words a formula may contain: functions (typeset as operators) and short names (upright)
_FUNCS = {"sin", "cos", "tan", "exp", "log", "det", "max", "min", "tanh", "arctan"}
_WORDS = {"ref", "jet", "diag", "mean", "sat", "plan", "true", "atan2", "rk4", "cond", "mod"}
_MATHY = re.compile(r"[\u0370-\u03ff\u0300-\u036f‖∘≤≥→↦∈⊙∂²³⁴ᵀ₀₁₂]")


def _is_formula(code: str) -> bool:
    if not _MATHY.search(code) or re.search(r"[\"'#@$%&\\`;]|\.[A-Za-z_]|[A-Za-z_]\.", code):
        return False
    if re.search(r"(?<![_^])\{", code):       # a set or a dict, not a sub- or superscript
        return False
    words = re.findall(r"[A-Za-z]+\d*", code)
    return all(len(w) <= 2 or w in _FUNCS or w in _WORDS for w in words)


def _tex(code: str) -> str:
    """A formula of a code span in TeX (see :func:`_is_formula`); precomposed letters (``ẋ``) are decomposed
    into a letter and its accent first."""
    code = unicodedata.normalize("NFD", code)
    out: list[str] = []
    i = 0
    while i < len(code):
        c = code[i]
        if c in _ACCENT and out:
            out[-1] = f"\\{_ACCENT[c]}{{{out[-1]}}}"
        elif c in _GREEK:
            out.append(f"\\{_GREEK[c]} ")
        elif c in _SYMBOL:
            out.append(_SYMBOL[c])
        elif c in _SUP or c in _SUB:
            table, mark = (_SUP, "^") if c in _SUP else (_SUB, "_")
            run = ""
            while i < len(code) and code[i] in table:
                run += table[code[i]]
                i += 1
            out.append(f"{mark}{{{run}}}")
            continue
        elif c == "^" and code[i + 1:i + 2] == "(" and ")" in code[i:]:
            j = code.index(")", i)
            out.append("^{" + _tex(code[i + 1:j + 1]) + "}")            # y^(r): the r-th derivative
            i = j + 1
            continue
        elif c == "_" and i + 1 < len(code) and code[i + 1].isascii() and code[i + 1].isalpha():
            m = re.match(r"[A-Za-z]+", code[i + 1:])
            word = m[0]
            out.append(f"_{{\\mathrm{{{word}}}}}" if len(word) > 1 else f"_{word}")
            i += 1 + len(word)
            continue
        elif c.isalpha() and c.isascii():
            m = re.match(r"[A-Za-z]+\d*", code[i:])
            word = m[0]
            if word in _FUNCS:
                out.append(f"\\{word} ")
            elif len(word) > 1 and not word.isdigit() and (word in _WORDS or len(word) > 2):
                out.append(f"\\mathrm{{{word}}}")
            else:
                out.append(word)
            i += len(word)
            continue
        else:
            out.append(c)
        i += 1
    return "".join(out).strip()


def _span(m: re.Match) -> str:
    code = m[1]
    if not _is_formula(unicodedata.normalize("NFD", code)):
        return m[0]
    tex = re.sub(r"\s+", " ", _tex(code))
    return f"${tex}$" if tex.isascii() else m[0]      # a character TeX does not know: left as code


def _math(text: str) -> str:
    """Code spans that are formulas as inline math; other code spans, and fenced blocks, as they are."""
    parts = re.split(r"(^\s*```.*?^\s*```)", text, flags=re.S | re.M)
    for k in range(0, len(parts), 2):
        parts[k] = re.sub(r"``([^`]+)``", _span, parts[k])
    return "".join(parts)


class RstDocstrings(griffe.Extension):
    """Rewrites roles, simple tables, literal blocks and formulas in every docstring (see the module docstring)."""

    def on_object(self, *, obj: griffe.Object, **kwargs) -> None:  # noqa: ARG002 - griffe hook signature
        if obj.docstring is not None:
            text = _literal_blocks(_tables(obj.docstring.value))     # columns before roles
            obj.docstring.value = _math(_ROLE.sub(_role, text))
