"""``flatres plan``: a flat-space plan with the nominal, true or a learned model."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from ..errors import EXIT_OK, UsageError
from ..files import write_atomic
from .common import (
    _count,
    _positive_float,
    _prepare_out,
    _system_and_config,
    add_configuration,
    add_system,
    command_line,
    examples,
    group,
)

#: the most spline segments of a plan (``PlanRequest.segments``): more make an NLP of thousands of constraints
MAX_SEGMENTS = 64


def _count_in(low: int, high: int):
    """An argparse type: a whole number in ``low … high``."""
    def parse(text: str) -> int:
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and v == int(v) and low <= v <= high):
            raise argparse.ArgumentTypeError(f"expected a whole number in {low} … {high}, got {text!r}")
        return int(v)

    parse.__name__ = f"count in {low}…{high}"
    return parse


def _state_arg(text: str, what: str) -> dict[str, float]:
    """``NAME=VALUE,NAME=VALUE`` or a JSON/TOML file holding a mapping of coordinate names to values."""
    p = Path(text)
    if "=" not in text and p.is_file():
        import tomllib

        raw = p.read_text(encoding="utf-8")
        try:
            data = json.loads(raw) if raw.lstrip().startswith("{") else tomllib.loads(raw)
        except (ValueError, tomllib.TOMLDecodeError) as e:
            raise UsageError(f"{what} {text}: not a JSON or TOML mapping ({e})") from None
    else:
        data = {}
        for item in filter(None, (x.strip() for x in text.split(","))):
            k, sep, v = item.partition("=")
            if not sep:
                raise UsageError(f"{what} expects NAME=VALUE,NAME=VALUE (for example px=0,py=0) or a file, "
                                 f"got {text!r}")
            data[k.strip()] = v
    out = {}
    for k, v in data.items():
        try:
            out[k] = float(v)
        except (TypeError, ValueError):
            raise UsageError(f"{what}: {k} = {v!r} is not a number") from None
    return out


def _units(system, names) -> str:
    """The unit shared by the named coordinates (``""`` when they have none or differ)."""
    us = {system.units.get(n, "") for n in names}
    return us.pop() if len(us) == 1 else ""


def _with_unit(value: float, unit: str) -> str:
    return f"{value:.4g} {unit}" if unit else f"{value:.4g}"


def _bounds_text(lower: float | None, upper: float | None, unit: str) -> str:
    """``[lo, hi]`` readably: an open end as ±inf, a strict side of a singular set (a lower bound of at most 1e-9)
    as ``> 0``."""
    if lower is not None and upper is None and 0 < lower <= 1e-9:
        text = "> 0"
    else:
        lo = "-inf" if lower is None else f"{lower:g}"
        hi = "inf" if upper is None else f"{upper:g}"
        text = f"[{lo}, {hi}]"
    return f"{text} {unit}" if unit else text


def _quantity_unit(system, name: str) -> str:
    """The unit of a constrained quantity of a plan (a plant input, a bounded coordinate, a side of a singular set)."""
    return system.units.get(name.split(" side of ")[0], "")


def _request(args, system):
    """The plan request of the options, every value checked with the option's name (before any work)."""
    from pydantic import ValidationError

    from ..planning import PlanRequest, Waypoint
    from ..resolve import _validation_message

    if args.free_time and args.time_weight is None:
        raise UsageError("--free-time needs --time-weight W > 0, the cost per second of duration (without it the "
                         "smoothness cost falls as the plan gets longer and nothing keeps the duration finite); "
                         "for example --time-weight 1")
    if args.time_weight is not None and not args.free_time:
        raise UsageError(f"--time-weight {args.time_weight:g} applies only with --free-time (the duration is fixed "
                         f"at --duration {args.duration:g} s otherwise)")
    via = []
    for v in args.via or []:
        point, _, at = v.partition("@")
        t = None
        if at:
            try:
                t = float(at)
            except ValueError:
                t = math.nan
            if not (math.isfinite(t) and 0 < t < args.duration):
                raise UsageError(f"--via {v!r}: the time after @ must be a number of seconds inside (0, --duration = "
                                 f"{args.duration:g}), got {at!r}")
        via.append(Waypoint(point=_state_arg(point, "--via"), t=t))
    bounds = {}
    for item in args.state_bound or []:
        name, _, rng = item.partition("=")
        try:
            lo, hi = (float(x) for x in rng.split(":"))
        except ValueError:
            raise UsageError(f"--state-bound expects NAME=LO:HI, got {item!r}") from None
        if math.isnan(lo) or math.isnan(hi) or not lo <= hi:
            raise UsageError(f"--state-bound {item!r}: need LO <= HI (numbers; -inf and inf for an open end)")
        bounds[name] = (lo, hi)
    options = {"time_weight": "--time-weight", "segments": "--segments", "duration": "--duration",
               "derivative": "--derivative", "via": "--via", "state_bounds": "--state-bound", "start": "--from",
               "goal": "--to"}
    try:
        return PlanRequest(start=_state_arg(args.start, "--from"), goal=_state_arg(args.goal, "--to"),
                           duration=args.duration, via=via, free_time=args.free_time,
                           time_weight=args.time_weight or 0.0, derivative=args.derivative, segments=args.segments,
                           state_bounds=bounds)
    except ValidationError as e:
        field = str(e.errors()[0]["loc"][0]) if e.errors() and e.errors()[0]["loc"] else ""
        raise UsageError(f"{options.get(field, 'plan request')}: {_validation_message(e)}") from None


