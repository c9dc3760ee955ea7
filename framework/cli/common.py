"""What every command shares: argument types, the one-line parser, the configuration of a command, the output folder."""

from __future__ import annotations

import argparse
import math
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


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        raise UsageError(f"{self.prog}: {message}")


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
    if part in ("closed-loop", "all", "baselines"):
        steps["closed_loop.dt"] = cfg.closed_loop.dt
    for rc in cfg.references:
        T = rc.duration if rc.duration is not None else rc.period
        for key, dt in steps.items():
            if abs(round(T / dt) * dt - T) > 1e-9 * max(1.0, T) or round(T / dt) < 1:
                raise UsageError(f"{where}reference {rc.name}: duration {T:g} s is not a whole number of steps of "
                                 f"{key} = {dt:g} s; choose a --duration that is")


#: result families a part writes (``NAME.json``, ``NAME.md``, ``NAME.png``)
PART_FILES = {"open-loop": ["open_loop"], "closed-loop": ["closed_loop"], "all": ["open_loop", "closed_loop"],
              "planning": ["planning"], "curves": ["curves"], "baselines": ["baselines"]}



# --------------------------------------------------------------------------- parser
def _add_overrides(p: argparse.ArgumentParser, duration: bool = True) -> None:
    p.add_argument("--config", default=None, help="named configuration (default: the system's default)")
    p.add_argument("--config-file", default=None, metavar="FILE",
                   help="a whole configuration from a TOML (or JSON) file, e.g. the output of `flatres config show` "
                        "(default: none; not together with --config)")
    p.add_argument("--n-trajectories", type=_count(1), default=None,
                   help="override the number of data trajectories (default: the configuration's)")
    p.add_argument("--epochs", type=_count(1), default=None,
                   help="override the number of training epochs (default: the configuration's)")
    p.add_argument("--targets", choices=["euler", "rk4"], default=None,
                   help="residual targets: the paper's Euler finite difference or the RK4 one (default: the "
                        "configuration's)")
    p.add_argument("--urdf", default=None, help="robot description for systems built from a URDF (manipulator) "
                                                "(default: the configuration's params.urdf)")
    if duration:
        p.add_argument("--duration", type=_positive_float, default=None,
                       help="evaluate only the first S seconds of every reference (default: one period)")
    p.add_argument("--loss", choices=["normalised", "raw"], default=None,
                   help="training loss scale: per-output normalised or raw, as the published code (default: the "
                        "configuration's)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="replace one setting by its dotted key, e.g. --set train.lr=1e-3 --set references.0.period=10 "
                        "(repeatable; VALUE is JSON or a string; applied after the options above; default: none)")
    p.add_argument("--memory-budget", type=_positive_float, default=MEMORY_BUDGET_GB, metavar="GB",
                   help="refuse a run whose data or evaluations would need more memory than this "
                        "(default: %(default)s GiB)")



#: the argument list of this run, for the command recorded in results (``main`` sets it)
argv_for_record: list[str] | None = None


def command_line() -> str:
    """The command of this run as one shell-quoted line, for the results it writes."""
    return "flatres " + " ".join(shlex.quote(a) for a in (argv_for_record or sys.argv[1:]))
