"""The property suite of flatres.testing for every registered system, through its pytest plugin, and the
mutation checks that show it can fail.

``test_property`` asks for ``flatres_case``: the plugin parametrizes it over every registered system
(quad2d, unicycle, manipulator and the test-local bicycle) and every property, with the example count in
the test id.  Each mutant below is a test-local plugin (or a patched twin) with one bug, and a test that
expects the named property to fail with a counterexample that shows the bug.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys

import casadi as ca
import pytest
import torch

from flatres.cli import main
from flatres.plugins import get_system, register, unregister
from flatres.residual import AnalyticResidual, BlockMLP, ResidualStructure
from flatres.testing import PropertyFailure, run_property, run_suite

from .systems.testbike import TestBike
from .test_cli_plugins import third_party  # noqa: F401 - the fixture: the docs' plugin package, pip-installed


def test_property(flatres_case):
    """One property of the suite for one registered system (the id names both and the number of examples)."""
    flatres_case.run()


# --------------------------------------------------------------------------- mutants
class WrongH2Bike(TestBike):
    """h_2 forgets the wheelbase: φ = atan(θ̇ / v) instead of atan(L θ̇ / v) (Assumption 3 broken)."""

    name = "testbike_wrong_h2"

    def build(self, config):
        s = super().build(config)
        h = list(s.h)
        h[1] = lambda xs, xd: ca.vertcat(xd[0], ca.atan(xd[1] / xs[1][0]))
        return _replace(s, h=tuple(h))


class BackwardsBike(TestBike):
    """h_1 takes the other branch of the inverse of f̄_1(v, θ) = v (cos θ, sin θ): (−‖ṗ‖, θ + π).  It is a right
    inverse (f̄_1(h_1(ṗ)) = ṗ) but not the plant's branch (v > 0 on the region)."""

    name = "testbike_backwards"

    def build(self, config):
        s = super().build(config)
        h = list(s.h)
        h[0] = lambda xs, xd: ca.vertcat(-ca.sqrt(ca.dot(xd, xd) + 1e-12), ca.atan2(-xd[1], -xd[0]))
        return _replace(s, h=tuple(h))


class UndeclaredHeadingBike(TestBike):
    """The heading comes from atan2 on (−π, π] but is not declared periodic: Φ̂ lands on the wrong branch of
    the heading once the plant's continuous heading passes ±π (the bug of the bicycle before the guard rails)."""

    name = "testbike_undeclared_heading"

    def build(self, config):
        return _replace(super().build(config), periodic={})


class PeekingBike(TestBike):
    """The true residual declares Δ_2(x_1, x_2) but its block reads x_3 through a closure over the sub-states
    (a structure violation that the declared structure does not show)."""

    name = "testbike_peeking"

    def true_residual(self, config):
        seen = {}

        def d2(p, x2):
            return ca.vertcat(-0.1 * x2[0], 0.05 * seen["xs"][2][1])  # φ = x_3[1]: read through the closure

        class Peeking(AnalyticResidual):
            def block(self, i, xs):
                seen["xs"] = xs
                return super().block(i, xs)

        return Peeking(ResidualStructure(r=3, blocks={2: (1, 2)}), 2, {2: d2}, name="peeking")


def _replace(system, **kw):
    import dataclasses

    return dataclasses.replace(system, **kw)


def test_mutant_with_a_wrong_h2_fails_consistency():
    with pytest.raises(PropertyFailure) as e:
        run_property("consistency", WrongH2Bike(), examples=30, seed=0, shrink_seconds=5)
    rep = e.value.report
    assert rep.status == "failed" and rep.failures >= 1 and rep.shrunk
    assert "Assumption 3 fails: h_2(x_1 … x_2, f̄_2(x_1 … x_3)) differs from x_3" in rep.error
    assert "point [x; u]: px=" in rep.counterexample
    # the correct bicycle (wheelbase WHEELBASE ≠ 1, so the mutant differs) passes on the same examples
    assert run_property("consistency", TestBike(), examples=30, seed=0).status == "passed"


