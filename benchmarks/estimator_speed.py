"""The flatness controller's tracking error against the LQG design's Kalman-filter speed, nominal and learned.

    python benchmarks/estimator_speed.py SYSTEM MODEL.pt [--config NAME] [--speeds 0.5,0.7,1,1.4,2] [--seed 0]
        [--conditions] [--lead-in SECONDS]

``MODEL.pt`` is a checkpoint of ``flatres train SYSTEM`` or of ``flatres reproduce SYSTEM`` (``DIR/models/``).
For each speed (``closed_loop.estimator_speed``, a multiple of the bandwidth ω) and for the nominal and the
learned model, the LQG design of eq. ``flat-controller-gain`` along all the configuration's references, then
the flatness controller's closed loop on the real plant for each reference (with the noise seed ``--seed``;
``--conditions`` adds the configuration's plant conditions, e.g. wind), as ``flatres reproduce --part
closed-loop`` flies it (``--lead-in``: each reference started from rest over that many seconds instead of
``closed_loop.lead_in``; ``0``: as it is, started on the moving reference). It prints the error e and its
split by unit (``error_by_unit``), then the speed that the design picks by itself from the noise model. The
design's prediction holds the noise only; this measures what the model's error adds, which is why the pick and
the best speed can differ.
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv=None) -> int:
    """Run the sweep of the module docstring and print it."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("system")
    ap.add_argument("model")
    ap.add_argument("--config", default=None)
    ap.add_argument("--speeds", default="0.5,0.7,1,1.4,2")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--conditions", action="store_true")
    ap.add_argument("--lead-in", type=float, default=None, metavar="SECONDS")
    args = ap.parse_args(argv)
    try:
        speeds = [float(s) for s in args.speeds.split(",")]
    except ValueError:
        ap.error(f"--speeds: expected comma-separated numbers, got {args.speeds!r}")
    if not speeds or any(not (s > 0 and np.isfinite(s)) for s in speeds):
        ap.error(f"--speeds: expected positive numbers, got {args.speeds!r}")
    if args.lead_in is not None and not (args.lead_in >= 0 and np.isfinite(args.lead_in)):
        ap.error(f"--lead-in: expected a time in s, 0 or more, got {args.lead_in!r}")

    from flatres.checkpoints import load_checkpoint
    from flatres.experiments.closed_loop import closed_loop_substeps, flat_design, plant_cases, run_flat
    from flatres.flatmap import compose, is_lower_triangular
    from flatres.plugins import closed_loop_references, get_system, real_plant, true_residual_or_none

    plugin = get_system(args.system)
    cfg = plugin.config(args.config)
    if cfg.closed_loop is None:
        ap.error(f"configuration {cfg.name} of {args.system} has no closed_loop settings")
    if args.lead_in is not None:
        cfg = cfg.model_copy(update={"closed_loop": cfg.closed_loop.model_copy(update={"lead_in": args.lead_in})})
    system = plugin.build(cfg)
    res, _ = load_checkpoint(args.model)
    refs = closed_loop_references(plugin, cfg)  # as the closed-loop part flies them (closed_loop.lead_in)
    models = {"nominal": (None, compose(system, None)), "learned": (res, compose(system, res))}
    true = true_residual_or_none(plugin, cfg)
    # every run starts where flatres reproduce starts it: the reference's state under the true model's flat map,
    # or the nominal one's when the true residual is unknown or not lower-triangular
    start = compose(system, true) if true is not None and is_lower_triangular(true) else models["nominal"][1]
    S = closed_loop_substeps(plugin, cfg)
    base = real_plant(plugin, cfg, "the sweep")
    cases = [(ref, plant) for ref, plant in plant_cases(plugin, cfg, base, args.seed, references=refs)
             if args.conditions or ref.name in {r.name for r in refs}]
    print(f"{args.system} {cfg.name}, model {args.model}, noise seed {args.seed}, lead-in "
          f"{cfg.closed_loop.lead_in or 0:g} s; e (and by unit) on the real plant")
    print("| speed | model | reference | e | by unit |")
    print("|---|---|---|---|---|")
    for speed in speeds:
        cl = cfg.closed_loop.model_copy(update={"estimator_speed": speed, "design": "lqg"})
        for name, (model, fm) in models.items():
            d = flat_design(system, cl, residual=model, references=refs, flat_map=fm)
            for ref, plant in cases:
                xp0, _ = system.pf_to_plant()(*start.flat(ref.jet(0.0, system.r)[0]))
                run, _ = run_flat(system, model, true, ref, cl, np.asarray(xp0).ravel(), args.seed, plant=plant,
                                  substeps=S, flat_map=fm, design=d)
                units = ", ".join(f"{v:.4g} {u}" for u, v in (run.error_by_unit or {}).items())
                print(f"| {speed:g} | {name} | {ref.name} | {run.error:.4g} | {units} |", flush=True)
    free = cfg.closed_loop.model_copy(update={"estimator_speed": None, "design": "lqg"})
    picks = {name: flat_design(system, free, residual=model, references=refs, flat_map=fm).info["estimator_speed"]
             for name, (model, fm) in models.items()}
    print("the design's own pick (noise model only): " + ", ".join(f"{k} {v:g}" for k, v in picks.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
