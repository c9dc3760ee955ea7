"""Command line: ``flatres list | check | train | reproduce``.

Every argument is validated before any work starts (counts, the output folder, the size of
what a run would allocate); errors are one line, ``flatres: error: …``, with the exit codes of
:mod:`flatres.errors`: 0 ok, 1 runtime failure, 2 usage, 3 model or reference check failed,
4 non-finite results.  ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shlex
import sys
import time
import traceback
import warnings
from pathlib import Path

import numpy as np

from .budget import MEMORY_BUDGET_GB, estimate_data, estimate_references, require_budget
from .config import _parse_value
from .errors import (
    EXIT_CHECK,
    EXIT_NONFINITE,
    EXIT_OK,
    EXIT_RUNTIME,
    EXIT_USAGE,
    AdmissionError,
    FlatresError,
    NonFiniteError,
    UsageError,
)
from .files import write_atomic


# --------------------------------------------------------------------------- argument types
def _count(minimum: int):
    def parse(text: str) -> int:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}") from None
        if not math.isfinite(v) or v != int(v) or v < minimum:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}")
        return int(v)

    parse.__name__ = f"count>={minimum}"
    return parse


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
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
    from .plugins import get_system
    from .resolve import resolve_config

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
    if getattr(overrides, "duration", None) is not None and getattr(overrides, "fn", None) is not cmd_plan:
        for i in range(len(base.references)):
            sets.setdefault(f"references.{i}.duration", overrides.duration)
    cfg = base
    if sets:
        from .resolve import _apply, validate_params

        cfg = validate_params(plugin, _apply(base, sets))
    return plugin, cfg


#: keys that a shorthand option sets and a --set may replace
_ALIASED = {"data.n_trajectories", "train.epochs", "train.targets", "train.loss", "params.urdf"}


# --------------------------------------------------------------------------- commands
def cmd_list(args) -> int:
    """``flatres list``: the registered systems (entry-point group ``flatres``) with m, r and configurations."""
    from .plugins import registry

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
        print(f"{'':12s} {sp.description}")
    return EXIT_OK


def _parse_box(items: list[str]) -> dict[str, tuple[float, float]]:
    out = {}
    for it in items or []:
        try:
            name, rng = it.split("=", 1)
            lo, hi = (float(v) for v in rng.split(":"))
        except ValueError:
            raise UsageError(f"--box expects NAME=LO:HI (for example F=-2:15), got {it!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise UsageError(f"--box {it!r}: need finite LO <= HI")
        if name in out:
            raise UsageError(f"--box gives {name!r} twice ({name}={out[name][0]:g}:{out[name][1]:g} and {it}); "
                             "give each coordinate once")
        out[name] = (lo, hi)
    return out


def cmd_check(args) -> int:
    """``flatres check``: Assumption 2 (regularity) and Assumption 3 (consistency of h_k) over a box, with
    ``--references`` the admission of every reference (regularity, consistency, branch jumps, input bounds), and
    with ``--properties`` the property suite of :mod:`flatres.testing` (exit code 3 when a property fails)."""
    from .regularity import check_model, sample_region

    plugin, cfg = _system_and_config(args.system, args.config, args)
    system = plugin.build(cfg)
    box = dict(plugin.check_region(cfg))
    extra = _parse_box(args.box)
    unknown = [k for k in extra if k not in system.coordinate_names]
    if unknown:
        raise UsageError(f"--box names {unknown}; coordinates of {system.name} are {system.coordinate_names}")
    n_special = 4 * (2 * len(system.coordinate_names) + len(system.singular_sets) + 1)
    require_budget(f"--points {args.points}", 8.0 * (args.points + n_special) * (system.n + system.m)
                    * (4 + 2 * system.r * system.m), args, "use fewer --points")
    box.update(extra)
    if args.examples is not None and not args.properties:
        raise UsageError(f"--examples {args.examples} is the number of examples of each property; give it with "
                         "--properties")
    if args.properties:  # the property suite of flatres.testing, on check_region with the --box overrides
        if args.references:
            raise UsageError("give --references or --properties, not both")
        try:
            from .testing import run_suite
            from .testing.properties import PropertyReport
        except ModuleNotFoundError as e:
            raise UsageError(f"--properties needs {e.name} (install flatres with its dev extra: "
                             "pip install 'flatres[dev]')") from None

        def progress(r: PropertyReport) -> None:
            if sys.stderr.isatty():
                print(f"flatres: {r.property}: {r.status} ({r.examples} examples, {r.seconds:.1f} s)", file=sys.stderr)

        rep = run_suite(plugin, cfg, examples=args.examples, seed=args.seed, box=extra, progress=progress)
        print(rep.model_dump_json(indent=2) if args.json else rep.table())
        return EXIT_OK if rep.ok else EXIT_CHECK
    if args.references:
        return _check_references(plugin, cfg, system, args)
    pts = sample_region(system, box, args.points, seed=args.seed)
    rep = check_model(system, pts)
    if args.json:
        print(rep.model_dump_json(indent=2))
        return EXIT_OK if rep.ok else EXIT_CHECK
    print(f"system {system.name} (m={system.m}, r={system.r}), {rep.n_points} points in the box "
          "(uniform, on every face, at 0 inside a range, on declared singular sets):")
    for c in system.coordinate_names:
        print(f"  {c:8s} [{box[c][0]:g}, {box[c][1]:g}]")
    print("\nregularity (Assumption 2): D_{x_{i+1}} f̄_i")
    print(f"  {'block':>5s} {'wrt':>5s} {'min |det|':>12s} {'max cond':>12s} {'singular':>9s}")
    for b in rep.regularity:
        print(f"  {b.block:5d} {b.wrt:>5s} {b.min_abs_det:12.4g} {b.max_cond:12.4g} {b.n_singular:9d}")
        for cond in b.singular_set:
            print(f"  {'':5s} singular where {cond}")
    print("\nconsistency (Assumption 3): max ‖h_k(x_1..x_k, f̄_k(..)) − x_{k+1}‖")
    print(f"  {'k':>5s} {'max error':>12s} {'failed':>9s}")
    for c in rep.consistency:
        print(f"  {c.k:5d} {c.max_error:12.3g} {c.n_failed:9d}")
        for cond in c.failed_where:
            print(f"  {'':5s} inconsistent where {cond}")
    if rep.ok:
        print("\nall points regular and consistent")
        return EXIT_OK
    print(f"\n{rep.n_failed} of {rep.n_points} points fail; singular set:")
    for s in rep.singular_set:
        print(f"  {s}")
    print("examples:")
    for p in rep.failing_examples[:3]:
        print("  " + ", ".join(f"{n}={v:.4g}" for n, v in zip(rep.coordinates, p)))
    return EXIT_CHECK


def _check_references(plugin, cfg, system, args) -> int:
    from .admission import _true_residual_or_none, check_reference
    from .flatmap import compose

    maps = {"nominal": compose(system, None)}
    true = _true_residual_or_none(plugin, cfg)
    from .flatmap import is_lower_triangular

    if true is not None and is_lower_triangular(true):
        maps["true"] = compose(system, true)
    reports = [check_reference(fm, ref, model=label) for ref in plugin.references(cfg) for label, fm in maps.items()]
    if args.json:
        print(json.dumps([r.model_dump(mode="json") for r in reports], indent=2))
    else:
        print(f"system {system.name}: reference admission along (Φ̂, Ψ̂)(jet_ref(t)) — regularity, declared "
              "singular sets, consistency, branch jumps, plant input bounds")
        for r in reports:
            print(f"  {r.reference:12s} {r.model:8s} {r.n_points:6d} points  "
                  + ("admitted" if r.ok else f"FAILS at t = {r.first.t:.4f} s"))
            for f in r.failures:
                print(f"      {f.condition} from t = {f.t:.4f} s: {f.detail}")
            for ir in r.inputs:
                print(f"      {ir.name:8s} in [{ir.min:.4g}, {ir.max:.4g}]  bounds [{ir.lower:g}, {ir.upper:g}]")
    return EXIT_OK if all(r.ok for r in reports) else EXIT_CHECK


def _prepare_out(path: str, what: str = "--out") -> Path:
    from .files import check_writable_dir

    try:
        return check_writable_dir(Path(path))
    except UsageError as e:
        raise UsageError(str(e).replace("--out", what, 1)) from None


def _estimate_files(paths: list[str]) -> float:
    """Bytes of reading recorded data files: Python cells of a ``.csv`` (about 16 per byte of text), the
    arrays of an ``.npz`` (their uncompressed size, twice)."""
    import zipfile

    total = 0.0
    for p in paths:
        f = Path(p)
        if not f.is_file():
            raise UsageError(f"--data {p}: no such file" if not f.exists() else f"--data {p}: not a regular file")
        if f.suffix.lower() == ".npz":
            try:
                with zipfile.ZipFile(f) as z:
                    total += 2.0 * sum(i.file_size for i in z.infolist())
            except (zipfile.BadZipFile, OSError) as e:
                raise UsageError(f"{p}: not a readable .npz file ({e})") from None
        else:
            total += 16.0 * f.stat().st_size
    return total


def _file_record(path: str, data) -> dict:
    """Where a checkpoint's training data came from: path, SHA-256, trajectories and transitions."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return {"path": str(Path(path).resolve()), "sha256": h.hexdigest(), "trajectories": data.n_trajectories,
            "transitions": data.n_transitions}


