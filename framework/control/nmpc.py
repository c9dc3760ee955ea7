"""The NMPC baseline of the paper's Section 6, on the same (nominal or learned) model.

Given the measured plant state ``ξ``, solve

    min  Σ_{k<N} Σ_j w_j ‖x_{j,k} − x_{j,ref}(t_k)‖² + ‖u_k‖²_R  +  w_T ‖y_N − y_ref(t_N)‖²
    s.t. x_{k+1} = RK4(f_p, x_k, u_k),  x_0 = ξ,  u_lb ≤ u_k ≤ u_ub

by multiple shooting with IPOPT (exact Hessian of an SX graph, which contains the
residual's exact CasADi twin), warm-started from the previous solution shifted
by one step.  ``f_p`` is the plant's vector field with the model's residual
(``PureFeedbackSystem.plant_dynamics``); the tracked sub-states ``x_j`` are read
off the plant through its view, their references are ``Φ̂_j(jet_ref)`` of the
same model's flat map.  Every solve's status is recorded; on a failed solve the
previous plan is shifted and applied, and the failure is counted.

Angle coordinates (``PureFeedbackSystem.periodic``) among the tracked sub-states enter the cost
through the smooth periodic square ``(P²/2π²)(1 − cos(2π e/P))`` instead of ``e²``, and their
references are unwrapped along time onto the plant's branch, so that neither a ``2π`` step of
``atan2`` nor a wound-up heading costs anything.  A non-finite measurement raises
:class:`~flatres.errors.NonFiniteError` (``on_nonfinite="raise"``) or applies the previous plan
shifted by one step and counts the event (``"hold"``).
"""

from __future__ import annotations

import hashlib
import os

import casadi as ca
import numpy as np

from ..angles import periodic_square
from ..config import NMPCConfig
from ..errors import NonFiniteError
from ..flatmap import compose, is_lower_triangular
from ..reference import Reference
from ..residual import LowerTriangularResidual
from ..system import PureFeedbackSystem

#: solvers built in this process, by architecture (the weights of a learned residual are parameters)
_SOLVERS: dict[str, ca.Function] = {}


