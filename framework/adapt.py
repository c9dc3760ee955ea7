"""Online adaptation of a learned lower-triangular residual that keeps flatness.

The paper (Yang, Welde, Matni) freezes the learned residual ``Δ̂_Θ`` after training and names "online
adaptation to slowly varying residual dynamics" as its next step.  This module adapts it without giving up
Definition 1:

* **Model.**  Each learned block is linear in the parameters of its network's *last* layer,
  ``Δ̂_i(x_1 … x_i; θ_i) = σ_out ⊙ (W_i h_i(x_1 … x_i) + b_i) + μ_out``, ``θ_i = (vec W_i, b_i)``, over the features
  ``h_i`` = the trained network's last hidden layer (:class:`AdaptiveResidual`).  The features read the same
  sub-states as the trained block, so the residual is lower-triangular for every ``θ`` (Definition 1 holds by
  construction) and, at the trained ``θ_0``, it is the trained residual's exact twin.
* **Flat map.**  It is composed once with ``θ`` as a symbolic input (Theorem 3 holds for each ``θ``,
  :func:`flatres.flatmap.compose` with ``extra_inputs``).
* **Estimator.**  ``θ`` is a random walk observed through the one-step prediction of the measured plant state,
  ``x_{p,k} = F(x_{p,k-1}, u_{p,k-1}; θ) + noise`` (``F``: one RK4 step of the plant view of ``f̄ + Δ̂(·; θ)``,
  eq. ``joint-dynamics-perturbed``): an extended Kalman filter on ``θ`` with exponential forgetting
  (:class:`ThetaEstimator`, :class:`~flatres.config.AdaptationConfig`).  Its targets are measured states, never
  differentiated measurements.  Its regressor is CasADi's Jacobian of the plant view in ``θ`` at the RK4 stages;
  its covariance is block-diagonal over the groups of ``θ`` that the measured components read.  Guards: each
  block is inflated by the forgetting factor only up to its initial trace (no covariance wind-up under poor
  excitation, e.g. hover), every measured component is processed as a scalar update with its own noise variance,
  and ``θ`` is projected onto its box ``θ_0 ± bound`` after each update.
* **Controller.**  :class:`AdaptiveFlatnessController` is the LQG flatness controller (Section 6) whose update
  also runs the estimator: one CasADi Function ``(meas, state, ref) ↦ (u, state⁺, …)`` whose state holds
  ``[ẑ⁻; ν; u; ι; θ; P; x_{p,k-1}; started]``, compiled to C like the static one, so that ``flatres export`` carries
  ``θ`` as part of the controller state.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from .angles import ca_wrap
from .config import AdaptationConfig
from .control.flat import FlatnessController
from .control.linear import ChainDesign
from .errors import UsageError
from .flatmap import FlatMap, compose
from .plant import ExternalPlant
from .residual import LowerTriangularResidual, NeuralResidual
from .system import PureFeedbackSystem


def _last_layer_slices(res: NeuralResidual) -> dict[int, tuple[int, int, int]]:
    """For each learned block ``i``: ``(offset of the block in Θ, offset of W_L in the block, entries of W_L and
    b_L)`` in the layout of :meth:`flatres.residual.BlockMLP.parameter_vector`."""
    out, k = {}, 0
    for i in sorted(res.structure.blocks):
        blk = res.module[str(i)]
        tensors = blk._tensors()
        sizes = [t.numel() for t in tensors]
        n_layers = len(blk.layers)
        w_index = 2 + 2 * (n_layers - 1)  # in_mean, in_std, W_1, b_1, …, W_L, b_L, out_std, out_mean
        out[i] = (k, int(sum(sizes[:w_index])), sizes[w_index] + sizes[w_index + 1])
        k += int(sum(sizes))
    return out


class AdaptiveResidual:
    """A trained :class:`~flatres.residual.NeuralResidual` made linear in ``θ`` = its blocks' last layers.

    ``theta0``: the trained ``θ_0`` (float64); ``scales``: per entry, the rms of its block's trained last layer
    (the unit of :class:`AdaptationConfig`'s ``initial_std`` and ``bound``); ``blocks``: each block's slice of
    ``θ``.  :meth:`parametric` gives the residual with a symbolic ``θ`` (lower-triangular for every ``θ``)."""

    def __init__(self, base: NeuralResidual):
        if not isinstance(base, NeuralResidual):
            raise UsageError(f"an adaptive residual starts from a trained NeuralResidual (its last hidden layer is the "
                             f"features), got {type(base).__name__}")
        self.base = base
        self.full = base.parameter_vector()
        self._slices = _last_layer_slices(base)
        parts, scales, bias, self.blocks, k = [], [], [], {}, 0
        for i, (blk, w0, n) in self._slices.items():
            th = self.full[blk + w0: blk + w0 + n]
            parts.append(th)
            scales.append(np.full(n, max(float(np.sqrt(np.mean(th ** 2))), 1e-12)))
            m_i = int(base.module[str(i)].out_std.numel())  # b_L: one entry per output of the block
            bias.append(np.r_[np.zeros(n - m_i, bool), np.ones(m_i, bool)])  # W_L, then b_L
            self.blocks[i] = slice(k, k + n)
            k += n
        self.theta0 = np.concatenate(parts)
        self.scales = np.concatenate(scales)
        #: True for the entries of ``θ`` that are a last-layer bias ``b_L`` (an offset of the block's output, which
        #: leaves the residual's derivatives, and so the flat map's linearisation, as they were)
        self.is_bias = np.concatenate(bias)

    def prior(self, cfg: AdaptationConfig) -> tuple[np.ndarray, np.ndarray]:
        """Per entry of ``θ``: the prior standard deviation and the half-width of the box about ``θ_0``, in the
        entry's units (``initial_std``, ``bound`` times its block's scale; ``bias_std``, ``bias_bound`` for the
        biases when they are set)."""
        std = np.where(self.is_bias, cfg.initial_std if cfg.bias_std is None else cfg.bias_std, cfg.initial_std)
        half = np.where(self.is_bias, cfg.bound if cfg.bias_bound is None else cfg.bias_bound, cfg.bound)
        return std * self.scales, half * self.scales

    @property
    def n_theta(self) -> int:
        """Entries of ``θ``: ``Σ_i m (h_i + 1)``, ``h_i`` the width of block ``i``'s last hidden layer."""
        return int(self.theta0.size)

    def parametric(self, theta) -> LowerTriangularResidual:
        """``Δ̂(·; θ)``: the trained residual with its last layers read from the symbol ``theta`` (every other
        number a float64 constant: the twin's formula, so ``θ = θ_0`` is the trained residual exactly)."""
        if theta.numel() != self.n_theta:
            raise ValueError(f"θ has {theta.numel()} entries, the adaptive residual has {self.n_theta}")
        pieces, k = [], 0
        for i, (blk, w0, n) in self._slices.items():
            start = blk + w0
            pieces += [ca.DM(self.full[k:start]), theta[self.blocks[i]]]
            k = start + n
        pieces.append(ca.DM(self.full[k:]))
        return self.base.parametric(ca.vertcat(*pieces))


