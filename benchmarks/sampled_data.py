"""Tracking error against the control period: the paper's flatness design against the sampled-data LQG design.

    python benchmarks/sampled_data.py [--out docs/tutorials] [--systems quad2d:paper unicycle]

Noise-free runs with the true model on the first reference (4 s), at the configured period and at 1/2, 1/4 and
1/8 of it.  The paper's poles are moved to each period (``z ↦ z^(dt'/dt)``, the same continuous-time loop), the
LQG design keeps its bandwidth fixed at ``--bandwidth`` rad/s.  Prints the errors and the fitted orders, and writes
``period.png`` (log-log) into ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from flatres.experiments.closed_loop import run_flat  # noqa: E402
from flatres.flatmap import compose  # noqa: E402
from flatres.plugins import get_system, true_residual_or_none  # noqa: E402


def errors(name: str, config: str | None, bandwidth: float, duration: float, divisors=(1, 2, 4, 8)):
    """``(periods, {design: errors})`` of the noise-free true-model closed loop of ``name`` on its first reference."""
    plugin = get_system(name)
    cfg = plugin.config(config)
    system = plugin.build(cfg)
    true = true_residual_or_none(plugin, cfg)
    fm = compose(system, true)
    ref = dataclasses.replace(plugin.references(cfg)[0], duration=duration)
    xp0, _ = system.pf_to_plant()(*fm.flat(ref.jet(0.0, system.r)[0]))
    cl0 = cfg.closed_loop.model_copy(update={"meas_noise_std": [], "input_noise_std": [], "bandwidth": bandwidth})
    dt0 = cl0.dt
    periods = [dt0 / d for d in divisors]
    out = {"paper": [], "lqg": []}
    has_paper = any(g is not None for g in (cl0.gains, cl0.continuous_poles, cl0.controller_poles))
    for dt in periods:
        def moved(p, dt=dt):
            return None if p is None else [float(z) ** (dt / dt0) for z in p]

        cl = cl0.model_copy(update={"dt": dt, "controller_poles": moved(cl0.controller_poles),
                                    "observer_poles": moved(cl0.observer_poles)})
        for kind in ("paper", "lqg") if has_paper else ("lqg",):
            run, _ = run_flat(system, true, true, ref, cl, np.asarray(xp0).ravel(), 0, flat_map=fm, design=kind,
                              backend="buffer")
            out[kind].append(run.error)
    return np.array(periods), {k: np.array(v) for k, v in out.items() if v}


def main() -> None:
    """Print the error against the period for each system and write the figure."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--systems", nargs="+", default=["quad2d:paper", "unicycle"], help="SYSTEM[:CONFIG] ...")
    ap.add_argument("--bandwidth", type=float, default=4.0, help="the LQG design's bandwidth, rad/s (default 4)")
    ap.add_argument("--duration", type=float, default=4.0, help="seconds of the reference (default 4)")
    ap.add_argument("--out", type=Path, default=None, help="folder for period.png")
    args = ap.parse_args()
    fig, axes = plt.subplots(1, len(args.systems), figsize=(5 * len(args.systems), 4), squeeze=False)
    for ax, spec in zip(axes[0], args.systems):
        name, _, config = spec.partition(":")
        periods, errs = errors(name, config or None, args.bandwidth, args.duration)
        for kind, e in errs.items():
            order = float(np.polyfit(np.log(periods), np.log(e), 1)[0])
            print(f"{spec} {kind}: " + ", ".join(f"dt={p:g}: {v:.3e}" for p, v in zip(periods, e))
                  + f"; order {order:.2f}")
            ax.loglog(periods, e, "o-", label=f"{kind} (order {order:.2f})")
        ax.set_xlabel("control period dt (s)")
        ax.set_ylabel("mean tracking error (flat-output units)")
        ax.set_title(f"{spec}: noise-free, true model")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle("python benchmarks/sampled_data.py" + (f" --out {args.out}" if args.out else ""), fontsize=9)
    fig.tight_layout()
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.out / "period.png", dpi=110)
        print(f"wrote {args.out / 'period.png'}")


if __name__ == "__main__":
    main()
