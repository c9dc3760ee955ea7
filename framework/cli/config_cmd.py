"""``flatres config show``: a resolved configuration as TOML."""

from __future__ import annotations

from ..errors import EXIT_OK
from .common import _Parser, _system_and_config, add_configuration, add_system, examples


def cmd_config(args) -> int:
    """``flatres config show``: the resolved configuration (named or from a file, with overrides) as TOML."""
    from ..config import config_to_toml

    _, cfg = _system_and_config(args.system, args.config, args)
    print(config_to_toml(cfg), end="")
    return EXIT_OK


def add_parser(sub, common) -> None:
    """The ``config`` subcommand's options."""
    p = sub.add_parser("config", help="show a resolved configuration", parents=[common],
                       description="Show a resolved configuration.")
    csub = p.add_subparsers(dest="config_cmd", required=True, parser_class=_Parser, metavar="COMMAND")
    q = csub.add_parser("show", help="print the resolved configuration as TOML (reusable with --config-file)",
                        parents=[common],
                        description="Print the configuration a command with the same options would use, as TOML "
                                    "(reusable with --config-file).",
                        epilog=examples(
                            "flatres config show quad2d --config paper-text --set train.lr=1e-3 > pt.toml",
                            "flatres reproduce quad2d --config-file pt.toml --part open-loop --out results/pt"))
    add_system(q)
    add_configuration(q)
    q.set_defaults(fn=cmd_config)
