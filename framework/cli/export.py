"""``flatres export``: the flatness controller as standalone C."""

from __future__ import annotations

import json

from ..errors import EXIT_OK, UsageError
from .common import _prepare_out, _system_and_config, add_configuration, add_system, examples, group


def cmd_export(args) -> int:
    """``flatres export``: the flatness controller of Section 6 (eq. ``flat-controller-gain``) with a trained
    ``Δ̂_Θ`` (Theorem 3) as one standalone C file and header, a harness ``main.c``, a Makefile and README.txt."""
    from ..checkpoints import check_compatible, load_checkpoint
    from ..control.export import c_prefix, check_export_folder, checkpoint_provenance, export_controller
    from ..control.flat import FlatnessController
    from ..experiments.closed_loop import flat_design
    from ..plugins import closed_loop_references

    plugin, cfg = _system_and_config(args.system, args.config, args)
    try:
        prefix = c_prefix(args.prefix, plugin.name)
    except UsageError as e:
        raise UsageError(f"--prefix: {e}") from None
    cl = cfg.closed_loop
    if cl is None:
        raise UsageError(f"configuration {cfg.name} of {plugin.name} has no closed_loop settings (gains, "
                         "observer, limits); the flatness controller cannot be built from it")
    res, meta = load_checkpoint(args.checkpoint, getattr(args, "memory_budget", None))
    system = plugin.build(cfg)
    check_compatible(meta, plugin, cfg, f"--checkpoint {args.checkpoint}", system)
    out = _prepare_out(args.out)
    check_export_folder(out, args.force)  # before anything is built: the user's main.c or Makefile stay
    if args.adaptive:  # the LQG design with the estimator of flatres.adapt: θ and P in the exported state
        from ..adapt import AdaptiveFlatnessController

        design = flat_design(system, cl, kind="lqg", residual=res, references=closed_loop_references(plugin, cfg))
        ctrl = AdaptiveFlatnessController(system, res, design, cfg.adaptation.estimator if cfg.adaptation else None,
                                          cl.meas_noise_std, "function", on_nonfinite=cl.on_nonfinite)
    else:
        design = flat_design(system, cl, residual=res, references=closed_loop_references(plugin, cfg))
        ctrl = FlatnessController(system, res, design, "observer" if design.kind == "lqg" else cl.flat_state,
                                  "function", on_nonfinite=cl.on_nonfinite)
    exported = export_controller(ctrl, out, prefix=prefix,
                                 provenance={"configuration": cfg.name,
                                             **checkpoint_provenance(args.checkpoint, meta),
                                             "design": design.kind + (" with online adaptation (flatres.adapt)"
                                                                      if args.adaptive else ""),
                                             "flat state": cl.flat_state if design.kind == "paper" else "kalman",
                                             "on_nonfinite": cl.on_nonfinite},
                                 force=args.force)
    print(json.dumps({"out": str(out), "files": [p.name for p in exported.files],
                      "compile": " ".join(exported.compile_command()), "prefix": exported.prefix,
                      "n_meas": exported.n_meas, "n_ref": exported.n_ref, "n_u": exported.n_u,
                      "n_state": exported.n_state, "on_nonfinite": exported.on_nonfinite}, indent=2))
    return EXIT_OK


def add_parser(sub, common) -> None:
    """The ``export`` subcommand's options."""
    p = sub.add_parser("export", help="the flatness controller with a trained model as standalone C (one .c file, "
                                      "a header, a harness and a Makefile)", parents=[common],
                       description="Write the flatness controller with a trained model as standalone C: one .c "
                                   "file and its header, a harness main.c, a Makefile and README.txt.",
                       epilog=examples(
                           "flatres export quad2d --checkpoint m.pt --out ctrl",
                           "flatres export quad2d --checkpoint m.pt --adaptive --out ctrl-adaptive",
                           "flatres export quad2d --checkpoint m.pt --set closed_loop.on_nonfinite=hold \\",
                           "    --prefix quad --out ctrl-hold"))
    add_system(p)
    add_configuration(p)
    group(p, "model").add_argument("--checkpoint", required=True, metavar="FILE",
                                   help="the trained residual (flatres train …)")
    group(p, "model").add_argument("--adaptive", action="store_true",
                                   help="the adaptive controller (flatres.adapt: the LQG design, the residual's last "
                                        "layers estimated online; theta and its covariance are part of the "
                                        "exported state; the configuration's adaptation.estimator settings)")
    g = group(p, "output")
    g.add_argument("--prefix", default=None, metavar="NAME",
                   help="name of the files and of every C symbol (default: flatres_SYSTEM)")
    g.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (created); a folder holding files that flatres did not write is refused, "
                        "and an earlier export's files (listed in its export.json) are replaced")
    g.add_argument("--force", action="store_true",
                   help="export into a folder that holds other files too (files named as the export's are "
                        "overwritten)")
    p.set_defaults(fn=cmd_export)