def noise_std(system: PureFeedbackSystem, cfg: AdaptationConfig, meas_noise_std: Sequence[float]) -> np.ndarray:
    """The per-state standard deviation of the one-step prediction error (:class:`AdaptationConfig`)."""
    n = len(system.plant_state_names)
    if cfg.noise_std is not None:
        v = np.asarray(cfg.noise_std, float)
        if v.size == 1:
            v = np.full(n, float(v[0]))
        if v.size != n or np.any(v <= 0):
            raise UsageError(f"adaptation.noise_std: expected 1 or {n} positive values (the plant states "
                             f"{', '.join(system.plant_state_names)}), got {cfg.noise_std}")
        return v
    m = np.asarray(meas_noise_std, float) if len(meas_noise_std) else np.zeros(n)
    if m.size == 1:
        m = np.full(n, float(m[0]))
    return np.maximum(np.sqrt(2.0) * m, cfg.noise_floor)


def _groups(rows: Sequence[int], J: ca.Sparsity) -> list[tuple[list[int], list[int]]]:
    """The connected components of the bipartite graph "measured row ``j`` reads entry ``l`` of ``θ``" (the
    sparsity of ``∂F/∂θ``): ``(rows, θ entries)`` of each.  A Kalman update on one row changes the covariance
    only within its component, so a covariance that starts block-diagonal over the components stays so."""
    reads = {a: sorted(set(J.get_col()[k] for k in range(J.nnz()) if J.row()[k] == a)) for a in range(len(rows))}
    parent = list(range(len(rows)))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    owner: dict[int, int] = {}
    for a, cols in reads.items():
        for c in cols:
            if c in owner:
                parent[find(a)] = find(owner[c])
            else:
                owner[c] = a
    comps: dict[int, tuple[list[int], set[int]]] = {}
    for a in range(len(rows)):
        r, cols = comps.setdefault(find(a), ([], set()))
        r.append(a)
        cols.update(reads[a])
    return [(r, sorted(cols)) for r, cols in comps.values() if cols]