def cmd_train(args) -> int:
    """``flatres train``: fit Δ̂_Θ (Section 5, eq. loss-fn) and write a checkpoint, on plant data sampled from
    the simulated real system, or with ``--data FILE …`` on recorded files (no simulation happens)."""
    import torch

    from .admission import admit_model
    from .data import Dataset
    from .experiments.executor import job_threads
    from .sampling import sample_data
    from .train import min_samples, save_checkpoint, train_residual

    plugin, cfg = _system_and_config(args.system, args.config, args)
    if args.smoothing is not None:
        from .resolve import _apply

        cfg = _apply(cfg, {"train.smoothing.method": args.smoothing})
    system = plugin.build(cfg)
    out = Path(args.out) if args.out else Path("results") / f"{system.name}-{cfg.name}-seed{args.seed}.pt"
    if out.is_dir():
        raise UsageError(f"--out {out} is a folder; give the checkpoint's file name")
    if args.data and args.n_trajectories is not None:
        raise UsageError("--n-trajectories sets the size of the simulated data; with --data nothing is simulated")
    if not args.gap_factor > 1:
        raise UsageError(f"--gap-factor must be above 1 (a multiple of the median step), got {args.gap_factor:g}")
    _prepare_out(str(out.parent), "--out (its folder)")
    if args.data:
        require_budget(f"reading --data {' '.join(args.data)}", _estimate_files(args.data), args,
                        "split the files")
    else:
        require_budget(f"the data of {system.name} ({cfg.data.n_trajectories} trajectories of {cfg.data.n_steps} "
                        "steps)", estimate_data(system, cfg), args, "use fewer --n-trajectories")
    parts = [Dataset.load(p, system, nonfinite=args.nonfinite, gap_factor=args.gap_factor,
                          min_samples=min_samples(cfg.train)) for p in args.data or []]
    admit_model(plugin, cfg)
    torch.set_num_threads(job_threads(args.threads))
    config = cfg.model_dump(mode="json")
    if args.data:
        data = Dataset.concatenate(parts)
        config["data"] = {"recorded": [_file_record(p, d) for p, d in zip(args.data, parts)],
                          "nonfinite": args.nonfinite, "gap_factor": args.gap_factor}
        source = f"{data.n_trajectories} recorded trajectories from {', '.join(args.data)}"
    else:
        data = sample_data(plugin, cfg, args.seed)
        source = f"{data.n_trajectories} simulated trajectories"
    smoothing = cfg.train.smoothing.method
    print(f"{system.name} ({cfg.name}): {data.n_transitions} transitions ({source}), targets {cfg.train.targets}"
          + (f" smoothed ({smoothing})" if smoothing != "none" else "") + f", {cfg.train.epochs} epochs, "
          f"seed {args.seed}", file=sys.stderr)
    res, rep = train_residual(system, data, plugin.residual_structure(cfg), cfg.train, args.seed,
                              progress=None if not args.quiet else False)
    save_checkpoint(out, res, system=system.name, config=config, report=rep)
    print(json.dumps({"checkpoint": str(out), "wall_time_s": round(rep.wall_time_s, 2),
                      "train_loss": rep.train_loss[-1], "val_loss": rep.val_loss[-1],
                      "objective": rep.objective[-1],
                      "n_train": rep.n_train, "n_val": rep.n_val,
                      "data": list(args.data) if args.data else "simulated", "targets": rep.targets,
                      "smoothing": rep.smoothing}, indent=2))
    return EXIT_OK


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


