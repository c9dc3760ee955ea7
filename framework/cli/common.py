"""What every command shares: argument types, the one-line parser, the configuration of a command, the output folder."""

from __future__ import annotations

import argparse
import math
import re
import shlex
import sys
from pathlib import Path

from ..budget import MEMORY_BUDGET_GB
from ..config import _parse_value
from ..errors import UsageError


# --------------------------------------------------------------------------- argument types
def _count(minimum: int):
    def parse(text: str) -> int:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}") from None
        if not math.isfinite(v) or v != int(v) or v < minimum or "_" in text:  # float() reads 1_0 as 10
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}")
        return int(v)

    parse.__name__ = f"count>={minimum}"
    return parse


def _seed(text: str) -> int:
    """A seed: a whole number 0 … :data:`flatres.config.MAX_SEED` (what numpy's and torch's seeding take)."""
    from ..config import MAX_SEED

    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v) or v != int(v) or not 0 <= int(v) <= MAX_SEED or "_" in text:
        raise argparse.ArgumentTypeError(f"expected a seed, a whole number 0 … {MAX_SEED} (2**32 - 1, what numpy "
                                         f"and torch take), got {text!r}")
    return int(v)


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0) or "_" in text:  # float() reads 1_0 as 10
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return v


def _near(word: str, choices, cutoff: float = 0.6) -> str | None:
    """The choice closest to a mistyped ``word``, or ``None``."""
    import difflib

    hit = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1, cutoff=cutoff)
    return hit[0] if hit else None


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (a :class:`~flatres.errors.UsageError`, exit code 2) that name the command
    and the option, suggest the nearest command, choice or option for a typo, and keep the epilog's layout."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)   # the epilog's examples
        if kwargs.get("description"):                                                # and a wrapped description
            import shutil
            import textwrap

            width = min(shutil.get_terminal_size().columns, 100) - 2
            kwargs["description"] = textwrap.fill(kwargs["description"], width)
        super().__init__(*args, **kwargs)

    @property
    def command(self) -> str:
        """The command's words after ``flatres`` (``"reproduce"``, ``"config show"``; ``""`` for the top level)."""
        return self.prog.split(" ", 1)[1] if " " in self.prog else ""

    def _check_value(self, action, value):  # argparse API: a value outside an option's choices
        if action.choices is None or value in action.choices:
            return
        choices = [str(c) for c in action.choices]
        near = _near(value, choices)
        hint = f"; did you mean {near}?" if near else ""
        if isinstance(action, argparse._SubParsersAction):
            raise argparse.ArgumentError(None, f"unknown command {value!r}{hint} (commands: {', '.join(choices)})")
        raise argparse.ArgumentError(action, f"invalid choice: {value!r}{hint} (choose from {', '.join(choices)})")

    def _subcommands(self):
        return next((a for a in self._actions if isinstance(a, argparse._SubParsersAction)), None)

    def error(self, message: str):  # noqa: D401 - argparse API
        message = re.sub(r"^argument ([^:]+): ", lambda m: m[1].split("/")[-1] + ": ", message)
        m = re.match(r"the following arguments are required: (.*)", message)
        if m:
            names = m[1].split(", ")
            sub = self._subcommands()
            if sub is not None and sub.metavar in names:
                message = f"no command given; choose one of {', '.join(sub.choices)}"
            else:
                message = f"missing {', '.join(names)}"
        where = self.command
        if where:
            message = f"{where} {message}" if message.startswith(("--", "takes ")) else f"{where}: {message}"
        raise UsageError(f"{message} (see {self.prog} --help)")

    def parse_args(self, args=None, namespace=None):
        """As argparse's, but an unknown option is refused by the command it was given to, naming the nearest
        option of that command, or the commands that do take it."""
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            leaf = self._leaf(ns)
            leaf.error(leaf._unknown(extras, self))
        return ns

    def _leaf(self, ns) -> _Parser:
        sub = self._subcommands()
        if sub is None or getattr(ns, sub.dest, None) not in sub.choices:
            return self
        return sub.choices[getattr(ns, sub.dest)]._leaf(ns)

    def _options(self) -> list[str]:
        return [s for a in self._actions for s in a.option_strings if s.startswith("--")]

    def _unknown(self, extras: list[str], top: _Parser) -> str:
        opt = next((e.split("=", 1)[0] for e in extras if e.startswith("-")), None)
        if opt is None:
            return f"unexpected argument {extras[0]!r}"
        others = [name for name, p in _all_commands(top) if opt in p._options()]
        if others:
            return (f"takes no {opt}; it is an option of {', '.join(others)}")
        near = _near(opt, self._options(), cutoff=0.75)
        return f"unknown option {opt}" + (f"; did you mean {near}?" if near else "")


