"""The NMPC baseline of the paper's Section 6, on the same (nominal or learned) model.

Given the measured plant state ``ξ``, solve

    min  Σ_{k<N} Σ_j w_j ‖x_{j,k} − x_{j,ref}(t_k)‖² + ‖u_k‖²_R  +  w_T ‖y_N − y_ref(t_N)‖²
    s.t. x_{k+1} = RK4(f_p, x_k, u_k),  x_0 = ξ,  u_lb ≤ u_k ≤ u_ub

by multiple shooting with IPOPT (by default the exact Hessian of an SX graph, which contains the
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

**Bounded build time** (``NMPCConfig.hessian``, ``jit``): the exact Hessian differentiates the RK4 steps twice
through the model (for an arm, ``M(q)⁻¹`` of the rigid-body dynamics and the learned network), and compiling
it to C grows with the expression: for a 6-joint arm gcc ran longer than ten minutes.  The cost is a sum of
squares, ``J = Σ ‖r_k‖²`` (an angle's periodic square is ``((P/π) sin(π e/P))²``), so a Gauss-Newton Hessian
``2 λ_f Σ J_{r_k}ᵀ J_{r_k}`` (first derivatives only, exact at a zero-residual optimum; the constraints' second
derivatives are left out) or IPOPT's limited-memory quasi-Newton Hessian need no second derivatives; then the
dynamics step and the cost are separate Functions, and only the step and its Jacobian (for the constraints)
are compiled, into one C library cached on disk by content (:func:`flatres.ccode.with_jacobian`).  With RK4
sub-steps (``NMPCConfig.substeps`` > 1, a stiff model) only one sub-step is compiled and the step calls it
``substeps`` times, so the C code does not grow with the sub-steps (a 7-joint arm's strong NMPC with 6
sub-steps: 5.1 million SX instructions inlined, interpreted at about 5 s per update).  With
``jit = "auto"`` the expressions the chosen Hessian needs are compiled when they hold at most ``jit_max_size``
SX instructions (with ``-O0`` above :data:`JIT_FULL_OPT_MAX`), otherwise interpreted.  The build time (the
solver's construction, including any C compilation) and the choices made are kept in :attr:`NMPC.build_info`.

**Solvers** (``NMPCConfig.solver``; the same NLP, the same warm start from the shifted plan and multipliers):
``"ipopt"`` (the default, as described above); ``"fatrop"``, Fatrop's interior point (Vanroye et al., IROS 2023),
which factorises the KKT system stage by stage with a Riccati recursion — the stages are detected from the order
of the decision vector ``x_0, u_0, …, x_N`` and of the equality constraints (``structure_detection = "auto"``),
and it needs the exact Hessian; ``"sqp-rti"``, the real-time iteration (Diehl, Bock, Schlöder 2005): CasADi's
``sqpmethod`` with one iteration and a full step, that is one QP (:data:`RTI_QPSOL`) per update linearised at
the shifted previous plan, with the exact Hessian (regularised) or the Gauss-Newton one.  The real-time
iteration stops after its step by design (status ``Maximum_Iterations_Exceeded``): that is its success; a QP
that fails (status :data:`RTI_QP_FAILED`) is a failed solve, as an IPOPT or Fatrop failure is.  On quad2d's
strong NMPC (circle, 500 updates, nominal model, compiled stage) the median update was 1.61 ms with IPOPT,
1.15 ms with Fatrop and 0.65 ms with the real-time iteration, at tracking errors of 3.55e-4, 3.55e-4 and
3.54e-4 m (``docs/control.md``, "Solvers").
"""

from __future__ import annotations

import hashlib
import os
import time

import casadi as ca
import numpy as np

from ..angles import periodic_square
from ..ccode import BuildError
from ..config import NMPCConfig
from ..errors import NonFiniteError, UsageError
from ..flatmap import FlatMap, checked_flat_map, compose, is_lower_triangular
from ..reference import Reference
from ..residual import LowerTriangularResidual
from ..system import PureFeedbackSystem

#: ``jit = "auto"``: the stage is compiled with ``-O{jit_opt_level}`` up to this many SX instructions and with
#: ``-O0`` above it (up to ``NMPCConfig.jit_max_size``).  Measured on the 2-core machine of the benchmarks, idle:
#: gcc compiles a stage Jacobian at about 3,000 SX instructions per second with -O1 and 13,000 with -O0 (a
#: 6-joint arm's: 286,000 instructions, 96 s and 21 s), and the -O0 code runs about 1.6 times slower.  The
#: default ``jit_max_size`` of 2 million bounds the -O0 build at about 2.5 minutes at that rate (the Panda's
#: true-model step and Jacobian, 1.19 million instructions: 43 s and 4.8 GB, cold, with updates 2.4 times
#: faster than interpreted).
JIT_FULL_OPT_MAX = 200_000

#: the strong NMPC's largest number of shooting steps (:func:`strong_config`): a step of the control period over
#: an arm's 0.5 s horizon
STRONG_MAX_STEPS = 50

