"""The flatness-based tracking controller (the paper's Section 6, eq. ``flat-controller-gain``).

Linear feedback on the Brunovsky chain ``y^(r) = ν``,
``ν = y_ref^(r) − Σ_i k_i (y^(i) − y_ref^(i))``, and ``u = Ψ̂(y … y^(r−1), ν)`` with the
(nominal or learned) flat map of Theorem 3.  The flat state ``z = (y … y^(r−1))`` comes from

* ``"observer"`` — a Luenberger observer on the chain (the paper's choice) that measures
  the derivatives the plant determines: ``z_1 … z_q`` of the forward map evaluated on the
  observable sub-states ``x_1 … x_q`` (for the quadrotor: position, velocity, and the
  acceleration from the commanded thrust, the measured attitude and the residual);
* ``"forward-map"`` — the exact forward map of the measured state completed by the
  controller's own dynamic-extension states (for the quadrotor ``F`` and ``Ḟ``), which it
  integrates with its model over each period.

The plant input is read off ``(Φ̂(z), Ψ̂(z, ν))`` through the plant view (the quadrotor's
thrust is ``x_3[0]``) and clipped to the plant's limits; every update with a clipped entry is counted once.
One control update is a single CasADi Function, compiled to C and called through the
buffer API (:mod:`flatres.control.fast`).

Non-finite values are never clipped (CasADi's ``fmin``/``fmax`` would turn a NaN into an actuator
limit): the update also returns a status, the sum of ``1`` (a measurement entry is not finite),
``2`` (a reference entry), ``4`` (the computed input or the next controller state).  With
``on_nonfinite="raise"`` (the default) a non-zero status raises
:class:`~flatres.errors.NonFiniteError` naming the entries; with ``"hold"`` the last finite input is
applied again, the controller state is kept, and the event is counted in ``nonfinite_events``.
Angle coordinates of the flat output (``PureFeedbackSystem.periodic``) enter the feedback and the
observer's innovation modulo their period.
"""

from __future__ import annotations

from typing import Literal

import casadi as ca
import numpy as np

from ..angles import ca_wrap
from ..errors import NonFiniteError, UsageError
from ..flatmap import FlatMap, checked_flat_map, compose, measured_jet
from ..residual import LowerTriangularResidual
from ..simulate import rk4_step
from ..system import PureFeedbackSystem
from .fast import fast_function
from .linear import ChainDesign

FlatSource = Literal["observer", "forward-map"]
#: flat-mpc's QP solver inside the update: CasADi's own active-set ``qrqp``, whose C code generation needs no
#: external headers (the update stays one generated C function; DAQP's needs ``daqp/api.h``, not installed with the
#: CasADi wheel)
FLAT_MPC_QP = "qrqp"