def test_mutant_heading_on_the_wrong_branch_of_h1_fails_consistency():
    with pytest.raises(PropertyFailure) as e:
        run_property("consistency", BackwardsBike(), examples=20, seed=0, shrink_seconds=5)
    assert "h_1(x_1 … x_1, f̄_1(x_1 … x_2)) differs from x_2" in e.value.report.error


def test_mutant_heading_not_declared_periodic_fails_the_round_trip():
    """Inside the region, Φ̂'s heading jumps by 2π where the reference's heading crosses ±π: the round trip
    refuses to treat that as a reference to skip."""
    with pytest.raises(PropertyFailure) as e:
        run_property("round_trip", UndeclaredHeadingBike(), examples=20, seed=0, shrink_seconds=3)
    rep = e.value.report
    assert "fail along a reference that stays inside check_region" in rep.error
    assert "branch-jump: theta jumps by 6.28" in rep.error
    assert "not declared in PureFeedbackSystem.periodic" in rep.error
    assert "the reference: orbit reference" in rep.error or "the reference: sweep reference" in rep.error


def test_mutant_residual_reading_x3_through_a_closure_fails_structure():
    with pytest.raises(PropertyFailure) as e:
        run_property("structure", PeekingBike(), examples=10, seed=0, shrink_seconds=5)
    err = e.value.report.error
    assert "the plugin's true residual peeking (declared structure {2: (1, 2)})" in err
    assert "Δ_2 depends on x_3, above the block diagonal (Definition 1)" in err


def test_mutant_twin_with_one_weight_off_by_1e6_fails(monkeypatch):
    """The CasADi twin built with one first-layer weight perturbed by 1e-6 (the PyTorch network unchanged)."""
    real = BlockMLP.casadi

    def perturbed(self, z, params=None):
        w = self.layers[0].weight
        keep = w.detach().clone()
        with torch.no_grad():
            w[0, 0] += 1e-6
        try:
            return real(self, z, params)
        finally:
            with torch.no_grad():
                w.copy_(keep)

    monkeypatch.setattr(BlockMLP, "casadi", perturbed)
    with pytest.raises(PropertyFailure) as e:
        run_property("twin", get_system("unicycle"), examples=20, seed=0, shrink_seconds=5)
    assert "the CasADi twin gives" in e.value.report.error
    monkeypatch.setattr(BlockMLP, "casadi", real)
    assert run_property("twin", get_system("unicycle"), examples=20, seed=0).status == "passed"


class RegularSetBike(TestBike):
    """Declares a singular set at φ = 0, where the bicycle is regular: the regularity check cannot flag it."""

    name = "testbike_regular_set"

    def build(self, config):
        from flatres.system import SingularSet

        return _replace(super().build(config), singular_sets=(SingularSet({"phi": 0.0}, reason="not singular"),))


def test_singular_sets_property_fails_on_a_set_where_the_model_is_regular():
    """The singular-set property is not vacuous: a set declared where D f̄_i is invertible is not flagged."""
    with pytest.raises(PropertyFailure, match="does not flag a point on the declared singular set phi = 0"):
        run_property("singular_sets", RegularSetBike(), examples=5, seed=0, shrink=False)


class ScaledBike(TestBike):
    """Declares a scaling of the whole plant state as a symmetry: the bicycle's kinematics are not scale-free."""

    name = "testbike_scaled"

    def build(self, config):
        from flatres.symmetry import Symmetry

        return _replace(super().build(config), symmetries=(Symmetry("scale", lambda x, a: (1 + a) * x, low=0.1,
                                                                     high=0.5, reason="not a symmetry"),))


def test_symmetry_property_fails_on_a_declared_symmetry_the_model_does_not_have():
    """The symmetry property is not vacuous: a scaling declared on the bicycle is caught and named."""
    with pytest.raises(PropertyFailure, match="not equivariant under the declared symmetry scale"):
        run_property("symmetry", ScaledBike(), examples=5, seed=0, shrink=False)


