"""The NMPC of an arm from a URDF: how it is built (Hessian, what is compiled, how large) and its time per update.

    python benchmarks/nmpc_build.py ROBOT --models DIR [--seed S] [--updates K] [--which paper,strong]
                                    [--model learned|true] [--set KEY=VALUE ...]

``ROBOT`` as in ``benchmarks/arms.py`` (``four-link``, ``arm3``, ``ur5``, ``panda``).  The learned model of seed
``S`` is loaded from ``DIR`` (``DIR/models`` of an ``arms.py`` run), or trained there when missing.  For the
paper-style NMPC (``closed_loop.nmpc``) and the strong one (``closed_loop.nmpc_strong``, with the RK4 sub-steps the
learned model needs along the first reference, :func:`flatres.control.nmpc.with_model_substeps`, which the
paper-style one gets too, as in the closed loop) it prints the
horizon, step, sub-steps, the build information (:attr:`flatres.control.nmpc.NMPC.build_info`: Hessian, jit
reason with the number of SX instructions compiled, build time) and the median wall time of ``K`` updates along
the first reference, started from its state under the true model and 1e-3 off it (Section 6's NMPC baseline).
``--model true`` builds both with the true residual instead (the closed loop's ``true:nmpc-paper`` and
``true:nmpc`` rows, whose analytic residual has no weights to pass as parameters, so its expressions are larger).
``--set`` overrides the configuration as in ``flatres`` (for example ``--set train.hidden=[32,32]`` for a
two-layer residual; give it a DIR of its own, since a model that differs from the stored one is retrained over it).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("robot", choices=["four-link", "arm3", "ur5", "panda"])
    ap.add_argument("--models", required=True, help="folder with the models/ of an arms.py run (or where to train)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--updates", type=int, default=5)
    ap.add_argument("--which", default="paper,strong", help="comma-separated: paper, strong")
    ap.add_argument("--model", choices=["learned", "true"], default="learned",
                    help="the residual the NMPC predicts with: the learned one of seed S, or the true one")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="dotted override (as flatres)")
    args = ap.parse_args(argv)

    import arms

    from flatres.config import _parse_value, with_overrides
    from flatres.control.nmpc import NMPC, with_model_substeps
    from flatres.experiments.closed_loop import with_strong_nmpc
    from flatres.experiments.reproduce import trained_model
    from flatres.flatmap import compose
    from flatres.plugins import true_residual_or_none

    out = Path(args.models)
    plugin, cfg = arms.robot_config(args.robot, out)
    if args.set:
        cfg = with_overrides(cfg, {k: _parse_value(v) for k, _, v in (item.partition("=") for item in args.set)})
    system = plugin.build(cfg)
    refs = plugin.references(cfg)
    cfg = with_strong_nmpc(system, cfg, refs)
    cl = cfg.closed_loop
    t0 = time.perf_counter()
    res, _, _ = trained_model("manipulator", cfg, args.seed, out / "models")
    print(f"{args.robot}: model of seed {args.seed} ({cfg.train.hidden} hidden, {cfg.train.activation}) ready in "
          f"{time.perf_counter() - t0:.1f} s", flush=True)
    ref = refs[0]
    true = true_residual_or_none(plugin, cfg)
    xp0, up0 = system.pf_to_plant()(*compose(system, true).flat(ref.jet(0.0, system.r)[0]))
    x0, u0 = np.asarray(xp0).ravel(), np.asarray(up0).ravel()
    model = true if args.model == "true" else res
    if model is None:
        raise SystemExit(f"{args.robot}: the plugin declares no true residual; use --model learned")
    for name in args.which.split(","):
        c = with_model_substeps(system, cl.nmpc if name == "paper" else cl.nmpc_strong, [ref], model)
        ctrl = NMPC(system, model, c)
        b = ctrl.build_info
        K = args.updates
        t = np.arange(K)[:, None] * cl.dt + np.arange(c.horizon + 1)[None, :] * c.dt
        win = ctrl.reference_windows(ref, t, start=x0)
        ctrl.reset(x0, u0, win[0])
        times = []
        for k in range(K):
            t0 = time.perf_counter()
            ctrl(x0 + 1e-3, win[k])
            times.append(time.perf_counter() - t0)
        tag = "true:" if args.model == "true" else ""
        print(f"{args.robot} {tag}nmpc-{name}: {c.horizon} steps of {c.dt:g} s, {c.substeps} RK4 sub-steps, "
              f"{b['hessian']} Hessian; {b['jit_reason']}; build {b['build_time_s']:.1f} s; "
              f"update median {np.median(times) * 1e3:.0f} ms over {K} ({ctrl.failures} solver failures)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
