"""Per-update latency of the learned flatness controller and of the NMPC, on the same state sequence.

    python benchmarks/controller_latency.py [--system quad2d] [--config paper] [--checkpoint PATH] [--steps N]
                                            [--set KEY=VALUE ...] [--json PATH]

A closed loop of the learned flatness controller on the first reference records the
sequence of measured states; every controller is then replayed on that same sequence
(the NMPC warm-starts along it as it would in closed loop) and its wall time per update
is measured with ``time.perf_counter_ns`` around the call.  Prints medians, 95th
percentiles and the ratio to the flatness controller measured in this same run.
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

    # 1. record the measured states of a closed loop with the learned flatness controller
    meas_log = []
    rec = FlatnessController(system, res, flat_design(system, cl), cl.flat_state, "c")
    rec.reset(jets[0])

    def recording(meas, jet):
        meas_log.append(meas.copy())
        return rec(meas, jet)

    short = ref.__class__(ref.name, ref.m, K * cl.dt, ref.expr, ref.description)
    simulate_closed_loop(system, true, recording, jets, short, cl.dt, x0, meas_noise_std=cl.meas_noise_std,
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

    results = {}
    labels = {"c": "generated C, buffer API", "buffer": "interpreted, buffer API", "function": "interpreted, call"}
    for backend, label in labels.items():
        c = FlatnessController(system, res, flat_design(system, cl), cl.flat_state, backend)
        if backend == "c" and not c.backend_used.startswith("generated C"):
            label = c.backend_used
        c.reset(jets[0])
        results[f"flat-learned [{label}]"] = replay(c, jets)
    from flatres.experiments.closed_loop import with_strong_nmpc

    strong = with_strong_nmpc(system, cfg, [ref]).closed_loop.nmpc_strong
    failures = {}
    for label, ncfg in (("nmpc-paper", cl.nmpc), ("nmpc (strong)", strong)):
        nmpc = NMPC(system, res, ncfg)
        N = ncfg.horizon
        t = np.arange(K)[:, None] * cl.dt + np.arange(N + 1)[None, :] * ncfg.dt
        windows = nmpc.reference_windows(ref, t, start=x0)
        nmpc.reset(x0, u0, windows[0])
        results[f"{label} [{N} steps of {ncfg.dt:g} s; {nmpc.backend}]"] = replay(nmpc, windows)
        failures[label] = nmpc.failures
    base = next(iter(results))
    base_med = np.median(results[base])
    print(f"{args.system} ({cfg.name}), reference {ref.name}, {K} updates on the same state sequence")
    print(f"{'controller':100s} {'median':>10s} {'p95':>10s} {'ratio':>9s}")
    table = {}
    for name, ts in results.items():
        st = TimingStats.of(ts)
        table[name] = st.model_dump() | {"ratio_to_flat_c": float(np.median(ts) / base_med)}
        print(f"{name:100s} {st.median * 1e6:8.2f}µs {st.p95 * 1e6:8.2f}µs {np.median(ts) / base_med:9.1f}")
    print("NMPC solver failures: " + ", ".join(f"{k} {v}" for k, v in failures.items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"system": args.system, "config": cfg.name, "updates": K,
                                               "controllers": table}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
