"""Write the results page ``docs/results.md`` from result folders of ``flatres reproduce``.

    .venv/bin/python docs/make_results.py results/paper-30 results/paper-text-30 results/paper-raw-30
    .venv/bin/python docs/make_results.py            # no folders: the page says that no results are generated

Each RUN_DIR is a folder that ``flatres reproduce … --out RUN_DIR`` wrote: ``open_loop.json`` and/or
``closed_loop.json`` with their ``.md`` tables and ``.png`` figures.  The script copies every ``*.md`` table and
``*.png`` figure of each folder into ``docs/results/NAME/`` (``NAME`` is the folder's name; the folder
``docs/results/`` is the script's and is replaced as a whole) and writes ``docs/results.md``:

* one summary table per part and system, like the README's: a row per (reference, model) or (reference,
  controller), a column per run, and a column per source of the configuration's ``paper_figures`` (the paper's
  Table 1 and 2, the published implementation) taken from runs that follow the configuration's protocol
  (``protocol_differences`` empty) — a run that differs from it is listed with its differences instead;
* a section per run and part: the command that produced it (as its JSON records it, with its ``--out`` given as the
  repository's ``results/NAME``, whatever folder the run wrote into, and wrapped at 88 columns), its table and its
  figure, which links to the full-size PNG (the page shows it at the width of the text).

With ``--keep`` the page is updated instead of rewritten: the sections of the runs already on the page whose
folders are not given are kept as they are (with their figures and files under ``docs/results/NAME``), a given
folder replaces the run of its name, and a summary table is written again from the given runs unless a kept run
has a column in it (then it is kept, with a line naming the given runs that are not in it).  Each run's JSON files
are copied beside its tables, so that ``docs/results/NAME`` is itself a folder this script reads.  ``--drop NAME``
(with ``--keep``, repeatable) takes a run off the page, with its files: a run that a newer one supersedes.

Nothing is computed here: every number comes from the JSON and Markdown files of the runs.  The page is written
atomically (a temporary file and a rename), and the figures are moved into place only once all are copied.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

DOCS = Path(__file__).resolve().parent
PARTS = (("open_loop", "Open loop", "model"), ("closed_loop", "Closed loop", "controller"))
#: the parts with a run section (their table and figure) but no summary table: ``--part baselines``
SECTIONS = PARTS + (("baselines", "Baselines", None),)
HEADER = "<!-- written by docs/make_results.py; do not edit by hand: rerun it -->"


class ResultsError(Exception):
    """A folder that is not a result folder, or two folders with the same name."""


def _fmt(x: float | None) -> str:
    if x is None:
        return ""
    if x == 0:
        return "0"
    return f"{x:.4g}" if abs(x) >= 1e-3 else f"{x:.2e}"


def _cell(mean: float | None, std: float | None, n: int | None = None) -> str:
    if mean is None:
        return ""
    text = _fmt(mean)
    if std is not None and (n is None or n > 1):
        text += f" ± {_fmt(std)}"
    return text


def load_runs(dirs: list[Path]) -> list[dict]:
    """The runs of the given folders: ``name``, ``dir`` and, per part found, its JSON (``parts[stem]``)."""
    runs, names = [], {}
    for d in dirs:
        d = Path(d)
        if not d.is_dir():
            raise ResultsError(f"{d}: not a folder")
        parts = {}
        for stem, _, _ in SECTIONS:
            f = d / f"{stem}.json"
            if f.is_file():
                try:
                    parts[stem] = json.loads(f.read_text(encoding="utf-8"))
                except (OSError, json.JSONDecodeError) as e:
                    raise ResultsError(f"{f}: not a readable results file ({e})") from None
                for key in ("system", "config", "rows", "command"):
                    if key not in parts[stem]:
                        raise ResultsError(f"{f}: no field {key!r}; is it a file of flatres reproduce?")
        if not parts:
            raise ResultsError(f"{d}: neither open_loop.json nor closed_loop.json; give folders that "
                               "flatres reproduce --out wrote")
        if d.name in names:
            raise ResultsError(f"{d} and {names[d.name]} have the same name {d.name!r}; the page names runs by "
                               "their folder")
        names[d.name] = d
        runs.append({"name": d.name, "dir": d, "parts": parts})
    return runs


def _label(run: dict, res: dict) -> str:
    return f"`{run['name']}` ({res['config']['name']})"


def summary(runs: list[dict], stem: str, key: str) -> list[str]:
    """The README-like table of one part: per system, rows (reference, model/controller), a column per run and a
    column per paper source (from the runs that follow their configuration's protocol)."""
    out = []
    systems = list(dict.fromkeys(r["parts"][stem]["system"] for r in runs if stem in r["parts"]))
    for system in systems:
        these = [r for r in runs if stem in r["parts"] and r["parts"][stem]["system"] == system]
        rows: dict[tuple[str, str], dict] = {}
        for r in these:
            res = r["parts"][stem]
            for row in res["rows"]:
                rows.setdefault((row["reference"], row[key]), {})[r["name"]] = row
            for row in res.get("true_model_rows", []):       # the same controllers with the true model
                name = row[key] if row[key].endswith("-true") else f"{row[key]}, true model"
                rows.setdefault((row["reference"], name), {})[r["name"]] = row
        sources: dict[str, dict[tuple[str, str], dict]] = {}
        for r in these:
            res = r["parts"][stem]
            if res.get("protocol_differences"):
                continue
            for pf in res["config"].get("paper_figures") or []:
                k = (pf["reference"], pf["model"])
                if k in rows:
                    sources.setdefault(pf["source"], {}).setdefault(k, pf)
        units = ", ".join(u for u in dict.fromkeys(these[0]["parts"][stem].get("flat_output_units") or []) if u)
        out += [f"### {system}" + (f" (errors in {units})" if units else ""), ""]
        head = ["reference", key, *(_label(r, r["parts"][stem]) for r in these), *sources]
        out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for (ref, what), by_run in rows.items():
            cells = [ref, what]
            for r in these:
                row = by_run.get(r["name"])
                cells.append(("diverged" if row["error_mean"] is None else
                              _cell(row["error_mean"], row.get("error_std"), row.get("n_seeds"))) if row else "")
            for src in sources.values():
                pf = src.get((ref, what))
                cells.append(_cell(pf["mean"], pf.get("std")) if pf else "")
            out.append("| " + " | ".join(cells) + " |")
        if stem == "closed_loop":
            # the median time per update of each row (over every update of its seeds), beside the paper's timing
            times: dict[str, dict] = {}
            for r in these:
                if r["parts"][stem].get("protocol_differences"):
                    continue
                for pf in r["parts"][stem]["config"].get("paper_figures") or []:
                    if pf["model"].startswith("time:") and pf["source"] in sources:
                        times.setdefault(pf["source"], {}).setdefault(pf["model"][5:], pf)
            refs = list(dict.fromkeys(ref for ref, _ in rows))
            timed = list(dict.fromkeys(row[key] for r in these for row in r["parts"][stem]["rows"]
                                       if row[key] == "flat-learned" or row[key].startswith("nmpc")))
            for ref in refs:
                for ctrl in timed:
                    cells = [ref, f"{ctrl}: time per update (median)"]
                    found = False
                    for r in these:
                        rs = [row for row in r["parts"][stem]["rows"] if row[key] == ctrl and row["reference"] == ref]
                        found |= bool(rs)
                        cells.append(_time(rs[0]["time_per_update_s"]["median"]) if rs else "")
                    for src in sources:
                        pf = times.get(src, {}).get(ctrl)
                        cells.append(_time(pf["mean"]) + (f" ± {_time(pf['std'])}" if pf.get("std") else "")
                                     if pf else "")
                    if found:
                        out.append("| " + " | ".join(cells) + " |")
        out.append("")
        n_seeds = [f"{_label(r, r['parts'][stem])} {len(r['parts'][stem].get('seeds', []))}" for r in these]
        out += ["Seeds per run: " + "; ".join(n_seeds) + ".", ""]
        differ = [r for r in these if r["parts"][stem].get("protocol_differences")]
        for r in differ:
            out += [f"{_label(r, r['parts'][stem])} differs from the protocol of its configuration in "
                    + ", ".join(r["parts"][stem]["protocol_differences"])
                    + "; it is not comparable with the published figures.", ""]
        if not sources and any(r["parts"][stem]["config"].get("paper_figures") for r in these):
            out += ["No run follows its configuration's protocol, so no published figure is shown.", ""]
    return out


def _time(seconds: float) -> str:
    if seconds < 1e-3:
        return f"{seconds * 1e6:.3g} µs"
    if seconds < 1:
        return f"{seconds * 1e3:.3g} ms"
    return f"{seconds:.3g} s"


def _demote(markdown: str, levels: int = 2) -> str:
    return re.sub(r"^(#{1,6}) ", lambda m: "#" * min(6, len(m[1]) + levels) + " ", markdown, flags=re.M)


#: LaTeX for the letters that the runs' tables put a combining accent on (plain text there, math on the site)
_GREEK = {"Φ": "\\Phi", "Ψ": "\\Psi", "Δ": "\\Delta", "θ": "\\theta", "φ": "\\phi"}
_ACCENTS = {"\u0302": "\\hat", "\u0303": "\\tilde", "\u0304": "\\bar", "\u0307": "\\dot"}


def _math_accents(markdown: str) -> str:
    """The tables' plain-text accents (``Ψ̂``: a letter and a combining circumflex) as inline math
    (``$\\hat{\\Psi}$``), which KaTeX draws on the right letter; code spans are left as the program printed them."""
    def one(m: re.Match) -> str:
        return f"${_ACCENTS[m[2]]}{{{_GREEK.get(m[1], m[1])}}}$"

    parts = re.split(r"(`[^`\n]*`)", markdown)
    return "".join(p if p.startswith("`") else re.sub(r"(\w)([\u0302\u0303\u0304\u0307])", one, p) for p in parts)


#: the widest line of a code block on the page
WIDTH = 88


def portable_command(command: str, name: str) -> str:
    """The run's command with its output folder as the repository's ``results/NAME``: a run made into a scratch
    folder of some machine is shown as the command a reader of the repository would type."""
    import shlex

    try:
        words = shlex.split(command)
    except ValueError:
        return command
    for i, w in enumerate(words):
        if w == "--out" and i + 1 < len(words):
            words[i + 1] = f"results/{name}"
        elif w.startswith("--out="):
            words[i] = f"--out=results/{name}"
    return shlex.join(words)


def wrap_command(command: str, width: int = WIDTH) -> list[str]:
    """A command as lines of at most ``width`` columns, broken with a backslash continuation before an option or
    a positional argument (an option's value stays with its option)."""
    pieces: list[str] = []
    for w in command.split(" "):
        if pieces and not w.startswith("-") and pieces[-1].startswith("-") and " " not in pieces[-1]:
            pieces[-1] += " " + w
        else:
            pieces.append(w)
    lines = [""]
    for pc in pieces:
        cand = f"{lines[-1]} {pc}" if lines[-1] else pc
        if len(cand) + 2 > width and lines[-1].strip():
            lines.append("    " + pc)
        else:
            lines[-1] = cand
    return [ln + " \\" for ln in lines[:-1]] + lines[-1:]


def _shown_dir(arg: str) -> str:
    """A run folder as the page names it: its path inside the repository, or ``results/NAME`` for a folder
    elsewhere (a scratch folder of the machine the runs were made on)."""
    path = Path(arg).resolve()
    try:
        return str(path.relative_to(DOCS.parent))
    except ValueError:
        return f"results/{path.name}"


def _png_size(path: Path) -> tuple[int, int] | None:
    head = path.read_bytes()[:24]
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def run_section(run: dict, stem: str, title: str) -> list[str]:
    """One run's part: its command, its table (the run's own Markdown, headings demoted) and its figure."""
    res = run["parts"][stem]
    out = [f"### `{run['name']}`: {title.lower()}", "", "Produced by", "", "```text",
           *wrap_command(portable_command(res["command"], run["name"])), "```", ""]
    md = run["dir"] / f"{stem}.md"
    if md.is_file():
        body = md.read_text(encoding="utf-8")
        body = re.sub(r"^# .*\n+", "", body, count=1)                  # the title is this section's heading
        body = re.sub(r"^Command: `.*`\n+", "", body, count=1, flags=re.M)   # shown above
        out += [_math_accents(_demote(body)).rstrip(), ""]
    png = run["dir"] / f"{stem}.png"
    if png.is_file():
        src = f"results/{run['name']}/{stem}.png"
        size = _png_size(png)
        out += [f"[![{title} of {run['name']}]({src})]({src})", "",
                "The figure links to its full size" + (f" ({size[0]} × {size[1]} pixels)." if size else "."), ""]
    return out


def parse_page(text: str) -> dict:
    """The blocks of a page this script wrote: ``summaries`` ``{(part title, system): lines}`` in page order and
    ``sections`` ``[(run name, lines)]`` (one per run and part, in page order)."""
    summaries: dict[tuple[str, str], list[str]] = {}
    sections: list[tuple[str, list[str]]] = []
    part, block = None, None
    for line in text.splitlines():
        if line.startswith("## "):
            part = line[3:].removesuffix(": summary") if line.endswith(": summary") else None
            block = None
            continue
        if line.startswith("### "):
            head = line[4:]
            if part is not None:
                block = summaries.setdefault((part, head.split(" (")[0]), [])
            else:
                m = re.match(r"`([^`]+)`: ", head)
                block = [] if m else None
                if m:
                    sections.append((m.group(1), block))
        if block is not None:
            block.append(line)
    for lines in list(summaries.values()) + [b for _, b in sections]:
        while lines and not lines[-1].strip():
            lines.pop()
    return {"summaries": summaries, "sections": sections}


def without_runs(lines: list[str], names: Sequence[str]) -> list[str] | None:
    """A kept summary block with the columns and the mentions of the runs ``names`` taken out (``--drop``): their
    columns, the rows only they filled, their seed counts and protocol notes; ``None`` when no run's column is
    left."""
    tags = tuple(f"`{n}`" for n in names)
    if not tags:
        return lines
    out: list[str] = []
    cols: list[int] | None = None
    any_left = False
    for line in lines:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if cols is None:  # the header of a table
                cols = [i for i, c in enumerate(cells) if c.startswith(tags)]
                any_left |= any(c.startswith("`") for i, c in enumerate(cells) if i not in cols)
            if not cols:
                out.append(line)
                continue
            rest = [c for i, c in enumerate(cells) if i not in cols]
            if len(out) and out[-1].startswith("|") and not any(rest[2:]) and not set("".join(rest)) <= set("-:"):
                continue  # a row that only a dropped run filled
            out.append("| " + " | ".join(rest) + " |")
            continue
        cols = None
        for lead, sep, tail in (("Seeds per run: ", "; ", "."), ("Not in this table: ", ", ",
                                                                 " (their sections are below).")):
            if line.startswith(lead) and line.endswith(tail):
                items = [x for x in line[len(lead):len(line) - len(tail)].split(sep) if not x.startswith(tags)]
                line = lead + sep.join(items) + tail if items else None
                break
        if line is not None and not (line.startswith(tags) and "differs from the protocol" in line):
            out.append(line)
    return out if any_left else None


def page(runs: list[dict], argv: list[str], kept: dict | None = None, dropped: Sequence[str] = ()) -> str:
    """The text of ``docs/results.md``; ``kept``: the blocks of the previous page to keep (:func:`parse_page` with
    the given runs' sections taken out, ``--keep``); ``dropped``: the runs ``--drop`` took off it."""
    out = ["# Results", "", HEADER, ""]
    kept_names = list(dict.fromkeys(n for n, _ in kept["sections"])) if kept else []
    if not runs and not kept_names:
        out += ["**Not yet generated.** No result folder has been turned into this page yet. The results will be",
                "the tables of the README (the paper's Table 1 and Table 2 beside flatres' figures over 30 seeds)",
                "and the figures of the runs, written by", "",
                "```text",
                "flatres reproduce quad2d --part all --seeds 30 --out results/paper-30",
                "python docs/make_results.py results/paper-30 …",
                "```", "",
                "(`docs/make_results.py` takes any number of folders that `flatres reproduce --out` wrote).", ""]
        return "\n".join(out)
    versions = sorted({res.get("flatres_version", "?") for r in runs for res in r["parts"].values()})
    shown = [_shown_dir(a) for a in argv]
    keep_txt = (f" The sections of {len(kept_names)} earlier run(s) whose folders were not given are kept from "
                "the previous page: " + ", ".join(f"`{n}`" for n in kept_names) + ".") if kept_names else ""
    out += ["Written by", "", "```text",
            *wrap_command("python docs/make_results.py " + ("--keep " if kept is not None else "")
                          + "".join(f"--drop {n} " for n in dropped) + " ".join(shown)), "```", "",
            f"from {len(runs)} result folder(s) of flatres {', '.join(versions)}.{keep_txt} Every number below is in "
            "a run's JSON file, and the command that produced each run is given with it. Errors are "
            "$e = \\operatorname{mean}_k \\lVert y(k\\tau) - y_{\\mathrm{ref}}(k\\tau) \\rVert$ in flat-output units; "
            "a learned model's entry is the mean ± standard deviation over its seeds.", ""]
    old = kept["summaries"] if kept else {}
    for stem, title, key in PARTS:
        blocks: dict[str, list[str]] = {}
        for (part, system), lines in old.items():
            if part == title:
                blocks[system] = lines + [""]
        given = [r for r in runs if stem in r["parts"]]
        for system in dict.fromkeys(r["parts"][stem]["system"] for r in given):
            these = [r for r in given if r["parts"][stem]["system"] == system]
            prev = blocks.get(system)
            if prev is not None and any(f"`{n}`" in prev[2] for n in kept_names if len(prev) > 2):
                blocks[system] = prev[:-1] + ["", "Not in this table: " + ", ".join(f"`{r['name']}`" for r in these)
                                              + " (their sections are below).", ""]
            else:
                blocks[system] = summary(these, stem, key)
        if blocks:
            out += [f"## {title}: summary", ""]
            for lines in blocks.values():
                out += lines
    out += ["## The runs", ""]
    new_sections = {r["name"]: r for r in runs}
    placed = set()
    for name, lines in (kept["sections"] if kept else []):
        if name in new_sections:
            continue
        out += lines + [""]
    for r in runs:
        if r["name"] in placed:
            continue
        placed.add(r["name"])
        for stem, title, _ in SECTIONS:
            if stem in r["parts"]:
                out += run_section(r, stem, title)
    return "\n".join(out).rstrip() + "\n"


def write(runs: list[dict], argv: list[str], docs: Path = DOCS, keep: bool = False,
          drop: Sequence[str] = ()) -> Path:
    """Copy the tables, figures and JSON files into ``docs/results/`` and write ``docs/results.md``; with ``keep``
    the previous page's other runs stay, but for those named in ``drop`` (module docstring).  Returns the page."""
    if drop and not keep:
        raise ResultsError("--drop takes runs off a page that --keep updates; without --keep the page holds only "
                           "the folders given")
    docs.mkdir(parents=True, exist_ok=True)
    md = docs / "results.md"
    kept = None
    if keep:
        if not md.is_file() or HEADER not in md.read_text(encoding="utf-8"):
            raise ResultsError(f"--keep: {md} is not a page this script wrote")
        kept = parse_page(md.read_text(encoding="utf-8"))
        given = {r["name"] for r in runs}
        on_page = list(dict.fromkeys(n for n, _ in kept["sections"] if n not in given))
        unknown = [n for n in drop if n not in on_page]
        if unknown:
            raise ResultsError(f"--drop {', '.join(unknown)}: not a kept run of the page; its kept runs are "
                               + (", ".join(on_page) or "none"))
        kept["sections"] = [(n, b) for n, b in kept["sections"] if n not in given and n not in drop]
        trimmed = {k: without_runs(v, drop) for k, v in kept["summaries"].items()}
        kept["summaries"] = {k: v for k, v in trimmed.items() if v is not None}
    staging = Path(tempfile.mkdtemp(prefix=".results-", dir=docs))
    staging.chmod(0o755)
    try:
        for name in dict.fromkeys(n for n, _ in (kept["sections"] if kept else [])):
            src = docs / "results" / name
            if src.is_dir():
                shutil.copytree(src, staging / name)
        for r in runs:
            dest = staging / r["name"]
            dest.mkdir()
            for f in sorted(r["dir"].glob("*.md")) + sorted(r["dir"].glob("*.png")) + sorted(r["dir"].glob("*.json")):
                shutil.copy2(f, dest / f.name)
        text = page(runs, argv, kept, list(dict.fromkeys(drop)))
        target = docs / "results"
        old = docs / f".results-old-{staging.name}"
        if target.exists():
            target.rename(old)
        staging.rename(target)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    tmp = md.with_name(md.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(md)
    return md


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", metavar="RUN_DIR", help="result folders of flatres reproduce (default: none)")
    ap.add_argument("--keep", action="store_true",
                    help="update the page: keep the runs on it whose folders are not given (module docstring)")
    ap.add_argument("--drop", action="append", default=[], metavar="NAME",
                    help="with --keep: take the run NAME off the page, with its files (repeatable)")
    ap.add_argument("--docs", default=str(DOCS), metavar="DIR",
                    help="the docs folder to write results.md and results/ into (default: this script's folder)")
    args = ap.parse_args(argv)
    try:
        runs = load_runs([Path(d) for d in args.runs])
    except ResultsError as e:
        print(f"make_results: error: {e}", file=sys.stderr)
        return 2
    try:
        md = write(runs, list(args.runs), Path(args.docs), keep=args.keep, drop=args.drop)
    except ResultsError as e:
        print(f"make_results: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {md} and {Path(args.docs) / 'results'}/ from {len(runs)} folder(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