def _out_can_be_made(path: str) -> None:
    """Refuse an ``--out`` that cannot become a writable folder, without creating anything yet."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise UsageError(f"--out {path}: cannot create or write (it exists and is not a folder)")
        if not os.access(p, os.W_OK | os.X_OK):
            raise UsageError(f"--out {path}: cannot create or write (no write permission)")
        return
    parent = p.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"--out {path}: cannot create or write (no write permission in {parent})")


def cmd_plan(args) -> int:
    """``flatres plan``: a flat-space plan (``flatres.planning``) for the nominal, true or a learned model."""
    from ..checkpoints import check_compatible, load_checkpoint
    from ..domain import along_reference
    from ..experiments.closed_loop import flat_design
    from ..experiments.planning import execute
    from ..experiments.report import plan_figure
    from ..files import RunLock
    from ..flatmap import compose
    from ..planning import check_request, plan
    from ..plugins import real_plant, true_residual_or_none

    plugin, cfg = _system_and_config(args.system, args.config, args)
    system = plugin.build(cfg)
    if args.checkpoint and args.model not in (None, "learned"):
        raise UsageError("give --checkpoint (a learned model) or --model nominal|true, not both")
    req = _request(args, system)
    if args.track:
        if cfg.closed_loop is None:
            raise UsageError(f"configuration {cfg.name} has no closed_loop settings for --track")
        if cfg.closed_loop.design == "paper":  # gains not defined at closed_loop.dt, refused now (the LQG design
            flat_design(system, cfg.closed_loop)  # is derived along the plan, once it exists)
    if args.checkpoint:
        residual, meta = load_checkpoint(args.checkpoint)
        check_compatible(meta, plugin, cfg, f"--checkpoint {args.checkpoint}", system)
        label = "learned"
    elif args.model == "true":
        residual = true_residual_or_none(plugin, cfg)
        if residual is None:
            raise UsageError(f"{system.name} has no true residual; give --checkpoint or --model nominal")
        label = "true"
    else:
        residual, label = None, "nominal"
    _out_can_be_made(args.out)
    command = command_line()
    fm = compose(system, residual)
    check_request(fm, req)  # endpoints and waypoints: refused before the folder exists
    ys = list(system.substate_names[0])
    y_unit = _units(system, ys)
    result = plan(fm, req, label)
    ood = along_reference(residual, fm, result.reference(), cfg.open_loop.dt)
    if ood is not None:
        result = result.model_copy(update={"ood_fraction": ood.fraction, "ood_first_t": ood.first_t,
                                           "ood_where": ood.where})
    out = _prepare_out(args.out)
    with RunLock(out, command):
        write_atomic(out / "plan.json", result.model_dump_json(indent=2))
        plan_figure(system, fm, result, out / "plan.png", command)
        k = req.derivative if req.derivative is not None else system.r
        cost_unit = f" in {y_unit}² s^{1 - 2 * k}" if y_unit else ""
        print(f"plan for {system.name} with the {label} model: T = {result.duration:.4g} s, cost "
              f"{result.cost:.6g} (∫‖y^({k})‖² dt{' + w·T' if req.free_time else ''}{cost_unit}), "
              f"{result.iterations} IPOPT iterations, {result.solve_time_s * 1e3:.1f} ms; largest bound violation on "
              f"the fine grid {result.max_relative_violation:.2g} (relative to 1 + |bound|)")
        print(f"  solver: {result.backend}")
        for mg in result.margins:
            u = _quantity_unit(system, mg.name)
            print(f"  {mg.name:24s} in [{mg.min:.4g}, {mg.max:.4g}]{' ' + u if u else ''}  bounds "
                  f"{_bounds_text(mg.lower, mg.upper, u)}  margin {_with_unit(mg.margin, u)}")
        if ood is not None and ood.fraction > 0:
            print(f"flatres: warning: the plan leaves the learned model's training data {100 * ood.fraction:.0f} % "
                  f"of the time, first at t = {ood.first_t:.2f} s ({ood.where}); the model extrapolates there, and "
                  "the plan is only as good as that", file=sys.stderr)
        print(f"wrote {out / 'plan.json'}, {out / 'plan.png'}")
        if args.track:
            run = execute(system, fm, true_residual_or_none(plugin, cfg), real_plant(plugin, cfg, "--track"),
                          result, cfg, 0, closed_loop=True)
            _write_track(system, cfg, fm, result, label, out, command)
            for mode, (f, e, _) in run.items():
                print(f"  {mode:12s} on the true plant: final error {_with_unit(f, y_unit)}, mean tracking error "
                      f"{_with_unit(e, y_unit)} (‖y − y_plan‖{'' if y_unit else ', flat-output units'})")
    return EXIT_OK


def _write_track(system, cfg, fm, result, label, out: Path, command: str) -> None:
    """``--track``: the plan closed loop on the true plant with the flatness controller, in the closed-loop schema."""
    from ..experiments.closed_loop import ClosedLoopResults, _row, closed_loop_substeps, run_flat
    from ..experiments.planning import execution_reference
    from ..experiments.report import closed_loop_figure, closed_loop_markdown
    from ..plugins import get_system, real_plant, true_residual_or_none

    plugin = get_system(system.name)
    ref = execution_reference(result, cfg.closed_loop.dt)
    xp0, _ = system.pf_to_plant()(*fm.flat(ref.jet(0.0, system.r)[0]))
    run, backend = run_flat(system, fm.residual, true_residual_or_none(plugin, cfg), ref, cfg.closed_loop,
                            np.asarray(xp0).ravel(), 0, plant=real_plant(plugin, cfg, "--track"), flat_map=fm,
                            substeps=closed_loop_substeps(plugin, cfg, references=[ref]))
    name = f"flat-{label}"
    cell = (run.error, run.path.tolist(), run.times_ns.tolist(), run.saturations, None, backend, run.nonfinite_events,
            getattr(run, "build_info", None))
    K = int(round(ref.duration / cfg.closed_loop.dt))
    res = ClosedLoopResults(system=system.name, config=cfg, seeds=[0], nmpc_seeds=[],
                            flat_output=list(system.substate_names[0]),
                            flat_output_units=[system.units.get(n, "") for n in system.substate_names[0]],
                            rows=[_row("plan", name, [cell], backend)], true_model_rows=[], command=command,
                            protocol_differences=["a plan, not the configuration's references"])
    write_atomic(out / "closed_loop.json", json.dumps(res.model_dump(mode="json"), indent=2))
    write_atomic(out / "closed_loop.md", closed_loop_markdown(res))
    closed_loop_figure(res, {("plan", name): run.path, ("plan", "reference"): ref.jet(cfg.closed_loop.dt *
                                                                                      np.arange(K + 1), 0)},
                       out / "closed_loop.png")


def add_parser(sub, common) -> None:
    """The ``plan`` subcommand's options."""
    p = sub.add_parser("plan", help="plan a trajectory in flat-output space with the nominal, true or a learned model",
                       parents=[common],
                       description="Plan a state-to-state trajectory (with waypoints) in flat-output space through "
                                   "the flat map of the nominal, true or a learned model, within the plant's input "
                                   "bounds; writes plan.json and plan.png.",
                       epilog=examples(
                           "flatres plan quad2d --from px=0,py=0 --to px=1,py=0.5 --duration 3 --out results/plan",
                           "flatres plan quad2d --from px=0,py=0 --to px=1,py=0 --via px=0.5,py=0.5@1.5 \\",
                           "    --duration 3 --checkpoint m.pt --track --out results/plan-learned"))
    add_system(p)
    add_configuration(p)
    g = group(p, "planning")
    g.add_argument("--from", dest="start", required=True, metavar="STATE",
                   help="start: NAME=VALUE,… (coordinates left out are at rest) or a JSON/TOML file")
    g.add_argument("--to", dest="goal", required=True, metavar="STATE", help="goal, like --from")
    g.add_argument("--duration", type=_positive_float, required=True, metavar="S",
                   help="the plan's duration in seconds (the initial guess with --free-time)")
    g.add_argument("--via", action="append", metavar="POINT[@T]",
                   help="a waypoint of the flat output, e.g. px=0.5,py=0.8@1.5 (time optional: free) (repeatable; "
                        "default: none)")
    g.add_argument("--free-time", action="store_true",
                   help="optimise the duration too (needs --time-weight)")
    g.add_argument("--time-weight", type=_positive_float, default=None, metavar="W",
                   help="with --free-time: cost per second of duration, in the units of the smoothness cost "
                        "(required with --free-time; default: none)")
    g.add_argument("--derivative", type=_count(1), default=None, metavar="K",
                   help="minimise the integral of the squared K-th derivative of the flat output (default: r)")
    g.add_argument("--segments", type=_count_in(1, MAX_SEGMENTS), default=6, metavar="N",
                   help=f"spline segments, 1 … {MAX_SEGMENTS} (default: %(default)s)")
    g.add_argument("--state-bound", action="append", metavar="NAME=LO:HI",
                   help="bound a state coordinate along the plan (repeatable; default: none)")
    g = group(p, "model")
    g.add_argument("--checkpoint", default=None, metavar="FILE",
                   help="plan with this learned model (flatres train …; default: none, see --model)")
    g.add_argument("--model", choices=["nominal", "true"], default=None,
                   help="plan with the nominal or the true model (default: nominal, or the --checkpoint's)")
    group(p, "evaluation").add_argument(
        "--track", action="store_true", help="also run the plan closed loop on the true plant with the flatness "
                                             "controller")
    group(p, "output").add_argument("--out", required=True, metavar="DIR",
                                    help="output folder: plan.json, plan.png (and closed_loop.* with --track)")
    p.set_defaults(fn=cmd_plan)