def _all_commands(parser: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser]]:
    """``(name, parser)`` of every (nested) command of ``parser``."""
    out = []
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                nested = _all_commands(sub)
                out += [(f"{name} {n}", p) for n, p in nested] if nested else [(name, sub)]
    return out


# --------------------------------------------------------------------------- configuration
def _system_and_config(name: str, config: str | None, overrides: argparse.Namespace):
    """The plugin and the resolved configuration of a command: ``--config`` or ``--config-file``, then the
    shorthand options (aliases of dotted keys), then every ``--set KEY=VALUE``, validated together."""
    from ..plugins import get_system
    from ..resolve import resolve_config

    try:
        plugin = get_system(name)
    except KeyError as e:
        raise UsageError(e.args[0] if e.args else str(e)) from None
    sets: dict = {}
    for opt, key in (("n_trajectories", "data.n_trajectories"), ("epochs", "train.epochs"),
                     ("targets", "train.targets"), ("loss", "train.loss")):
        if getattr(overrides, opt, None) is not None:
            sets[key] = getattr(overrides, opt)
    if getattr(overrides, "urdf", None) is not None:
        path = Path(overrides.urdf)
        if not path.is_file():
            raise UsageError(f"--urdf {overrides.urdf}: no such file")
        sets["params.urdf"] = str(path.resolve())
    for item in getattr(overrides, "set", None) or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UsageError(f"--set expects KEY=VALUE with a dotted KEY (for example train.lr=1e-3), got {item!r}")
        if key in sets and key not in _ALIASED:
            raise UsageError(f"--set gives {key} twice")
        sets[key] = _parse_value(value)
    base = resolve_config(plugin, config, config_file=getattr(overrides, "config_file", None))
    if "params.urdf" in sets and "urdf" not in base.params:
        raise UsageError(f"system {name} takes no URDF (--urdf is for systems built from one)")
    if getattr(overrides, "duration", None) is not None and getattr(overrides, "cmd", None) != "plan":
        for i in range(len(base.references)):
            sets.setdefault(f"references.{i}.duration", overrides.duration)
    cfg = base
    if sets:
        from ..resolve import _apply, validate_params

        cfg = validate_params(plugin, _apply(base, sets))
    from ..budget import estimate_network, require_budget

    require_budget(f"the network of train.hidden = {cfg.train.hidden}", estimate_network(plugin.build(cfg), cfg),
                   overrides, "use narrower or fewer layers")
    return plugin, cfg


#: keys that a shorthand option sets and a --set may replace
_ALIASED = {"data.n_trajectories", "train.epochs", "train.targets", "train.loss", "params.urdf"}



def _prepare_out(path: str, what: str = "--out") -> Path:
    from ..files import check_writable_dir

    try:
        return check_writable_dir(Path(path))
    except UsageError as e:
        raise UsageError(str(e).replace("--out", what, 1)) from None



def _check_steps(cfg, part: str, where: str = "") -> None:
    """Refuse a reference whose duration is not a whole number of the open loop's (and, for the closed-loop part,
    the control period's) steps; ``where`` starts the message (a sweep names its setting)."""
    steps = {"open_loop.dt": cfg.open_loop.dt}
    if part in ("closed-loop", "all", "baselines", "controller-gap", "adaptation"):
        steps["closed_loop.dt"] = cfg.closed_loop.dt
    for rc in cfg.references:
        T = rc.duration if rc.duration is not None else rc.period
        for key, dt in steps.items():
            if abs(round(T / dt) * dt - T) > 1e-9 * max(1.0, T) or round(T / dt) < 1:
                raise UsageError(f"{where}reference {rc.name}: duration {T:g} s is not a whole number of steps of "
                                 f"{key} = {dt:g} s; choose a --duration that is")


#: result families a part writes (``NAME.json``, ``NAME.md``, ``NAME.png``)
PART_FILES = {"open-loop": ["open_loop"], "closed-loop": ["closed_loop"], "all": ["open_loop", "closed_loop"],
              "planning": ["planning"], "curves": ["curves"], "baselines": ["baselines"],
              "controller-gap": ["controller_gap"], "adaptation": ["adaptation"]}



