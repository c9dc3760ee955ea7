"""``flatres reproduce``: the paper's experiments for a system."""

from __future__ import annotations

import contextlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from ..budget import estimate_data, estimate_references, estimate_seeds, require_budget
from ..errors import EXIT_OK, AdmissionError, NonFiniteError, UsageError
from .common import (
    DEFAULT_SEEDS,
    PART_FILES,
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


def _write_timing(out: Path, part: str, ex, wall_s: float, command: str) -> None:
    """``DIR/timing.json``, the entry of ``part``: the per-task times of the run and the wall time projected for
    more workers (:func:`flatres.experiments.executor.timing_record`); one line of it on stderr."""
    from ..experiments.executor import timing_record
    from ..files import write_atomic

    rec = timing_record(ex, wall_s, command)
    path = out / "timing.json"
    try:
        previous = json.loads(path.read_text()) if path.is_file() else {}
        if not isinstance(previous, dict):
            previous = {}
    except (OSError, ValueError):
        previous = {}
    previous[part] = rec
    write_atomic(path, json.dumps(previous, indent=2) + "\n")
    proj = rec["projected_wall_s"]
    print(f"flatres: {sum(p['tasks'] for p in rec['phases'])} tasks, {rec['task_s_total']:.0f} s of task time, "
          f"{wall_s:.0f} s wall on {rec['executor']}; projected wall "
          + ", ".join(f"{proj[k]:.0f} s on {k}" for k in ("1", "2", "8", "32"))
          + f" workers (wrote {path})", file=sys.stderr)


def cmd_reproduce(args) -> int:
    """``flatres reproduce``: the paper's open-loop (Table 1) and closed-loop (Table 2) experiments, plans, and the
    data and noise curves of the open loop."""
    from ..admission import admit_experiment
    from ..experiments.curves import CURVES_SEEDS, check_curves
    from ..experiments.executor import check_executor_options, default_jobs, stop_on_sigterm
    from ..experiments.reproduce import run_open_loop
    from ..files import RunLock, all_or_none, retire_stale

    plugin, cfg = _system_and_config(args.system, args.config, args)
    if args.seeds is None:
        args.seeds = CURVES_SEEDS if args.part == "curves" else DEFAULT_SEEDS
    if args.part == "curves":
        check_curves(plugin, cfg, args)
    else:
        check_executor_options(args.executor, args.address, args.jobs)
    jobs = args.jobs or default_jobs()
    if args.nmpc_seeds is not None and args.nmpc_seeds > args.seeds:
        raise UsageError(f"--nmpc-seeds must be between 0 and --seeds = {args.seeds}, got {args.nmpc_seeds}")
    if args.part in ("closed-loop", "all", "baselines", "controller-gap", "adaptation") and cfg.closed_loop is None:
        raise UsageError(f"configuration {cfg.name} of {plugin.name} has no closed_loop settings; "
                         "use --part open-loop")
    if args.part == "adaptation" and cfg.adaptation is None:
        raise UsageError(f"configuration {cfg.name} of {plugin.name} has no adaptation settings (the drifts of "
                         "--part adaptation); quad2d's configurations have them")
    _check_steps(cfg, args.part)
    system = plugin.build(cfg)
    require_budget(f"the data of {system.name} ({cfg.data.n_trajectories} trajectories of {cfg.data.n_steps} "
                    "steps)", estimate_data(system, cfg) * min(jobs, args.seeds), args,
                    "use fewer --n-trajectories or --jobs")
    require_budget("the reference evaluations", estimate_references(system, cfg) * min(jobs, args.seeds), args,
                    "use a shorter --duration")
    nmpc_n = args.seeds if args.nmpc_seeds is None else args.nmpc_seeds
    require_budget(f"--seeds {args.seeds}", estimate_seeds(
        system, cfg, args.seeds, open_loop=args.part in ("open-loop", "all", "curves", "planning"),
        closed_loop=args.part in ("closed-loop", "all", "baselines", "controller-gap", "adaptation")), args,
        "use fewer --seeds (or a shorter --duration)")
    out = _prepare_out(args.out)
    command = command_line()
    admit_experiment(plugin, cfg, allow_infeasible=args.allow_infeasible,
                     warn=lambda msg: print(f"flatres: {msg}", file=sys.stderr))
    bad, failures = [], []
    with stop_on_sigterm("flatres"), RunLock(out, command):
        run = {"seeds": list(range(args.seeds))}
        if args.part in ("closed-loop", "all", "baselines", "controller-gap", "adaptation"):
            run["nmpc_seeds"] = list(range(nmpc_n))
        files = ([f.replace("-", "_") for f in cfg.all_parts] if args.part == "all" else PART_FILES[args.part])
        moved = retire_stale(out, files, cfg.model_dump_json(), run,
                             say=lambda line: print(f"flatres: {line}", file=sys.stderr))
        from ..experiments.executor import make_executor

        # a Ray cluster (--address) has its own CPUs; a local Ray takes --jobs, by default this machine's
        ex_jobs = args.jobs if args.executor == "ray" else jobs
        ex_ctx = make_executor(args.executor, jobs=ex_jobs, address=args.address, threads=args.threads) \
            if args.part != "curves" else contextlib.nullcontext(None)
        t_run = time.perf_counter()
        with ex_ctx as ex:
            if args.part == "open-loop" or (args.part == "all" and "open-loop" in cfg.all_parts):
                res = run_open_loop(plugin.name, cfg, args.seeds, out, jobs=jobs, command=command, admitted=True,
                                    threads=args.threads, executor=ex)  # its three files: all or none
                print((out / "open_loop.md").read_text())
                print(f"wrote {out / 'open_loop.json'}, {out / 'open_loop.md'}, {out / 'open_loop.png'}")
                bad += [f"open loop {r.reference}/{r.model}" for r in res.rows if not np.isfinite(r.error_mean)]
                failures += res.failures
            if args.part == "closed-loop" or (args.part == "all" and "closed-loop" in cfg.all_parts):
                from ..experiments.closed_loop import run_closed_loop

                nmpc_seeds = args.seeds if args.nmpc_seeds is None else args.nmpc_seeds
                with all_or_none(out, ["closed_loop"]):
                    res = run_closed_loop(plugin.name, cfg, args.seeds, nmpc_seeds, out, jobs=jobs,
                                          command=command, admitted=True, threads=args.threads, executor=ex)
                print((out / "closed_loop.md").read_text())
                print(f"wrote {out / 'closed_loop.json'}, {out / 'closed_loop.md'}, {out / 'closed_loop.png'}")
                bad += [f"closed loop {r.reference}/{r.controller}"
                        + (f" (diverged on {r.diverged} of {r.n_seeds} seeds)" if r.diverged else "")
                        for r in res.rows + res.true_model_rows if not np.isfinite(r.error_mean)]
            if args.part == "baselines" or (args.part == "all" and "baselines" in cfg.all_parts):
                from ..experiments.baselines import run_baselines

                nmpc_seeds = args.seeds if args.nmpc_seeds is None else args.nmpc_seeds
                with all_or_none(out, ["baselines"]):
                    run_baselines(plugin.name, cfg, args.seeds, nmpc_seeds, out, jobs=jobs, command=command,
                                  threads=args.threads, executor=ex)
                print((out / "baselines.md").read_text())
                print(f"wrote {out / 'baselines.json'}, {out / 'baselines.md'}, {out / 'baselines.png'}")
            if args.part == "controller-gap":
                from ..experiments.controller_gap import run_controller_gap

                with all_or_none(out, ["controller_gap"]):
                    run_controller_gap(plugin.name, cfg, args.seeds, nmpc_n, out, jobs=jobs, command=command,
                                       threads=args.threads, executor=ex)
                print((out / "controller_gap.md").read_text())
                print(f"wrote {out / 'controller_gap.json'}, {out / 'controller_gap.md'}")
            if args.part == "adaptation":
                from ..experiments.adaptation import run_adaptation

                with all_or_none(out, ["adaptation"]):
                    run_adaptation(plugin.name, cfg, args.seeds, nmpc_n, out, jobs=jobs, command=command,
                                   threads=args.threads, executor=ex)
                print((out / "adaptation.md").read_text())
                print(f"wrote {out / 'adaptation.json'}, {out / 'adaptation.md'}, {out / 'adaptation.png'}")
            if args.part == "planning":
                from ..experiments.planning import run_planning

                with all_or_none(out, ["planning"]):
                    res = run_planning(plugin.name, cfg, args.seeds, out, jobs=jobs, command=command,
                                       threads=args.threads, executor=ex)
                print((out / "planning.md").read_text())
                print(f"wrote {out / 'planning.json'}, {out / 'planning.md'}, {out / 'planning.png'}")
            if ex is not None and ex.phases:
                _write_timing(out, args.part, ex, time.perf_counter() - t_run, command)
        if args.part == "curves":
            from ..experiments.curves import nonfinite_points, reproduce_curves

            res = reproduce_curves(plugin, cfg, args, out, command, moved)
            bad += nonfinite_points(res)
            failures += res.failures
    if failures:
        raise AdmissionError("; ".join(failures))
    if bad:
        raise NonFiniteError(f"non-finite results in {', '.join(bad)}")
    return EXIT_OK


def add_parser(sub, common) -> None:
    """The ``reproduce`` subcommand's options."""
    p = sub.add_parser("reproduce", help="reproduce the paper's experiment for a system", parents=[common],
                       description="Reproduce the paper's experiments for a system: train one model per seed and "
                                   "evaluate it open loop (Table 1), closed loop (Table 2), in plans, against the "
                                   "data size and noise, or against a structure-agnostic model.",
                       epilog=examples(
                           "flatres reproduce quad2d --part open-loop --out results/quick       # 3 seeds, minutes",
                           "flatres reproduce quad2d --part closed-loop --out results/quick     # reuses the models",
                           "flatres reproduce quad2d --part all --seeds 30 --nmpc-seeds 30 --jobs 2 \\",
                           "    --out results/paper                                     # the paper's protocol"))
    add_system(p)
    g = group(p, "evaluation")
    g.add_argument("--part", metavar="PART", required=True,
                   choices=["open-loop", "closed-loop", "all", "planning", "curves", "baselines", "controller-gap",
                            "adaptation"],
                   help="open-loop (Table 1), closed-loop (Table 2), all (both on one set of trained models), planning "
                        "(plans with each model executed on the true plant), curves (the learned open-loop error "
                        "against the number of trajectories and against measurement noise; the configuration's "
                        "curves settings), baselines (the lower-triangular model against a structure-agnostic "
                        "one: one-step, open- and closed-loop errors, time per update, planning), or controller-gap "
                        "(where the flatness controller's error goes: model, noise, sample-and-hold, gains), or "
                        "adaptation (flat-adaptive, the residual's last layers estimated online, against the frozen "
                        "model under the configuration's drifts)")
    g.add_argument("--seeds", type=_count(1), default=None, metavar="N",
                   help=f"train and evaluate seeds 0 … N-1 (default: {DEFAULT_SEEDS}, a run of minutes, or 5 for "
                        "--part curves; the paper's protocol is --seeds 30)")
    g.add_argument("--nmpc-seeds", type=_count(0), default=None, metavar="K",
                   help="closed loop: run the NMPC baseline and the true-model rows on the first K seeds only "
                        "(default: all seeds)")
    g.add_argument("--allow-infeasible", action="store_true",
                   help="run references that fail their admission (singular, branch jump, input bounds) anyway")
    _add_overrides(p)
    g = group(p, "execution")
    g.add_argument("--jobs", type=_count(1), default=None, metavar="N",
                   help="seeds at once: local processes (default: 2, or 1 on a one-core machine), or with --executor "
                        "ray the CPUs of a local Ray (default: this machine's)")
    g.add_argument("--threads", type=_count(1), default=None, metavar="N",
                   help="torch threads of each job (default: 1)")
    g.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="where the seeds run: local processes, or Ray (pip install 'flatres[ray]') "
                        "(default: %(default)s)")
    g.add_argument("--address", default=None, metavar="HOST:PORT",
                   help="--executor ray: the address of an existing Ray cluster (default: start a local Ray)")
    group(p, "output").add_argument("--out", required=True, metavar="DIR",
                                    help="output folder (created; locked while the run lasts)")
    p.set_defaults(fn=cmd_reproduce)