def _write_timing(out: Path, part: str, ex, wall_s: float, command: str) -> None:
    """``DIR/timing.json``, the entry of ``part``: the per-task times of the run and the wall time projected for
    more workers (:func:`flatres.experiments.executor.timing_record`); one line of it on stderr."""
    from .experiments.executor import timing_record
    from .files import write_atomic

    rec = timing_record(ex, wall_s, command)
    path = out / "timing.json"
    try:
        previous = json.loads(path.read_text()) if path.exists() else {}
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
    from .admission import admit_experiment
    from .experiments.curves import CURVES_SEEDS, check_curves
    from .experiments.executor import check_executor_options, default_jobs
    from .experiments.reproduce import run_open_loop
    from .files import RunLock, retire_stale

    plugin, cfg = _system_and_config(args.system, args.config, args)
    if args.seeds is None:
        args.seeds = CURVES_SEEDS if args.part == "curves" else 30
    if args.part == "curves":
        check_curves(plugin, cfg, args)
    else:
        check_executor_options(args.executor, args.address, args.jobs)
    jobs = args.jobs or default_jobs()
    if args.nmpc_seeds is not None and args.nmpc_seeds > args.seeds:
        raise UsageError(f"--nmpc-seeds must be between 0 and --seeds = {args.seeds}, got {args.nmpc_seeds}")
    if args.part in ("closed-loop", "all", "baselines") and cfg.closed_loop is None:
        raise UsageError(f"configuration {cfg.name} of {plugin.name} has no closed_loop settings; "
                         "use --part open-loop")
    _check_steps(cfg, args.part)
    system = plugin.build(cfg)
    require_budget(f"the data of {system.name} ({cfg.data.n_trajectories} trajectories of {cfg.data.n_steps} "
                    "steps)", estimate_data(system, cfg) * min(jobs, args.seeds), args,
                    "use fewer --n-trajectories or --jobs")
    require_budget("the reference evaluations", estimate_references(system, cfg) * min(jobs, args.seeds), args,
                    "use a shorter --duration")
    out = _prepare_out(args.out)
    command = "flatres " + " ".join(shlex.quote(a) for a in (argv_for_record or sys.argv[1:]))
    admit_experiment(plugin, cfg, allow_infeasible=args.allow_infeasible,
                     warn=lambda msg: print(f"flatres: {msg}", file=sys.stderr))
    bad, failures = [], []
    with RunLock(out, command):
        moved = retire_stale(out, PART_FILES[args.part], cfg.model_dump_json())
        if moved:
            print(f"flatres: moved {len(moved)} earlier result file(s) into {moved[0].parent} "
                  "(another run's, or about to be rewritten)", file=sys.stderr)
        from .experiments.executor import make_executor

        ex_ctx = make_executor(args.executor, jobs=jobs, address=args.address, threads=args.threads) \
            if args.part != "curves" else contextlib.nullcontext(None)
        t_run = time.perf_counter()
        with ex_ctx as ex:
            if args.part in ("open-loop", "all"):
                res = run_open_loop(plugin.name, cfg, args.seeds, out, jobs=jobs, command=command, admitted=True,
                                    threads=args.threads, executor=ex)
                print((out / "open_loop.md").read_text())
                print(f"wrote {out / 'open_loop.json'}, {out / 'open_loop.md'}, {out / 'open_loop.png'}")
                bad += [f"open loop {r.reference}/{r.model}" for r in res.rows if not np.isfinite(r.error_mean)]
                failures += res.failures
            if args.part in ("closed-loop", "all"):
                from .experiments.closed_loop import run_closed_loop

                nmpc_seeds = args.seeds if args.nmpc_seeds is None else args.nmpc_seeds
                res = run_closed_loop(plugin.name, cfg, args.seeds, nmpc_seeds, out, jobs=jobs, command=command,
                                      admitted=True, threads=args.threads, executor=ex)
                print((out / "closed_loop.md").read_text())
                print(f"wrote {out / 'closed_loop.json'}, {out / 'closed_loop.md'}, {out / 'closed_loop.png'}")
                bad += [f"closed loop {r.reference}/{r.controller}"
                        + (f" (diverged on {r.diverged} of {r.n_seeds} seeds)" if r.diverged else "")
                        for r in res.rows + res.true_model_rows if not np.isfinite(r.error_mean)]
            if args.part == "baselines":
                from .experiments.baselines import run_baselines

                nmpc_seeds = args.seeds if args.nmpc_seeds is None else args.nmpc_seeds
                run_baselines(plugin.name, cfg, args.seeds, nmpc_seeds, out, jobs=jobs, command=command,
                              threads=args.threads, executor=ex)
                print((out / "baselines.md").read_text())
                print(f"wrote {out / 'baselines.json'}, {out / 'baselines.md'}, {out / 'baselines.png'}")
            if args.part == "planning":
                from .experiments.planning import run_planning

                res = run_planning(plugin.name, cfg, args.seeds, out, jobs=jobs, command=command,
                                   threads=args.threads, executor=ex)
                print((out / "planning.md").read_text())
                print(f"wrote {out / 'planning.json'}, {out / 'planning.md'}, {out / 'planning.png'}")
            if ex is not None and ex.phases:
                _write_timing(out, args.part, ex, time.perf_counter() - t_run, command)
        if args.part == "curves":
            from .experiments.curves import nonfinite_points, reproduce_curves

            res = reproduce_curves(plugin, cfg, args, out, command, moved)
            bad += nonfinite_points(res)
            failures += res.failures
    if failures:
        raise AdmissionError("; ".join(failures))
    if bad:
        raise NonFiniteError(f"non-finite results in {', '.join(bad)}")
    return EXIT_OK


