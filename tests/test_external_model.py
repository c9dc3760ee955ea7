"""A plugin whose model exists only as numeric code (the Callback route: Pinocchio's PyPI wheel has no
pinocchio.casadi).

The arm's f̄_2 is a ``casadi.Callback`` around ``pin.aba`` whose Jacobian is another Callback returning
the blocks of ``computeABADerivatives``; h_2 is a Callback around ``pin.rnea`` (Jacobian from
``computeRNEADerivatives``).  The MX system goes through the composer (Theorem 3), the regularity and
consistency checkers (Assumptions 2 and 3) and the flatness controller (Section 6), and gives the same
numbers as the symbolic (adam-robotics) arm.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from flatres.control.flat import FlatnessController
from flatres.experiments.closed_loop import flat_design
from flatres.flatmap import compose
from flatres.plugins import get_system
from flatres.regularity import check_model, sample_region
from flatres.system import PureFeedbackSystem

from .conftest import random_residual


class _PinJacobian(ca.Callback):
    """Jacobian of a Pinocchio map ``(q, v, w) ↦ y``: inputs ``(q, v, w, y)``, outputs ``∂y/∂q, ∂y/∂v, ∂y/∂w``."""

    def __init__(self, name, model, derivatives):
        ca.Callback.__init__(self)
        self.model, self.data, self.derivatives, self.n = model, model.createData(), derivatives, model.nv
        self.construct(name, {})

    def get_n_in(self):
        return 4

    def get_n_out(self):
        return 3

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.n, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.n, self.n)

    def eval(self, arg):
        q, v, w = (np.asarray(a, float).ravel() for a in arg[:3])
        return [ca.DM(np.asarray(b)) for b in self.derivatives(self.model, self.data, q, v, w)]


class PinMap(ca.Callback):
    """``y = fn(model, data, q, v, w)`` (``pin.aba`` or ``pin.rnea``) as a numeric CasADi Function with a Jacobian."""

    def __init__(self, name, model, fn, derivatives):
        ca.Callback.__init__(self)
        self.model, self.data, self.fn, self.n = model, model.createData(), fn, model.nv
        self.jac = _PinJacobian(f"jac_{name}", model, derivatives)  # kept alive with its parent
        self.construct(name, {})

    def get_n_in(self):
        return 3

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.n, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.n, 1)

    def eval(self, arg):
        q, v, w = (np.asarray(a, float).ravel() for a in arg)
        return [ca.DM(self.fn(self.model, self.data, q, v, w))]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        ins = [ca.MX.sym(n, self.n) for n in inames]
        return ca.Function(name, ins, self.jac.call(ins), inames, onames, opts)


def _aba_derivatives(model, data, q, v, tau):
    dq, dv, minv = pin.computeABADerivatives(model, data, q, v, tau)
    minv = np.triu(minv) + np.triu(minv, 1).T  # Pinocchio fills the upper triangle of M⁻¹
    return dq, dv, minv


def _rnea_derivatives(model, data, q, v, a):
    dq, dv, M = pin.computeRNEADerivatives(model, data, q, v, a)
    return dq, dv, np.triu(M) + np.triu(M, 1).T


@pytest.fixture(scope="module")
def arms():
    """The symbolic arm of the manipulator plugin and the same arm built from numeric Callbacks only."""
    import flatres_manipulator as mp

    plugin = get_system("manipulator")
    cfg = plugin.config()
    sym = plugin.build(cfg)
    model = mp.arm_of(cfg).model
    aba = PinMap("aba", model, pin.aba, _aba_derivatives)
    rnea = PinMap("rnea", model, pin.rnea, _rnea_derivatives)
    ext = PureFeedbackSystem(
        name="arm_external", m=sym.m, r=2,
        f_bar=(lambda xs: xs[1], lambda xs: aba(xs[0], xs[1], xs[2])),
        h=(lambda xs, xd: xd, lambda xs, xd: rnea(xs[0], xs[1], xd)),
        substate_names=sym.substate_names, input_names=sym.input_names, plant=sym.plant, symbolic=ca.MX,
    )
    return plugin, cfg, sym, ext, (aba, rnea)


def test_callback_jacobian_matches_finite_differences(arms):
    _, _, sym, _, (aba, _) = arms
    q, v, tau = (ca.MX.sym(n, sym.m) for n in ("q", "v", "tau"))
    J = ca.Function("J", [q, v, tau], [ca.jacobian(aba(q, v, tau), ca.vertcat(q, v, tau))])
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.8, 0.8, 3 * sym.m)
    Jn = np.asarray(J(x[:3], x[3:6], x[6:]))
    h = 1e-6
    fd = np.column_stack([(np.asarray(aba(*np.split(x + h * e, 3))) - np.asarray(aba(*np.split(x - h * e, 3))))
                          .ravel() / (2 * h) for e in np.eye(x.size)])
    assert np.max(np.abs(Jn - fd)) < 1e-5 * (1 + np.max(np.abs(fd)))


def test_composer_gives_the_symbolic_arms_flat_map(arms):
    """Φ̂ and Ψ̂ (Theorem 3) of the Callback arm = those of the adam arm to 1e-8, with a learned-like residual."""
    plugin, cfg, sym, ext, _ = arms
    res = random_residual(sym, seed=5)
    a, b = compose(sym, res), compose(ext, res)
    for ref in plugin.references(cfg):
        for t in (0.0, 1.3, 4.7):
            jet = ref.jet(t, 2)[0]
            for xa, xb in zip(a.flat(jet), b.flat(jet)):
                assert np.max(np.abs(np.asarray(xa) - np.asarray(xb))) < 1e-8
            xa = np.asarray(a.phi(jet[: 2 * sym.m]))
            assert np.max(np.abs(np.asarray(b.forward(xa)) - np.asarray(a.forward(xa)))) < 1e-8


def test_regularity_checker_on_the_callback_arm(arms):
    """D_τ f̄_2 = M(q)⁻¹ through the Callback's Jacobian (Assumption 2); h_2(f̄_2) = τ (Assumption 3)."""
    plugin, cfg, sym, ext, _ = arms
    pts = sample_region(ext, plugin.check_region(cfg), 40)
    rep = check_model(ext, pts)
    assert rep.ok and max(c.max_error for c in rep.consistency) < 1e-8
    ref = check_model(sym, pts)
    assert abs(rep.regularity[1].min_abs_det - ref.regularity[1].min_abs_det) < 1e-8 * ref.regularity[1].min_abs_det
    xs, xu = ext.symbols()
    D = ca.Function("D", [xu], [ca.jacobian(ext.f_bar[1](xs), xs[2])])
    import flatres_manipulator as mp

    arm = mp.arm_of(cfg)
    for p in pts[:5]:
        Minv = np.linalg.inv(np.asarray(arm.M(p[: sym.m])))
        assert np.max(np.abs(np.asarray(D(p)) - Minv)) < 1e-9 * (1 + np.max(np.abs(Minv)))


