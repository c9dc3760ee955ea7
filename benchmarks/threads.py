"""Wall time of ``flatres train`` on an idle machine and beside a CPU-bound process, per torch thread count; and
(``--api``) the command line against the Python API on the same data.

    python benchmarks/threads.py [--system quad2d] [--threads default,2] [--busy 1] [--repeat 1] [--json PATH]
    python benchmarks/threads.py --api [--system quad2d] [--repeat 1] [--json PATH] [-- --epochs 5 ...]

For each thread setting (``default``: no ``--threads``, what the command does by itself; or a number)
the training of the residual ``Δ̂_Θ`` (Section 5) runs as its own ``flatres train SYSTEM --quiet``
process, first alone ("idle"), then while this script keeps ``--busy`` other processes busy with a
pure-Python loop ("busy"; they are ended by their PID when the training is done).  Reported per
setting: the wall time of the whole command, its CPU time and the training time it reports
(``wall_time_s``), idle and busy, and their ratio.  The machine's load average before each run is
printed too: on a shared machine "idle" means without the loop of this script, not without everything
else, and under ``nice`` the training and the loop share what the machine's other work leaves over.

``--api`` times, in one run and alternating, ``flatres train SYSTEM --quiet`` (its own process, default threads)
and ``flatres.system(SYSTEM, overrides=…).fit(data)`` in this process on the same data (the configuration's
sampling with the same seed: the same ``--n-trajectories``, ``--epochs`` and ``--seed`` go to both), with the
API's default (one torch thread, as the command line) and with ``threads=`` this process's torch default (what
the API did before it set a default).  Reported: the training time each reports (``wall_time_s``), the command's
wall time, their ratios, and whether both trainings end at the same loss (the same data and seed).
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
            "load_before": load, "train_loss": report.get("train_loss")}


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


def _api_overrides(extra: list[str]) -> tuple[dict, int]:
    """The dotted overrides and the seed that the ``flatres train`` options of ``extra`` stand for."""
    keys = {"--n-trajectories": ("data.n_trajectories", int), "--epochs": ("train.epochs", int)}
    out, seed, it = {}, 0, iter(extra)
    for a in it:
        if a in keys:
            key, typ = keys[a]
            out[key] = typ(float(next(it)))
        elif a == "--seed":
            seed = int(next(it))
        elif a == "--set":
            k, _, v = next(it).partition("=")
            out[k] = json.loads(v) if v[:1] in "[{0123456789-.tfn" else v
        else:
            raise SystemExit(f"--api: option {a!r} of flatres train has no API equivalent here")
    return out, seed


def _api_fit(system: str, extra: list[str], threads: int | None) -> dict:
    """``fit`` through the Python API on the data ``flatres train`` samples with the same options."""
    import flatres

    overrides, seed = _api_overrides(extra)
    exp = flatres.system(system, overrides=overrides)
    data = exp.simulate(seed)
    t0 = time.perf_counter()
    _, rep = exp.fit(data, seed=seed, threads=threads)
    return {"call_s": time.perf_counter() - t0, "train_s": float(rep.wall_time_s), "train_loss": rep.train_loss[-1],
            "threads": threads, "load_before": os.getloadavg()[0]}


def _compare_api(args, extra: list[str]) -> list[dict]:
    """``--api``: the command line against ``Experiment.fit`` on the same data, alternating (module docstring)."""
    import torch

    caller = torch.get_num_threads()
    rows = []
    print(f"flatres train {args.system} {' '.join(extra)} against Experiment.fit on the same data: "
          f"{os.cpu_count()} CPUs, this process's torch default {caller} threads", flush=True)
    with tempfile.TemporaryDirectory(prefix="flatres-threads-") as tmp:
        for k in range(args.repeat):
            cli = _train(args.system, "default", Path(tmp) / "cli.pt", extra)
            api = _api_fit(args.system, extra, None)
            old = _api_fit(args.system, extra, caller)
            same = cli["train_loss"] is not None and \
                abs(cli["train_loss"] - api["train_loss"]) <= 1e-9 * max(1.0, abs(api["train_loss"]))
            row = {"run": k, "cli": cli, "api": api, "api_caller_threads": old,
                   "ratio_train": api["train_s"] / cli["train_s"],
                   "ratio_call_to_cli_wall": api["call_s"] / cli["wall_s"],
                   "ratio_caller_threads": old["train_s"] / cli["train_s"], "same_loss": same}
            torch.set_num_threads(caller)
            rows.append(row)
            print(f"run {k}: flatres train {cli['wall_s']:.1f} s (training {cli['train_s']:.1f} s, load "
                  f"{cli['load_before']:.1f}); Experiment.fit {api['call_s']:.1f} s (training {api['train_s']:.1f} s, "
                  f"1 thread, load {api['load_before']:.1f}); fit/train training ratio {row['ratio_train']:.2f}, fit "
                  f"call / command wall {row['ratio_call_to_cli_wall']:.2f}; fit with threads={caller}: training "
                  f"{old['train_s']:.1f} s, ratio {row['ratio_caller_threads']:.2f}; same final loss: {same}",
                  flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="quad2d")
    ap.add_argument("--threads", default="default",
                    help="comma-separated thread settings: 'default' (no --threads) or numbers (default: default)")
    ap.add_argument("--busy", type=int, default=1, help="CPU-bound processes beside the busy runs (default: 1)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each (setting, idle/busy) (default: 1)")
    ap.add_argument("--json", default=None, help="also write the measurements to this JSON file")
    ap.add_argument("--api", action="store_true",
                    help="time flatres train against Experiment.fit on the same data instead (module docstring)")
    ap.add_argument("train_args", nargs=argparse.REMAINDER,
                    help="after --: more options of flatres train (e.g. -- --epochs 5)")
    args = ap.parse_args(argv)
    extra = [a for a in args.train_args if a != "--"]
    if args.api:
        rows = _compare_api(args, extra)
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps({"system": args.system, "cpus": os.cpu_count(), "api": rows},
                                                  indent=2))
        return 0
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
