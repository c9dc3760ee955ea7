"""``flatres sweep``: the experiments over a grid of settings and seeds."""

from __future__ import annotations

import os
import sys

import numpy as np

from ..budget import estimate_data, estimate_references, estimate_seeds, require_budget
from ..errors import EXIT_OK, AdmissionError, NonFiniteError, UsageError
from .common import (
    _add_overrides,
    _check_steps,
    _count,
    _prepare_out,
    _system_and_config,
    add_system,
    command_line,
    examples,
    group,
)

#: shorthand options and the dotted key each one sets (a --grid over the key refuses the option)
_SHORTHAND_KEYS = {"n_trajectories": "data.n_trajectories", "epochs": "train.epochs", "targets": "train.targets",
                   "loss": "train.loss", "urdf": "params.urdf"}


def cmd_sweep(args) -> int:
    """``flatres sweep``: the open-loop (Table 1) and closed-loop (Table 2) experiments over the product of a grid
    of configuration overrides × seeds, on local processes or a Ray cluster; one table and a figure per key."""
    from ..experiments.executor import check_executor_options, default_jobs, make_executor, stop_on_sigterm
    from ..experiments.sweep import (
        admit_settings,
        grid_settings,
        parse_grid,
        retire_sweep,
        run_sweep,
        setting_configs,
        setting_text,
    )
    from ..files import RunLock

    check_executor_options(args.executor, args.address, args.jobs)
    grid = parse_grid(args.grid)
    given = {item.partition("=")[0] for item in args.set or []}
    for key in grid:
        if key in given:
            raise UsageError(f"--grid {key} and --set {key} both set {key}; give it in one place")
        for opt, k in _SHORTHAND_KEYS.items():
            if k == key and getattr(args, opt, None) is not None:
                raise UsageError(f"--grid {key} and --{opt.replace('_', '-')} both set {key}; give it in one place")
        if args.duration is not None and key.startswith("references.") and key.endswith(".duration"):
            raise UsageError(f"--grid {key} and --duration both set {key}; give it in one place")
    plugin, base = _system_and_config(args.system, args.config, args)
    if args.nmpc_seeds is not None and args.nmpc_seeds > args.seeds:
        raise UsageError(f"--nmpc-seeds must be between 0 and --seeds = {args.seeds}, got {args.nmpc_seeds}")
    settings = grid_settings(grid)
    system = plugin.build(base)
    require_budget(f"--seeds {args.seeds} × {len(settings)} grid setting(s)", estimate_seeds(
        system, base, args.seeds, open_loop=args.part in ("open-loop", "all"),
        closed_loop=args.part in ("closed-loop", "all"), paths=False, settings=len(settings)), args,
        "use fewer --seeds or grid values")
    configs = setting_configs(plugin, base, settings)
    for st, c in zip(settings, configs):
        if args.part in ("closed-loop", "all") and c.closed_loop is None:
            raise UsageError(f"--grid setting {setting_text(st)}: configuration {c.name} of {plugin.name} has no "
                             "closed_loop settings; use --part open-loop")
        _check_steps(c, args.part, f"--grid setting {setting_text(st)}: ")
    if args.executor == "local":
        at_once = args.jobs or default_jobs()
    else:
        at_once = 1 if args.address else max(1, (args.jobs or os.cpu_count() or 1) // (args.threads or 1))
    for st, c in zip(settings, configs):
        system = plugin.build(c)
        where = f" (--grid setting {setting_text(st)})" if len(settings) > 1 else ""
        require_budget(f"the data of {system.name} ({c.data.n_trajectories} trajectories of {c.data.n_steps} "
                        f"steps){where}", estimate_data(system, c) * at_once, args,
                        "use fewer --n-trajectories or --jobs")
        require_budget(f"the reference evaluations{where}", estimate_references(system, c) * at_once, args,
                        "use a shorter --duration")
    out = _prepare_out(args.out)
    command = command_line()
    admit_settings(plugin, settings, configs, args.allow_infeasible)
    nmpc_n = args.seeds if args.nmpc_seeds is None else args.nmpc_seeds
    run = {"grid": grid, "part": args.part, "seeds": list(range(args.seeds)),
           "nmpc_seeds": list(range(nmpc_n)) if args.part in ("closed-loop", "all") else []}
    with stop_on_sigterm("flatres"), RunLock(out, command):
        retire_sweep(out, base.model_dump_json(), run, say=lambda line: print(f"flatres: {line}", file=sys.stderr))
        with make_executor(args.executor, jobs=args.jobs, address=args.address, threads=args.threads) as ex:
            res = run_sweep(plugin.name, base, grid, args.seeds, out, part=args.part, nmpc_seeds=args.nmpc_seeds,
                            executor=ex, threads=args.threads, command=command, admitted=True)
    from ..experiments.sweep import figure_name

    print((out / "sweep.md").read_text())
    print(f"wrote {out / 'sweep.json'}, {out / 'sweep.md'}, "
          + ", ".join(str(out / figure_name(k)) for k in res.grid))
    bad = [f"{setting_text(r.setting)} {r.part} {r.reference}/{r.name}" for r in res.rows
           if not np.isfinite(r.error_mean)]
    if res.failures:
        raise AdmissionError("; ".join(res.failures))
    if bad:
        raise NonFiniteError(f"non-finite results in {', '.join(bad)}")
    return EXIT_OK


def add_parser(sub, common) -> None:
    """The ``sweep`` subcommand's options."""
    p = sub.add_parser("sweep", help="the experiments over a grid of settings × seeds, on local processes or Ray",
                       parents=[common],
                       description="Run the open- or closed-loop experiment for every setting of a grid × seeds; "
                                   "the tasks run on local processes or on Ray, and finished tasks are reused.",
                       epilog=examples(
                           "flatres sweep quad2d --grid train.epochs=5,10,20 --part open-loop --seeds 3 \\",
                           "    --out results/epochs",
                           "flatres sweep quad2d --grid data.n_trajectories=500,5000 --part all --seeds 2 \\",
                           "    --executor ray --out results/data"))
    add_system(p)
    g = group(p, "configuration")
    g.add_argument("--grid", action="append", required=True, metavar="KEY=V1,V2,…",
                   help="sweep one setting by its dotted key (as --set) over the values, e.g. "
                        "--grid train.epochs=5,10,20 or --grid train.hidden=[16],[32,32] (repeatable: the product "
                        "of the grids is run)")
    g = group(p, "evaluation")
    g.add_argument("--part", metavar="PART", choices=["open-loop", "closed-loop", "all"], required=True,
                   help="open-loop (Table 1), closed-loop (Table 2) or both, for every setting")
    g.add_argument("--seeds", type=_count(1), required=True, metavar="N",
                   help="train and evaluate seeds 0 … N-1 per setting")
    g.add_argument("--nmpc-seeds", type=_count(0), default=None, metavar="K",
                   help="closed loop: run the NMPC baseline on the first K seeds only (default: all)")
    g.add_argument("--allow-infeasible", action="store_true",
                   help="run references that fail their admission (singular, branch jump, input bounds) anyway")
    _add_overrides(p)
    g = group(p, "execution")
    g.add_argument("--jobs", type=_count(1), default=None, metavar="N",
                   help="tasks at once: local processes (default: 2, or 1 on a one-core machine), or with --executor "
                        "ray the CPUs of a local Ray (default: this machine's)")
    g.add_argument("--threads", type=_count(1), default=None, metavar="N",
                   help="torch threads of each task (default: 1)")
    g.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="where the tasks run: local processes, or Ray (pip install 'flatres[ray]') "
                        "(default: %(default)s)")
    g.add_argument("--address", default=None, metavar="HOST:PORT",
                   help="--executor ray: the address of an existing Ray cluster (default: start a local Ray)")
    group(p, "output").add_argument(
        "--out", required=True, metavar="DIR",
        help="output folder (created; locked while the run lasts; its models/ and tasks/ are reused)")
    p.set_defaults(fn=cmd_sweep)
