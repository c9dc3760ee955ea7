"""flatres.ccode: CasADi Functions built into cached shared objects, and what happens when the build fails."""

import shutil

import casadi as ca
import numpy as np
import pytest

import flatres
from flatres.ccode import BuildError, shared_library, with_jacobian
from flatres.control.fast import compile_c

from .conftest import random_residual

needs_cc = pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")


def _f():
    x = ca.SX.sym("x", 3)
    return ca.Function("ccode_f", [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[2] ** 3)])


@needs_cc
def test_a_library_is_built_once_and_its_jacobian_is_the_functions(tmp_path, monkeypatch):
    monkeypatch.setenv("FLATRES_CACHE", str(tmp_path))
    monkeypatch.delenv("FLATRES_CC_OPT", raising=False)  # the suite caps the level at 0 (tests/conftest.py)
    f = _f()
    so, cached = shared_library([f], 1, "t")
    assert not cached and so.parent == tmp_path / "t" and so.name.startswith("ccode_f_")
    assert shared_library([f], 1, "t") == (so, True)
    assert shared_library([f], 2, "t")[0] != so  # the -O level is part of the key
    g, cached = with_jacobian(f, 1, "t")
    x = np.array([0.3, -1.2, 0.7])
    assert np.allclose(np.asarray(g(x)).ravel(), np.asarray(f(x)).ravel(), rtol=0, atol=1e-15)
    xs = ca.MX.sym("x", 3)
    jg = ca.Function("jg", [xs], [ca.jacobian(g(xs), xs)])  # CasADi takes the derivative from jac_ccode_f
    assert np.allclose(np.asarray(jg(x)), np.asarray(f.jacobian()(x, 0)), rtol=0, atol=1e-14)


@needs_cc
def test_flatres_cc_opt_caps_every_builds_level_and_a_bad_value_is_refused(tmp_path, monkeypatch):
    """``FLATRES_CC_OPT`` lowers the -O level of a build (and so its cache key), never raises it; a value that is
    not 0-3 is refused naming it, before anything is written to the cache."""
    from flatres.ccode import opt_level
    from flatres.errors import UsageError

    monkeypatch.setenv("FLATRES_CACHE", str(tmp_path))
    monkeypatch.delenv("FLATRES_CC_OPT", raising=False)
    f = _f()
    assert opt_level(2) == 2
    o2, _ = shared_library([f], 2, "t")
    o0, _ = shared_library([f], 0, "t")
    monkeypatch.setenv("FLATRES_CC_OPT", "0")
    assert opt_level(2) == 0 and opt_level(0) == 0
    assert shared_library([f], 2, "t") == (o0, True)  # asked for -O2, built (here: found) at -O0
    monkeypatch.setenv("FLATRES_CC_OPT", "3")
    assert opt_level(1) == 1 and shared_library([f], 2, "t") == (o2, True)  # a cap, not a floor
    before = sorted(tmp_path.rglob("*"))
    for bad in ("fast", "4", "-1", "1.5"):
        monkeypatch.setenv("FLATRES_CC_OPT", bad)
        with pytest.raises(UsageError, match=f"FLATRES_CC_OPT='{bad}': expected an integer from 0 to 3"):
            shared_library([_f()], 2, "t")
    assert sorted(tmp_path.rglob("*")) == before


