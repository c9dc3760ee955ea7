"""Command line: ``flatres list | config | check | train | plan | reproduce | sweep | export``.

Every argument is validated before any work starts (counts, the output folder, the size of
what a run would allocate); errors are one line, ``flatres: error: …``, with the exit codes of
:mod:`flatres.errors`: 0 ok, 1 runtime failure, 2 usage, 3 model or reference check failed,
4 non-finite results.  ``--debug`` shows the traceback.

One module per command (``flatres.cli.train`` …), each with ``cmd_NAME(args)`` and ``add_parser``;
:mod:`flatres.cli.common` holds what they share.
"""

from __future__ import annotations

import argparse
import sys
import traceback
import warnings

from ..errors import EXIT_NONFINITE, EXIT_RUNTIME, EXIT_USAGE, FlatresError
from . import check, common, config_cmd, export, list_cmd, plan, reproduce, sweep, train
from .common import _add_overrides, _Parser

__all__ = ["main", "build_parser", "_add_overrides"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``flatres`` command."""
    common_opts = argparse.ArgumentParser(add_help=False)
    common_opts.add_argument("--debug", action="store_true", help="show the traceback of an error")
    ap = _Parser(prog="flatres", description="Learn flatness-preserving residual dynamics for pure-feedback "
                 "systems, and plan and control with the learned model.", parents=[common_opts],
                 epilog=common.examples(
                     "flatres list                                # the registered systems",
                     "flatres check quad2d                        # Assumptions 2 and 3 on its region",
                     "flatres reproduce quad2d --part open-loop --out results/quick",
                     "flatres COMMAND --help                      # the options of one command"))
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=_Parser, metavar="COMMAND")
    for mod in (list_cmd, config_cmd, check, train, plan, reproduce, sweep, export):
        mod.add_parser(sub, common_opts)
    for _, p in common._all_commands(ap):          # --help lists the groups in one order for every command
        rank = {t: i for i, t in enumerate(common.GROUPS)}
        p._action_groups.sort(key=lambda g: rank.get(g.title, -1))
    return ap


def _warning_line(message, category, filename, lineno, file=None, line=None):
    print(f"flatres: warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``flatres`` command; returns the exit code (module docstring)."""
    common.argv_for_record = argv
    raw = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in raw
    old_show = warnings.showwarning
    warnings.showwarning = _warning_line
    try:
        try:
            args = build_parser().parse_args(raw)
        except SystemExit as e:  # --help, or argparse's own exit
            return int(e.code or 0)
        from ..progress import command

        what = " ".join(x for x in (args.cmd, getattr(args, "config_cmd", None), getattr(args, "system", None)) if x)
        with command(what, quiet=getattr(args, "quiet", False)):   # a line at least every few seconds
            return args.fn(args)
    except KeyboardInterrupt:
        print("flatres: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - every error becomes one line and an exit code
        if debug:
            traceback.print_exc()
        code, msg = _classify(e)
        print(f"flatres: error: {msg}", file=sys.stderr)
        return code
    finally:
        warnings.showwarning = old_show


def _classify(e: BaseException) -> tuple[int, str]:
    from pydantic import ValidationError

    if isinstance(e, FlatresError):
        return e.exit_code, str(e)
    if isinstance(e, ValidationError):
        first = e.errors()[0]
        loc = ".".join(str(x) for x in first["loc"])
        return EXIT_USAGE, f"invalid configuration: {loc}: {first['msg']}" + (
            f" (and {e.error_count() - 1} more)" if e.error_count() > 1 else "")
    if isinstance(e, FloatingPointError):
        return EXIT_NONFINITE, str(e)
    if isinstance(e, KeyError):
        return EXIT_USAGE, e.args[0] if e.args else str(e)
    if isinstance(e, (ValueError, FileNotFoundError)):
        return EXIT_USAGE, str(e)
    return EXIT_RUNTIME, f"unexpected {type(e).__name__}: {e} (run with --debug for the traceback)"


if __name__ == "__main__":
    sys.exit(main())
