"""The round-trip property of flatres.testing on a tree from before the guard rails: the bicycle's ±π failure.

Before the guard-rails work (for example commit 54144f6), a heading computed by ``atan2`` inside ``h_1``
stayed on (−π, π] while the plant integrated a continuous heading, and a learned block read the raw
angle.  A kinematic bicycle (m = 2, r = 3, the test-local ``testbike`` of this repository) passed
``flatres check`` and failed the round trip at the instant its heading crossed ±π.

This script runs the round-trip property of :mod:`flatres.testing` (Theorems 2 and 3: simulate
``f̄ + Δ̂`` under ``Ψ̂(jet_ref(t))`` from ``Φ̂(jet_ref(0))`` and compare with ``y_ref``) with its default
example count on that bicycle, against the framework of another tree::

    git worktree add /tmp/wt-old 54144f6
    .venv/bin/python benchmarks/heading_before_fix.py --tree /tmp/wt-old --seeds 0 1 2 3 4
    .venv/bin/python benchmarks/heading_before_fix.py --tree . --seeds 0 1 2 3 4      # after the fix

``--tree`` selects whose ``framework/`` is imported as ``flatres``; the property suite itself
(``flatres.testing``, and ``flatres.angles`` it uses) always comes from this repository.  What the old
tree lacks is supplied with the value the old tree had in effect, and nothing else:

* no ``PureFeedbackSystem.periodic``: the heading is not declared periodic (the bicycle does declare it on
  a tree that supports it);
* no ``periodic_inputs``: learned blocks read every input raw (no ``(cos, sin)`` features);
* no ``FlatMap.along``: ``(Φ̂, Ψ̂)`` are evaluated on the jets as they come (no unwrapping), as the old
  round-trip test did with ``state_and_input``;
* no ``flatres.admission``: references are not admitted (the old tree had no reference admission);
  they still have to keep ``(Φ̂, Ψ̂)`` inside ``check_region``.

Nothing is written into the other tree (no byte code).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import types
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def import_framework(tree: Path):
    """Import ``tree/framework`` as ``flatres``, with ``flatres.testing`` (and ``flatres.angles``) of this
    repository, and the neutral stand-ins listed in the module docstring for what the tree lacks."""
    sys.dont_write_bytecode = True
    link_dir = Path(tempfile.mkdtemp(prefix="flatres-tree-"))
    (link_dir / "flatres").symlink_to((tree / "framework").resolve(), target_is_directory=True)
    sys.path.insert(0, str(link_dir))
    for name in [k for k in sys.modules if k == "flatres" or k.startswith("flatres.")]:
        del sys.modules[name]
    import flatres

    assert Path(flatres.__file__).resolve().is_relative_to((tree / "framework").resolve()), flatres.__file__
    own = (tree / "framework").resolve()
    stand_ins = []
    for sub in ("testing", "angles"):  # the suite and its angle helpers: from this repository
        if not (own / sub).exists() and not (own / f"{sub}.py").exists():
            flatres.__path__.append(str(HERE / "framework"))
            break
    import flatres.flatmap
    import flatres.residual

    if not hasattr(flatres.residual, "periodic_inputs"):
        flatres.residual.periodic_inputs = lambda system, structure: {}
        stand_ins.append("periodic_inputs -> {} (no (cos, sin) features)")
    if not hasattr(flatres.flatmap.FlatMap, "along"):
        def along(self, reference, t, start=None):
            return self.state_and_input(reference.jet(t, self.system.r))

        flatres.flatmap.FlatMap.along = along
        stand_ins.append("FlatMap.along -> state_and_input of the jets (no unwrapping)")
    if not (own / "admission.py").exists():
        adm = types.ModuleType("flatres.admission")

        def check_reference(flat_map, reference, **kw):
            return types.SimpleNamespace(ok=True, failures=[], message=lambda: "admitted (no admission)")

        adm.check_reference = check_reference
        sys.modules["flatres.admission"] = adm
        flatres.admission = adm
        stand_ins.append("check_reference -> admits every reference (no reference admission)")
    return flatres, stand_ins


def bicycle_plugin(flatres):
    """The kinematic bicycle of tests/systems/testbike.py (m = 2, r = 3, heading through atan2 in h_1), written
    against whichever framework was imported; the heading is declared periodic where the framework can."""
    import casadi as ca

    from flatres.config import DataConfig, ExperimentConfig, ReferenceConfig
    from flatres.plugins import SystemPlugin
    from flatres.residual import AnalyticResidual, ResidualStructure
    from flatres.system import PlantView, PureFeedbackSystem

    L, eps = 0.5, 1e-6
    fields = PureFeedbackSystem.__dataclass_fields__

    class Bike(SystemPlugin):
        name = "testbike"

        def configs(self):
            return {"default": ExperimentConfig(
                system="testbike", name="default", residual={2: [1, 2], 3: [2, 3]},
                data=DataConfig(n_trajectories=10, duration=0.5, x0_low=[-3, -3, 0.3, -math.pi, -1, -0.5],
                                x0_high=[3, 3, 2.0, math.pi, 1, 0.5], u_low=[-2, -1], u_high=[2, 1]),
                references=[ReferenceConfig(name="circle", period=12.0, params={"radius": 2.0})])}

        def build(self, config):
            extra = {"periodic": {"theta": 2 * math.pi}} if "periodic" in fields else {}
            return PureFeedbackSystem(
                name="testbike", m=2, r=3,
                f_bar=(lambda xs: ca.vertcat(xs[1][0] * ca.cos(xs[1][1]), xs[1][0] * ca.sin(xs[1][1])),
                       lambda xs: ca.vertcat(xs[2][0], xs[1][0] * ca.tan(xs[2][1]) / L),
                       lambda xs: xs[3]),
                h=(lambda xs, xd: ca.vertcat(ca.sqrt(ca.dot(xd, xd) + eps**2), ca.atan2(xd[1], xd[0])),
                   lambda xs, xd: ca.vertcat(xd[0], ca.atan(L * xd[1] / xs[1][0])),
                   lambda xs, xd: xd),
                substate_names=(("px", "py"), ("v", "theta"), ("a", "phi")), input_names=("jerk", "sigma"),
                plant=PlantView(state_index=tuple(range(6)), input_source=(("u", 0), ("u", 1)),
                                state_names=("px", "py", "v", "theta", "a", "phi"), input_names=("jerk", "sigma"),
                                input_lower=(-20.0, -5.0), input_upper=(20.0, 5.0)), **extra)

        def true_residual(self, config):  # as testbike: rolling resistance and drift; actuator lag, self-alignment
            def d2(p, x2):
                v = x2[0]
                return ca.vertcat(-0.1 * v - 0.05 * v * ca.sqrt(v**2 + eps**2), 0.06 * v * (1 + 0.3 * ca.sin(p[0])))

            return AnalyticResidual(ResidualStructure(r=3, blocks={2: (1, 2), 3: (2, 3)}), 2,
                                    {2: d2, 3: lambda x2, x3: ca.vertcat(-0.5 * x3[0], -0.3 * x3[1])})

        def check_region(self, config):
            return {"px": (-3, 3), "py": (-3, 3), "v": (0.2, 2.5), "theta": (-math.pi, math.pi), "a": (-2, 2),
                    "phi": (-1.2, 1.2), "jerk": (-5, 5), "sigma": (-2, 2)}

    return Bike()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, default=HERE, help="the tree whose framework/ is flatres (default: this one)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="hypothesis seeds, one run each")
    args = ap.parse_args(argv)
    flatres, stand_ins = import_framework(args.tree)
    import subprocess

    from flatres.testing.properties import default_examples, format_table, run_property

    commit = subprocess.run(["git", "-C", str(args.tree), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip() or "?"
    print(f"framework: {Path(flatres.__file__).parent} (commit {commit}); the suite: {HERE / 'framework/testing'}")
    for s in stand_ins:
        print(f"  stand-in for what this tree lacks: {s}")
    plugin = bicycle_plugin(flatres)
    n = default_examples("round_trip")
    reports = []
    import numpy as np

    import flatres.testing.properties as props

    seen = []  # per round trip: does the heading of Φ̂ cross ±π, the largest error, the largest error before
    simulate = props.round_trip_error

    def round_trip_error(fm, ref, dt=props.ROUND_TRIP_DT):  # the suite's own, observed
        tk, err, Y = simulate(fm, ref, dt)
        t = np.linspace(0.0, ref.duration, 801)
        theta = fm.state_and_input(ref.jet(t, fm.system.r))[0][:, fm.system.state_names.index("theta")]
        jumps = np.flatnonzero(np.abs(np.diff(theta)) > math.pi)  # the principal heading passes ±π
        before = err[tk < t[jumps[0]]] if jumps.size else err
        seen.append((bool(jumps.size), float(err.max()), float(before.max()) if before.size else 0.0))
        return tk, err, Y

    props.round_trip_error = round_trip_error
    tol = props.C_RK4 * props.ROUND_TRIP_DT**4
    for seed in args.seeds:
        seen.clear()
        rep = run_property("round_trip", plugin, examples=n, seed=seed, shrink=False, raise_on_failure=False)
        bad = [x for x in seen if not x[1] <= tol]
        print(f"seed {seed}: {rep.status}, {rep.failures} of {rep.examples} examples failed; of the {len(seen)} "
              f"round trips {sum(x[0] for x in seen)} cross ±π, and so do {sum(x[0] for x in bad)} of the {len(bad)} "
              f"failing ones; largest error {max(x[1] for x in seen):.3g}, before the crossing "
              f"{max((x[2] for x in bad), default=0.0):.3g} ({rep.seconds:.1f} s)")
        if seed == args.seeds[0] and rep.status == "failed":  # the first seed again, shrunk
            rep = run_property("round_trip", plugin, examples=n, seed=seed, shrink_seconds=60,
                               raise_on_failure=False)
        reports.append(rep)
    props.round_trip_error = simulate
    print()
    print(format_table(reports, title=f"round_trip on the bicycle, default example count {n}, one row per seed"))
    return 1 if any(r.status == "failed" for r in reports) else 0


if __name__ == "__main__":
    sys.exit(main())
