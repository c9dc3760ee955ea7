"""Write the generated sections of ``docs/cli.md`` from the argument parser, so the page cannot drift from ``--help``.

    .venv/bin/python docs/gen_cli.py            # rewrite the marked sections of docs/cli.md
    .venv/bin/python docs/gen_cli.py --check    # exit 1 (and say where) if docs/cli.md is not what it would write

The sections sit between ``<!-- gen_cli: NAME -->`` and ``<!-- /gen_cli: NAME -->`` lines; everything else on the
page is hand-written.  ``synopsis`` is one usage line per command, ``options`` one table per command with every
option's argument and its help text as ``flatres COMMAND --help`` prints it (``%(default)s`` expanded), under
the headings of its argument groups (configuration, data, training, evaluation, execution, output, …).  The
configuration options, which every command but ``list`` takes, are listed once.  Nothing here depends on the
machine: a default that does (``--jobs``) is stated in words by its help text.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

PAGE = Path(__file__).resolve().parent / "cli.md"
WIDTH = 88


def commands(parser: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser]]:
    """``(name, parser)`` of every command, nested ones (``config show``) by their full name, in parser order."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                nested = commands(sub)
                out += [(f"{name} {n}", p) for n, p in nested] if nested else [(name, sub)]
    return out


def command_help(parser: argparse.ArgumentParser) -> dict[str, str]:
    """The one-line help of every command (what ``flatres --help`` lists), by full name."""
    out = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:
                out[choice.dest] = choice.help or ""
            for name, sub in action.choices.items():
                out.update({f"{name} {k}": v for k, v in command_help(sub).items()})
    return out


def _options(p: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in p._actions if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))]


#: the argument group every command but ``list`` takes, listed once on the page
SHARED = "configuration"


def shared_dests(parser: argparse.ArgumentParser | None = None) -> list[str]:
    """The options of the configuration group (``flatres.cli.common.add_configuration``), in their order."""
    from flatres.cli.common import add_configuration

    p = argparse.ArgumentParser(add_help=False)
    add_configuration(p)
    return [a.dest for a in p._actions]


def groups(p: argparse.ArgumentParser) -> list[tuple[str, list[argparse.Action]]]:
    """The argument groups of a command in ``--help`` order, with their options (help and ``--debug`` left out;
    options outside a named group under ``other``)."""
    out = []
    for g in p._action_groups:
        acts = [a for a in g._group_actions if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))
                and a.dest != "debug"]
        if acts:
            title = g.title if g.title not in ("options", "optional arguments") else "other"
            out.append(("arguments" if title == "positional arguments" else title, acts))
    return out


def _has_shared(p: argparse.ArgumentParser) -> bool:
    return set(shared_dests()) <= {a.dest for a in _options(p)}


def _is_flag(a: argparse.Action) -> bool:
    return a.nargs == 0


def _value(a: argparse.Action) -> str:
    if _is_flag(a):
        return ""
    if a.metavar is not None:
        return str(a.metavar)
    if a.choices is not None:
        return "{" + ",".join(map(str, a.choices)) + "}"
    return a.dest.upper()


def _usage_item(a: argparse.Action) -> str:
    if not a.option_strings:
        return _value(a)
    text = a.option_strings[-1] + (f" {_value(a)}" if _value(a) else "")
    if isinstance(a, argparse._AppendAction):
        text += " ..."
    return text if a.required else f"[{text}]"


def help_text(a: argparse.Action, prog: str = "flatres") -> str:
    """The help of an option as argparse prints it (``HelpFormatter._expand_help``), on one line."""
    if not a.help:
        return ""
    params = dict(vars(a), prog=prog)
    for name in list(params):
        if params[name] is argparse.SUPPRESS:
            del params[name]
        elif hasattr(params[name], "__name__"):
            params[name] = params[name].__name__
    if params.get("choices") is not None:
        params["choices"] = ", ".join(map(str, params["choices"]))
    return " ".join((a.help % params).split())


def _wrap(words: list[str], first: str, indent: int) -> list[str]:
    lines, cur = [], first
    for w in words:
        if len(cur) + 1 + len(w) > WIDTH and cur.strip():
            lines.append(cur)
            cur = " " * indent + w
        else:
            cur = f"{cur} {w}" if cur else w
    lines.append(cur)
    return lines