class ThetaEstimator:
    """The estimator of :mod:`flatres.adapt`: an extended Kalman filter on ``θ`` observed through the one-step
    prediction of the measured plant state, ``x_{p,k} = F(x_{p,k-1}, u_{p,k-1}; θ) + v_k`` (``F``: one RK4 step of
    the plant view of ``f̄ + Δ̂(·; θ)``, eq. ``joint-dynamics-perturbed``).

    * ``∂F/∂θ`` is CasADi's Jacobian of the plant view at each RK4 stage with the stages' states held,
      ``dt/6 Σ_s w_s ∂f/∂θ(x_s, u, θ)`` (the chain through the stages' states is ``O(dt²)``): for a residual
      linear in ``θ`` this is its regressor at the stages, and it costs the features the prediction evaluates;
    * the covariance is kept per group of :func:`_groups` (block-diagonal ``P``; ``P_0`` diagonal), each block
      inflated by ``1/λ`` only while its trace stays at most its initial trace (no wind-up without excitation);
    * every measured component whose prediction reads ``θ`` is one scalar update with its own noise variance;
    * ``θ`` is projected onto ``θ_0 ± bound · scale`` after the updates.

    :attr:`update` is the CasADi Function ``(x_p, x_p,prev, u_p,prev, θ, P, started) ↦ (θ⁺, P⁺, innovation)``
    (``P`` the groups' blocks, each as its lower triangle column by column, one after the other); with
    ``started = 0`` (no previous measurement) ``θ`` and ``P`` come back unchanged."""

    def __init__(self, system: PureFeedbackSystem, adaptive: AdaptiveResidual, cfg: AdaptationConfig, dt: float,
                 noise: np.ndarray):
        sym = system.symbolic
        n = adaptive.n_theta
        n_xp = len(system.plant_state_names)
        theta = sym.sym("theta", n)
        f = system.plant_dynamics(adaptive.parametric(theta), extra_inputs=[theta])
        n_up = f.size1_in(1)
        xprev, up, xs = sym.sym("xp_prev", n_xp), sym.sym("up_prev", n_up), sym.sym("x", n_xp)
        fx = f(xs, up, theta)
        fJ = ca.Function("f_and_regressor", [xs, up, theta], [fx, ca.jacobian(fx, theta)])
        k1, J1 = fJ(xprev, up, theta)
        k2, J2 = fJ(xprev + dt / 2 * k1, up, theta)
        k3, J3 = fJ(xprev + dt / 2 * k2, up, theta)
        k4, J4 = fJ(xprev + dt * k3, up, theta)
        pred = xprev + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        J = dt / 6 * (J1 + 2 * J2 + 2 * J3 + J4)
        self.rows = sorted(set(J.sparsity().row()))
        if not self.rows:
            raise UsageError(f"{system.name}: no measured plant state's prediction depends on the adaptive "
                             f"residual's θ; there is nothing to estimate")
        Jr = J[self.rows, :]
        self.prediction = ca.Function("theta_prediction", [xprev, up, theta], [pred, Jr])
        self.groups = _groups(self.rows, Jr.sparsity())
        self.n_theta, self.adaptive, self.config = n, adaptive, cfg
        var0 = adaptive.prior(cfg)[0] ** 2
        self.P0 = np.concatenate([_vech(np.diag(var0[cols])) for _, cols in self.groups])
        self.n_P = int(self.P0.size)
        self.update = self._build(system, n_xp, n_up, noise, var0)

    def _build(self, system, n_xp, n_up, noise, var0) -> ca.Function:
        cfg, a, n = self.config, self.adaptive, self.n_theta
        # SX: the filter's few thousand operations as straight-line C beside the controller's (no copies of P
        # between MX nodes); each block is stored as its lower triangle, so P stays symmetric exactly
        sym = ca.SX
        X, Xp, U = sym.sym("xp", n_xp), sym.sym("xp_prev", n_xp), sym.sym("up_prev", n_up)
        TH, PV, ST = sym.sym("theta", n), sym.sym("P", self.n_P), sym.sym("started")
        on = ca.if_else(ST > 0.5, 1, 0)
        pr, Jr = self.prediction(Xp, U, TH)
        periods = system.periods(system.plant_state_names)
        err = X - pr
        dth, P_next, innov, off = sym.zeros(n, 1), [], [], 0
        for grows, cols in self.groups:
            ng = len(cols)
            nv = ng * (ng + 1) // 2
            P = ca.densify(ca.tril2symm(sym(ca.Sparsity.lower(ng), PV[off: off + nv])))
            off += nv
            grow = ca.if_else(ca.trace(P) / cfg.forgetting <= float(np.sum(var0[cols])), 1 / cfg.forgetting, 1)
            P = ca.if_else(on, grow, 1) * P
            d = sym.zeros(ng, 1)  # θ_g − θ_g,prior: the sequential updates' linearisation point moves
            for ra in grows:
                j = self.rows[ra]
                e = ca_wrap(err[j], periods[j]) if periods[j] > 0 else err[j]
                Jj = Jr[ra, cols]
                PJ = ca.mtimes(P, Jj.T)
                S = ca.mtimes(Jj, PJ) + float(noise[j]) ** 2
                e_j = e - ca.mtimes(Jj, d)
                d = d + on * PJ * (e_j / S)
                P = P - (on / S) * ca.mtimes(PJ, PJ.T)
                innov.append(on * e_j / ca.sqrt(S))
            dth[cols] = d
            P_next.append(ca.vertcat(*ca.tril(P).nonzeros()))
        half = a.prior(cfg)[1]
        lo, hi = ca.DM(a.theta0 - half), ca.DM(a.theta0 + half)
        th = ca.fmin(ca.fmax(TH + dth, lo), hi)
        return ca.Function(f"{system.name}_theta_update", [X, Xp, U, TH, PV, ST],
                           [th, ca.vertcat(*P_next), ca.vertcat(*innov)],
                           ["xp", "xp_prev", "up_prev", "theta", "P", "started"],
                           ["theta_next", "P_next", "innovation"])

    def covariance(self, P: np.ndarray) -> np.ndarray:
        """The full ``n_θ × n_θ`` covariance from the stored blocks (zero across groups and for entries of ``θ``
        that no measurement reads, which keep ``θ_0``)."""
        full = np.zeros((self.n_theta, self.n_theta))
        off = 0
        for _, cols in self.groups:
            ng = len(cols)
            nv = ng * (ng + 1) // 2
            L = np.zeros((ng, ng))
            L.T[np.triu_indices(ng)] = P[off: off + nv]  # column-major lower triangle
            full[np.ix_(cols, cols)] = L + np.tril(L, -1).T
            off += nv
        return full