class FlatnessController:
    """The controller of Section 6 for any registered system and any (nominal or learned) residual.

    ``design`` holds the gains and, for ``source="observer"``, the observer gain; build it with
    :meth:`ChainDesign.build` using ``n_measured = self.n_measured`` (see :meth:`for_system`).
    ``backend``: ``"c"`` (generated C, falls back to interpreted), ``"buffer"`` or ``"function"``
    (a normal CasADi call, for reference).  ``flat_map``: the flat map ``(Φ̂, Ψ̂)`` of ``system`` and ``residual``
    (Theorem 3) when the caller has composed it already (the same objects; :func:`flatres.flatmap.checked_flat_map`),
    else it is composed here.

    Every update checks the sizes of ``meas`` and ``ref_jet`` (a comparison of ``.size``) and that :meth:`reset`
    was called (the exported C controller returns status 8 before its init); both refusals are
    :class:`~flatres.errors.UsageError`.
    """

    def __init__(self, system: PureFeedbackSystem, residual: LowerTriangularResidual | None, design: ChainDesign,
                 source: FlatSource = "observer", backend: str = "c", on_nonfinite: str = "raise",
                 flat_map: FlatMap | None = None, mpc_horizon: int | None = None):
        if (design.m, design.r) != (system.m, system.r):
            raise ValueError(f"design is for m={design.m}, r={design.r}; system {system.name} has "
                             f"m={system.m}, r={system.r}")
        if source not in ("observer", "forward-map"):
            raise ValueError(f"unknown flat-state source {source!r}; expected 'observer' or 'forward-map'")
        if on_nonfinite not in ("raise", "hold"):
            raise ValueError(f"unknown non-finite policy {on_nonfinite!r}; expected 'raise' or 'hold'")
        if design.kind == "lqg" and source != "observer":
            raise ValueError("the LQG design estimates the flat state with its Kalman filter: use source='observer'")
        if source == "observer":
            if design.L is None:
                raise ValueError("the observer needs observer poles (design.L is None)")
            if design.C.shape[0] != self.measured_depth(system) * system.m:
                raise ValueError(f"the design measures {design.C.shape[0] // system.m} derivatives; the plant "
                                 f"of {system.name} determines {self.measured_depth(system)}")
        if mpc_horizon is not None and (design.kind != "lqg" or mpc_horizon < 1):
            raise ValueError(f"flat-mpc needs the LQG design and a horizon of at least 1 step, got design "
                             f"{design.kind!r} and mpc_horizon = {mpc_horizon}")
        self.mpc_horizon = mpc_horizon
        #: integral action (the LQG design's ``Ki``); flat-mpc's QP is over the chain without it
        self.integral = design.Ki is not None and not mpc_horizon
        self.system, self.residual, self.design, self.source = system, residual, design, source
        self.on_nonfinite = on_nonfinite
        self.flat_map = self._flat_map(flat_map)
        self.step_function = self._build()
        self.backend = backend
        if backend == "function":
            self._call, self.backend_used = None, "interpreted (normal call)"
        else:
            self._call, self.backend_used = fast_function(self.step_function, backend)
        self.state = np.zeros(self.step_function.nnz_in(1))
        #: the reference jet of update ``k`` is evaluated at ``t_k + ref_offset`` (the middle of the hold interval
        #: for the LQG design)
        self.ref_offset = design.ref_offset
        self._meas_shape = (self.step_function.nnz_in(0),)
        self._ref_shape = (self.step_function.nnz_in(2),)
        self._ready = False  # reset() has set the controller state (the exported C returns status 8 before it)
        self.saturations = 0
        self.updates = 0
        self.nonfinite_events = 0
        self.last_clipped = False
        self._u_last = np.zeros(self.step_function.nnz_out(0))

    # ------------------------------------------------------------------ construction
    #: further symbolic inputs of the LQG update after ``(meas, state, ref)`` (an adaptive residual's ``θ``,
    #: :class:`flatres.adapt.AdaptiveFlatnessController`); the flat map is then composed with them
    _extra: tuple = ()

    def _flat_map(self, flat_map: FlatMap | None) -> FlatMap:
        """The flat map ``(Φ̂, Ψ̂)`` of Theorem 3 that the update evaluates: the caller's (checked) or composed here."""
        if flat_map is not None:
            return checked_flat_map(flat_map, self.system, self.residual, "FlatnessController")
        return compose(self.system, self.residual)

    @staticmethod
    def measured_depth(system: PureFeedbackSystem) -> int:
        """How many flat-output derivatives ``y … y^(q'-1)`` the plant's measured state and input determine."""
        return min(system.observable_depth, system.r)

    @property
    def ext_index(self) -> list[int]:
        """Pure-feedback state entries that the plant state does not contain (the controller's own states)."""
        s = self.system
        if s.plant is None:
            return []
        have = set(s.plant.state_index)
        return [j for j in range(s.n) if j not in have]

    def _build(self) -> ca.Function:
        if self.design.kind == "lqg":
            return self._build_lqg()
        s, d, fm = self.system, self.design, self.flat_map
        m, r = s.m, s.r
        sym = s.symbolic
        n_xp = s.plant.n_x if s.plant else s.n
        meas = sym.sym("meas", n_xp)
        ref = sym.sym("ref", (r + 1) * m)
        z_ref, nu_ref = ref[: r * m], ref[r * m :]
        lo, hi = s.plant_input_bounds
        to_plant = s.pf_to_plant()
        y_periods = s.periods(list(s.substate_names[0]))

        def wrap_y(e):  # the flat output's angle entries modulo their period
            if not y_periods.any():
                return e
            parts = [ca_wrap(e[c], y_periods[c]) if y_periods[c] > 0 else e[c] for c in range(m)]
            return ca.vertcat(*parts, e[m:])

        if self.source == "observer":
            st = sym.sym("zhat", r * m)
            z = st
            nu = nu_ref - ca.mtimes(ca.DM(d.K), wrap_y(z - z_ref))
            x_cmd, u_pf = fm.flat(ca.vertcat(z, nu))
        else:
            ext = self.ext_index
            st = sym.sym("ext", len(ext))
            entries = [None] * s.n
            if s.plant is not None:
                for a, j in enumerate(s.plant.state_index):
                    entries[j] = meas[a]
            else:
                entries = [meas[j] for j in range(s.n)]
            for a, j in enumerate(ext):
                entries[j] = st[a]
            x_cmd = ca.vertcat(*entries)
            z = fm.forward(x_cmd)
            nu = nu_ref - ca.mtimes(ca.DM(d.K), wrap_y(z - z_ref))
            u_pf = fm.psi(ca.vertcat(z, nu))
        _, up = to_plant(x_cmd, u_pf)
        up_sat = ca.fmin(ca.fmax(up, ca.DM(lo)), ca.DM(hi))
        # this update was clipped (a NaN compares false and is reported by the status instead)
        n_sat = ca.if_else(ca.sum1(up < ca.DM(lo)) + ca.sum1(up > ca.DM(hi)) > 0, 1, 0)
        if self.source == "observer":
            q = self.measured_depth(s)
            obs = s.observe()(meas, up_sat)
            z_meas = measured_jet(s, self.residual, s.observable_depth)(obs)[: q * m]
            st_next = (ca.mtimes(ca.DM(d.A), st) + ca.mtimes(ca.DM(d.B), nu)
                       + ca.mtimes(ca.DM(d.L), wrap_y(z_meas - ca.mtimes(ca.DM(d.C), st))))
        else:
            step = rk4_step(s.dynamics(self.residual), d.dt)
            x_next = step(x_cmd, u_pf)
            st_next = ca.vertcat(*[x_next[j] for j in self.ext_index]) if self.ext_index else sym.zeros(0)
            # extension entries that are plant inputs stay within the plant's limits
            if s.plant is not None:
                for a, (kind, j) in enumerate(s.plant.input_source):
                    if kind == "x" and j in self.ext_index:
                        e = self.ext_index.index(j)
                        st_next[e] = ca.fmin(ca.fmax(st_next[e], lo[a]), hi[a])
        def not_all_finite(v):
            return ca.if_else(ca.sum1(ca.fabs(v) < ca.inf) < v.numel(), 1, 0)

        status = (not_all_finite(meas) + 2 * not_all_finite(ref)
                  + 4 * not_all_finite(ca.vertcat(up, st_next)))
        f = ca.Function(f"{s.name}_flat_{self.source.replace('-', '_')}_step", [meas, st, ref],
                        [up_sat, st_next, n_sat, nu, status], ["meas", "state", "ref"],
                        ["u", "state_next", "n_sat", "nu", "status"])
        # what a non-finite status reports: the input before clipping and the next controller state (interpreted,
        # evaluated only when an update has gone non-finite)
        self._diagnostic = ca.Function("nonfinite_diagnostic", [meas, st, ref], [up, st_next])
        if sym is ca.MX:
            try:
                f = f.expand()
            except RuntimeError:
                pass  # external Functions cannot be expanded; keep the MX graph
        return f

    def _build_lqg(self) -> ca.Function:
        """The sampled-data update of the LQG design (:func:`flatres.control.design.lqg_design`), one Function.

        State ``[ẑ⁻; ν_prev; u_prev]``: the predicted flat state at ``t_k``, the chain input and the plant input
        held since the last update.  With ``δ`` the computation delay and the reference jet ``ref`` evaluated at
        the middle ``t_m = t_k + δ + dt/2`` of the interval the new input is held over:

        1. ``ζ`` = the measured derivatives of ``(meas, u_prev)``; ``ẑ = ẑ⁻ + L (ζ − C ẑ⁻)`` (Kalman, current);
        2. ``ẑ_δ = A_δ ẑ + B_δ ν_prev`` (the chain over the delay, under the input still held);
        3. ``z_ref(t_k + δ) = A_{−dt/2} z_ref(t_m) + B_{−dt/2} y_ref^(r)(t_m)`` (the reference at the interval's start);
        4. ``ν = y_ref^(r)(t_m) − K (ẑ_δ − z_ref(t_k + δ))``: the feed-forward of the hold interval;
        5. ``u = Ψ̂(z_m, ν)`` at the predicted middle ``z_m = A_{dt/2} ẑ_δ + B_{dt/2} ν`` (Theorem 3's flat map, read
           through the plant view and clipped);
        6. ``ẑ⁻ ← A_{dt−δ} ẑ_δ + B_{dt−δ} ν`` (the exact discrete chain).

        With integral action (``design.Ki``) the state also holds ``ι = ∫ (y − y_ref) dt`` (rectangle rule at the
        estimate, frozen while the input is clipped: anti-windup) and ``ν −= K_ι ι``."""
        s, d, fm = self.system, self.design, self.flat_map
        m, r = s.m, s.r
        N = self.mpc_horizon
        sym = ca.MX if N else s.symbolic  # the QP solver is a conic Function: MX
        n_xp = s.plant.n_x if s.plant else s.n
        lo, hi = s.plant_input_bounds
        n_up = lo.size
        meas = sym.sym("meas", n_xp)
        ref = sym.sym("ref", (r + 1) * m * (N or 1))
        n_i = m if self.integral else 0
        st = sym.sym("state", r * m + m + n_up + n_i)
        zpred, nu_prev, u_prev = st[: r * m], st[r * m: r * m + m], st[r * m + m: r * m + m + n_up]
        iota = st[r * m + m + n_up:]
        z_mid_ref, nu_ff = ref[: r * m], ref[r * m: (r + 1) * m]
        to_plant = s.pf_to_plant()
        y_periods = s.periods(list(s.substate_names[0]))

        def wrap_y(e):
            if not y_periods.any():
                return e
            parts = [ca_wrap(e[c], y_periods[c]) if y_periods[c] > 0 else e[c] for c in range(m)]
            return ca.vertcat(*parts, e[m:]) if e.numel() > m else ca.vertcat(*parts)

        def M(a):
            return ca.DM(np.asarray(a, float))

        q = self.measured_depth(s)
        # the plant inputs that are pure-feedback states (the quadrotor's thrust) enter the measured derivatives at
        # the model's value at t_k, Φ̂(ẑ⁻): the input held since t_{k-1} is the previous interval's, not the chain's
        u_obs = u_prev
        ex = list(self._extra)
        if s.plant is not None and any(kind == "x" for kind, _ in s.plant.input_source):
            x_model = fm.phi(zpred, *ex)
            u_obs = ca.vertcat(*[x_model[j] if kind == "x" else u_prev[a]
                                 for a, (kind, j) in enumerate(s.plant.input_source)])
        obs = s.observe()(meas, u_obs)
        zeta = measured_jet(s, self.residual, s.observable_depth, ex)(obs, *ex)[: q * m]
        zhat = zpred + ca.mtimes(M(d.L), wrap_y(zeta - ca.mtimes(M(d.C), zpred)))
        Ad, Bd = d.flow(d.delay)
        z_del = ca.mtimes(M(Ad), zhat) + ca.mtimes(M(Bd), nu_prev) if d.delay > 0 else zhat
        Ab, Bb = d.flow(-d.dt / 2)
        z_ref = ca.mtimes(M(Ab), z_mid_ref) + ca.mtimes(M(Bb), nu_ff)
        if N:  # flat-mpc: the first move of the QP over the chain (flatres.control.flat_mpc)
            from .flat_mpc import FlatChainMPC

            self.mpc = FlatChainMPC(s, fm, d.A, d.B, d.Q, d.R, N, d.dt, lo, hi, to_plant, P=d.P, solver=FLAT_MPC_QP)
            W = ca.reshape(ref, (r + 1) * m, N)
            Zr = ca.mtimes(M(Ab), W[: r * m, :]) + ca.mtimes(M(Bb), W[r * m:, :])
            nu = self.mpc.solve(wrap_y(z_del - z_ref), Zr, W[r * m:, :])[0]
        else:
            nu = nu_ff - ca.mtimes(M(d.K), wrap_y(z_del - z_ref))
        if n_i:  # integral action on the flat output's error (the model's error acts like a constant disturbance)
            e_y = wrap_y(z_del - z_ref)[:m]
            nu = nu - ca.mtimes(M(d.Ki), iota)
            iota_next = iota + d.dt * e_y  # anti-windup: not while the input is clipped (below)
        Ah, Bh = d.flow(d.dt / 2)
        z_mid = ca.mtimes(M(Ah), z_del) + ca.mtimes(M(Bh), nu)
        x_cmd, u_pf = fm.flat(ca.vertcat(z_mid, nu), *ex)
        _, up = to_plant(x_cmd, u_pf)
        up_sat = ca.fmin(ca.fmax(up, ca.DM(lo)), ca.DM(hi))
        n_sat = ca.if_else(ca.sum1(up < ca.DM(lo)) + ca.sum1(up > ca.DM(hi)) > 0, 1, 0)
        Ar, Br = d.flow(d.dt - d.delay)
        z_next = ca.mtimes(M(Ar), z_del) + ca.mtimes(M(Br), nu)
        if n_i:
            iota_next = ca.if_else(n_sat, iota, iota_next)
        st_next = ca.vertcat(z_next, nu, up_sat, iota_next) if n_i else ca.vertcat(z_next, nu, up_sat)

        def not_all_finite(v):
            return ca.if_else(ca.sum1(ca.fabs(v) < ca.inf) < v.numel(), 1, 0)

        status = (not_all_finite(meas) + 2 * not_all_finite(ref)
                  + 4 * not_all_finite(ca.vertcat(up, st_next)))
        f = ca.Function(f"{s.name}_flat_{'mpc' if N else 'lqg'}_step", [meas, st, ref, *ex],
                        [up_sat, st_next, n_sat, nu, status],
                        ["meas", "state", "ref", *[f"p{i}" for i in range(len(ex))]],
                        ["u", "state_next", "n_sat", "nu", "status"])
        self._diagnostic = ca.Function("nonfinite_diagnostic", [meas, st, ref, *ex], [up, st_next])
        if sym is ca.MX and not N:
            try:
                f = f.expand()
            except RuntimeError:
                pass
        return f

    # ------------------------------------------------------------------ run time
    def reset(self, ref_jet0: np.ndarray) -> None:
        """Initialise on the reference at ``t = 0``: ``ẑ = z_ref(0)`` (observer) or the extension
        states of ``Φ̂(jet_ref(0))`` (forward map); the held input for ``"hold"`` is the feed-forward
        ``Ψ̂(jet_ref(0))`` read through the plant view."""
        ref_jet0 = np.asarray(ref_jet0, float).ravel()
        r, m = self.system.r, self.system.m
        if self.mpc_horizon and ref_jet0.size == (r + 1) * m * self.mpc_horizon:
            ref_jet0 = ref_jet0[: (r + 1) * m]  # flat-mpc: the window's first jet
        if ref_jet0.size != (r + 1) * m:
            raise ValueError(f"reference jet has {ref_jet0.size} entries, expected (r+1) m = {(r + 1) * m}")
        x0, u0 = self.flat_map.state_and_input(ref_jet0)
        if self.design.kind == "lqg":
            _, up0 = self.system.pf_to_plant()(x0[0], u0[0])
            lo, hi = self.system.plant_input_bounds
            up0 = np.clip(np.asarray(up0, float).ravel(), lo, hi)
            # the reference at t = 0 from the jet at the first interval's middle, as the update reconstructs it
            Ab, Bb = self.design.flow(-self.design.ref_offset)
            z0 = Ab @ ref_jet0[: r * m] + Bb @ ref_jet0[r * m:]
            self.state = np.concatenate([z0, ref_jet0[r * m:], up0, np.zeros(m if self.integral else 0)])
            self._u_last = up0.copy()
            self.saturations = self.updates = self.nonfinite_events = 0
            self.last_clipped = False
            self._ready = True
            return
        if self.source == "observer":
            self.state = ref_jet0[: r * m].copy()
        else:
            self.state = x0[0][self.ext_index].copy()
        _, up0 = self.system.pf_to_plant()(x0[0], u0[0])
        lo, hi = self.system.plant_input_bounds
        self._u_last = np.clip(np.asarray(up0, float).ravel(), lo, hi)
        self.saturations = 0
        self.updates = 0
        self.nonfinite_events = 0
        self.last_clipped = False
        self._ready = True

    @property
    def state_names(self) -> list[str]:
        """Names of the controller state: the flat-state estimate ``ẑ = (y … y^(r−1))`` (observer) or the
        dynamic-extension states (forward map)."""
        if self.design.kind == "lqg":
            ys = self.system.substate_names[0]
            return (self.flat_map.jet_names(self.system.r - 1) + [f"{n}^({self.system.r}) held" for n in ys]
                    + [f"{n} held" for n in self.system.plant_input_names]
                    + ([f"integral of {n} error" for n in ys] if self.integral else []))
        if self.source == "observer":
            return self.flat_map.jet_names(self.system.r - 1)
        return [self.system.state_names[j] for j in self.ext_index]

    def _nonfinite(self, status: int, meas: np.ndarray, ref_jet: np.ndarray, u: np.ndarray) -> np.ndarray:
        what = []
        if status & 1:
            names = self.system.plant_state_names
            bad = np.flatnonzero(~np.isfinite(meas))
            what.append("measurement " + ", ".join(f"{names[j]} = {meas[j]}" for j in bad))
        if status & 2:
            names = self.flat_map.jet_names()
            what.append("reference " + ", ".join(f"{names[j]} = {ref_jet[j]}"
                                                  for j in np.flatnonzero(~np.isfinite(ref_jet))))
        if status & 4:
            up, st_next = (np.asarray(v, float).ravel() for v in self._diagnostic(meas, self.state, ref_jet))
            bad_u = [f"{n} = {v}" for n, v in zip(self.system.plant_input_names, up) if not np.isfinite(v)]
            bad_s = [f"{n} = {v}" for n, v in zip(self.state_names, st_next) if not np.isfinite(v)]
            if bad_u:
                what.append("computed input (before clipping) " + ", ".join(bad_u))
            if bad_s:
                what.append("next controller state " + ", ".join(bad_s))
            if not (bad_u or bad_s):
                what.append("computed input " + ", ".join(f"{n} = {v}"
                                                          for n, v in zip(self.system.plant_input_names, u)))
        msg = f"update {self.updates}: non-finite " + "; ".join(what)
        if self.on_nonfinite == "raise":
            raise NonFiniteError(msg + " (never clipped to a limit; on_nonfinite='hold' keeps the last finite input)")
        self.nonfinite_events += 1
        self.updates += 1
        self.last_clipped = False
        return self._u_last.copy()

    def _sizes(self, meas, ref_jet) -> tuple[np.ndarray, np.ndarray]:
        """``meas`` and ``ref_jet`` as flat float arrays of the controller's sizes, or a one-line refusal."""
        if not self._ready:
            raise UsageError("FlatnessController: call reset(jet_ref(0)) before the first update (the exported C "
                             "controller returns status 8)")
        a = np.asarray(meas, float).ravel()
        b = np.asarray(ref_jet, float).ravel()
        if a.shape != self._meas_shape:
            names = self.system.plant_state_names
            raise UsageError(f"FlatnessController: meas has {a.size} entries, expected the {len(names)} plant states "
                             f"({', '.join(names)})")
        if b.shape != self._ref_shape:
            raise UsageError(f"FlatnessController: ref_jet has {b.size} entries, expected (r+1) m = "
                             f"{self._ref_shape[0]} ({', '.join(self.flat_map.jet_names())})")
        return a, b

    def __call__(self, meas: np.ndarray, ref_jet: np.ndarray) -> np.ndarray:
        """One control update: the plant input for the measured plant state and the reference jet at ``t_k``.

        ``meas`` must have the plant's ``n_x`` entries and ``ref_jet`` the ``(r+1) m`` of ``y_ref … y_ref^(r)``
        (checked on their shapes, a cheap test); :meth:`reset` must have been called first."""
        try:  # the sizes, cheaply (an attribute each); anything else goes through the full check
            ok = meas.size == self._meas_shape[0] and ref_jet.size == self._ref_shape[0] and self._ready
        except AttributeError:
            ok = False
        if not ok:
            meas, ref_jet = self._sizes(meas, ref_jet)
        if self._call is None:
            u, st, ns, _, status = self.step_function(meas, self.state, ref_jet)
            if int(status):
                return self._nonfinite(int(status), np.asarray(meas, float), np.asarray(ref_jet, float),
                                       np.asarray(u).ravel())
            self.state = np.asarray(st).ravel()
            self.last_clipped = bool(int(ns))
            self.saturations += int(ns)
            self.updates += 1
            self._u_last = np.asarray(u).ravel()
            return self._u_last.copy()
        c = self._call
        try:
            np.copyto(c.args[0], meas)
            np.copyto(c.args[2], ref_jet)
        except ValueError:  # the right sizes in another shape, e.g. a column
            meas, ref_jet = self._sizes(meas, ref_jet)
            np.copyto(c.args[0], meas)
            np.copyto(c.args[2], ref_jet)
        np.copyto(c.args[1], self.state)
        c.trigger()
        u, res = c.res[0], c.res
        if res[4][0]:
            return self._nonfinite(int(res[4][0]), c.args[0], c.args[2], u)
        self.state[:] = res[1]
        n = res[2][0]
        self.last_clipped = n != 0
        self.saturations += int(n)
        self.updates += 1
        self._u_last[:] = u
        return u.copy()
