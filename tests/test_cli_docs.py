"""``docs/cli.md`` cannot drift from ``--help``: its synopsis and option reference are generated from the parser
(``docs/gen_cli.py``), every option has help text that shows its default, and the hand-written prose names only
options that exist."""

import argparse
import importlib.util
import re

from flatres.cli import build_parser, main

from .docs_blocks import ROOT

PAGE = ROOT / "docs" / "cli.md"


def _gen_cli():
    spec = importlib.util.spec_from_file_location("gen_cli", ROOT / "docs" / "gen_cli.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_cli_page_equals_the_generated_text():
    gen = _gen_cli()
    text = PAGE.read_text(encoding="utf-8")
    assert gen.render(text, gen.sections()) == text, "docs/cli.md is stale: run python docs/gen_cli.py"
    assert gen.main(["--check"]) == 0


def test_the_generator_notices_a_changed_option():
    """A help text or an option that changes shows up in the generated text (the check above can fail)."""
    gen = _gen_cli()
    parser = build_parser()
    before = gen.sections(parser)["options"]
    train = dict(gen.commands(parser))["train"]
    train.add_argument("--brand-new", type=int, default=7, help="a new option (default: %(default)s)")
    after = gen.sections(parser)
    assert "`--brand-new BRAND_NEW` | a new option (default: 7) |" in after["options"]
    assert "[--brand-new BRAND_NEW]" in after["synopsis"] and after["options"] != before


def test_every_option_has_help_showing_its_default():
    gen = _gen_cli()
    missing = []
    for name, p in gen.commands(build_parser()):
        for a in p._actions:
            if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            label = f"flatres {name} {a.option_strings[-1] if a.option_strings else a.dest}"
            if not a.help:
                missing.append(f"{label}: no help")
            elif a.option_strings and a.nargs != 0 and not a.required and "default" not in a.help:
                missing.append(f"{label}: the help does not say the default")
    assert not missing, missing


def _prose(text: str) -> str:
    return re.sub(r"<!-- gen_cli: (\w+) -->.*?<!-- /gen_cli: \1 -->", "", text, flags=re.S)


def test_the_prose_names_only_real_options():
    gen = _gen_cli()
    known = {"--help"}
    for _, p in gen.commands(build_parser()):
        known |= {s for a in p._actions for s in a.option_strings}
    prose = _prose(PAGE.read_text(encoding="utf-8"))
    named = set(re.findall(r"(?<![\w-])--[a-z][a-z-]*", prose))
    # the page also describes the benchmark scripts; their options are theirs
    scripts = {o for f in (ROOT / "benchmarks").glob("*.py")
               for o in re.findall(r"add_argument\(\s*\"(--[a-z][a-z-]*)\"", f.read_text(encoding="utf-8"))}
    assert named - known - scripts == set(), sorted(named - known - scripts)
    # and the prose describes every option at least once (the generated reference is not the only mention)
    assert {o for o in known - named if o.startswith("--")} - {"--help"} == set()


def test_the_prose_names_every_choice():
    """Each value an option accepts (``--part``'s parts, ``--smoothing``'s methods, …) is described by the prose."""
    gen = _gen_cli()
    prose = _prose(PAGE.read_text(encoding="utf-8"))
    def named(value) -> bool:
        return re.search(rf"(?<![\w-]){re.escape(str(value))}(?![\w-])", prose) is not None

    missing = {f"{a.option_strings[-1]} {c}" for _, p in gen.commands(build_parser()) for a in p._actions
               if a.option_strings and a.choices for c in a.choices if not named(c)}
    assert not missing, sorted(missing)


def test_documented_list_output_is_what_list_prints(capsys):
    assert main(["list"]) == 0
    printed = capsys.readouterr().out.splitlines()
    text = PAGE.read_text(encoding="utf-8")
    block = text.split("## `flatres list`", 1)[1].split("```text\n", 1)[1].split("```", 1)[0].splitlines()
    assert block and all(line in printed for line in block), (block, printed)