#: shorthand options and the dotted key each one sets (a --grid over the key refuses the option)
_SHORTHAND_KEYS = {"n_trajectories": "data.n_trajectories", "epochs": "train.epochs", "targets": "train.targets",
                   "loss": "train.loss", "urdf": "params.urdf"}


def cmd_sweep(args) -> int:
    """``flatres sweep``: the open-loop (Table 1) and closed-loop (Table 2) experiments over the product of a grid
    of configuration overrides × seeds, on local processes or a Ray cluster; one table and a figure per key."""
    from .experiments.executor import check_executor_options, default_jobs, make_executor
    from .experiments.sweep import (
        admit_settings,
        grid_settings,
        parse_grid,
        retire_sweep,
        run_sweep,
        setting_configs,
        setting_text,
    )
    from .files import RunLock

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
    command = "flatres " + " ".join(shlex.quote(a) for a in (argv_for_record or sys.argv[1:]))
    admit_settings(plugin, settings, configs, args.allow_infeasible)
    with RunLock(out, command):
        moved = retire_sweep(out, base.model_dump_json())
        if moved:
            print(f"flatres: moved {len(moved)} earlier result file(s) into {moved[0].parent} "
                  "(another run's, or about to be rewritten)", file=sys.stderr)
        with make_executor(args.executor, jobs=args.jobs, address=args.address, threads=args.threads) as ex:
            res = run_sweep(plugin.name, base, grid, args.seeds, out, part=args.part, nmpc_seeds=args.nmpc_seeds,
                            executor=ex, threads=args.threads, command=command, admitted=True)
    from .experiments.sweep import figure_name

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