# --------------------------------------------------------------------------- parser
#: the argument groups of ``--help``, in the order they are shown
GROUPS = ("configuration", "data", "training", "evaluation", "planning", "checking", "model", "execution", "output")

#: the default of ``flatres reproduce --seeds`` (a run of minutes; the paper's protocol is ``--seeds 30``)
DEFAULT_SEEDS = 3


def group(p: argparse.ArgumentParser, title: str):
    """The argument group ``title`` of ``p`` (created on first use), so that ``--help`` lists options by purpose."""
    for g in p._action_groups:
        if g.title == title:
            return g
    return p.add_argument_group(title)


def add_system(p: argparse.ArgumentParser) -> None:
    """The positional ``SYSTEM`` of a command."""
    p.add_argument("system", metavar="SYSTEM", help="a registered system, as `flatres list` prints them")


def add_configuration(p: argparse.ArgumentParser) -> None:
    """The options that choose the configuration and change single settings: every command but ``list``."""
    g = group(p, "configuration")
    g.add_argument("--config", default=None, metavar="NAME",
                   help="named configuration (default: the system's default, see `flatres list`)")
    g.add_argument("--config-file", default=None, metavar="FILE",
                   help="a whole configuration from a TOML (or JSON) file, e.g. the output of `flatres config show` "
                        "(default: none; not together with --config)")
    g.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="replace one setting by its dotted key, e.g. --set train.lr=1e-3 (repeatable; VALUE is JSON or "
                        "a string; applied after the other options; default: none)")
    g.add_argument("--urdf", default=None, metavar="FILE",
                   help="robot description for systems built from a URDF (manipulator) (default: the "
                        "configuration's params.urdf)")


def add_data_overrides(p: argparse.ArgumentParser) -> None:
    """The shorthand of ``data.n_trajectories``: the commands that sample training data."""
    group(p, "data").add_argument("--n-trajectories", type=_count(1), default=None, metavar="N",
                                  help="number of sampled data trajectories, data.n_trajectories (default: the "
                                       "configuration's)")


def add_training_overrides(p: argparse.ArgumentParser) -> None:
    """The shorthands of ``train.epochs``, ``train.targets`` and ``train.loss``: the commands that train."""
    g = group(p, "training")
    g.add_argument("--epochs", type=_count(1), default=None, metavar="N",
                   help="training epochs, train.epochs (default: the configuration's)")
    g.add_argument("--targets", choices=["euler", "rk4"], default=None,
                   help="residual targets, train.targets: the paper's Euler finite difference or the RK4 one "
                        "(default: the configuration's)")
    g.add_argument("--loss", choices=["normalised", "raw"], default=None,
                   help="training loss scale, train.loss: per-output normalised, or raw as the published code "
                        "(default: the configuration's)")


def add_duration(p: argparse.ArgumentParser) -> None:
    """``--duration S``: the commands that evaluate the configuration's references."""
    group(p, "evaluation").add_argument(
        "--duration", type=_positive_float, default=None, metavar="S",
        help="evaluate only the first S seconds of every reference (default: one period of each)")


def add_memory_budget(p: argparse.ArgumentParser) -> None:
    """``--memory-budget GB``: the commands whose allocations are estimated before they start."""
    group(p, "execution").add_argument(
        "--memory-budget", type=_positive_float, default=MEMORY_BUDGET_GB, metavar="GB",
        help="refuse a run whose data or evaluations would need more memory than this (default: %(default)s GiB)")


def _add_overrides(p: argparse.ArgumentParser, duration: bool = True) -> None:
    """Every configuration option and override (configuration, data, training, ``--duration``, the memory budget):
    what ``reproduce`` and ``sweep`` take."""
    add_configuration(p)
    add_data_overrides(p)
    add_training_overrides(p)
    if duration:
        add_duration(p)
    add_memory_budget(p)


def examples(*lines: str) -> str:
    """An epilog of examples for ``--help``: one command a line, ``#`` comments aligned."""
    return "examples:\n" + "\n".join(f"  {ln}" for ln in lines)


#: the argument list of this run, for the command recorded in results (``main`` sets it)
argv_for_record: list[str] | None = None


def command_line() -> str:
    """The command of this run as one shell-quoted line, for the results it writes."""
    return "flatres " + " ".join(shlex.quote(a) for a in (argv_for_record or sys.argv[1:]))
