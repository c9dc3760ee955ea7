"""Command line: ``flatres list | check | train | reproduce``."""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
from pathlib import Path

import numpy as np


def _system_and_config(name: str, config: str | None, overrides: argparse.Namespace):
    from .plugins import get_system

    plugin = get_system(name)
    cfg = plugin.config(config)
    upd_data, upd_train = {}, {}
    if getattr(overrides, "n_trajectories", None) is not None:
        upd_data["n_trajectories"] = overrides.n_trajectories
    if getattr(overrides, "epochs", None) is not None:
        upd_train["epochs"] = overrides.epochs
    if getattr(overrides, "targets", None) is not None:
        upd_train["targets"] = overrides.targets
    if getattr(overrides, "loss", None) is not None:
        upd_train["loss"] = overrides.loss
    if upd_data or upd_train:
        cfg = cfg.model_validate({**cfg.model_dump(), "data": {**cfg.data.model_dump(), **upd_data},
                                  "train": {**cfg.train.model_dump(), **upd_train}})
    if getattr(overrides, "urdf", None) is not None:
        if "urdf" not in cfg.params:
            raise ValueError(f"system {name} takes no URDF (--urdf is for systems built from one)")
        path = Path(overrides.urdf)
        if not path.is_file():
            raise FileNotFoundError(f"--urdf {overrides.urdf}: no such file")
        cfg = cfg.model_validate({**cfg.model_dump(), "params": {**cfg.params, "urdf": str(path.resolve())}})
    if getattr(overrides, "duration", None) is not None:
        refs = [{**rc.model_dump(), "duration": overrides.duration} for rc in cfg.references]
        cfg = cfg.model_validate({**cfg.model_dump(), "references": refs})
    return plugin, cfg


def cmd_list(args) -> int:
    """``flatres list``: the registered systems (entry-point group ``flatres``) with m, r and configurations."""
    from .plugins import registry

    reg = registry()
    if not reg:
        print("no systems registered (entry-point group 'flatres')")
        return 1
    for name, sp in sorted(reg.items()):
        cfgs = sp.configs()
        s = sp.build(sp.config())
        print(f"{name:12s} m={s.m} r={s.r}  configs: {', '.join(sorted(cfgs))} (default {sp.default_config})")
        print(f"{'':12s} {sp.description}")
    return 0