def cmd_export(args) -> int:
    """``flatres export``: the flatness controller of Section 6 (eq. ``flat-controller-gain``) with a trained
    ``Δ̂_Θ`` (Theorem 3) as one standalone C file and header, a harness ``main.c``, a Makefile and README.txt."""
    from .control.export import c_prefix, checkpoint_provenance, export_controller
    from .control.flat import FlatnessController
    from .experiments.closed_loop import flat_design
    from .train import load_checkpoint

    plugin, cfg = _system_and_config(args.system, args.config, args)
    try:
        prefix = c_prefix(args.prefix, plugin.name)
    except UsageError as e:
        raise UsageError(f"--prefix: {e}") from None
    cl = cfg.closed_loop
    if cl is None:
        raise UsageError(f"configuration {cfg.name} of {plugin.name} has no closed_loop settings (gains, "
                         "observer, limits); the flatness controller cannot be built from it")
    res, meta = load_checkpoint(args.checkpoint)
    if meta.get("system") != plugin.name:
        raise UsageError(f"--checkpoint {args.checkpoint} is a model of system {meta.get('system')!r}, "
                         f"not {plugin.name!r}")
    trained = (meta.get("config") or {}).get("params")
    if trained is not None and trained != cfg.params:
        diff = sorted(k for k in set(trained) | set(cfg.params) if trained.get(k) != cfg.params.get(k))
        raise UsageError(f"--checkpoint {args.checkpoint} was trained on the nominal model with "
                         + ", ".join(f"{k}={trained.get(k)!r}" for k in diff) + f"; configuration {cfg.name} has "
                         + ", ".join(f"{k}={cfg.params.get(k)!r}" for k in diff)
                         + " (choose its --config, or --set params.KEY=VALUE)")
    out = _prepare_out(args.out)
    system = plugin.build(cfg)
    ctrl = FlatnessController(system, res, flat_design(system, cl), cl.flat_state, "function",
                              on_nonfinite=cl.on_nonfinite)
    exported = export_controller(ctrl, out, prefix=prefix,
                                 provenance={"configuration": cfg.name,
                                             **checkpoint_provenance(args.checkpoint, meta),
                                             "flat state": cl.flat_state, "on_nonfinite": cl.on_nonfinite})
    print(json.dumps({"out": str(out), "files": [p.name for p in exported.files],
                      "compile": " ".join(exported.compile_command()), "prefix": exported.prefix,
                      "n_meas": exported.n_meas, "n_ref": exported.n_ref, "n_u": exported.n_u,
                      "n_state": exported.n_state, "on_nonfinite": exported.on_nonfinite}, indent=2))
    return EXIT_OK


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
    from .experiments.planning import execute
    from .experiments.report import plan_figure
    from .files import RunLock
    from .flatmap import compose
    from .planning import PlanRequest, Waypoint, plan
    from .plugins import real_plant, true_residual_or_none
    from .train import load_checkpoint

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
    command = "flatres " + " ".join(shlex.quote(a) for a in (argv_for_record or sys.argv[1:]))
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
    from .experiments.closed_loop import ClosedLoopResults, _row, run_flat
    from .experiments.report import closed_loop_figure, closed_loop_markdown
    from .plugins import get_system, real_plant, true_residual_or_none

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