@pytest.mark.parametrize("source", ["observer", "forward-map"])
def test_flatness_controller_on_the_callback_arm(arms, source):
    """The flatness controller (Section 6) built on the Callback arm gives the symbolic arm's inputs to 1e-8."""
    plugin, cfg, sym, ext, _ = arms
    res = random_residual(sym, seed=6, scale=0.02)
    cl = cfg.closed_loop.model_copy(update={"flat_state": source})
    design = flat_design(sym, cl, kind="paper")
    a = FlatnessController(sym, res, design, source, backend="c")
    b = FlatnessController(ext, res, design, source, backend="c")
    assert b.backend_used.startswith("interpreted"), b.backend_used  # no C code for a Callback
    ref = plugin.references(cfg)[1]
    jets = ref.jet(0.01 * np.arange(40), 2)
    a.reset(jets[0])
    b.reset(jets[0])
    x = np.asarray(sym.pf_to_plant()(*compose(sym, res).flat(jets[0]))[0]).ravel()
    rng = np.random.default_rng(1)
    for k in range(40):
        meas = x + rng.normal(0, 1e-3, x.size)
        ua, ub = a(meas, jets[k]), b(meas, jets[k])
        assert np.max(np.abs(ua - ub)) < 1e-8
        assert a.state.shape == b.state.shape and np.all(np.abs(a.state - b.state) < 1e-8)
        x = x + 0.01 * np.r_[x[sym.m:], rng.normal(0, 0.1, sym.m)]  # some motion between updates