class NMPC:
    """Multiple-shooting NMPC with IPOPT for any system with a plant view (Section 6 baseline)."""

    def __init__(self, system: PureFeedbackSystem, residual: LowerTriangularResidual | None, config: NMPCConfig,
                 jit: bool | None = None, on_nonfinite: str = "raise"):
        if jit is None:  # FLATRES_NMPC_JIT=0 skips the C build of the stage Function (quick tests)
            jit = os.environ.get("FLATRES_NMPC_JIT", "1") != "0"
        if on_nonfinite not in ("raise", "hold"):
            raise ValueError(f"unknown non-finite policy {on_nonfinite!r}; expected 'raise' or 'hold'")
        self.system, self.residual, self.cfg, self.jit = system, residual, config, jit
        self.on_nonfinite = on_nonfinite
        self.nonfinite_events = 0
        self.last_clipped = False
        n_track = len(config.track)
        if not 1 <= n_track <= min(system.observable_depth, system.r):
            raise ValueError(f"NMPC tracks {n_track} sub-states; the plant of {system.name} exposes "
                             f"x_1 … x_{min(system.observable_depth, system.r)}")
        # the references come from the flat map of the same model, or, for a model beyond Definition 1 (a
        # structure-agnostic residual, a true residual that reads later sub-states), of the nominal one
        self.flat_map = compose(system, residual if is_lower_triangular(residual) else None)
        self._build()
        self.failures = 0
        self.statuses: list[str] = []
        self.iterations: list[int] = []
        self._w0 = None
        self._lam_x = None
        self._lam_g = None

    def _build(self) -> None:
        s, c = self.system, self.cfg
        m, N = s.m, c.horizon
        sym = s.symbolic
        res = self.residual
        theta_val = np.zeros(0)
        theta = sym.sym("theta", 0)
        if res is not None and hasattr(res, "parametric"):
            theta_val = res.parameter_vector()
            theta = sym.sym("theta", theta_val.size)
            res = res.parametric(theta)
        f = s.plant_dynamics(res, extra_inputs=[theta])
        nx = f.size1_in(0)
        nu = f.size1_in(1)
        h = c.dt / c.substeps
        xk, uk = sym.sym("x", nx), sym.sym("u", nu)
        n_tr = len(c.track) * m
        rk = sym.sym("r", n_tr)
        xn = xk
        for _ in range(c.substeps):  # RK4 sub-steps with the input held
            k1 = f(xn, uk, theta)
            k2 = f(xn + h / 2 * k1, uk, theta)
            k3 = f(xn + h / 2 * k2, uk, theta)
            k4 = f(xn + h * k3, uk, theta)
            xn = xn + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        obs = s.observe()
        W = np.repeat(np.asarray(c.track, float), m)
        periods = s.periods(s.state_names[:n_tr])
        e = obs(xk, uk)[:n_tr] - rk

        def sq(err, j):  # e² or, for an angle, its smooth periodic square
            return periodic_square(err, periods[j]) if periods[j] > 0 else err**2

        cost = sum(W[j] * sq(e[j], j) for j in range(n_tr) if W[j] != 0) + c.R * ca.dot(uk, uk)
        eN = obs(xk, uk)[:m] - rk[:m]
        term_cost = sum(sq(eN[j], j) for j in range(m))
        jit_opts = {}
        if sym is ca.SX and self.jit and _has_compiler():
            from .fast import cache_dir

            jit_dir = cache_dir() / "jit"
            jit_dir.mkdir(parents=True, exist_ok=True)
            # temporary C sources and objects go to the cache folder and are removed once loaded
            jit_opts = {"jit": True, "compiler": "shell", "jit_cleanup": True, "jit_name": "nmpc_stage",
                        "jit_options": {"flags": ["-O1"], "verbose": False, "directory": str(jit_dir) + os.sep}}
        self.backend = "IPOPT, multiple shooting, exact Hessian, " + (
            "stage Function compiled to C (jit)" if jit_opts else "interpreted")
        stage = ca.Function("stage", [xk, uk, rk, theta], [xn, cost])
        term = ca.Function("term", [xk, uk, rk], [c.terminal * term_cost])
        lo, hi = s.plant_input_bounds
        xlo, xhi = np.full(nx, -np.inf), np.full(nx, np.inf)
        names = s.plant_state_names
        for name, (a, b) in c.state_bounds.items():
            if name not in names:
                raise ValueError(f"NMPC state bound on {name!r}: plant states of {s.name} are {names}")
            if a > b:
                raise ValueError(f"NMPC state bound on {name!r}: lower {a} above upper {b}")
            xlo[names.index(name)], xhi[names.index(name)] = a, b
        self.lbw = np.concatenate([np.tile(np.r_[xlo, lo], N), xlo])
        self.ubw = np.concatenate([np.tile(np.r_[xhi, hi], N), xhi])
        self.ng = (N + 1) * nx
        self.nx, self.nu, self.n_tr = nx, nu, n_tr
        self.stride = nx + nu
        self.theta_val = theta_val
        # the solver depends on the architecture, not on the weights (they are parameters): reuse it
        key = hashlib.sha256((stage.serialize() + term.serialize() + c.model_dump_json()
                              + repr(jit_opts)).encode()).hexdigest()
        if key in _SOLVERS:
            self.solver = _SOLVERS[key]
            return
        if jit_opts:
            stage = ca.Function("stage", [xk, uk, rk, theta], [xn, cost], jit_opts)
        S = nx + nu
        w = ca.MX.sym("w", N * S + nx)
        XU = ca.reshape(w[: N * S], S, N)
        X = ca.horzcat(XU[:nx, :], w[N * S :])
        U = XU[nx:, :]
        x0 = ca.MX.sym("x0", nx)
        R = ca.MX.sym("ref", n_tr, N + 1)
        th = ca.MX.sym("theta", theta.numel())
        Xn, L = stage.map(N)(X[:, :N], U, R[:, :N], ca.repmat(th, 1, N))
        J = ca.sum2(L) + term(X[:, N], U[:, N - 1], R[:, N])
        g = ca.vertcat(X[:, 0] - x0, ca.vec(X[:, 1:] - Xn))
        p = ca.vertcat(x0, ca.vec(R), th)
        opts = {
            "print_time": False,
            "ipopt": {
                "print_level": 0, "sb": "yes", "max_iter": c.max_iter, "tol": c.tol,
                # warm start from the shifted plan: a small initial barrier parameter and bound push keep
                # IPOPT near the previous solution (3 iterations per solve instead of 17 on quad2d)
                "warm_start_init_point": "yes", "warm_start_bound_push": 1e-9, "warm_start_mult_bound_push": 1e-9,
                "bound_push": 1e-9, "bound_frac": 1e-9, "mu_init": c.mu_init,
                "linear_solver": "mumps", "hessian_approximation": "exact",
            },
        }
        self.solver = ca.nlpsol("nmpc", "ipopt", {"x": w, "f": J, "g": g, "p": p}, opts)
        _SOLVERS[key] = self.solver

    # ------------------------------------------------------------------ references
    def reference_track(self, reference: Reference, t: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        """References of the tracked sub-states, ``Φ̂_j(jet_ref(t))`` along the times ``t`` (ascending), shape
        ``(len(t), n_tracked m)``, angles unwrapped and on the branch of the plant state ``start``."""
        x, _ = self.flat_map.along(reference, np.asarray(t, float).ravel(), start=self._pf_start(start))
        return x[:, : self.n_tr]

    def reference_windows(self, reference: Reference, t: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        """The tracked references over each horizon: ``t`` is ``(K, N+1)`` (row ``k``: ``t_k + j dt_NMPC``);
        returns ``(K, N+1, n_tracked m)``.  Angles follow the unwrapped track at the window starts ``t[:, 0]``
        (on the plant's branch of ``start``), so a window never jumps by a period."""
        t = np.asarray(t, float)
        base = self.reference_track(reference, t[:, 0], start)
        x, _ = self.flat_map.state_and_input(reference.jet(t.ravel(), self.system.r))
        W = x[:, : self.n_tr].reshape(t.shape[0], t.shape[1], -1)
        periods = self.system.periods(self.system.state_names[: self.n_tr])
        for c in np.flatnonzero(periods > 0):
            P = periods[c]
            W[:, 0, c] = base[:, c]
            W[:, 1:, c] = np.unwrap(np.concatenate([base[:, c : c + 1], W[:, 1:, c]], axis=1), period=P, axis=1)[:, 1:]
        return W

    def _pf_start(self, start: np.ndarray | None) -> np.ndarray | None:
        """A plant state as a pure-feedback state (extension coordinates 0) for choosing angle branches."""
        if start is None:
            return None
        s = self.system
        xp = np.asarray(start, float).ravel()
        if s.plant is None:
            return xp
        x = np.zeros(s.n)
        x[list(s.plant.state_index)] = xp
        return x

    def reset(self, x0: np.ndarray, u0: np.ndarray) -> None:
        """Initial guess: the state ``x0`` and input ``u0`` held over the horizon."""
        N = self.cfg.horizon
        self._w0 = np.concatenate([np.concatenate([x0, u0]) for _ in range(N)] + [x0])
        self._lam_x = np.zeros_like(self._w0)
        self._lam_g = np.zeros(self.ng)
        self.failures = 0
        self.saturations = 0
        self.nonfinite_events = 0
        self.last_clipped = False
        self.statuses = []
        self.iterations = []

    # ------------------------------------------------------------------ run time
    def __call__(self, meas: np.ndarray, ref_window: np.ndarray) -> np.ndarray:
        """Solve for the measured plant state and the tracked references at ``t_k … t_{k+N}``
        (``ref_window``: ``(N+1, n_tracked m)``); return the first input of the plan."""
        if self._w0 is None:
            raise RuntimeError("call reset(x0, u0) before the first solve")
        if not (np.all(np.isfinite(meas)) and np.all(np.isfinite(ref_window))):
            names = self.system.plant_state_names
            bad = ", ".join(f"{names[j]} = {meas[j]}" for j in np.flatnonzero(~np.isfinite(meas))) or "the reference"
            if self.on_nonfinite == "raise":
                raise NonFiniteError(f"NMPC: non-finite measurement {bad} (on_nonfinite='hold' applies the previous "
                                     "plan)")
            self.nonfinite_events += 1
            self.last_clipped = False
            S, nx = self.stride, self.nx
            prev = self._w0
            self._w0 = np.concatenate([prev[S:], prev[-S:]])
            return np.clip(prev[nx : nx + self.nu].copy(), *self.system.plant_input_bounds)
        p = np.concatenate([meas, ref_window.ravel(), self.theta_val])
        sol = self.solver(x0=self._w0, p=p, lbx=self.lbw, ubx=self.ubw, lbg=0.0, ubg=0.0,
                          lam_x0=self._lam_x, lam_g0=self._lam_g)
        st = self.solver.stats()
        status = st.get("return_status", "unknown")
        self.statuses.append(status)
        self.iterations.append(int(st.get("iter_count", -1)))
        w = np.asarray(sol["x"]).ravel()
        ok = bool(st.get("success", False)) and np.all(np.isfinite(w))
        S, nx = self.stride, self.nx
        if ok:
            u0 = w[nx : nx + self.nu].copy()
            lo, hi = self.lbw[nx : nx + self.nu], self.ubw[nx : nx + self.nu]
            self.last_clipped = bool(np.any(u0 <= lo + 1e-9) or np.any(u0 >= hi - 1e-9))  # a bound is active
            self.saturations += self.last_clipped
            # warm start: the plan shifted by one step, the last input and state repeated
            self._w0 = np.concatenate([w[S:], w[-S:]])
            lx = np.asarray(sol["lam_x"]).ravel()
            self._lam_x = np.concatenate([lx[S:], lx[-S:]])
            lg = np.asarray(sol["lam_g"]).ravel()
            self._lam_g = np.concatenate([lg[nx:], lg[-nx:]])
            return u0
        # failed solve: apply the previous plan shifted by one step
        self.failures += 1
        self.last_clipped = False
        prev = self._w0
        u0 = prev[nx : nx + self.nu].copy()
        self._w0 = np.concatenate([prev[S:], prev[-S:]])
        return np.clip(u0, *self.system.plant_input_bounds)


def _has_compiler() -> bool:
    from .fast import _compiler

    return _compiler() is not None

