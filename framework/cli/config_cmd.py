"""``flatres config show``: a resolved configuration as TOML."""

from __future__ import annotations

from ..errors import EXIT_OK
from .common import _add_overrides, _Parser, _system_and_config


def cmd_config(args) -> int:
    """``flatres config show``: the resolved configuration (named or from a file, with overrides) as TOML."""
    from ..config import config_to_toml

    _, cfg = _system_and_config(args.system, args.config, args)
    print(config_to_toml(cfg), end="")
    return EXIT_OK


def add_parser(sub, common) -> None:
    """The ``config`` subcommand's options."""
    p = sub.add_parser("config", help="show a resolved configuration", parents=[common])
    csub = p.add_subparsers(dest="config_cmd", required=True, parser_class=_Parser)
    q = csub.add_parser("show", help="print the resolved configuration as TOML (reusable with --config-file)",
                        parents=[common])
    q.add_argument("system", help="a registered system, as `flatres list` prints them")
    _add_overrides(q)
    q.set_defaults(fn=cmd_config)