# --------------------------------------------------------------------------- the command line and the plugin
def test_cli_properties_table_and_exit_codes(capsys):
    assert main(["check", "unicycle", "--properties", "--examples", "2", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert "flatres property suite: system unicycle, configuration default" in out and "seed 1" in out
    for name in ("consistency", "round_trip", "closed_loop", "external_model"):
        assert name in out
    assert "9 passed, 0 failed, 1 skipped" in out  # symmetry: the unicycle declares none
    register(RegularSetBike(), replace=True)
    try:
        assert main(["check", "testbike_regular_set", "--properties", "--examples", "3"]) == 3
        out = capsys.readouterr().out
        row = [ln for ln in out.splitlines() if ln.startswith("singular_sets ")][0]
        assert "failed" in row and "does not flag a point" in row
        assert "8 passed, 1 failed, 1 skipped" in out and "shrunk counterexample:" in out
    finally:
        unregister("testbike_regular_set")
    assert main(["check", "unicycle", "--examples", "3"]) == 2
    assert "give it with --properties" in capsys.readouterr().err
    assert main(["check", "unicycle", "--properties", "--references"]) == 2


def test_suite_report_counts_and_skips():
    """A system without declared singular sets skips that property, with the reason."""
    rep = run_suite(get_system("manipulator"), properties=["singular_sets", "twin"], examples=3, seed=0)
    by = {r.property: r for r in rep.reports}
    assert by["singular_sets"].status == "skipped" and "declares no singular sets" in by["singular_sets"].reason
    assert by["twin"].status == "passed" and by["twin"].examples == 3 and rep.ok


def test_pytest_plugin_runs_the_suite_on_the_docs_tutorial_plugin(third_party, tmp_path):  # noqa: F811
    """``pytest -p flatres.testing --flatres-system dint`` on the plugin of the docs' tutorial
    (``docs/examples/flatres-dint``), installed as a separate package: every property runs, those it has nothing
    for are skipped with the reason."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(third_party) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-p", "flatres.testing", "--flatres-system", "dint",
                           "--flatres-examples", "3", "-p", "no:cacheprovider", "-rs"],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert "8 passed, 2 skipped" in out     # its closed_loop settings: that one runs; no symmetries, singular sets
    assert "collected 10 items" in out                               # only the suite: 10 properties of dint
    # the table at the end; the profile is hypothesis's own choice (it loads ``ci`` by itself under CI=true)
    assert re.search(r"system dint \(default\), hypothesis profile (default|ci)\b", out), out
    assert "declares no singular sets" in out


def test_plugin_case_ids_and_failure():
    """The parameter of the plugin names system, property and examples; a failing case raises with the report."""
    from flatres.testing import plugin
    from flatres.testing.plugin import SuiteCase

    register(RegularSetBike(), replace=True)
    n = len(plugin._REPORTS)
    try:
        case = SuiteCase("testbike_regular_set", "singular_sets", 4)
        assert case.id == "testbike_regular_set-singular_sets-4ex"
        with pytest.raises(PropertyFailure) as e:
            case.run()
        assert e.value.report.examples == 4 and e.value.report.failures == 4
        assert "does not flag a point on the declared singular set" in str(e.value)
    finally:
        unregister("testbike_regular_set")
        del plugin._REPORTS[n:]  # an expected failure: not in the session's table of the suite


def test_a_property_that_rejects_past_its_budget_reports_instead_of_crashing(monkeypatch):
    """Past the rejection budget the body stops drawing; hypothesis then sees fewer draws on a prefix it replays
    (``FlakyStrategyDefinition``), which must not escape as a crash: the report says how many were rejected."""
    from hypothesis import reject
    from hypothesis import strategies as st

    from flatres.testing import properties as P

    def body(case, data, notes):
        if data.draw(st.integers(0, 10**6)) > 0:
            reject()
        data.draw(st.floats(0, 1))

    monkeypatch.setitem(P.PROPERTIES, "rejecting", P.Property("rejecting", "none", "rejects nearly every draw", body))
    rep = P.run_property("rejecting", get_system("unicycle"), examples=5, seed=0, raise_on_failure=False)
    assert rep.rejected > P.MAX_REJECTIONS_PER_EXAMPLE * 5
    assert rep.status in ("failed", "passed") and rep.examples <= 5
