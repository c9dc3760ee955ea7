"""Per-update latency of the learned flatness controllers and of the NMPCs, on the same state sequence.

    python benchmarks/controller_latency.py [--system quad2d] [--config paper] [--checkpoint PATH] [--steps N]
                                            [--set KEY=VALUE ...] [--no-nmpc] [--json PATH]

A closed loop of the learned flatness controller (the LQG design) on the first reference records the
sequence of measured states; every controller is then replayed on that same sequence
(the NMPC warm-starts along it as it would in closed loop) and its wall time per update
is measured with ``time.perf_counter_ns`` around the call.  The flatness controllers: the paper's design (when
the configuration gives its gains or poles; today's controller, the baseline of the ratios) and the sampled-data
LQG design, in generated C and interpreted, ``flat-mpc`` (the QP over the chain) in generated C, and
``flat-adaptive`` (the LQG design's update with the estimator of ``flatres.adapt``) in generated C.  The NMPCs:
the paper's and the strong one with IPOPT, and the strong one's problem with Fatrop and with the real-time
iteration (``sqp-rti``), each with its solver failures.  Prints medians, 95th percentiles, the ratio to the first
row and to the LQG design in C, measured in this same run, and which NMPC was the fastest.
Without ``--checkpoint`` a model is trained with seed 0 first (the latency does not
depend on the weights' values, only on the architecture).  ``--set KEY=VALUE`` changes one setting
of the configuration by its dotted key, as on the command line (``--set closed_loop.nmpc.horizon=50``,
``--set data.n_trajectories=500`` for a quicker model).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="quad2d", help="registered system (default: %(default)s)")
    ap.add_argument("--config", default=None, help="named configuration (default: the system's default)")
    ap.add_argument("--checkpoint", default=None,
                    help="a trained residual (flatres train ...; default: train one with seed 0 first)")
    ap.add_argument("--steps", type=int, default=None, help="updates to time (default: the whole reference)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="replace one setting by its dotted key (repeatable; default: none)")
    ap.add_argument("--no-nmpc", action="store_true", help="time the flatness controllers only (default: all)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file (default: none)")
    args = ap.parse_args(argv)

    from flatres.api import resolve_config
    from flatres.checkpoints import load_checkpoint
    from flatres.config import _parse_value
    from flatres.control.flat import FlatnessController
    from flatres.control.nmpc import NMPC
    from flatres.experiments.closed_loop import TimingStats, flat_design, simulate_closed_loop
    from flatres.experiments.reproduce import sample_data
    from flatres.flatmap import compose
    from flatres.plugins import get_system
    from flatres.train import train_residual

    plugin = get_system(args.system)
    sets = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            ap.error(f"--set expects KEY=VALUE with a dotted KEY, got {item!r}")
        sets[key] = _parse_value(value)
    cfg = resolve_config(plugin, args.config, overrides=sets)
    cl = cfg.closed_loop
    if cl is None:
        raise SystemExit(f"configuration {cfg.name} of {args.system} has no closed-loop settings")
    system = plugin.build(cfg)
    true = plugin.true_residual(cfg)
    if args.checkpoint:
        res, _ = load_checkpoint(args.checkpoint)
    else:
        print("training a model (seed 0) ...", file=sys.stderr)
        res, _ = train_residual(system, sample_data(plugin, cfg, 0), plugin.residual_structure(cfg), cfg.train, 0,
                                progress=False)
    ref = plugin.references(cfg)[0]
    K = int(round(ref.duration / cl.dt))
    if args.steps is not None:
        K = min(K, args.steps)
    jets = ref.jet(cl.dt * np.arange(K), system.r)
    fm = compose(system, res)
    xp0, up0 = system.pf_to_plant()(*fm.flat(jets[0]))
    x0, u0 = np.asarray(xp0).ravel(), np.asarray(up0).ravel()

    # 1. record the measured states of a closed loop with the learned flatness controller of the LQG design (the
    # controllers that hold their own input in their state, the LQG design and flat-mpc, then see the plant they
    # would drive; the paper's design and the NMPC read the measurement only)
    meas_log = []
    design = flat_design(system, cl, kind="lqg", residual=res, references=[ref], flat_map=fm)
    rec = FlatnessController(system, res, design, "observer", "c", flat_map=fm)
    rec_jets = ref.jet(cl.dt * np.arange(K) + rec.ref_offset, system.r)
    rec.reset(rec_jets[0])

    def recording(meas, jet):
        meas_log.append(meas.copy())
        return rec(meas, jet)

    short = ref.__class__(ref.name, ref.m, K * cl.dt, ref.expr, ref.description)
    simulate_closed_loop(system, true, recording, rec_jets, short, cl.dt, x0, meas_noise_std=cl.meas_noise_std,
                         input_noise_std=cl.input_noise_std, seed=0)
    meas_log = np.array(meas_log)

    def replay(ctrl, step_args):
        ts = np.empty(K, dtype=np.int64)
        clock = time.perf_counter_ns
        for k in range(K):
            m, a = meas_log[k], step_args[k]
            t0 = clock()
            ctrl(m, a)
            ts[k] = clock() - t0
        return ts

    from flatres.experiments.closed_loop import fast_nmpc_config, flat_mpc_horizon, with_strong_nmpc

    results = {}
    labels = {"c": "generated C, buffer API", "buffer": "interpreted, buffer API"}
    has_paper = any(g is not None for g in (cl.gains, cl.continuous_poles, cl.controller_poles))
    lqg = flat_design(system, cl, kind="lqg", residual=res, references=[ref], flat_map=fm)
    designs = ([("flat (paper design)", flat_design(system, cl, kind="paper"))] if has_paper else []) \
        + [("flat (LQG design)", lqg)]
    lqg_row = None
    for name, d in designs:
        for backend, label in labels.items():
            c = FlatnessController(system, res, d, "observer" if d.kind == "lqg" else cl.flat_state, backend,
                                   flat_map=fm)
            if backend == "c" and not c.backend_used.startswith("generated C"):
                label = c.backend_used
            js = ref.jet(cl.dt * np.arange(K) + c.ref_offset, system.r)
            c.reset(js[0])
            row = f"{name} [{label}]"
            results[row] = replay(c, js)
            if d.kind == "lqg" and backend == "c":
                lqg_row = row
    N_mpc = flat_mpc_horizon(lqg)
    c = FlatnessController(system, res, lqg, "observer", "c", flat_map=fm, mpc_horizon=N_mpc)
    tw = (cl.dt * np.arange(K) + c.ref_offset)[:, None] + cl.dt * np.arange(N_mpc)[None, :]
    js = ref.jet(tw.ravel(), system.r).reshape(K, -1)
    c.reset(js[0])
    results[f"flat-mpc [{N_mpc} steps; {c.backend_used.split(' (')[0]}]"] = replay(c, js)
    from flatres.adapt import AdaptiveFlatnessController

    # the LQG design's update with the estimator of flatres.adapt (θ = the network's last layers, updated every step)
    c = AdaptiveFlatnessController(system, res, lqg, cfg.adaptation.estimator if cfg.adaptation else None,
                                   cl.meas_noise_std, "c")
    js = ref.jet(cl.dt * np.arange(K) + c.ref_offset, system.r)
    c.reset(js[0])
    adaptive_row = (f"flat-adaptive (LQG design + estimator, n_θ = {c.adaptive.n_theta}) "
                    f"[{c.backend_used.split(' (')[0]}]")
    results[adaptive_row] = replay(c, js)
    if args.no_nmpc:
        nmpc_cases = ()
    strong = with_strong_nmpc(system, cfg, [ref]).closed_loop
    strong_cl = strong.model_copy(update={"nmpc": strong.nmpc_strong})
    failures = {}
    nmpc_rows = []
    fatrop = fast_nmpc_config(strong_cl).nmpc
    rti = strong.nmpc_strong.model_copy(update={"solver": "sqp-rti", "hessian": "gauss-newton"
                                                if strong.nmpc_strong.hessian == "limited-memory"
                                                else strong.nmpc_strong.hessian})
    if not args.no_nmpc:
        nmpc_cases = (("nmpc-paper", cl.nmpc), ("nmpc (strong, IPOPT)", strong.nmpc_strong),
                      (f"nmpc-fast ({fatrop.solver})", fatrop), ("nmpc (strong, sqp-rti)", rti))
    for label, ncfg in nmpc_cases:
        nmpc = NMPC(system, res, ncfg)
        N = ncfg.horizon
        t = np.arange(K)[:, None] * cl.dt + np.arange(N + 1)[None, :] * ncfg.dt
        windows = nmpc.reference_windows(ref, t, start=x0)
        nmpc.reset(x0, u0, windows[0])
        row = f"{label} [{N} steps of {ncfg.dt:g} s; {nmpc.backend}]"
        results[row] = replay(nmpc, windows)
        failures[label] = nmpc.failures
        nmpc_rows.append(row)
    base = next(iter(results))
    base_med = np.median(results[base])
    lqg_med = np.median(results[lqg_row])
    print(f"{args.system} ({cfg.name}), reference {ref.name}, {K} updates on the same state sequence")
    print(f"{'controller':100s} {'median':>10s} {'p95':>10s} {'/first':>9s} {'/LQG C':>9s}")
    table = {}
    for name, ts in results.items():
        st = TimingStats.of(ts)
        table[name] = st.model_dump() | {"ratio_to_first": float(np.median(ts) / base_med),
                                         "ratio_to_lqg_c": float(np.median(ts) / lqg_med)}
        print(f"{name:100s} {st.median * 1e6:8.2f}µs {st.p95 * 1e6:8.2f}µs {np.median(ts) / base_med:9.2f} "
              f"{np.median(ts) / lqg_med:9.1f}")
    print(f"flat-adaptive / LQG C: {np.median(results[adaptive_row]) / lqg_med:.2f} (medians, this run)")
    fastest = None
    if nmpc_rows:
        print("NMPC solver failures: " + ", ".join(f"{k} {v}" for k, v in failures.items()))
        fastest = min(nmpc_rows, key=lambda r: np.median(results[r]))
        print(f"fastest NMPC: {fastest.split(' [')[0]}, {np.median(results[fastest]) / lqg_med:.0f} times the LQG "
              "flatness controller's update (generated C)")
    if args.json:
        Path(args.json).write_text(json.dumps({"system": args.system, "config": cfg.name, "updates": K,
                                               "controllers": table, "solver_failures": failures,
                                               "fastest_nmpc": fastest, "adaptive_over_lqg_c":
                                                   float(np.median(results[adaptive_row]) / lqg_med)}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
