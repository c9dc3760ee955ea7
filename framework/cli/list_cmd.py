"""``flatres list``: the registered systems."""

from __future__ import annotations

import sys

from ..errors import EXIT_OK, EXIT_RUNTIME


def cmd_list(args) -> int:
    """``flatres list``: the registered systems (entry-point group ``flatres``) with m, r and configurations."""
    from ..plugins import registry

    reg = registry()
    if not reg:
        print("no systems registered (entry-point group 'flatres')")
        return EXIT_RUNTIME
    for name, sp in sorted(reg.items()):
        try:
            cfgs = sp.configs()
            s = sp.build(sp.config())
        except Exception as e:  # noqa: BLE001 - one broken system must not hide the others
            print(f"flatres: warning: system {name} cannot build its default configuration "
                  f"({type(e).__name__}: {' '.join(str(e).split())[:200]}); listed without its sizes", file=sys.stderr)
            print(f"{name:12s} (not buildable)")
            continue
        print(f"{name:12s} m={s.m} r={s.r}  configs: {', '.join(sorted(cfgs))} (default: {sp.default_config})")
        import textwrap

        for line in textwrap.wrap(sp.description, 88 - 13) or [""]:   # an 88-column terminal (and the docs)
            print(f"{'':12s} {line}")
    return EXIT_OK


def add_parser(sub, common) -> None:
    """The ``list`` subcommand's options."""
    sub.add_parser("list", help="list registered systems", parents=[common],
                   description="List the registered systems (entry-point group flatres) with m, r and their "
                               "configurations.").set_defaults(fn=cmd_list)