def _vech(M: np.ndarray) -> np.ndarray:
    """The lower triangle of ``M``, column by column (CasADi's ``Sparsity.lower`` order)."""
    return M.T[np.triu_indices(M.shape[0])]


class AdaptiveFlatnessController(FlatnessController):
    """The LQG flatness controller (Section 6) on ``Δ̂(·; θ̂_k)``, with ``θ̂_k`` estimated online
    (:mod:`flatres.adapt`).  One update: the estimator with the new measurement and the previous one and the input
    held since, then the flatness update with the new ``θ̂`` — one CasADi Function of ``(meas, state, ref)``,
    compiled like the static controller's.  The state is ``[ẑ⁻; ν; u; ι; θ; vec P; x_{p,k-1}; started]``;
    :attr:`theta` reads ``θ̂``, :attr:`theta_bounds` its box."""

    def __init__(self, system: PureFeedbackSystem, residual: NeuralResidual, design: ChainDesign,
                 adaptation: AdaptationConfig | None = None, meas_noise_std: Sequence[float] = (),
                 backend: str = "c", on_nonfinite: str = "raise"):
        if design.kind != "lqg":
            raise UsageError(f"the adaptive controller extends the LQG design; got a {design.kind!r} design")
        self.adaptive = AdaptiveResidual(residual)
        self.adaptation = adaptation or AdaptationConfig()
        self.noise = noise_std(system, self.adaptation, meas_noise_std)
        self._theta_sym = system.symbolic.sym("theta", self.adaptive.n_theta)
        self._extra = (self._theta_sym,)
        self.trained = residual
        super().__init__(system, self.adaptive.parametric(self._theta_sym), design, "observer", backend,
                         on_nonfinite)

    def _flat_map(self, flat_map: FlatMap | None) -> FlatMap:
        """The flat map of ``f̄ + Δ̂(·; θ)`` composed once with ``θ`` symbolic (Theorem 3 for each ``θ``)."""
        return compose(self.system, self.residual, extra_inputs=[self._theta_sym])

    def _build(self) -> ca.Function:
        s = self.system
        core = self._build_lqg()  # (meas, state, ref, θ) ↦ (u, state⁺, n_sat, ν, status)
        diag_core = self._diagnostic
        est = ThetaEstimator(s, self.adaptive, self.adaptation, self.design.dt, self.noise)
        n, n_P, n_xp = est.n_theta, est.n_P, len(s.plant_state_names)
        n_core = core.size1_in(1)
        self._layout = (n_core, n, n_P, n_xp)
        sym = ca.SX  # the core and the filter inlined: one straight-line C function
        meas, ref = sym.sym("meas", core.size1_in(0)), sym.sym("ref", core.size1_in(2))
        st = sym.sym("state", n_core + n + n_P + n_xp + 1 + n)
        c_st = st[:n_core]
        theta, Pv = st[n_core: n_core + n], st[n_core + n: n_core + n + n_P]
        xprev, started = st[n_core + n + n_P: n_core + n + n_P + n_xp], st[n_core + n + n_P + n_xp]
        theta_bar = st[n_core + n + n_P + n_xp + 1:]
        lo_u = core.size1_out(0)
        u_prev = c_st[s.r * s.m + s.m: s.r * s.m + s.m + lo_u]  # the input held since t_{k-1} (LQG state)
        th_next, P_next, _ = est.update(meas, xprev, u_prev, theta, Pv, started)
        # the controller flies on θ̄, θ̂ low-passed: the flat map's feed-forward and the measured jet read the
        # residual's derivatives, and a θ̂ that moves at every update would move them at every update too
        T = self.adaptation.smoothing
        beta = 1.0 if T == 0 else float(-np.expm1(-self.design.dt / T))
        bar_next = theta_bar + beta * (th_next - theta_bar)
        up, c_next, n_sat, nu, status = core(meas, c_st, ref, bar_next)
        st_next = ca.vertcat(c_next, th_next, P_next, meas, 1, bar_next)

        # a NaN or an infinity anywhere in θ⁺ or P⁺ makes their sum non-finite: one pass, not three
        total = ca.sum1(th_next) + ca.sum1(P_next)
        status = ca.if_else(status > 0, status, ca.if_else(ca.fabs(total) < ca.inf, 0, 4))
        f = ca.Function(f"{s.name}_flat_adaptive_step", [meas, st, ref], [up, st_next, n_sat, nu, status],
                        ["meas", "state", "ref"], ["u", "state_next", "n_sat", "nu", "status"])
        up_raw, c_next_raw = diag_core(meas, c_st, ref, bar_next)
        self._diagnostic = ca.Function("nonfinite_diagnostic", [meas, st, ref],
                                       [up_raw, ca.vertcat(c_next_raw, th_next, P_next, meas, 1, bar_next)])
        self.estimator = est
        return f

    def reset(self, ref_jet0: np.ndarray) -> None:
        """The LQG controller's reset at ``θ̂ = θ_0`` (:meth:`FlatnessController.reset`, on the flat map at ``θ_0``),
        ``P = P_0`` and no previous measurement."""
        a = self.adaptive
        fm0 = self.flat_map
        theta0 = ca.DM(a.theta0)

        class _AtTheta0:  # the flat map evaluated at θ_0, for the base reset's state_and_input
            def state_and_input(self, jets):
                jets = np.atleast_2d(jets)
                x, u = fm0.flat.map(jets.shape[0])(jets.T, ca.repmat(theta0, 1, jets.shape[0]))
                return np.asarray(x).T, np.asarray(u).T

        saved = self.flat_map
        self.flat_map = _AtTheta0()
        try:
            super().reset(ref_jet0)
        finally:
            self.flat_map = saved
        self.state = np.concatenate([self.state, a.theta0, self.estimator.P0,
                                     np.zeros(len(self.system.plant_state_names)), [0.0], a.theta0])

    def export_init(self) -> ca.Function:
        """``ref_jet0 ↦ (state0, u_hold, status)`` for :func:`flatres.control.export.init_function`: the LQG
        controller's initialisation on the flat map at ``θ_0`` (as :meth:`reset`), then ``θ_0``, ``P_0``, no previous
        measurement and the start flag at 0."""
        from .control.export import init_function

        fm, theta0 = self.flat_map, ca.DM(self.adaptive.theta0)

        class _AtTheta0:  # the controller as init_function reads it, with the flat map at θ_0
            def __init__(self, c):
                self.system, self.design, self.integral, self.source = c.system, c.design, c.integral, c.source
                self.flat_map = type("FlatMapAtTheta0", (), {"flat": staticmethod(lambda ref: fm.flat(ref, theta0))})

        base = init_function(_AtTheta0(self))
        ref = self.system.symbolic.sym("ref_jet0", base.size1_in(0))
        st0, u_hold, status = base(ref)
        tail = ca.DM(np.concatenate([self.adaptive.theta0, self.estimator.P0,
                                     np.zeros(len(self.system.plant_state_names)), [0.0], self.adaptive.theta0]))
        return ca.Function(f"{self.system.name}_flat_adaptive_init", [ref], [ca.vertcat(st0, tail), u_hold, status],
                           ["ref_jet0"], ["state0", "u_hold", "status"])

    @property
    def theta(self) -> np.ndarray:
        """The current estimate ``θ̂_k`` (the last layers of the residual's blocks)."""
        k, n = self._layout[0], self._layout[1]
        return self.state[k: k + n].copy()

    @property
    def theta_applied(self) -> np.ndarray:
        """``θ̄_k``, the estimate low-passed with ``AdaptationConfig.smoothing``: what the flat map flies on."""
        return self.state[-self.adaptive.n_theta:].copy()

    @property
    def covariance(self) -> np.ndarray:
        """The estimator's covariance ``P_k`` of ``θ̂_k`` (block-diagonal over :attr:`ThetaEstimator.groups`)."""
        k, n, n_P, _ = self._layout
        return self.estimator.covariance(self.state[k + n: k + n + n_P])

    @property
    def theta_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The box ``θ_0 ± bound · scale`` that every estimate is projected onto."""
        a = self.adaptive
        half = a.prior(self.adaptation)[1]
        return a.theta0 - half, a.theta0 + half

    @property
    def state_summary(self) -> str:
        """The state's layout in one sentence (what ``flatres export`` writes into the header and README)."""
        k, n, n_P, n_xp = self._layout
        base = super().state_names
        return (f"the LQG controller's predicted flat state and held inputs ({', '.join(base)}; {k} entries), then "
                f"theta ({n} entries: the residual's last layers), the covariance blocks of theta ({n_P} entries, "
                f"each block's lower triangle column by column), the previous measurement ({n_xp} entries), the "
                f"estimator's start flag, and theta_bar ({n} entries: theta low-passed, what the flat map uses)")

    @property
    def state_names(self) -> list[str]:
        """The LQG controller's state names, then ``θ̂``, the covariance blocks, the previous measurement, the
        start flag and ``θ̄``."""
        n = self.adaptive.n_theta
        base = super().state_names
        P = [f"P[{cols[i]},{cols[j]}]" for _, cols in self.estimator.groups  # each block's lower triangle
             for j in range(len(cols)) for i in range(j, len(cols))]
        return (base + [f"theta[{i}]" for i in range(n)] + P
                + [f"{x} previous" for x in self.system.plant_state_names] + ["estimator started"]
                + [f"theta_bar[{i}]" for i in range(n)])


