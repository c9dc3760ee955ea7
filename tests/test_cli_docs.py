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


# --------------------------------------------------------------------------- --help and the parser's errors
def _error(capsys, argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_each_command_takes_only_the_options_it_uses(capsys):
    """``check``, ``config show``, ``export`` and ``plan`` refuse the training shorthands instead of ignoring them,
    naming the commands that take them; every command but ``list`` takes the configuration options."""
    err = _error(capsys, ["check", "quad2d", "--epochs", "3", "--loss", "raw"])
    assert err.startswith("flatres: error: check takes no --epochs; it is an option of train, reproduce, sweep"), err
    for argv in (["config", "show", "quad2d", "--n-trajectories", "5"],
                 ["export", "quad2d", "--checkpoint", "m.pt", "--out", "d", "--targets", "rk4"],
                 ["plan", "quad2d", "--from", "px=0", "--to", "px=1", "--duration", "3", "--out", "d", "--loss", "raw"],
                 ["train", "quad2d", "--duration", "2"]):
        assert "takes no --" in _error(capsys, argv), argv
    gen = _gen_cli()
    for name, p in gen.commands(build_parser()):
        dests = {a.dest for a in p._actions}
        assert (name == "list") != ({"config", "config_file", "set", "urdf"} <= dests), name


def test_typos_get_the_nearest_command_option_or_choice(capsys):
    assert "unknown command 'reproduc'; did you mean reproduce?" in _error(capsys, ["reproduc", "quad2d"])
    assert "check: unknown option --pionts; did you mean --points?" in _error(capsys, ["check", "quad2d", "--pionts"])
    err = _error(capsys, ["reproduce", "quad2d", "--part", "open-lop", "--out", "d"])
    assert "reproduce --part: invalid choice: 'open-lop'; did you mean open-loop?" in err


def test_parser_errors_have_one_prefix_and_no_internal_names(capsys):
    for argv in ([], ["reproduce", "quad2d", "--seeds", "x", "--part", "all", "--out", "d"], ["reproduce", "quad2d"],
                 ["config"], ["nosuch"], ["check"]):
        err = _error(capsys, argv)
        assert err.count("flatres") == 2 and err.startswith("flatres: error: ") and "error: flatres" not in err, err
        assert "argument " not in err and " cmd" not in err and "config_cmd" not in err, err
        assert err.endswith("--help)"), err
    assert "reproduce --seeds: expected a whole number >= 1, got 'x'" in _error(
        capsys, ["reproduce", "quad2d", "--seeds", "x", "--part", "all", "--out", "d"])
    assert "reproduce: missing --part, --out" in _error(capsys, ["reproduce", "quad2d"])
    assert "no command given; choose one of list, config" in _error(capsys, [])


def test_help_groups_the_options_gives_metavars_and_examples_that_parse():
    """Every option of every command sits in a named group, every option with a value names it by a metavar (or
    its choices), and the examples of each command's epilog are commands its parser accepts."""
    import shlex

    from flatres.cli.common import GROUPS

    gen = _gen_cli()
    parser = build_parser()
    for name, p in gen.commands(parser):
        for title, acts in gen.groups(p):
            assert title in GROUPS or title == "arguments" or (title == "other" and not acts), (name, title)
        for a in gen._options(p):
            if a.option_strings and a.nargs != 0:
                assert a.metavar is not None or a.choices is not None, f"flatres {name} {a.option_strings[-1]}"
        if name == "list":
            continue
        assert p.epilog and p.epilog.startswith("examples:"), name
        text = p.epilog.split("\n", 1)[1].replace("\\\n", " ")
        for line in text.splitlines():
            words = shlex.split(line, comments=True)
            words = words[:next((i for i, w in enumerate(words) if w in (">", "|")), len(words))]   # redirections
            assert words[0] == "flatres", line
            parser.parse_args(words[1:])
    assert "--seeds 30" in dict(gen.commands(parser))["reproduce"].format_help()
    assert "default: 3" in " ".join(dict(gen.commands(parser))["reproduce"].format_help().split())
