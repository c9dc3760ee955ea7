"""Planning time of a rest-to-rest quad2d manoeuvre with input constraints, beside python-control, in one run.

    python benchmarks/planning_latency.py [--system quad2d] [--plans 20] [--checkpoint PT] [--json FILE]

flatres plans ``--plans`` rest-to-rest manoeuvres (random goals 0.5–1.5 m away, 3 s, within the plant's thrust and
torque bounds) with the nominal model; the first plan builds the solver and is reported apart, the median and 95th
percentile are over the others.  python-control's ``point_to_point`` runs on the same nominal flat system (the
adapter ``flatres.interop.control``) for the same endpoints: unconstrained with the minimal polynomial basis (its
default, a linear solve), and with the same input bounds as ``trajectory_constraints`` and a cost on the inputs
(scipy's SLSQP).  With ``--checkpoint`` the same manoeuvres are also planned with that learned model, twice:
with the planner's default (``hessian="auto"``: IPOPT's limited-memory Hessian, the per-point constraints and their
Jacobian compiled to C) and with the exact Hessian of the expanded NLP; each first plan (the solver's build) is
reported apart.  Prints medians and the ratios to flatres's nominal median, measured in this same run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="quad2d")
    ap.add_argument("--plans", type=int, default=20)
    ap.add_argument("--checkpoint", default=None, help="a learned model's checkpoint to plan with too")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import control.flatsys as fs
    import scipy.optimize

    import flatres
    from flatres.interop.control import flat_system
    from flatres.planning import PlanRequest, endpoint, plan

    ex = flatres.system(args.system)
    fm = ex.compose(None)
    s = ex.model
    ys = list(s.substate_names[0])
    rng = np.random.default_rng(0)
    goals = []
    for _ in range(args.plans + 1):
        d = rng.normal(size=len(ys))
        goals.append(d / np.linalg.norm(d) * rng.uniform(0.5, 1.5))
    times = {"flatres": [], "pc-unconstrained": [], "pc-constrained": []}
    first = None
    for i, g in enumerate(goals):
        goal = {n: float(v) for n, v in zip(ys, g)}
        t0 = time.perf_counter()
        plan(fm, PlanRequest(start={}, goal=goal, duration=3.0), "nominal")
        dt = time.perf_counter() - t0
        if i == 0:
            first = dt
        else:
            times["flatres"].append(dt)
    firsts = {"flatres": first}
    costs: dict[str, list[float]] = {}
    if args.checkpoint:
        fl = ex.compose(args.checkpoint)
        for name, hess in (("flatres-learned", "auto"), ("flatres-learned-exact", "exact")):
            times[name] = []
            for i, g in enumerate(goals):
                goal = {n: float(v) for n, v in zip(ys, g)}
                t0 = time.perf_counter()
                res = plan(fl, PlanRequest(start={}, goal=goal, duration=3.0, hessian=hess), "learned")
                dt = time.perf_counter() - t0
                costs.setdefault(name, []).append(res.cost)
                if i:
                    times[name].append(dt)
                else:
                    firsts[name] = dt
            print(f"{name}: {res.backend}", flush=True)
    sysc = flat_system(fm)
    lo, hi = s.plant_input_bounds
    r = s.r
    # the plant's inputs as a function of the pure-feedback (x, u): quad2d's thrust is x_3[0], its torque u[1]
    pf2p = s.pf_to_plant()

    def plant_u(x, u):
        return np.asarray(pf2p(x, u)[1]).ravel()

    cons = [(scipy.optimize.NonlinearConstraint, plant_u, lo, hi)]
    failures = 0
    for g in goals[1:]:
        goal = {n: float(v) for n, v in zip(ys, g)}
        _, x0, u0 = endpoint(fm, {})
        _, xT, uT = endpoint(fm, goal)
        t0 = time.perf_counter()
        fs.point_to_point(sysc, 3.0, x0, u0, xT, uT)
        times["pc-unconstrained"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            traj = fs.point_to_point(sysc, np.linspace(0, 3.0, 31), x0, u0, xT, uT,
                                     basis=fs.PolyFamily(2 * (r + 1) + 4, 3.0), trajectory_constraints=cons,
                                     cost=lambda x, u: float(u @ u))
        times["pc-constrained"].append(time.perf_counter() - t0)
        failures += not getattr(traj, "success", True)
    base = float(np.median(times["flatres"]))
    print(f"{args.system}: {args.plans} rest-to-rest plans of 3 s with input bounds, nominal model")
    for name, v in firsts.items():
        print(f"{name}: first plan (builds the solver) {v * 1e3:.0f} ms")
    out = {"system": args.system, "plans": args.plans, "first_plan_s": first, "first_plans_s": firsts,
           "methods": {}}
    for name, ts in times.items():
        med, p95 = float(np.median(ts)), float(np.percentile(ts, 95))
        out["methods"][name] = {"median_s": med, "p95_s": p95, "ratio_to_flatres": med / base}
        print(f"  {name:22s} median {med * 1e3:8.2f} ms  p95 {p95 * 1e3:8.2f} ms  ratio {med / base:7.2f}")
    print(f"python-control constrained solves reported unsuccessful: {failures} of {args.plans}")
    if costs:
        a, b = np.array(costs["flatres-learned"]), np.array(costs["flatres-learned-exact"])
        out["learned_cost_rel_diff_max"] = float(np.max(np.abs(a - b) / np.abs(b)))
        print(f"learned model, default against exact Hessian: largest relative difference of the plans' costs "
              f"{out['learned_cost_rel_diff_max']:.2e} over {a.size} manoeuvres")
    out["pc_constrained_failures"] = failures
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