class DriftingPlant(ExternalPlant):
    """A CasADi true plant whose dynamics drift from ``before`` to ``after`` (eq. ``joint-dynamics-perturbed`` with
    a time-varying residual): ``ẋ_p = (1 − α(t)) f_before(x_p, u_p) + α(t) f_after(x_p, u_p)``, ``α`` rising linearly
    from 0 at ``t_start`` to 1 at ``t_end`` (a step when they are equal), integrated by ``substeps`` RK4 steps per
    held step with ``α`` at the stages' times.  Its native state is ``(x_p, t)``: a run's clock starts at its first
    state.  For a residual linear in a parameter (the quadrotor's drag ``C_p``) the blend is the parameter's ramp
    exactly; a wind step is the switch between the two air-relative drags."""

    def __init__(self, system: PureFeedbackSystem, before: ca.Function, after: ca.Function, t_start: float,
                 t_end: float, substeps: int = 1, description: str = "", seed: int = 0):
        if not (0 <= t_start <= t_end):
            raise UsageError(f"drift: expected 0 <= t_start <= t_end, got t_start = {t_start}, t_end = {t_end}")
        self.state_names = tuple(system.plant_state_names)
        self.input_names = tuple(system.plant_input_names)
        self.description = description or f"{system.name}, drifting over t = {t_start:g} … {t_end:g} s"
        super().__init__(None, seed)
        sym = ca.SX
        x, u, a = sym.sym("x", len(self.state_names)), sym.sym("u", len(self.input_names)), sym.sym("alpha")
        blend = ca.Function("blend", [x, u, a], [(1 - a) * before(x, u) + a * after(x, u)])
        self._f, self.t_start, self.t_end, self.substeps = blend, float(t_start), float(t_end), int(substeps)

    def alpha(self, t: float) -> float:
        """How far the drift has gone at time ``t``: 0 before ``t_start``, 1 after ``t_end``."""
        if t < self.t_start:
            return 0.0
        if t >= self.t_end:
            return 1.0
        return (t - self.t_start) / (self.t_end - self.t_start)

    def initial(self, x_p, rng):
        return (np.asarray(x_p, float).copy(), 0.0)

    def step(self, native, u_p, dt):
        x, t = native
        h = dt / self.substeps
        f = self._f
        for _ in range(self.substeps):
            a0, am, a1 = self.alpha(t), self.alpha(t + h / 2), self.alpha(t + h)
            k1 = np.asarray(f(x, u_p, a0)).ravel()
            k2 = np.asarray(f(x + h / 2 * k1, u_p, am)).ravel()
            k3 = np.asarray(f(x + h / 2 * k2, u_p, am)).ravel()
            k4 = np.asarray(f(x + h * k3, u_p, a1)).ravel()
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            t += h
        return (x, t)

    def view(self, native):
        return native[0]