def synopsis(parser: argparse.ArgumentParser) -> str:
    """One usage line per command, wrapped at ``WIDTH``; the configuration options appear as ``[configuration]``."""
    shared = set(shared_dests())
    out = ["```text"]
    for name, p in commands(parser):
        opts = [a for a in _options(p) if a.dest != "debug"]
        has_shared = _has_shared(p)
        items = [_usage_item(a) for a in opts if a.option_strings and not (has_shared and a.dest in shared)]
        if has_shared:
            items.append("[configuration]")
        items += [_usage_item(a) for a in opts if not a.option_strings]
        head = f"flatres {name}"
        out += _wrap(items, head, len(head) + 1)
    p0 = dict(commands(parser))["check"]
    items = [_usage_item(a) for a in _options(p0) if a.dest in shared]
    out += _wrap(items, "configuration:", len("configuration: "))
    out.append("every command: [--debug] [--help]")
    out.append("```")
    return "\n".join(out)


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _table(actions: list[argparse.Action]) -> list[str]:
    rows = ["| option | help |", "|---|---|"]
    for a in actions:
        name = a.dest.upper() if not a.option_strings else ", ".join(a.option_strings)
        value = _value(a) if a.option_strings else ""
        opt = f"`{name} {value}`" if value else f"`{name}`"
        notes = []
        if a.required and a.option_strings:
            notes.append("required")
        if isinstance(a, argparse._AppendAction) and "repeatable" not in (a.help or ""):
            notes.append("repeatable")
        if _is_flag(a):
            notes.append("a flag, off by default")
        cell = help_text(a) + (f" ({'; '.join(notes)})" if notes else "")
        rows.append(f"| {opt} | {_cell(cell)} |")
    return rows


def options(parser: argparse.ArgumentParser) -> str:
    """A table per command and argument group of its options, with their help text; the configuration options,
    which every command but ``list`` shares, in one table first."""
    cmds = commands(parser)
    helps = command_help(parser)
    users = [n for n, p in cmds if _has_shared(p)]
    out = ["### The configuration options", "",
           "`" + "`, `".join(users) + "` take these:", ""]
    p0 = dict(cmds)["check"]
    out += _table(dict(groups(p0))[SHARED])
    out += ["", "Every command also takes `--debug` (show the traceback of an error) and `-h`, `--help`.", ""]
    for name, p in cmds:
        out += [f"### Options of `flatres {name}`", ""]
        if helps.get(name):
            out += [helps[name][0].upper() + helps[name][1:] + ".", ""]
        own = [(title, acts) for title, acts in groups(p) if not (title == SHARED and _has_shared(p)
                                                                 and {a.dest for a in acts} == set(shared_dests()))]
        if not own:
            out += ["No options besides `--debug`."]
        for title, acts in own:
            if title == SHARED and _has_shared(p):
                acts = [a for a in acts if a.dest not in shared_dests()]
            out += [f"*{title}*", ""] + _table(acts) + [""]
        if _has_shared(p):
            out += ["and [the configuration options](#the-configuration-options).", ""]
        out.append("")
    return "\n".join(out).rstrip()


def sections(parser: argparse.ArgumentParser | None = None) -> dict[str, str]:
    """The generated text of every marked section, by name."""
    if parser is None:
        from flatres.cli import build_parser

        parser = build_parser()
    return {"synopsis": synopsis(parser), "options": options(parser)}


_MARK = re.compile(r"(^<!-- gen_cli: (?P<name>\w+) -->\n)(?P<body>.*?)(^<!-- /gen_cli: (?P=name) -->$)", re.S | re.M)


def render(text: str, generated: dict[str, str]) -> str:
    """``text`` with the body of each marked section replaced; a section named in ``generated`` but missing from
    the page, or marked on the page but unknown, is an error."""
    found = {m["name"] for m in _MARK.finditer(text)}
    if found != set(generated):
        raise SystemExit(f"{PAGE}: marked sections {sorted(found)}, expected {sorted(generated)}")
    return _MARK.sub(lambda m: m.group(1) + generated[m["name"]] + "\n" + m.group(4), text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true",
                    help="do not write; exit 1 if the page differs from the generated text (default: write)")
    ap.add_argument("--page", default=str(PAGE), help="the page to rewrite (default: docs/cli.md)")
    args = ap.parse_args(argv)
    page = Path(args.page)
    text = page.read_text(encoding="utf-8")
    new = render(text, sections())
    if args.check:
        if new != text:
            print(f"{page} differs from the parser's help; run python docs/gen_cli.py", file=sys.stderr)
            return 1
        return 0
    if new != text:
        tmp = page.with_name(page.name + ".tmp")
        tmp.write_text(new, encoding="utf-8")
        tmp.replace(page)
        print(f"wrote {page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