@needs_cc
def test_a_parameter_input_is_left_out_of_the_compiled_jacobian(tmp_path, monkeypatch):
    """The NMPC's step ``(x, u, Θ) ↦ x⁺`` with a network's weights Θ as NLP parameters: the library's Jacobian holds
    the derivatives in x and u only (exact), Θ's block is structurally zero, and the C is smaller."""
    monkeypatch.setenv("FLATRES_CACHE", str(tmp_path))
    x, u, th = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("theta", 40)
    W = ca.reshape(th, 20, 2)
    xn = x + 0.1 * ca.vertcat(x[1], u + ca.sum1(ca.tanh(ca.mtimes(W, x))))
    f = ca.Function("ccode_step", [x, u, th], [xn], ["x", "u", "theta"], ["x_next"])
    g, _ = with_jacobian(f, 1, "t", parameters=(2,))
    full, _ = with_jacobian(f, 1, "t")
    rng = np.random.default_rng(0)
    a = [rng.normal(size=2), rng.normal(size=1), rng.normal(size=40)]
    X, U, T = ca.MX.sym("x", 2), ca.MX.sym("u"), ca.MX.sym("t", 40)
    z = ca.vertcat(X, U)
    jg = ca.Function("jg", [X, U, T], [ca.jacobian(g(X, U, T), z), ca.jacobian(g(X, U, T), T)])
    jf = ca.Function("jf", [X, U, T], [ca.jacobian(f(X, U, T), z)])
    J_xu, J_th = jg(*a)
    assert np.allclose(np.asarray(J_xu), np.asarray(jf(*a)), rtol=0, atol=1e-14)
    assert J_th.nnz() == 0
    assert np.array_equal(np.asarray(g(*a)), np.asarray(f(*a)))
    sizes = {p.name: p.stat().st_size for p in (tmp_path / "t").glob("ccode_step_*.so")}
    assert len(sizes) == 2 and min(sizes.values()) < max(sizes.values())
    with pytest.raises(ValueError, match="parameters \\[3\\] are not among them"):
        with_jacobian(f, 1, "t", parameters=(3,))


def test_a_failed_build_raises_names_the_function_and_leaves_nothing_in_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FLATRES_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", shutil.which("false"))
    with pytest.raises(BuildError, match="the C build of ccode_f failed"):
        shared_library([_f()], 1, "t")
    assert list((tmp_path / "t").iterdir()) == []  # no object, no build folder
    g, how = compile_c(_f())
    assert how.startswith("interpreted: the C build of ccode_f failed") and g.name() == "ccode_f"
    monkeypatch.setenv("CC", "no-such-compiler-xyz")
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(BuildError, match="no C compiler found"):
        shared_library([_f()], 1, "t")


def test_the_planner_falls_back_to_the_expanded_nlp_when_the_build_fails(tmp_path, monkeypatch):
    """A learned model's plan without a working compiler: the per-point constraints are interpreted (the NLP
    expanded), the backend says why, and the plan is the same."""
    import flatres.planning as planning
    from flatres.planning import PlanRequest, plan

    quad = flatres.system("quad2d")
    fm = quad.compose(random_residual(quad.model, seed=3, scale=0.2))
    req = PlanRequest(start={"px": 0.0, "py": 0.0}, goal={"px": 0.8, "py": 0.3}, duration=2.5)
    monkeypatch.setenv("FLATRES_CACHE", str(tmp_path))
    monkeypatch.setattr(planning, "_SOLVERS", {})
    monkeypatch.setenv("CC", shutil.which("false"))
    fallback = plan(fm, req, "random")
    assert "NLP expanded to SX (per-point constraints interpreted: the C build of plan_g failed" in fallback.backend
    monkeypatch.setattr(planning, "_SOLVERS", {})
    monkeypatch.delenv("CC")
    if shutil.which("cc") or shutil.which("gcc"):
        compiled = plan(fm, req, "random")
        assert "compiled to C" in compiled.backend
        assert abs(compiled.cost - fallback.cost) <= 1e-6 * fallback.cost


def test_generated_c_above_the_size_cap_runs_interpreted(monkeypatch, tmp_path):
    from flatres import ccode

    monkeypatch.setenv("FLATRES_CACHE", str(tmp_path))
    monkeypatch.setattr(ccode, "MAX_SOURCE_BYTES", 100)
    x = ca.SX.sym("x", 3)
    f = ca.Function("capped", [x], [ca.sin(x) * ca.cos(x)])
    g, backend = compile_c(f)
    assert backend.startswith("interpreted: the generated C of capped is") and "MB" in backend
    assert g is f and not list(tmp_path.rglob("*.so"))  # nothing was built or left in the cache
