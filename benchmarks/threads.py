"""Wall time of ``flatres train`` on an idle machine and beside a CPU-bound process, per torch thread count.

    python benchmarks/threads.py [--system quad2d] [--threads default,2] [--busy 1] [--repeat 1] [--json PATH]

For each thread setting (``default``: no ``--threads``, what the command does by itself; or a number)
the training of the residual ``Δ̂_Θ`` (Section 5) runs as its own ``flatres train SYSTEM --quiet``
process, first alone ("idle"), then while this script keeps ``--busy`` other processes busy with a
pure-Python loop ("busy"; they are ended by their PID when the training is done).  Reported per
setting: the wall time of the whole command, its CPU time and the training time it reports
(``wall_time_s``), idle and busy, and their ratio.  The machine's load average before each run is
printed too: on a shared machine "idle" means without the loop of this script, not without everything
else, and under ``nice`` the training and the loop share what the machine's other work leaves over.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BUSY_LOOP = "while True:\n    pass\n"


def _flatres() -> list[str]:
    exe = Path(sys.executable).with_name("flatres")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "flatres.cli"]


def _train(system: str, threads: str, out: Path, extra: list[str]) -> dict:
    cmd = [*_flatres(), "train", system, "--quiet", "--out", str(out), *extra]
    if threads != "default":
        cmd += ["--threads", threads]
    load = os.getloadavg()[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()}")
    report = json.loads(proc.stdout)
    return {"command": " ".join(cmd), "wall_s": wall, "cpu_s": cpu, "train_s": float(report["wall_time_s"]),
            "load_before": load}


def _busy(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(n)]


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="quad2d")
    ap.add_argument("--threads", default="default",
                    help="comma-separated thread settings: 'default' (no --threads) or numbers (default: default)")
    ap.add_argument("--busy", type=int, default=1, help="CPU-bound processes beside the busy runs (default: 1)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each (setting, idle/busy) (default: 1)")
    ap.add_argument("--json", default=None, help="also write the measurements to this JSON file")
    ap.add_argument("train_args", nargs=argparse.REMAINDER,
                    help="after --: more options of flatres train (e.g. -- --epochs 5)")
    args = ap.parse_args(argv)
    extra = [a for a in args.train_args if a != "--"]
    settings = [t.strip() for t in args.threads.split(",") if t.strip()]
    results = []
    print(f"flatres train {args.system} {' '.join(extra)}: {os.cpu_count()} CPUs, {args.busy} busy process(es) "
          f"in the busy runs", flush=True)
    with tempfile.TemporaryDirectory(prefix="flatres-threads-") as tmp:
        for threads in settings:
            for k in range(args.repeat):
                idle = _train(args.system, threads, Path(tmp) / "idle.pt", extra)
                procs = _busy(args.busy)
                try:
                    time.sleep(1.0)  # let the loop take its core
                    busy = _train(args.system, threads, Path(tmp) / "busy.pt", extra)
                finally:
                    _stop(procs)
                row = {"threads": threads, "run": k, "idle": idle, "busy": busy,
                       "ratio_wall": busy["wall_s"] / idle["wall_s"], "ratio_train": busy["train_s"] / idle["train_s"]}
                results.append(row)
                print(f"threads {threads:>7s}: idle {idle['wall_s']:7.1f} s (training {idle['train_s']:6.1f} s, CPU "
                      f"{idle['cpu_s']:6.1f} s, load {idle['load_before']:.1f}); busy {busy['wall_s']:7.1f} s "
                      f"(training {busy['train_s']:6.1f} s, CPU {busy['cpu_s']:6.1f} s, load "
                      f"{busy['load_before']:.1f}); busy/idle {row['ratio_wall']:.2f} (training "
                      f"{row['ratio_train']:.2f})", flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"system": args.system, "cpus": os.cpu_count(), "busy": args.busy,
                                               "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
