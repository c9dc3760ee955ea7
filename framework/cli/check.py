"""``flatres check``: Assumptions 2 and 3 over a box, reference admission, the property suite."""

from __future__ import annotations

import json
import math

from ..budget import require_budget
from ..errors import EXIT_CHECK, EXIT_OK, UsageError
from ..progress import say
from .common import (
    _count,
    _seed,
    _system_and_config,
    add_configuration,
    add_duration,
    add_memory_budget,
    add_system,
    examples,
    group,
)


def _parse_box(items: list[str]) -> dict[str, tuple[float, float]]:
    out = {}
    for it in items or []:
        try:
            name, rng = it.split("=", 1)
            if "_" in rng:  # float() reads 1_0 as 10
                raise ValueError(rng)
            lo, hi = (float(v) for v in rng.split(":"))
        except ValueError:
            raise UsageError(f"--box expects NAME=LO:HI (for example F=-2:15), got {it!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise UsageError(f"--box {it!r}: need finite LO <= HI")
        if name in out:
            raise UsageError(f"--box gives {name!r} twice ({name}={out[name][0]:g}:{out[name][1]:g} and {it}); "
                             "give each coordinate once")
        out[name] = (lo, hi)
    return out


def cmd_check(args) -> int:
    """``flatres check``: Assumption 2 (regularity) and Assumption 3 (consistency of h_k) over a box, with
    ``--references`` the admission of every reference (regularity, consistency, branch jumps, input bounds), and
    with ``--properties`` the property suite of :mod:`flatres.testing` (exit code 3 when a property fails)."""
    from ..regularity import check_model, sample_region

    plugin, cfg = _system_and_config(args.system, args.config, args)
    system = plugin.build(cfg)
    box = dict(plugin.check_region(cfg))
    extra = _parse_box(args.box)
    unknown = [k for k in extra if k not in system.coordinate_names]
    if unknown:
        raise UsageError(f"--box names {unknown}; coordinates of {system.name} are {system.coordinate_names}")
    n_special = 4 * (2 * len(system.coordinate_names) + len(system.singular_sets) + 1)
    require_budget(f"--points {args.points}", 8.0 * (args.points + n_special) * (system.n + system.m)
                    * (4 + 2 * system.r * system.m), args, "use fewer --points")
    box.update(extra)
    if args.examples is not None and not args.properties:
        raise UsageError(f"--examples {args.examples} is the number of examples of each property; give it with "
                         "--properties")
    if args.properties:  # the property suite of flatres.testing, on check_region with the --box overrides
        if args.references:
            raise UsageError("give --references or --properties, not both")
        try:
            from ..testing import run_suite
            from ..testing.properties import PropertyReport
        except ModuleNotFoundError as e:
            raise UsageError(f"--properties needs {e.name} (install flatres with its dev extra: "
                             "pip install 'flatres[dev]')") from None

        def progress(r: PropertyReport) -> None:
            say(f"{r.property}: {r.status} ({r.examples} examples, {r.seconds:.1f} s)")

        rep = run_suite(plugin, cfg, examples=args.examples, seed=args.seed, box=extra, progress=progress)
        print(rep.model_dump_json(indent=2) if args.json else rep.table())
        return EXIT_OK if rep.ok else EXIT_CHECK
    if args.references:
        return _check_references(plugin, cfg, system, args)
    pts = sample_region(system, box, args.points, seed=args.seed)
    rep = check_model(system, pts)
    plant_check = plugin.plant_check(cfg)  # (report, ok) of the real plant against f̄, or None
    sym_check = _check_symmetries(plugin, cfg, system, args.seed)
    if sym_check is not None:
        plant_check = (sym_check if plant_check is None else (plant_check[0] + "\n\n" + sym_check[0],
                                                              plant_check[1] and sym_check[1]))
    plant_ok = plant_check is None or plant_check[1]
    if args.json:
        print(rep.model_dump_json(indent=2))
        if plant_check is not None:
            say(plant_check[0])
        return EXIT_OK if rep.ok and plant_ok else EXIT_CHECK
    print(f"system {system.name} (m={system.m}, r={system.r}), {rep.n_points} points in the box "
          "(uniform, on every face, at 0 inside a range, on declared singular sets):")
    for c in system.coordinate_names:
        print(f"  {c:8s} [{box[c][0]:g}, {box[c][1]:g}]")
    print("\nregularity (Assumption 2): D_{x_{i+1}} f̄_i")
    print(f"  {'block':>5s} {'wrt':>5s} {'min |det|':>12s} {'max cond':>12s} {'singular':>9s}")
    for b in rep.regularity:
        print(f"  {b.block:5d} {b.wrt:>5s} {b.min_abs_det:12.4g} {b.max_cond:12.4g} {b.n_singular:9d}")
        for cond in b.singular_set:
            print(f"  {'':5s} singular where {cond}")
    print("\nconsistency (Assumption 3): max ‖h_k(x_1..x_k, f̄_k(..)) − x_{k+1}‖")
    print(f"  {'k':>5s} {'max error':>12s} {'failed':>9s}")
    for c in rep.consistency:
        print(f"  {c.k:5d} {c.max_error:12.3g} {c.n_failed:9d}")
        for cond in c.failed_where:
            print(f"  {'':5s} inconsistent where {cond}")
    if plant_check is not None:
        print("\n" + plant_check[0])
    if rep.ok:
        print("\nall points regular and consistent")
        return EXIT_OK if plant_ok else EXIT_CHECK
    print(f"\n{rep.n_failed} of {rep.n_points} points fail; singular set:")
    for s in rep.singular_set:
        print(f"  {s}")
    print("examples:")
    for p in rep.failing_examples[:3]:
        print("  " + ", ".join(f"{n}={v:.4g}" for n, v in zip(rep.coordinates, p)))
    return EXIT_CHECK


#: the largest relative equivariance gap of the nominal vector field (rounding) and of the real plant's held step
#: that a declared symmetry is accepted with: an integrator's accuracy (RotorPy steps with solve_ivp at its default
#: rtol 1e-3: gaps of 1e-6 … 2e-5 on quad3d's rotation; tests/test_symmetry.py catches one that forgets the heading)
SYMMETRY_TOL_MODEL, SYMMETRY_TOL_PLANT = 1e-9, 1e-4
#: points of the symmetry check: the real plant's are steps of a simulator, a few dozen say enough
SYMMETRY_POINTS_MODEL, SYMMETRY_POINTS_PLANT = 200, 20


def _check_symmetries(plugin, cfg, system, seed: int):
    """The declared symmetries (``PureFeedbackSystem.symmetries``) on random points of the data box: the nominal
    vector field's equivariance gap and the real plant's over one held step of ``data.dt``
    (:mod:`flatres.symmetry`); ``(report, ok)``, or ``None`` without symmetries."""
    if not system.symmetries:
        return None
    import numpy as np

    from ..plugins import real_plant
    from ..simulate import plant_step
    from ..symmetry import model_equivariance_error, plant_equivariance_error

    d = cfg.data
    rng = np.random.default_rng([int(seed), 0x5E77])
    n = SYMMETRY_POINTS_MODEL
    X = rng.uniform(d.x0_low, d.x0_high, size=(n, len(d.x0_low)))
    U = rng.uniform(d.u_low, d.u_high, size=(n, len(d.u_low)))
    try:
        plant = real_plant(plugin, cfg, "the symmetry check")
    except UsageError:
        plant = None
    step = None if plant is None else plant_step(plant, d.dt)
    periods = [system.periodic.get(name) for name in system.plant_state_names]
    lines, ok = [f"symmetries (train.augment = {cfg.train.augment}): relative gap of f_p(g x, g u) = D(g x) f_p(x, u) "
                 f"(nominal, {n} points) and of step(g x, g u) = g step(x, u) (real plant, "
                 f"{SYMMETRY_POINTS_PLANT} steps of {d.dt:g} s)"], True
    for s in system.symmetries:
        alphas = s.sample(rng, n)
        e_model = model_equivariance_error(system.plant_dynamics(), s, X, U, alphas)
        k = SYMMETRY_POINTS_PLANT
        e_plant = None if step is None else plant_equivariance_error(step, s, X[:k], U[:k], alphas[:k], periods)
        good = e_model <= SYMMETRY_TOL_MODEL and (e_plant is None or e_plant <= SYMMETRY_TOL_PLANT)
        ok = ok and good
        plant_txt = "no real plant" if e_plant is None else f"real plant {e_plant:.3g}"
        lines.append(f"  {s.name:8s} nominal {e_model:.3g}  {plant_txt}  "
                     + ("holds" if good else f"FAILS (tolerances {SYMMETRY_TOL_MODEL:g}, {SYMMETRY_TOL_PLANT:g}): "
                                             "augmenting the data with it would teach a wrong residual"))
        if s.reason:
            lines.append(f"  {'':8s} {s.reason}")
    return "\n".join(lines), ok


def _check_references(plugin, cfg, system, args) -> int:
    from ..admission import _true_residual_or_none, admitted_references, check_reference
    from ..flatmap import compose

    maps = {"nominal": compose(system, None)}
    true = _true_residual_or_none(plugin, cfg)
    from ..flatmap import is_lower_triangular

    if true is not None and is_lower_triangular(true):
        maps["true"] = compose(system, true)
    reports = [check_reference(fm, ref, model=label) for ref in admitted_references(plugin, cfg)
               for label, fm in maps.items()]
    if args.json:
        print(json.dumps([r.model_dump(mode="json") for r in reports], indent=2))
    else:
        print(f"system {system.name}: reference admission along (Φ̂, Ψ̂)(jet_ref(t)) — regularity, declared "
              "singular sets, consistency, branch jumps, plant input bounds")
        w = max([12] + [len(r.reference) for r in reports])
        for r in reports:
            print(f"  {r.reference:{w}s} {r.model:8s} {r.n_points:6d} points  "
                  + ("admitted" if r.ok else f"FAILS at t = {r.first.t:.4f} s"))
            for f in r.failures:
                print(f"      {f.condition} from t = {f.t:.4f} s: {f.detail}")
            for ir in r.inputs:
                print(f"      {ir.name:8s} in [{ir.min:.4g}, {ir.max:.4g}]  bounds [{ir.lower:g}, {ir.upper:g}]")
    return EXIT_OK if all(r.ok for r in reports) else EXIT_CHECK


def add_parser(sub, common) -> None:
    """The ``check`` subcommand's options."""
    p = sub.add_parser("check", help="regularity (Assumption 2) and consistency (Assumption 3) of a system, "
                                     "or the admission of its references", parents=[common],
                       description="Check Assumptions 2 and 3 on random points of the plugin's region, or admit "
                                   "every reference (--references), or run the property suite (--properties).",
                       epilog=examples(
                           "flatres check quad2d                      # the plugin's own region",
                           "flatres check quad2d --box F=-2:15        # widen one range (exit code 3: F = 0)",
                           "flatres check quad2d --references         # every reference of the configuration",
                           "flatres check unicycle --properties --examples 5"))
    add_system(p)
    add_configuration(p)
    add_duration(p)
    g = group(p, "checking")
    g.add_argument("--box", action="append", metavar="NAME=LO:HI",
                   help="override the range of one coordinate, e.g. --box F=-2:15 (repeatable, each name once; "
                        "default: the plugin's check_region)")
    g.add_argument("--points", type=_count(1), default=2000, metavar="N",
                   help="random points in the box, besides those on its faces (default: %(default)s)")
    g.add_argument("--seed", type=_seed, default=0, metavar="N",
                   help="seed of the random points (default: %(default)s)")
    g.add_argument("--references", action="store_true",
                   help="check every reference of the configuration instead: regularity, singular sets, "
                        "consistency, branch jumps and input bounds along the flat map of the reference's jet")
    g.add_argument("--properties", action="store_true",
                   help="run the property suite of flatres.testing instead (Assumptions 2-3, Theorems 2-3, "
                        "Definition 1, the twin, external Functions, the closed loop) on random examples, seeded "
                        "by --seed; prints one row per property with the shrunk counterexample of a failure")
    g.add_argument("--examples", type=_count(1), default=None, metavar="N",
                   help="with --properties: examples of every property; a few (5) make a quick smoke run "
                        "(default: per property, from the hypothesis profile 'default')")
    add_memory_budget(p)
    group(p, "output").add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(fn=cmd_check)