def cmd_config(args) -> int:
    """``flatres config show``: the resolved configuration (named or from a file, with overrides) as TOML."""
    from .config import config_to_toml

    _, cfg = _system_and_config(args.system, args.config, args)
    print(config_to_toml(cfg), end="")
    return EXIT_OK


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


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``flatres`` command."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", help="show the traceback of an error")
    ap = _Parser(prog="flatres", description="learn flatness-preserving residual dynamics", parents=[common])
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    sub.add_parser("list", help="list registered systems", parents=[common]).set_defaults(fn=cmd_list)

    p = sub.add_parser("config", help="show a resolved configuration", parents=[common])
    csub = p.add_subparsers(dest="config_cmd", required=True, parser_class=_Parser)
    q = csub.add_parser("show", help="print the resolved configuration as TOML (reusable with --config-file)",
                        parents=[common])
    q.add_argument("system", help="a registered system, as `flatres list` prints them")
    _add_overrides(q)
    q.set_defaults(fn=cmd_config)

    p = sub.add_parser("check", help="regularity (Assumption 2) and consistency (Assumption 3) of a system, "
                                     "or the admission of its references", parents=[common])
    p.add_argument("system", help="a registered system, as `flatres list` prints them")
    _add_overrides(p)
    p.add_argument("--box", action="append", metavar="NAME=LO:HI",
                   help="override the range of one coordinate, e.g. --box F=-2:15 (repeatable, each name once; "
                        "default: the plugin's check_region)")
    p.add_argument("--points", type=_count(1), default=2000,
                   help="random points in the box, besides those on its faces (default: %(default)s)")
    p.add_argument("--seed", type=_count(0), default=0, help="seed of the random points (default: %(default)s)")
    p.add_argument("--references", action="store_true",
                   help="check every reference of the configuration instead: regularity, singular sets, "
                        "consistency, branch jumps and input bounds along the flat map of the reference's jet")
    p.add_argument("--properties", action="store_true",
                   help="run the property suite of flatres.testing instead (Assumptions 2-3, Theorems 2-3, "
                        "Definition 1, the twin, external Functions, the closed loop) on random examples, seeded "
                        "by --seed; prints one row per property with the shrunk counterexample of a failure")
    p.add_argument("--examples", type=_count(1), default=None, metavar="N",
                   help="with --properties: examples of every property (default: per property, from the "
                        "hypothesis profile 'default')")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(fn=cmd_check)

    p = sub.add_parser("train", help="train one residual model, on sampled plant data or on recorded files (--data)",
                       parents=[common])
    p.add_argument("system", help="a registered system, as `flatres list` prints them")
    _add_overrides(p)
    p.add_argument("--data", action="append", metavar="FILE",
                   help="train on recorded plant data instead of simulating: a .csv or .npz file in long format "
                        "(columns trajectory, t, the plant's state and input names; repeatable, the files are "
                        "joined; default: none, sample the configuration's protocol)")
    p.add_argument("--nonfinite", choices=["refuse", "drop"], default="refuse",
                   help="--data rows with NaN, inf or empty cells: refuse the file, or drop the rows and split "
                        "their trajectories there (default: %(default)s)")
    p.add_argument("--gap-factor", type=_positive_float, default=5.0, metavar="K",
                   help="--data: a step longer than K times the file's median step splits its trajectory "
                        "(default: %(default)s)")
    p.add_argument("--smoothing", choices=["none", "savgol", "spline"], default=None,
                   help="smooth before differentiating the residual targets, for noisy recorded data: Savitzky-Golay "
                        "or a smoothing spline; an alias of --set train.smoothing.method=… (default: the "
                        "configuration's)")
    p.add_argument("--seed", type=_count(0), default=0,
                   help="seed of the training, and of the sampled data without --data (default: %(default)s)")
    p.add_argument("--out", default=None, help="checkpoint path (default: results/SYSTEM-CONFIG-seedS.pt)")
    p.add_argument("--threads", type=_count(1), default=None,
                   help="torch threads of the training (default: 1, the fastest on a shared machine; see "
                        "benchmarks/threads.py)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or progress lines")
    p.set_defaults(fn=cmd_train)

    p = sub.add_parser("plan", help="plan a trajectory in flat-output space with the nominal, true or a learned model",
                       parents=[common])
    p.add_argument("system", help="a registered system, as `flatres list` prints them")
    p.add_argument("--from", dest="start", required=True, metavar="STATE",
                   help="start: NAME=VALUE,… (coordinates left out are at rest) or a JSON/TOML file")
    p.add_argument("--to", dest="goal", required=True, metavar="STATE", help="goal, like --from")
    p.add_argument("--duration", type=_positive_float, required=True, metavar="T",
                   help="duration in seconds (the initial guess with --free-time)")
    p.add_argument("--via", action="append", metavar="POINT[@T]",
                   help="a waypoint of the flat output, e.g. px=0.5,py=0.8@1.5 (time optional: free) (repeatable; "
                        "default: none)")
    p.add_argument("--checkpoint", default=None,
                   help="plan with this learned model (flatres train …; default: none, see --model)")
    p.add_argument("--model", choices=["nominal", "true"], default=None,
                   help="plan with the nominal or the true model (default: nominal, or the --checkpoint's)")
    p.add_argument("--free-time", action="store_true", help="optimise the duration too")
    p.add_argument("--time-weight", type=float, default=0.0,
                   help="cost per second of duration with --free-time (default: %(default)s)")
    p.add_argument("--derivative", type=_count(1), default=None,
                   help="minimise the integral of the squared K-th derivative of the flat output (default: r)")
    p.add_argument("--segments", type=_count(1), default=6, help="spline segments (default: %(default)s)")
    p.add_argument("--state-bound", action="append", metavar="NAME=LO:HI",
                   help="bound a state coordinate along the plan (repeatable; default: none)")
    p.add_argument("--track", action="store_true",
                   help="also run the plan closed loop on the true plant with the flatness controller")
    _add_overrides(p, duration=False)
    p.add_argument("--out", required=True, help="output folder: plan.json, plan.png (and closed_loop.* with --track)")
    p.set_defaults(fn=cmd_plan)

    p = sub.add_parser("reproduce", help="reproduce the paper's experiment for a system", parents=[common])
    p.add_argument("system", help="a registered system, as `flatres list` prints them")
    p.add_argument("--part", choices=["open-loop", "closed-loop", "all", "planning", "curves", "baselines"],
                   required=True,
                   help="open-loop (Table 1), closed-loop (Table 2), both on one set of trained models, planning "
                        "(plans with each model executed on the true plant), curves (the learned open-loop error "
                        "against the number of trajectories and against measurement noise; the configuration's "
                        "curves settings), or baselines (the lower-triangular model against a structure-agnostic "
                        "one: one-step, open- and closed-loop errors, time per update, planning)")
    p.add_argument("--seeds", type=_count(1), default=None,
                   help="train and evaluate seeds 0 … N-1 (default: 30; 5 for --part curves)")
    p.add_argument("--nmpc-seeds", type=_count(0), default=None,
                   help="closed loop: run the NMPC baseline and the true-model rows on the first K seeds only "
                        "(default: all seeds)")
    _add_overrides(p)
    p.add_argument("--out", required=True, help="output folder (created; locked while the run lasts)")
    p.add_argument("--jobs", type=_count(1), default=None,
                   help="seeds run in parallel processes (default: 2, or 1 on a one-core machine); with --executor "
                        "ray: the CPUs of a local Ray (default: this machine's)")
    p.add_argument("--threads", type=_count(1), default=None,
                   help="torch threads of each parallel job (default: 1)")
    p.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="where the per-seed tasks run, local processes or Ray (pip install 'flatres[ray]') "
                        "(default: %(default)s)")
    p.add_argument("--address", default=None,
                   help="--executor ray: the address of an existing Ray cluster (default: start a local Ray)")
    p.add_argument("--allow-infeasible", action="store_true",
                   help="run references that fail their admission (singular, branch jump, input bounds) anyway")
    p.set_defaults(fn=cmd_reproduce)

    p = sub.add_parser("sweep", help="the experiments over a grid of settings × seeds, on local processes or Ray",
                       parents=[common])
    p.add_argument("system", help="a registered system, as `flatres list` prints them")
    p.add_argument("--grid", action="append", required=True, metavar="KEY=V1,V2,…",
                   help="sweep one setting by its dotted key (as --set) over the values, e.g. "
                        "--grid train.epochs=5,10,20 or --grid train.hidden=[16],[32,32] (repeatable: the product "
                        "of the grids is run)")
    p.add_argument("--part", choices=["open-loop", "closed-loop", "all"], required=True,
                   help="open-loop (Table 1), closed-loop (Table 2) or both, for every setting")
    p.add_argument("--seeds", type=_count(1), required=True, help="train and evaluate seeds 0 … N-1 per setting")
    p.add_argument("--nmpc-seeds", type=_count(0), default=None,
                   help="closed loop: run the NMPC baseline on the first K seeds only (default: all)")
    _add_overrides(p)
    p.add_argument("--out", required=True,
                   help="output folder (created; locked while the run lasts; its models/ and tasks/ are reused)")
    p.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="where the tasks run: local processes, or Ray (pip install 'flatres[ray]') (default: "
                        "%(default)s)")
    p.add_argument("--address", default=None,
                   help="--executor ray: the address of an existing Ray cluster (default: start a local Ray with "
                        "this machine's CPUs)")
    p.add_argument("--jobs", type=_count(1), default=None,
                   help="tasks at once: local processes (default: 2, or 1 on a one-core machine), or the CPUs of a "
                        "local Ray (default: this machine's)")
    p.add_argument("--threads", type=_count(1), default=None, help="torch threads of each task (default: 1)")
    p.add_argument("--allow-infeasible", action="store_true",
                   help="run references that fail their admission (singular, branch jump, input bounds) anyway")
    p.set_defaults(fn=cmd_sweep)

    p = sub.add_parser("export", help="the flatness controller with a trained model as standalone C (one .c file, "
                                      "a header, a harness and a Makefile)", parents=[common])
    p.add_argument("system", help="a registered system, as `flatres list` prints them")
    p.add_argument("--checkpoint", required=True, help="the trained residual (flatres train ...)")
    p.add_argument("--config", default=None, help="named configuration (default: the system's default)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="replace one setting by its dotted key, e.g. --set closed_loop.on_nonfinite=hold "
                        "(repeatable; VALUE is JSON or a string; default: none)")
    p.add_argument("--prefix", default=None,
                   help="name of the files and of every C symbol (default: flatres_SYSTEM)")
    p.add_argument("--out", required=True, help="output folder (created)")
    p.set_defaults(fn=cmd_export)
    return ap


argv_for_record: list[str] | None = None


def _warning_line(message, category, filename, lineno, file=None, line=None):
    print(f"flatres: warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``flatres`` command; returns the exit code (module docstring)."""
    global argv_for_record
    argv_for_record = argv
    raw = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in raw
    old_show = warnings.showwarning
    warnings.showwarning = _warning_line
    try:
        try:
            args = build_parser().parse_args(raw)
        except SystemExit as e:  # --help, or argparse's own exit
            return int(e.code or 0)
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
