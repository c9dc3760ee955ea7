"""Arms from URDFs with the manipulator plugin's robot-derived defaults: open and closed loop, NMPC build time.

    python benchmarks/arms.py ROBOT --out DIR [--part open-loop|closed-loop|all] [--seeds N] [--nmpc-seeds K]
                              [--jobs J] [--n-trajectories N] [--duration S] [--set KEY=VALUE ...]

``ROBOT`` is ``four-link`` (the planar 4-link arm of ``flatres_manipulator.planar``: lengths 0.4/0.35/0.3/0.25 m,
masses 2/1.5/1/0.5 kg, efforts 80/40/15/5 N m, 3 rad/s; its URDF is written into ``DIR``), ``arm3`` (the
shipped arm), ``ur5`` or ``panda`` (the optional extra ``flatres[robots]``, example-robot-data).  Every robot
runs the plugin's default configuration with only its URDF (and, for UR5 and Panda, the named configuration's
tool frame and payload) set: friction, boxes, references, horizons and controllers come from the robot.

The experiments are those of ``flatres reproduce manipulator``, through the same functions
(:func:`flatres.experiments.reproduce.run_open_loop`, :func:`flatres.experiments.closed_loop.run_closed_loop`),
and write the same ``open_loop.json``/``.md``/``.png`` and ``closed_loop.*`` into ``DIR``.  At the end one line
per reference summarises them: the open-loop errors over the growth horizon (nominal, true, learned mean ± std,
the ratio nominal / learned), the closed-loop errors (flat-nominal, flat-learned, NMPC with the learned model),
the NMPC's build time and the median time per update of both controllers.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np


def robot_config(robot: str, out: Path):
    """The plugin's configuration for ``robot`` (module docstring)."""
    from flatres.plugins import get_system

    plugin = get_system("manipulator")
    if robot == "arm3":
        return plugin, plugin.config("default")
    if robot == "four-link":
        from flatres_manipulator.planar import four_link_urdf

        out.mkdir(parents=True, exist_ok=True)
        path = out / "four_link.urdf"
        path.write_text(four_link_urdf())
        cfg = plugin.config("default")
        return plugin, cfg.model_validate({**cfg.model_dump(), "name": "four-link",
                                           "params": {**cfg.params, "urdf": str(path.resolve())}})
    if robot in ("ur5", "panda"):
        cfgs = plugin.configs()
        if robot not in cfgs:
            raise SystemExit(f"{robot}: install the optional extra: pip install -e .[robots]")
        return plugin, cfgs[robot]
    raise SystemExit(f"unknown robot {robot!r}; choose four-link, arm3, ur5 or panda")


def _num(x) -> float:
    """A number of the results' JSON, where a diverged error is ``null``: NaN for it."""
    return float("nan") if x is None else float(x)


def _mean(v: list) -> float:
    return float(np.mean([_num(x) for x in v])) if v else float("nan")


def _fmt(x) -> str:
    x = _num(x)
    if not np.isfinite(x):
        return "diverged"
    return f"{x:.3g}" if abs(x) >= 1e-3 else f"{x:.2e}"


def summary(out: Path) -> list[str]:
    """One line per reference from the results in ``out`` (module docstring)."""
    lines = []
    ol = json.loads((out / "open_loop.json").read_text()) if (out / "open_loop.json").is_file() else None
    cl = json.loads((out / "closed_loop.json").read_text()) if (out / "closed_loop.json").is_file() else None
    refs = [r["reference"] for r in (ol or cl)["rows"]]
    for ref in dict.fromkeys(refs):
        parts = [ref]
        if ol:
            row = {r["model"]: r for r in ol["rows"] if r["reference"] == ref}
            n, t, lr = row["nominal"], row["true"], row["learned"]
            parts.append(f"open loop over {n['horizon_s']:.2f} s: nominal {_fmt(n['error_mean'])}, true "
                         f"{_fmt(t['error_mean'])}, learned {_fmt(lr['error_mean'])} ± {_fmt(lr['error_std'])} "
                         f"(n={lr['n_seeds']}; nominal/learned {_num(n['error_mean']) / _num(lr['error_mean']):.1f}x)")
            for h, v in sorted(lr["errors_at"].items(), key=lambda kv: float(kv[0])):
                parts.append(f"e({h} s) nominal {_fmt(_mean(n['errors_at'][h]))} learned {_fmt(_mean(v))}")
            failed = [a for a in ol["acceptance"] if not a["accepted"]]
            parts.append(f"acceptance ratio median {np.median([a['ratio'] for a in ol['acceptance']]):.3g}, "
                         f"{len(failed)} failed")
        if cl:
            rows = {r["controller"]: r for r in cl["rows"] if r["reference"] == ref}
            trows = {r["controller"]: r for r in cl["true_model_rows"] if r["reference"] == ref}
            txt = "closed loop: " + ", ".join(f"{k} {_fmt(v['error_mean'])}" for k, v in rows.items())
            txt += "".join(f", {k} {_fmt(v['error_mean'])}" for k, v in trows.items())
            if "nmpc" in rows and "flat-learned" in rows:
                txt += (f" (flat-learned / NMPC "
                        f"{_num(rows['flat-learned']['error_mean']) / _num(rows['nmpc']['error_mean']):.2f})")
                b = rows["nmpc"]
                txt += (f"; NMPC build {b['build_time_s']:.1f} s ({b['build']['hessian']}, {b['build']['jit_reason']}),"
                        f" update median {b['time_per_update_s']['median'] * 1e3:.1f} ms; flat update median "
                        f"{rows['flat-learned']['time_per_update_s']['median'] * 1e6:.1f} µs")
            parts.append(txt)
        lines.append(" | ".join(parts))
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("robot", choices=["four-link", "arm3", "ur5", "panda"])
    ap.add_argument("--out", required=True)
    ap.add_argument("--part", choices=["open-loop", "closed-loop", "all"], default="all")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--nmpc-seeds", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--n-trajectories", type=int, default=None)
    ap.add_argument("--duration", type=float, default=None, help="evaluate the first S seconds of each reference")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="dotted override (as flatres)")
    args = ap.parse_args(argv)

    from flatres.config import _parse_value, with_overrides
    from flatres.experiments.closed_loop import run_closed_loop
    from flatres.experiments.reproduce import run_open_loop

    out = Path(args.out)
    plugin, cfg = robot_config(args.robot, out)
    sets = {}
    if args.n_trajectories is not None:
        sets["data.n_trajectories"] = args.n_trajectories
    if args.duration is not None:
        for i in range(len(cfg.references)):
            sets[f"references.{i}.duration"] = args.duration
    for item in args.set:
        k, _, v = item.partition("=")
        sets[k] = _parse_value(v)
    if sets:
        cfg = with_overrides(cfg, sets)
    command = "python benchmarks/arms.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    t0 = time.perf_counter()
    if args.part in ("open-loop", "all"):
        run_open_loop("manipulator", cfg, args.seeds, out, jobs=args.jobs, command=command, progress=False)
    if args.part in ("closed-loop", "all"):
        run_closed_loop("manipulator", cfg, args.seeds, args.nmpc_seeds, out, jobs=args.jobs, command=command,
                        progress=False)
    print(f"{args.robot} ({time.perf_counter() - t0:.0f} s): {command}")
    for line in summary(out):
        print("  " + line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