#: the QP solver of ``NMPCConfig.solver = "sqp-rti"`` (one QP per control update).  Measured on quad2d's strong
#: NMPC (20 steps, 166 variables; circle, nominal model, interpreted, 300 updates, 2-core machine shared): qrqp
#: (sparse active set) 0.54 ms per update, tracking error 3.52e-4 m, as IPOPT's; osqp 0.61 ms but 1.41e-3 m (ADMM
#: to its default accuracy, four times IPOPT's error); daqp 2.8-5.4 ms (dense); hpipm refused: CasADi's interface
#: needs the constraint rows stage by stage (``x_1 − F_0``, then ``x_0 − ξ``, …) and, in that order, its QP failed
#: on the first update.
RTI_QPSOL = "qrqp"

#: the status recorded in :attr:`NMPC.statuses` when the real-time iteration's QP fails
RTI_QP_FAILED = "QP_Failed"

#: the options of each QP solver :data:`RTI_QPSOL` can name
RTI_QPSOL_OPTIONS: dict[str, dict] = {
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
    "osqp": {"osqp": {"verbose": False}},
    "daqp": {},
}

#: solvers built in this process, by architecture (the weights of a learned residual are parameters), with
#: their build information
_SOLVERS: dict[str, tuple[ca.Function, dict]] = {}


