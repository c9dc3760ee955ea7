"""``flatres plan``: a flat-space plan with the nominal, true or a learned model."""

from __future__ import annotations

import json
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


def cmd_plan(args) -> int:
    """``flatres plan``: a flat-space plan (``flatres.planning``) for the nominal, true or a learned model."""
    from ..experiments.planning import execute
    from ..experiments.report import plan_figure
    from ..files import RunLock
    from ..flatmap import compose
    from ..planning import PlanRequest, Waypoint, plan
    from ..plugins import real_plant, true_residual_or_none
    from ..checkpoints import load_checkpoint

    plugin, cfg = _system_and_config(args.system, args.config, args)
    system = plugin.build(cfg)
    if args.checkpoint and args.model not in (None, "learned"):
        raise UsageError("give --checkpoint (a learned model) or --model nominal|true, not both")
    via = []
    for v in args.via or []:
        point, _, at = v.partition("@")
        try:
            t = float(at) if at else None
        except ValueError:
            raise UsageError(f"--via {v!r}: the time after @ must be a number of seconds") from None
        via.append(Waypoint(point=_state_arg(point, "--via"), t=t))
    bounds = {}
    for item in args.state_bound or []:
        name, _, rng = item.partition("=")
        try:
            lo, hi = (float(x) for x in rng.split(":"))
        except ValueError:
            raise UsageError(f"--state-bound expects NAME=LO:HI, got {item!r}") from None
        bounds[name] = (lo, hi)
    try:
        req = PlanRequest(start=_state_arg(args.start, "--from"), goal=_state_arg(args.goal, "--to"),
                          duration=args.duration, via=via, free_time=args.free_time, time_weight=args.time_weight,
                          derivative=args.derivative, segments=args.segments, state_bounds=bounds)
    except ValueError as e:
        raise UsageError(f"plan request: {e}") from None
    if args.checkpoint:
        residual, meta = load_checkpoint(args.checkpoint)
        if meta.get("system") != system.name:
            raise UsageError(f"--checkpoint {args.checkpoint} is a model of {meta.get('system')!r}, "
                             f"not {system.name!r}")
        label = "learned"
    elif args.model == "true":
        residual = true_residual_or_none(plugin, cfg)
        if residual is None:
            raise UsageError(f"{system.name} has no true residual; give --checkpoint or --model nominal")
        label = "true"
    else:
        residual, label = None, "nominal"
    out = _prepare_out(args.out)
    command = command_line()
    fm = compose(system, residual)
    with RunLock(out, command):
        result = plan(fm, req, label)
        write_atomic(out / "plan.json", result.model_dump_json(indent=2))
        plan_figure(system, fm, result, out / "plan.png", command)
        print(f"plan for {system.name} with the {label} model: T = {result.duration:.4g} s, cost {result.cost:.6g}, "
              f"{result.iterations} IPOPT iterations, {result.solve_time_s * 1e3:.1f} ms; largest bound violation on "
              f"the fine grid {result.max_relative_violation:.2g} (relative)")
        print(f"  solver: {result.backend}")
        for mg in result.margins:
            print(f"  {mg.name:24s} in [{mg.min:.4g}, {mg.max:.4g}]  bounds [{mg.lower}, {mg.upper}]  "
                  f"margin {mg.margin:.4g}")
        print(f"wrote {out / 'plan.json'}, {out / 'plan.png'}")
        if args.track:
            if cfg.closed_loop is None:
                raise UsageError(f"configuration {cfg.name} has no closed_loop settings for --track")
            run = execute(system, fm, true_residual_or_none(plugin, cfg), real_plant(plugin, cfg, "--track"),
                          result, cfg, 0, closed_loop=True)
            _write_track(system, cfg, fm, result, label, out, command)
            for mode, (f, e, _) in run.items():
                print(f"  {mode:12s} on the true plant: final error {f:.3g}, mean tracking error {e:.3g}")
    return EXIT_OK


def _write_track(system, cfg, fm, result, label, out: Path, command: str) -> None:
    """``--track``: the plan closed loop on the true plant with the flatness controller, in the closed-loop schema."""
    from ..experiments.closed_loop import ClosedLoopResults, _row, run_flat
    from ..experiments.report import closed_loop_figure, closed_loop_markdown
    from ..plugins import get_system, real_plant, true_residual_or_none

    plugin = get_system(system.name)
    ref = result.reference()
    xp0, _ = system.pf_to_plant()(*fm.flat(ref.jet(0.0, system.r)[0]))
    run, backend = run_flat(system, fm.residual, true_residual_or_none(plugin, cfg), ref, cfg.closed_loop,
                            np.asarray(xp0).ravel(), 0, plant=real_plant(plugin, cfg, "--track"))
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
    g.add_argument("--free-time", action="store_true", help="optimise the duration too")
    g.add_argument("--time-weight", type=float, default=0.0, metavar="W",
                   help="cost per second of duration with --free-time (default: %(default)s)")
    g.add_argument("--derivative", type=_count(1), default=None, metavar="K",
                   help="minimise the integral of the squared K-th derivative of the flat output (default: r)")
    g.add_argument("--segments", type=_count(1), default=6, metavar="N",
                   help="spline segments (default: %(default)s)")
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