def _parse_box(items: list[str]) -> dict[str, tuple[float, float]]:
    out = {}
    for it in items or []:
        try:
            name, rng = it.split("=", 1)
            lo, hi = (float(v) for v in rng.split(":"))
        except ValueError:
            raise SystemExit(f"flatres: --box expects NAME=LO:HI (for example F=-2:15), got {it!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise SystemExit(f"flatres: --box {it!r}: need finite LO <= HI")
        out[name] = (lo, hi)
    return out


def cmd_check(args) -> int:
    """``flatres check``: Assumption 2 (regularity) and Assumption 3 (consistency of h_k) over a box."""
    from .regularity import check_model, sample_region

    plugin, cfg = _system_and_config(args.system, args.config, args)
    system = plugin.build(cfg)
    box = dict(plugin.check_region(cfg))
    extra = _parse_box(args.box)
    unknown = [k for k in extra if k not in system.coordinate_names]
    if unknown:
        raise SystemExit(f"flatres: --box names {unknown}; coordinates of {system.name} are "
                         f"{system.coordinate_names}")
    box.update(extra)
    pts = sample_region(system, box, args.points, seed=args.seed)
    rep = check_model(system, pts)
    if args.json:
        print(rep.model_dump_json(indent=2))
        return 0 if rep.ok else 2
    print(f"system {system.name} (m={system.m}, r={system.r}), {rep.n_points} points in the box:")
    for c in system.coordinate_names:
        print(f"  {c:8s} [{box[c][0]:g}, {box[c][1]:g}]")
    print("\nregularity (Assumption 2): D_{x_{i+1}} f̄_i")
    print(f"  {'block':>5s} {'wrt':>5s} {'min |det|':>12s} {'max cond':>12s} {'singular':>9s}")
    for b in rep.regularity:
        print(f"  {b.block:5d} {b.wrt:>5s} {b.min_abs_det:12.4g} {b.max_cond:12.4g} {b.n_singular:9d}")
    print("\nconsistency (Assumption 3): max ‖h_k(x_1..x_k, f̄_k(..)) − x_{k+1}‖")
    print(f"  {'k':>5s} {'max error':>12s} {'failed':>9s}")
    for c in rep.consistency:
        print(f"  {c.k:5d} {c.max_error:12.3g} {c.n_failed:9d}")
    if rep.ok:
        print("\nall points regular and consistent")
        return 0
    print(f"\n{rep.n_failed} of {rep.n_points} points fail; singular set:")
    for s in rep.singular_set:
        print(f"  {s}")
    print("examples:")
    for p in rep.failing_examples[:3]:
        print("  " + ", ".join(f"{n}={v:.4g}" for n, v in zip(rep.coordinates, p)))
    return 2


def cmd_train(args) -> int:
    """``flatres train``: sample plant data and fit Δ̂_Θ (Section 5, eq. loss-fn); writes a checkpoint."""
    import torch

    from .experiments.reproduce import sample_data
    from .train import save_checkpoint, train_residual

    plugin, cfg = _system_and_config(args.system, args.config, args)
    system = plugin.build(cfg)
    if args.threads:
        torch.set_num_threads(args.threads)
    data = sample_data(plugin, cfg, args.seed)
    print(f"{system.name} ({cfg.name}): {data.n_transitions} transitions, {cfg.train.epochs} epochs, "
          f"seed {args.seed}", file=sys.stderr)
    res, rep = train_residual(system, data, plugin.residual_structure(cfg), cfg.train, args.seed,
                              progress=None if not args.quiet else False)
    out = Path(args.out) if args.out else Path("results") / f"{system.name}-{cfg.name}-seed{args.seed}.pt"
    save_checkpoint(out, res, system=system.name, config=cfg.model_dump(mode="json"), report=rep)
    print(json.dumps({"checkpoint": str(out), "wall_time_s": round(rep.wall_time_s, 2),
                      "train_loss": rep.train_loss[-1], "val_loss": rep.val_loss[-1],
                      "n_train": rep.n_train, "n_val": rep.n_val}, indent=2))
    return 0


def cmd_reproduce(args) -> int:
    """``flatres reproduce``: the paper's open-loop (Table 1) and closed-loop (Table 2) experiments."""
    from .experiments.reproduce import run_open_loop

    plugin, cfg = _system_and_config(args.system, args.config, args)
    command = "flatres " + " ".join(shlex.quote(a) for a in (argv_for_record or sys.argv[1:]))
    out = Path(args.out)
    bad = []
    if args.part in ("open-loop", "all"):
        res = run_open_loop(plugin.name, cfg, args.seeds, out, jobs=args.jobs, command=command)
        print((out / "open_loop.md").read_text())
        print(f"wrote {out / 'open_loop.json'}, {out / 'open_loop.md'}, {out / 'open_loop.png'}")
        bad += [r for r in res.rows if not np.isfinite(r.error_mean)]
    if args.part in ("closed-loop", "all"):
        from .experiments.closed_loop import run_closed_loop

        nmpc_seeds = args.seeds if args.nmpc_seeds is None else args.nmpc_seeds
        res = run_closed_loop(plugin.name, cfg, args.seeds, nmpc_seeds, out, jobs=args.jobs, command=command)
        print((out / "closed_loop.md").read_text())
        print(f"wrote {out / 'closed_loop.json'}, {out / 'closed_loop.md'}, {out / 'closed_loop.png'}")
        bad += [r for r in res.rows if not np.isfinite(r.error_mean)]
    return 1 if bad else 0


def _add_overrides(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="named configuration (default: the system's default)")
    p.add_argument("--n-trajectories", type=int, default=None, help="override the number of data trajectories")
    p.add_argument("--epochs", type=int, default=None, help="override the number of training epochs")
    p.add_argument("--targets", choices=["euler", "rk4"], default=None,
                   help="residual targets: the paper's Euler finite difference or the RK4 one")
    p.add_argument("--urdf", default=None, help="robot description for systems built from a URDF (manipulator)")
    p.add_argument("--duration", type=float, default=None,
                   help="evaluate only the first S seconds of every reference (default: one period)")
    p.add_argument("--loss", choices=["normalised", "raw"], default=None,
                   help="training loss scale: per-output normalised (default) or raw, as the published code")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``flatres`` command."""
    ap = argparse.ArgumentParser(prog="flatres", description="learn flatness-preserving residual dynamics")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list", help="list registered systems").set_defaults(fn=cmd_list)

    p = sub.add_parser("check", help="regularity (Assumption 2) and consistency (Assumption 3) of a system")
    p.add_argument("system")
    _add_overrides(p)
    p.add_argument("--box", action="append", metavar="NAME=LO:HI",
                   help="override the range of one coordinate, e.g. --box F=-2:15 (repeatable)")
    p.add_argument("--points", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(fn=cmd_check)

    p = sub.add_parser("train", help="sample data and train one residual model")
    p.add_argument("system")
    _add_overrides(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="checkpoint path (default results/SYSTEM-CONFIG-seedS.pt)")
    p.add_argument("--threads", type=int, default=None, help="torch threads")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(fn=cmd_train)

    p = sub.add_parser("reproduce", help="reproduce the paper's experiment for a system")
    p.add_argument("system")
    p.add_argument("--part", choices=["open-loop", "closed-loop", "all"], required=True)
    p.add_argument("--seeds", type=int, default=30)
    p.add_argument("--nmpc-seeds", type=int, default=None,
                   help="closed loop: run the NMPC baseline on the first K seeds only (default: all)")
    _add_overrides(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="parallel seeds")
    p.set_defaults(fn=cmd_reproduce)
    return ap


argv_for_record: list[str] | None = None


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``flatres`` command."""
    global argv_for_record
    argv_for_record = argv
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (KeyError, ValueError, FileNotFoundError, FloatingPointError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        print(f"flatres: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
