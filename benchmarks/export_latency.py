"""Per-update latency of the exported C flatness controller, timed in C, beside the Python controller call.

    python benchmarks/export_latency.py [--system quad2d] [--config paper] [--checkpoint PATH] [--epochs 1]
                                        [--passes 200] [--py-passes 10] [--rounds 5] [--cflags "-O2 -fno-math-errno"]

A closed loop of the Python flatness controller (Section 6) on the circle records the measured
plant states of one period (1400 updates for quad2d ``paper``).  The controller is exported with
``flatres.control.export`` and its harness built with the Makefile's flags (or ``--cflags``).  Each
round then replays that same sequence

* in C: ``harness bench`` makes ``--passes`` passes (each from init) and times every update with
  ``clock_gettime(CLOCK_MONOTONIC)``;
* in Python: ``FlatnessController.__call__`` with the generated C through CasADi's buffer API
  (the fast path of ``flatres.control.fast``), ``--py-passes`` passes, every call timed with
  ``time.perf_counter_ns``.

Printed: per round the medians and their ratio, and the median over rounds; the largest
difference between the C and the Python inputs on the sequence.  Without ``--checkpoint`` a model
of the configuration's architecture is trained for ``--epochs`` epochs with seed 0 (the latency
depends on the architecture, not on the weights' values).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="quad2d")
    ap.add_argument("--config", default=None)
    ap.add_argument("--checkpoint", default=None, help="a trained residual (flatres train ...)")
    ap.add_argument("--epochs", type=int, default=1, help="without --checkpoint: epochs of the model trained here")
    ap.add_argument("--passes", type=int, default=200, help="C: passes over the sequence per round")
    ap.add_argument("--py-passes", type=int, default=10, help="Python: passes over the sequence per round")
    ap.add_argument("--rounds", type=int, default=5, help="alternating C and Python rounds")
    ap.add_argument("--cflags", default=None, help="compiler flags of the harness (default: the Makefile's)")
    ap.add_argument("--out", default=None, help="keep the export in this folder (default: a temporary one)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)

    import torch

    from flatres.checkpoints import load_checkpoint
    from flatres.config import with_overrides
    from flatres.control.export import CFLAGS, export_controller
    from flatres.control.flat import FlatnessController
    from flatres.experiments.closed_loop import TimingStats, flat_design, simulate_closed_loop
    from flatres.experiments.reproduce import sample_data
    from flatres.plugins import get_system
    from flatres.train import train_residual

    torch.set_num_threads(1)
    plugin = get_system(args.system)
    cfg = plugin.config(args.config)
    cl = cfg.closed_loop
    if cl is None:
        raise SystemExit(f"configuration {cfg.name} of {args.system} has no closed-loop settings")
    system = plugin.build(cfg)
    if args.checkpoint:
        res, _ = load_checkpoint(args.checkpoint)
        model = f"checkpoint {args.checkpoint}"
    else:
        print(f"training a model (seed 0, {args.epochs} epoch(s)) ...", file=sys.stderr)
        tcfg = with_overrides(cfg, {"train.epochs": args.epochs})
        res, _ = train_residual(system, sample_data(plugin, tcfg, 0), plugin.residual_structure(tcfg), tcfg.train, 0,
                                progress=False)
        model = f"trained here: seed 0, {args.epochs} epoch(s), hidden {cfg.train.hidden} {cfg.train.activation}"
    ref = next((r for r in plugin.references(cfg) if r.name == "circle"), plugin.references(cfg)[0])
    K = int(round(ref.duration / cl.dt))
    jets = ref.jet(cl.dt * np.arange(K), system.r)

    def controller(backend):
        return FlatnessController(system, res, flat_design(system, cl), cl.flat_state, backend,
                                  on_nonfinite=cl.on_nonfinite)

    # the sequence: measurements of a closed loop of the Python controller on the true plant
    rec = controller("c")
    rec.reset(jets[0])
    xp0, _ = system.pf_to_plant()(*rec.flat_map.flat(jets[0]))
    meas_log = []

    def recording(m, jet):
        meas_log.append(np.array(m, float))
        return rec(m, jet)

    simulate_closed_loop(system, plugin.true_residual(cfg), recording, jets, dataclasses.replace(ref), cl.dt,
                         np.asarray(xp0).ravel(), meas_noise_std=cl.meas_noise_std,
                         input_noise_std=cl.input_noise_std, seed=0)
    meas = np.array(meas_log)

    cflags = tuple(shlex.split(args.cflags)) if args.cflags is not None else CFLAGS
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        ex = export_controller(controller("function"), out)
        t0 = time.perf_counter()
        ex.build(cflags=cflags)
        build_s = time.perf_counter() - t0

        py = controller("c")
        if not py.backend_used.startswith("generated C"):
            print(f"note: the Python controller runs {py.backend_used}", file=sys.stderr)
        py.reset(jets[0])
        U_py = np.array([py(meas[k], jets[k]) for k in range(K)])
        U_c = ex.run(jets[0], meas, jets).u
        max_diff = float(np.abs(U_c - U_py).max())

        def replay_python(passes):
            ts = np.empty(passes * K, dtype=np.int64)
            clock = time.perf_counter_ns
            j = 0
            for _ in range(passes):
                py.reset(jets[0])
                for k in range(K):
                    m, a = meas[k], jets[k]
                    t0 = clock()
                    py(m, a)
                    ts[j] = clock() - t0
                    j += 1
            return ts

        rounds = []
        for _ in range(args.rounds):
            c = ex.bench(jets[0], meas, jets, args.passes)
            p = TimingStats.of(replay_python(args.py_passes))
            rounds.append({"c_median_ns": c["median_ns"], "c_p95_ns": c["p95_ns"],
                           "c_median_pass_mean_ns": c["median_pass_mean_ns"],
                           "python_median_ns": p.median * 1e9, "python_p95_ns": p.p95 * 1e9,
                           "ratio": p.median * 1e9 / c["median_ns"]})

    print(f"{args.system} ({cfg.name}), reference {ref.name}: {K} updates on one recorded closed-loop sequence; "
          f"model {model}")
    print(f"CPU {_cpu()}; harness built with: {' '.join(ex.compile_command(cflags=cflags))} ({build_s:.1f} s)")
    print(f"C: {args.passes} passes ({args.passes * K} updates) per round; Python: {args.py_passes} passes "
          f"({args.py_passes * K} calls) per round, FlatnessController.__call__ [{py.backend_used}, buffer API]")
    print(f"max |u_C - u_Python| over the sequence: {max_diff:.3g}")
    print(f"{'round':>5s} {'C median':>10s} {'C p95':>10s} {'C pass mean':>12s} {'Py median':>10s} {'Py p95':>10s} "
          f"{'ratio':>7s}")
    for i, r in enumerate(rounds):
        print(f"{i:5d} {r['c_median_ns'] / 1e3:8.3f}µs {r['c_p95_ns'] / 1e3:8.3f}µs "
              f"{r['c_median_pass_mean_ns'] / 1e3:10.3f}µs {r['python_median_ns'] / 1e3:8.3f}µs "
              f"{r['python_p95_ns'] / 1e3:8.3f}µs {r['ratio']:7.2f}")
    med = {k: float(np.median([r[k] for r in rounds])) for k in rounds[0]}
    print(f"{'all':>5s} {med['c_median_ns'] / 1e3:8.3f}µs {med['c_p95_ns'] / 1e3:8.3f}µs "
          f"{med['c_median_pass_mean_ns'] / 1e3:10.3f}µs {med['python_median_ns'] / 1e3:8.3f}µs "
          f"{med['python_p95_ns'] / 1e3:8.3f}µs {med['ratio']:7.2f}   (medians over rounds)")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "system": args.system, "config": cfg.name, "reference": ref.name, "updates": K, "model": model,
            "cpu": _cpu(), "cflags": list(cflags), "max_abs_input_difference": max_diff,
            "python_backend": py.backend_used, "rounds": rounds, "median_over_rounds": med}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