class NMPC:
    """Multiple-shooting NMPC for any system with a plant view (Section 6 baseline), solved by IPOPT, Fatrop or
    a real-time iteration (``NMPCConfig.solver``; the module docstring's "Solvers").  Every solve's status and
    iteration count are kept in :attr:`statuses` and :attr:`iterations`, failed solves counted in
    :attr:`failures`; :attr:`build_info` names the solver (and the real-time iteration's QP solver).

    ``flat_map``: the flat map of the references' model (``residual``, or the nominal one for a residual beyond
    Definition 1) when the caller has composed it already (the same objects), else it is composed here.  A solve
    before :meth:`reset`, or a measurement or reference window of the wrong size, is refused with
    :class:`~flatres.errors.UsageError`.
    """

    def __init__(self, system: PureFeedbackSystem, residual: LowerTriangularResidual | None, config: NMPCConfig,
                 jit: bool | None = None, on_nonfinite: str = "raise", flat_map: FlatMap | None = None):
        if jit is None and os.environ.get("FLATRES_NMPC_JIT", "1") == "0":
            jit = False  # FLATRES_NMPC_JIT=0 skips the C build of the stage Function (quick tests)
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
        ref_model = residual if is_lower_triangular(residual) else None
        self.flat_map = checked_flat_map(flat_map, system, ref_model, "NMPC") if flat_map is not None \
            else compose(system, ref_model)
        self._build()
        self.failures = 0
        self.statuses: list[str] = []
        self.iterations: list[int] = []
        self._w0 = None
        self._lam_x = None
        self._lam_g = None

    def _build(self) -> None:
        t_start = time.perf_counter()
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
        n_ref = n_tr + (nu if c.input_reference else 0)  # the tracked references, then u_ref
        rk = sym.sym("r", n_ref)

        def rk4(x):  # one RK4 sub-step with the input held
            k1 = f(x, uk, theta)
            k2 = f(x + h / 2 * k1, uk, theta)
            k3 = f(x + h / 2 * k2, uk, theta)
            k4 = f(x + h * k3, uk, theta)
            return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

        x1 = rk4(xk)  # one sub-step: what the Hessians without second derivatives compile (module docstring)
        xn = x1
        for _ in range(c.substeps - 1):
            xn = rk4(xn)
        obs = s.observe()
        W = np.asarray(c.state_weights, float) if c.state_weights is not None else \
            np.repeat(np.asarray(c.track, float), m)
        if W.size != n_tr:
            raise ValueError(f"NMPC: {W.size} state weights for {n_tr} tracked coordinates")
        Rv = np.asarray(c.input_weights, float) if c.input_weights is not None else np.full(nu, c.R)
        if Rv.size != nu:
            raise ValueError(f"NMPC: {Rv.size} input weights for {nu} plant inputs")
        periods = s.periods(s.state_names[:n_tr])
        e = obs(xk, uk)[:n_tr] - rk[:n_tr]
        du = uk - rk[n_tr:] if c.input_reference else uk  # relative to the flat feed-forward u_ref

        def sq(err, j):  # e² or, for an angle, its smooth periodic square
            return periodic_square(err, periods[j]) if periods[j] > 0 else err**2

        cost = sum(W[j] * sq(e[j], j) for j in range(n_tr) if W[j] != 0) + ca.dot(ca.DM(Rv) * du, du)
        eN = obs(xk, uk)[:m] - rk[:m]  # the flat output at the end of the horizon
        term_cost = sum(sq(eN[j], j) for j in range(m))

        def lsq(err, j):  # the least-squares residual whose square is sq(err, j)
            return (periods[j] / np.pi) * ca.sin(np.pi * err / periods[j]) if periods[j] > 0 else err

        # the same cost as residuals, ‖r‖² = cost, for the Gauss-Newton Hessian
        r_stage = ca.vertcat(*[np.sqrt(W[j]) * lsq(e[j], j) for j in range(n_tr) if W[j] != 0],
                             ca.DM(np.sqrt(Rv)) * du if np.any(Rv > 0) else sym(0, 1))
        r_term = ca.vertcat(*[np.sqrt(c.terminal) * lsq(eN[j], j) for j in range(m)]) if c.terminal > 0 \
            else sym(0, 1)
        stage = ca.Function("stage", [xk, uk, rk, theta], [xn, cost])
        term = ca.Function("term", [xk, uk, rk], [c.terminal * term_cost])
        # without second derivatives only the dynamics step is compiled, and with sub-steps only one of them: the
        # C code (and its build time) does not grow with the sub-steps, which are calls of the compiled sub-step
        per_substep = c.hessian != "exact" and c.substeps > 1
        sized = ca.Function("stage1", [xk, uk, rk, theta], [x1, cost]) if per_substep else stage
        jit_opts, jit_reason = self._jit_choice(sized, (xk, uk, rk, theta), x1 if per_substep else xn, cost,
                                                r_stage)
        if jit_opts and per_substep:
            jit_reason += f" (one RK4 sub-step of {c.substeps}, called {c.substeps} times per step)"
        solver_label = {"ipopt": "IPOPT", "fatrop": "Fatrop", "sqp-rti": f"SQP-RTI ({RTI_QPSOL} QP)"}[c.solver]
        self.backend = f"{solver_label}, multiple shooting, {c.hessian} Hessian, " + (
            f"stage Function compiled to C (jit, -O{self._jit_level})" if jit_opts else "interpreted")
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
        self.nx, self.nu, self.n_tr, self.n_ref = nx, nu, n_tr, n_ref
        self.stride = nx + nu
        self.theta_val = theta_val
        # the solver depends on the architecture, not on the weights (they are parameters): reuse it
        key_opts = {k: v for k, v in jit_opts.items() if k != "jit_options"}
        key_opts["jit_flags"] = jit_opts.get("jit_options", {}).get("flags")  # not the per-build folder
        key = hashlib.sha256((stage.serialize() + term.serialize() + c.model_dump_json()
                              + repr(key_opts) + (RTI_QPSOL if c.solver == "sqp-rti" else "")).encode()).hexdigest()
        if key in _SOLVERS:
            self.solver, info = _SOLVERS[key]
            self.build_info = {**info, "reused": True, "setup_time_s": time.perf_counter() - t_start}
            if getattr(self, "_jit_tmp", None):
                import shutil

                shutil.rmtree(self._jit_tmp, ignore_errors=True)
            return
        exact = c.hessian == "exact"
        log = None
        if exact and jit_opts:
            log = os.path.join(self._jit_tmp, "jitcache.log")
            os.environ["JITCACHE_LOG"] = log  # the wrapper records hits and misses there
            try:
                stage = ca.Function("stage", [xk, uk, rk, theta], [xn, cost], jit_opts)
            finally:
                os.environ.pop("JITCACHE_LOG", None)
        # without second derivatives the dynamics and the cost are separate Functions: only the dynamics (and
        # its Jacobian, for the constraints) is large, the cost residuals are cheap and need no compilation
        dyn = None
        if not exact:
            dyn = ca.Function("nmpc_dyn", [xk, uk, theta], [xn])
            if jit_opts and per_substep:  # one sub-step and its Jacobian compiled; the step composes its calls
                one, cached = _with_jacobian(ca.Function("nmpc_substep", [xk, uk, theta], [x1]),
                                             self._jit_level, theta.numel())
                xm, um, tm = ca.MX.sym("x", nx), ca.MX.sym("u", nu), ca.MX.sym("theta", theta.numel())
                xx = xm
                for _ in range(c.substeps):
                    xx = one(xx, um, tm)
                dyn = ca.Function("nmpc_dyn", [xm, um, tm], [xx])
                jit_reason += " (C library from the disk cache)" if cached else ""
            elif jit_opts:  # the step and its Jacobian as one C library, cached on disk by content
                dyn, cached = _with_jacobian(dyn, self._jit_level, theta.numel())
                jit_reason += " (C library from the disk cache)" if cached else ""
        res_fn = None if exact else ca.Function("stage_r", [xk, uk, rk], [r_stage])
        S = nx + nu
        w = ca.MX.sym("w", N * S + nx)
        XU = ca.reshape(w[: N * S], S, N)
        X = ca.horzcat(XU[:nx, :], w[N * S :])
        U = XU[nx:, :]
        x0 = ca.MX.sym("x0", nx)
        R = ca.MX.sym("ref", n_ref, N + 1)
        th = ca.MX.sym("theta", theta.numel())
        if exact:
            Xn, L = stage.map(N)(X[:, :N], U, R[:, :N], ca.repmat(th, 1, N))
            J = ca.sum2(L) + term(X[:, N], U[:, N - 1], R[:, N])
        else:
            Xn = dyn.map(N)(X[:, :N], U, ca.repmat(th, 1, N))
            term_r = ca.Function("term_r", [xk, uk, rk], [r_term])
            rv = ca.vertcat(ca.vec(res_fn.map(N)(X[:, :N], U, R[:, :N])), term_r(X[:, N], U[:, N - 1], R[:, N]))
            J = ca.sumsqr(rv)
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
                "linear_solver": "mumps",
                "hessian_approximation": "limited-memory" if c.hessian == "limited-memory" else "exact",
            },
        }
        if c.hessian == "gauss-newton":
            # Gauss-Newton: the Hessian of the Lagrangian is 2 λ_f J_rᵀ J_r of the stacked cost residuals
            Jr = ca.jacobian(rv, w)
            lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g.numel())
            opts["hess_lag"] = ca.Function("nlp_hess_l", [w, p, lam_f, lam_g],
                                           [ca.triu(2 * lam_f * ca.mtimes(Jr.T, Jr))],
                                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
        plugin = "ipopt"
        if c.solver != "ipopt":  # the same NLP, another solver (module docstring, "Solvers")
            gn = None
            if c.hessian == "gauss-newton":  # sqpmethod takes the whole symmetric matrix, not its upper triangle
                gn = ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [2 * lam_f * ca.mtimes(Jr.T, Jr)],
                                 ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
            plugin, opts = _other_solver_options(c, gn, expand=not jit_opts, n_g=g.numel())
        if log is not None:
            os.environ["JITCACHE_LOG"] = log
        try:
            self.solver = ca.nlpsol("nmpc", plugin, {"x": w, "f": J, "g": g, "p": p}, opts)
        finally:
            os.environ.pop("JITCACHE_LOG", None)
        cache = _read_cache_log(log)
        if log is not None:  # the shared objects are loaded; their build folder can go
            import shutil

            shutil.rmtree(self._jit_tmp, ignore_errors=True)

        info = {"solver": c.solver, "qpsol": RTI_QPSOL if c.solver == "sqp-rti" else None,
                "hessian": c.hessian, "horizon": c.horizon, "dt": c.dt, "substeps": c.substeps,
                "jit": bool(jit_opts), "jit_reason": jit_reason,
                "jit_opt_level": self._jit_level if jit_opts else None,
                "build_time_s": time.perf_counter() - t_start, "reused": False, "jit_cache": cache}
        if cache and cache["hits"] and not cache["misses"]:
            import sys

            print(f"flatres: nmpc: compiled stage from cache ({cache['hits']} objects, {info['build_time_s']:.1f} s "
                  "to set up)", file=sys.stderr)
        info["setup_time_s"] = info["build_time_s"]
        self.build_info = info
        _SOLVERS[key] = (self.solver, info)

    def _jit_choice(self, stage: ca.Function, args, xn, cost, r_stage) -> tuple[dict, str]:
        """The jit options of the stage Function and why (``NMPCConfig.jit``; the module docstring)."""
        c, sym = self.cfg, self.system.symbolic
        self._jit_level = None
        if self.jit is False:
            return {}, "jit turned off (FLATRES_NMPC_JIT=0 or jit=False)"
        mode = "on" if self.jit is True else c.jit
        if mode == "off":
            return {}, "jit = off"
        if sym is not ca.SX:
            return {}, "the model calls external Functions (MX graph): interpreted"
        if not _has_compiler():
            return {}, "no C compiler found: interpreted"
        size = self._compiled_size(stage, args, xn, cost, r_stage)
        from ..ccode import opt_level

        level = opt_level(c.jit_opt_level)
        if mode == "auto" and size > c.jit_max_size:
            return {}, (f"jit = auto: the expressions to compile hold {size} SX instructions, above jit_max_size = "
                        f"{c.jit_max_size}: interpreted")
        if mode == "auto" and size > JIT_FULL_OPT_MAX:
            level = 0
        self._jit_level = level
        import tempfile

        from ..ccode import cache_dir, compiler
        from .jitcache import compiler_command

        jit_dir = cache_dir() / "jit"
        jit_dir.mkdir(parents=True, exist_ok=True)
        # a fresh folder per build (concurrent processes never share a source file), the same source text in
        # every process (no random suffix), and a compiler wrapper that reuses the object of a source it has
        # compiled before (flatres.control.jitcache): a second process with this architecture compiles nothing
        self._jit_tmp = tempfile.mkdtemp(dir=jit_dir, prefix="build-")
        # CasADi leaves the build files (jit_cleanup and the shell compiler's cleanup off: derivative Functions
        # share one source name, and removing it twice warns); the folder is removed once the solver is built
        opts = {"jit": True, "compiler": "shell", "jit_cleanup": False, "jit_temp_suffix": False,
                "jit_options": {"flags": [f"-O{level}"], "verbose": os.environ.get("FLATRES_JIT_VERBOSE") == "1",
                                "directory": self._jit_tmp + os.sep, "compiler": compiler_command(compiler()),
                                "cleanup": False}}
        return opts, f"jit = {mode}: {size} SX instructions compiled with -O{level}"

    def _compiled_size(self, stage: ca.Function, args, xn, cost, r_stage) -> int:
        """SX instructions of what the chosen Hessian compiles: the stage, its Jacobian and, for the exact
        Hessian, the Hessian of a stage's Lagrangian ``ℓ + λᵀ x_{k+1}`` in ``(x_k, u_k)``."""
        xk, uk = args[0], args[1]
        z = ca.vertcat(xk, uk)
        size = stage.n_instructions()
        out = ca.vertcat(xn, r_stage if self.cfg.hessian == "gauss-newton" else cost)
        size += ca.Function("stage_jac", list(args), [ca.jacobian(out, z)]).n_instructions()
        if self.cfg.hessian == "exact":
            lam = ca.SX.sym("lam", xn.numel())
            H, _ = ca.hessian(cost + ca.dot(lam, xn), z)
            size += ca.Function("stage_hess", [*args, lam], [H]).n_instructions()
        return int(size)

    # ------------------------------------------------------------------ references
    def reference_track(self, reference: Reference, t: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        """References of the tracked sub-states, ``Φ̂_j(jet_ref(t))`` along the times ``t`` (ascending), shape
        ``(len(t), n_tracked m)``, angles unwrapped and on the branch of the plant state ``start``."""
        x, _ = self.flat_map.along(reference, np.asarray(t, float).ravel(), start=self._pf_start(start))
        return x[:, : self.n_tr]

    def reference_windows(self, reference: Reference, t: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        """The references over each horizon: ``t`` is ``(K, N+1)`` (row ``k``: ``t_k + j dt_NMPC``); returns
        ``(K, N+1, n_tracked m + n_u + n_x)``: the tracked sub-states ``Φ̂_j(jet_ref)``, then the flat feed-forward
        of the plant, its input ``u_ref`` and its state ``x_ref`` (the plant view of ``(Φ̂, Ψ̂)(jet_ref)``), used by
        the input cost relative to ``u_ref`` and the flat warm start.  Angles follow the unwrapped track at the
        window starts ``t[:, 0]`` (on the plant's branch of ``start``), so a window never jumps by a period."""
        t = np.asarray(t, float)
        s = self.system
        base = self.reference_track(reference, t[:, 0], start)
        x, u = self.flat_map.state_and_input(reference.jet(t.ravel(), s.r))
        xp, up = (np.asarray(a).T for a in s.pf_to_plant().map(x.shape[0])(x.T, u.T))
        K, N1 = t.shape
        W = np.concatenate([x[:, : self.n_tr], up, xp], axis=1).reshape(K, N1, -1)
        names = s.state_names[: self.n_tr] + [""] * up.shape[1] + s.plant_state_names
        periods = s.periods(names)
        for c in np.flatnonzero(periods > 0):
            P = periods[c]
            if c < self.n_tr:
                starts = base[:, c]  # unwrapped along the window starts, on the plant's branch
            else:
                starts = np.unwrap(W[:, 0, c], period=P)
                if start is not None:  # a plant-state angle: onto the measured branch
                    j = c - self.n_tr - up.shape[1]
                    starts = starts + P * np.round((np.asarray(start, float)[j] - starts[0]) / P)
            W[:, 0, c] = starts
            W[:, :, c] = np.unwrap(np.concatenate([starts[:, None], W[:, :, c]], axis=1), period=P, axis=1)[:, 1:]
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

    def reset(self, x0: np.ndarray, u0: np.ndarray, window: np.ndarray | None = None) -> None:
        """Initial guess: the state ``x0`` and input ``u0`` held over the horizon (``warm_start = "hold"``), or the
        flat feed-forward of the first reference ``window`` (``"flat"``: ``x_ref``, ``u_ref`` from
        :meth:`reference_windows`, starting at the measured ``x0``)."""
        N = self.cfg.horizon
        x0, u0 = np.asarray(x0, float).ravel(), np.asarray(u0, float).ravel()
        if x0.size != self.nx or u0.size != self.nu:
            raise UsageError(f"NMPC.reset: x0 has {x0.size} entries and u0 {u0.size}; expected the {self.nx} plant "
                             f"states ({', '.join(self.system.plant_state_names)}) and the {self.nu} plant inputs "
                             f"({', '.join(self.system.plant_input_names)})")
        if self.cfg.warm_start == "flat" and window is not None:
            nu, nx = self.nu, self.nx
            ur = window[:, self.n_tr : self.n_tr + nu]
            xr = window[:, self.n_tr + nu : self.n_tr + nu + nx].copy()
            xr[0] = x0
            lo, hi = self.system.plant_input_bounds
            ur = np.clip(ur, lo, hi)
            self._w0 = np.concatenate([np.concatenate([xr[k], ur[k]]) for k in range(N)] + [xr[N]])
        else:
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
    def _sizes(self, meas, ref_window) -> tuple[np.ndarray, np.ndarray]:
        """``meas`` and ``ref_window`` as float arrays of the solver's sizes, or a one-line refusal."""
        a = np.asarray(meas, float).ravel()
        names = self.system.plant_state_names
        if a.size != self.nx:
            raise UsageError(f"NMPC: meas has {a.size} entries, expected the {self.nx} plant states "
                             f"({', '.join(names)})")
        w = np.asarray(ref_window, float)
        N1 = self.cfg.horizon + 1
        if w.ndim != 2 or w.shape[0] != N1 or w.shape[1] < self.n_ref:
            raise UsageError(f"NMPC: ref_window has shape {w.shape}, expected (horizon + 1, at least {self.n_ref}) = "
                             f"({N1}, {self.n_ref}) or wider (the rows of reference_windows)")
        return a, w

    def __call__(self, meas: np.ndarray, ref_window: np.ndarray) -> np.ndarray:
        """Solve for the measured plant state and the tracked references at ``t_k … t_{k+N}``
        (``ref_window``: ``(N+1, n_tracked m)``); return the first input of the plan."""
        if self._w0 is None:
            raise UsageError("NMPC: call reset(x0, u0) before the first solve")
        if getattr(meas, "shape", None) != (self.nx,) or getattr(ref_window, "ndim", 0) != 2 \
                or ref_window.shape[0] != self.cfg.horizon + 1 or ref_window.shape[1] < self.n_ref:
            meas, ref_window = self._sizes(meas, ref_window)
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
        p = np.concatenate([meas, ref_window[:, : self.n_ref].ravel(), self.theta_val])
        rti = self.cfg.solver == "sqp-rti"
        try:
            sol = self.solver(x0=self._w0, p=p, lbx=self.lbw, ubx=self.ubw, lbg=0.0, ubg=0.0,
                              lam_x0=self._lam_x, lam_g0=self._lam_g)
        except RuntimeError as e:  # the real-time iteration's QP failed (the QP solver raises): a failed solve
            if not rti or "conic process failed" not in str(e):
                raise
            sol, st = None, {"return_status": RTI_QP_FAILED, "iter_count": 0, "success": False}
        else:
            st = self.solver.stats()
        status = st.get("return_status", "unknown")
        if not isinstance(status, str):  # Fatrop's is a number; its unified status says what it means
            status = str(st.get("unified_return_status", status))
        self.statuses.append(status)
        self.iterations.append(int(st.get("iter_count", -1)))
        w = np.asarray(sol["x"]).ravel() if sol is not None else np.full(self._w0.shape, np.nan)
        # the real-time iteration stops after its one step by design: that step (its QP solved) is its success
        done = bool(st.get("success", False)) or (rti and status == "Maximum_Iterations_Exceeded")
        ok = done and np.all(np.isfinite(w))
        S, nx = self.stride, self.nx
        if ok:
            u0 = w[nx : nx + self.nu].copy()
            lo, hi = self.lbw[nx : nx + self.nu], self.ubw[nx : nx + self.nu]
            self.last_clipped = bool(np.any(u0 <= lo + 1e-9) or np.any(u0 >= hi - 1e-9))  # a bound is active
            self.saturations += self.last_clipped
            # warm start: the plan shifted by one step, the last input and state repeated (or, with the flat
            # warm start, the feed-forward's at the new end of the horizon)
            self._w0 = np.concatenate([w[S:], w[-S:]])
            if self.cfg.warm_start == "flat" and ref_window.shape[1] >= self.n_tr + self.nu + nx:
                # layout [… x_N, u_N−1, x_N]: the last input and the terminal state from the feed-forward
                lo_u, hi_u = self.system.plant_input_bounds
                self._w0[-(self.nu + nx) : -nx] = np.clip(ref_window[-1, self.n_tr : self.n_tr + self.nu], lo_u, hi_u)
                self._w0[-nx:] = ref_window[-1, self.n_tr + self.nu : self.n_tr + self.nu + nx]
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


def _other_solver_options(c: NMPCConfig, gauss_newton: ca.Function | None, expand: bool,
                          n_g: int) -> tuple[str, dict]:
    """The ``nlpsol`` plugin and options of ``NMPCConfig.solver`` ``"fatrop"`` or ``"sqp-rti"`` for the NMPC's
    multiple-shooting NLP (the module docstring's "Solvers"); ``gauss_newton``: the Gauss-Newton Hessian of the
    Lagrangian, or ``None`` for the exact one; ``expand``: the NLP's MX graph is expanded to SX (not with compiled
    Functions in it); ``n_g``: the number of constraints (all equalities).

    * Fatrop (Vanroye et al., "FATROP: A fast constrained optimal control problem solver for robot trajectory
      optimization and control", IROS 2023): its stage structure is detected from the decision vector's order
      ``x_0, u_0, x_1, …, x_N`` and the constraints' ``x_0 − ξ``, ``x_{k+1} − F(x_k, u_k)``; warm-started from
      the shifted plan with the same small barrier parameter and bound push as IPOPT.
    * The real-time iteration (Diehl, Bock, Schlöder, "A real-time iteration scheme for nonlinear optimization in
      optimal feedback control", SIAM J. Control Optim. 43(5), 2005): ``sqpmethod`` with one iteration and a full
      step (no line search), the QP solver :data:`RTI_QPSOL`, the exact Hessian regularised to be positive
      definite or the Gauss-Newton one."""
    common = {"print_time": False, "expand": expand}
    if c.solver == "fatrop":  # the exact Hessian only (NMPCConfig refuses the others)
        return "fatrop", {**common, "structure_detection": "auto", "equality": [True] * n_g, "fatrop": {
            "print_level": 0, "max_iter": c.max_iter, "tol": c.tol, "mu_init": c.mu_init,
            "bound_push": 1e-9, "bound_frac": 1e-9}}
    if c.solver == "sqp-rti":
        if gauss_newton is not None:
            common["hess_lag"] = gauss_newton
        return "sqpmethod", {**common, "qpsol": RTI_QPSOL, "qpsol_options": dict(RTI_QPSOL_OPTIONS[RTI_QPSOL]),
                             "max_iter": 1, "max_iter_ls": 0, "print_header": False, "print_iteration": False,
                             "print_status": False, "error_on_fail": False, "hessian_approximation": "exact",
                             **({"convexify_strategy": "regularize"} if c.hessian == "exact" else {})}
    raise ValueError(f"NMPC solver {c.solver!r}; expected 'ipopt', 'fatrop' or 'sqp-rti'")


def _with_jacobian(f: ca.Function, level: int, n_theta: int = 0) -> tuple[ca.Function, bool]:
    """:func:`flatres.ccode.with_jacobian` of a step ``(x, u, Θ) ↦ x⁺`` under the cache's ``nmpc`` folder; a failed
    build names the NMPC.  The model's weights ``Θ`` (``n_theta > 0``) are NLP parameters, never differentiated by
    the solver: their Jacobian block is left out of the C (it was most of it: for quad3d's learned step the
    derivatives in 4.6 thousand weights, computed at every Jacobian evaluation and never used)."""
    from ..ccode import with_jacobian

    try:
        return with_jacobian(f, level, "nmpc", parameters=(2,) if n_theta else ())
    except BuildError as e:
        raise RuntimeError(f"NMPC: {e}") from None


def _read_cache_log(path: str | None) -> dict | None:
    """Hits and misses the jit object cache recorded during a build (``None`` without a jit build)."""
    if path is None or not os.path.isfile(path):
        return None
    lines = open(path, encoding="utf-8").read().split()
    return {"hits": lines[0::3].count("hit"), "misses": lines[0::3].count("miss")}


def _has_compiler() -> bool:
    from ..ccode import compiler

    return compiler() is not None



def strong_config(system: PureFeedbackSystem, closed_loop, references, residual=None) -> NMPCConfig:
    """The strong NMPC baseline's settings, derived from quantities that mean something (in time units):

    * **horizon** ``T_h = clip(2 τ, 0.5 s, 2 s)``, ``τ`` the time constant of the slowest pole of the flatness
      controller's closed loop (Section 6.2) — the time scale the tracking task is asked to settle on; a step
      ``min(T_h / 20, τ_fast)`` rounded up to the control period, ``τ_fast`` the time constant of that loop's
      fastest pole (a step longer than the loop's fastest mode holds each planned input over a time in which the
      plant, under that loop, would have moved on: on an arm, whose poles are a few milliseconds, a 30 ms step
      tracked about 4 times worse than one of the control period), and at most :data:`STRONG_MAX_STEPS` steps;
      RK4 sub-steps from the model's local stiffness along the references' feed-forward
      (:func:`flatres.integration.auto_substeps`), raised per model by :func:`with_model_substeps` when a
      learned model is stiffer;
    * **tracking** of the flat output and, when the plant measures it, the next sub-state (``x_1``, ``x_2``), each
      coordinate weighted by ``1 / s_c²`` with ``s_c`` its scale along the references (half its range, at least
      1 % of its size), and ten times the flat output's weight at the end of the horizon;
    * **input cost** relative to the flat feed-forward, ``‖u − Ψ̂(jet_ref)‖²_R`` with ``R_j = 10⁻² / h_j²``, ``h_j``
      half the range of input ``j`` (its bounds, or its feed-forward range when unbounded) — so the cost no longer
      pulls the plan off the input the reference needs (the paper's ``‖u‖²`` pulls a quadrotor below hover);
    * **warm start** from the flat feed-forward trajectory ``x_ref = Φ̂(jet_ref)``.

    ``residual``: the model whose stiffness sets the sub-steps (default: nominal).  The solver options
    (Hessian, jit) are the configuration's ``closed_loop.nmpc`` ones.
    """
    from ..control.linear import ChainDesign

    cl = closed_loop
    m, r = system.m, system.r
    if any(g is not None for g in (cl.gains, cl.continuous_poles, cl.controller_poles)):
        d = ChainDesign.build(m, r, cl.dt, gains=cl.gains, continuous_poles=cl.continuous_poles,
                              discrete_poles=cl.controller_poles)
    else:  # no hand-placed poles: the time scales of the LQG design (flatres.control.design)
        from .design import lqg_design

        d = lqg_design(system, cl, residual if is_lower_triangular(residual) else None, references)
    z = np.linalg.eigvals(d.A - d.B @ d.K).astype(complex)
    rate = -(np.log(np.where(np.abs(z) > 0, z, 1e-300)) / cl.dt).real
    tau = 1.0 / max(float(rate.min()), 1e-6)
    tau_fast = 1.0 / max(float(rate.max()), 1e-6)
    T_h = float(np.clip(2 * tau, 0.5, 2.0))
    dt_n = float(np.ceil(min(T_h / 20, tau_fast) / cl.dt - 1e-9) * cl.dt)
    if T_h / dt_n > STRONG_MAX_STEPS + 1e-9:  # the step resolves the fastest pole only up to the step budget
        dt_n = float(np.ceil(T_h / STRONG_MAX_STEPS / cl.dt - 1e-9) * cl.dt)
    N = max(5, int(round(T_h / dt_n)))
    q = min(system.observable_depth, r, 2)
    fm = compose(system, residual if is_lower_triangular(residual) else None)
    X, U, XP, UP = [], [], [], []
    for ref in references:
        t = np.linspace(0.0, ref.duration, 201)
        x, u = fm.along(ref, t)
        xp, up = (np.asarray(a).T for a in system.pf_to_plant().map(t.size)(x.T, u.T))
        X.append(x)
        U.append(u)
        XP.append(xp)
        UP.append(up)
    X, XP, UP = np.vstack(X), np.vstack(XP), np.vstack(UP)
    tracked = X[:, : q * m]
    span = 0.5 * (tracked.max(0) - tracked.min(0))
    periods = system.periods(system.state_names[: q * m])
    span = np.where(periods > 0, np.minimum(span, periods / 2), span)
    scale = np.maximum(span, 0.01 * (1 + np.abs(tracked).max(0)))
    w_state = 1.0 / scale**2
    lo, hi = system.plant_input_bounds
    half = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (hi - lo),
                    np.maximum(0.5 * (UP.max(0) - UP.min(0)), 0.01 * (1 + np.abs(UP).max(0))))
    w_input = 1e-2 / np.maximum(half, 1e-9) ** 2
    substeps = _substeps_along(system, residual, XP, UP, dt_n)
    base = cl.nmpc
    return base.model_copy(update={
        "horizon": N, "dt": dt_n, "substeps": int(substeps), "track": [1.0] * q, "state_weights": w_state.tolist(),
        "input_weights": w_input.tolist(), "R": 0.0, "terminal": float(10 * np.mean(w_state[:m])),
        "input_reference": True, "warm_start": "flat", "state_bounds": {}})


def _feed_forward(system: PureFeedbackSystem, references, residual=None, n: int = 201, flat_map=None):
    """The plant states and inputs of the flat feed-forward ``(Φ̂, Ψ̂)(jet_ref(t))`` (Definition 1) of the model
    (``residual``, or nominal when it is ``None`` or not lower-triangular) on ``n`` instants of each reference;
    ``flat_map``: that model's flat map, already composed."""
    model = residual if is_lower_triangular(residual) else None
    fm = checked_flat_map(flat_map, system, model, "NMPC sub-steps") if flat_map is not None \
        else compose(system, model)
    XP, UP = [], []
    for ref in references:
        t = np.linspace(0.0, ref.duration, n)
        x, u = fm.along(ref, t)
        xp, up = (np.asarray(a).T for a in system.pf_to_plant().map(t.size)(x.T, u.T))
        XP.append(xp)
        UP.append(up)
    return np.vstack(XP), np.vstack(UP)


def _substeps_along(system: PureFeedbackSystem, residual, XP: np.ndarray, UP: np.ndarray, dt: float) -> int:
    """RK4 sub-steps per NMPC step ``dt`` for the model ``f̄ + Δ̂`` from its local stiffness at the plant states
    ``XP`` and inputs ``UP`` (:func:`flatres.integration.auto_substeps`)."""
    from ..integration import auto_substeps, local_stiffness

    f = system.plant_dynamics(residual)
    return int(auto_substeps(local_stiffness(f, XP, UP).rho, dt))


def with_model_substeps(system: PureFeedbackSystem, cfg: NMPCConfig, references, residual,
                        flat_map=None) -> NMPCConfig:
    """``cfg`` with its RK4 sub-steps raised, where needed, to what the model the NMPC predicts with
    (``f̄ + Δ̂`` of ``residual``) needs along the references' feed-forward.

    :func:`strong_config` is derived once per experiment from the nominal model; a learned residual can be
    stiffer than the nominal dynamics (an arm's learned Coulomb friction ``F_c tanh(q̇/ε)``), and its prediction
    over the strong NMPC's longer steps is then inaccurate enough that IPOPT runs out of iterations.  Only the
    sub-steps change (the problem's horizon, weights and time grid stay those of the experiment).  ``flat_map``:
    the flat map of ``residual`` (or of the nominal model for a residual beyond Definition 1), already composed."""
    XP, UP = _feed_forward(system, references, residual, flat_map=flat_map)
    S = max(int(cfg.substeps), _substeps_along(system, residual, XP, UP, cfg.dt))
    return cfg if S == cfg.substeps else cfg.model_copy(update={"substeps": S})
