"""Stiffness-aware RK4: how many sub-steps a fixed-step simulation of the true plant needs.

The true plant ``ẋ_p = f_p(x_p, u_p)`` (eq. ``joint-dynamics-perturbed``: ``f̄ + Δ`` seen through the
plant view) is simulated with the classical RK4 step of :mod:`flatres.simulate` at the step of the
protocol (data sampling, open loop, closed loop).  One RK4 step of size ``h`` multiplies a mode
``e^{λt}`` of the local linearisation ``A = ∂f_p/∂x_p`` by the stability polynomial

    R(z) = 1 + z + z²/2 + z³/6 + z⁴/24,     z = h λ,

so a decaying mode (``Re λ < 0``) is *amplified* when ``|R(hλ)| > 1``: on the negative real axis
that happens for ``h |λ| > 2.785``.  A smooth Coulomb law ``F_c tanh(q̇/ε)`` acting on a light link
gives ``λ ≈ −F_c/(ε M_jj)`` near a velocity reversal, hundreds per second on a 0.5 kg link, and RK4 at
10 ms then produces an open loop that even the exact model cannot follow (the integrator, not the
model, is wrong).

The rule (:func:`choose_substeps`):

* the eigenvalues of ``A`` are computed on sample points of where the simulation goes (the data box
  for the data, ``(Φ̂, Ψ̂)(jet_ref(t))`` of the true model for the open and closed loops);
  ``ρ = max |λ|`` over them (exact CasADi Jacobians, or central differences for a plant without
  derivatives, as a Pinocchio Callback);
* ``substeps = "auto"``: ``S = ⌈h ρ / c⌉`` sub-steps of ``h/S`` per protocol step, with the accuracy
  target ``c = ACCURACY`` (``h ρ / S ≤ 1``: inside RK4's stability region by a factor 2.8, and the
  stiffest mode's one-step error ``|R(z) − e^z| ≤ 1e-2``); a non-stiff plant gets ``S = 1``, which is the
  plain RK4 step, so its results do not change;
* a fixed ``substeps`` is checked: a decaying mode that RK4 amplifies at that step is refused
  (:class:`~flatres.errors.AdmissionError`, naming the eigenvalue, the sample where it occurs, the
  largest stable step and the sub-steps ``"auto"`` would choose); a stable but inaccurate step
  (``h ρ / S > c``) is only warned about.

CasADi's adaptive integrators (``cvodes``) were not used: the arm's true plant is a numeric Pinocchio
Callback without derivatives, which their Newton iterations need, and a fixed number of RK4 sub-steps
keeps the cost of a rollout known in advance and the batched ``Function.map`` rollouts intact.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .errors import AdmissionError, UsageError

#: accuracy target ``c`` of the automatic choice: ``h ρ / S ≤ c``
ACCURACY = 1.0
#: ``|R(z)| = 1`` on the negative real axis: RK4 is stable for ``h |λ| ≤ 2.785…`` there
RK4_REAL_BOUND = 2.785293563405282
#: most sub-steps the automatic choice takes before refusing (the plant would be too stiff for RK4)
MAX_SUBSTEPS = 1000


def rk4_amplification(z: np.ndarray) -> np.ndarray:
    """``|R(z)|`` of the classical RK4 step, ``R(z) = 1 + z + z²/2 + z³/6 + z⁴/24`` (module docstring)."""
    z = np.asarray(z, complex)
    return np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)


def rk4_stable_step(lam: complex) -> float:
    """The largest step ``h`` with ``|R(h λ)| ≤ 1`` for a decaying mode ``λ`` (``Re λ < 0``); ``inf`` for a mode
    that does not decay (its growth is the plant's own, not the integrator's)."""
    lam = complex(lam)
    if lam.real >= 0 or lam == 0:
        return math.inf
    # along the ray z = s λ/|λ| the region {|R| ≤ 1} is an interval [0, s*] (RK4's region is star-shaped
    # with respect to 0 for Re z < 0); find s* by bisection
    d = lam / abs(lam)
    lo, hi = 0.0, 3.0
    if rk4_amplification(hi * d) <= 1:
        return hi / abs(lam)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if rk4_amplification(mid * d) <= 1:
            lo = mid
        else:
            hi = mid
    return lo / abs(lam)


def plant_jacobians(f: ca.Function, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``∂f/∂x`` of the plant ``f(x, u)`` at each row of ``X`` (with the input of the same row of ``U``), shape
    ``(N, n_x, n_x)``: CasADi's exact Jacobian when ``f`` has derivatives, else central differences (a numeric
    Callback, as the arm's Pinocchio plant)."""
    X = np.atleast_2d(np.asarray(X, float))
    U = np.atleast_2d(np.asarray(U, float))
    N, n = X.shape
    try:
        x = ca.MX.sym("x", n)
        u = ca.MX.sym("u", U.shape[1])
        J = ca.Function("A", [x, u], [ca.jacobian(f(x, u), x)])
        out = np.asarray(J.map(N)(X.T, U.T))
        return out.reshape(n, N, n).transpose(1, 0, 2)  # map stacks the N Jacobians side by side
    except RuntimeError:
        pass  # no derivatives: differences below
    fN = f.map(N)
    A = np.empty((N, n, n))
    for j in range(n):
        step = 1e-6 * (1.0 + np.abs(X[:, j]))
        Xp, Xm = X.copy(), X.copy()
        Xp[:, j] += step
        Xm[:, j] -= step
        A[:, :, j] = ((np.asarray(fN(Xp.T, U.T)) - np.asarray(fN(Xm.T, U.T))) / (2 * step)).T
    return A


@dataclass(frozen=True)
class Stiffness:
    """The local eigenvalues of ``∂f_p/∂x_p`` on sample points: ``rho = max |λ|``, the eigenvalue ``lam`` where
    it occurs and the sample's index ``where``; ``growth`` the largest ``Re λ`` (the plant's own instability,
    0 or less for an open-loop stable plant); ``h_stable`` the largest RK4 step that amplifies no decaying
    mode at any sample, and ``worst_stable`` the eigenvalue that sets it."""

    rho: float
    lam: complex
    where: int
    growth: float
    h_stable: float
    worst_stable: complex
    worst_stable_where: int
    n_points: int
    #: the state entry with the largest component in the eigenvector of ``lam`` (what the mode moves)
    mode: int = -1


def local_stiffness(f: ca.Function, X: np.ndarray, U: np.ndarray) -> Stiffness:
    """Eigenvalues of the plant's linearisation at the sample points ``(X, U)`` (module docstring)."""
    A = plant_jacobians(f, X, U)
    if not np.all(np.isfinite(A)):
        k = int(np.flatnonzero(~np.isfinite(A).all(axis=(1, 2)))[0])
        raise FloatingPointError(f"the plant's Jacobian is not finite at sample {k} (x = {np.asarray(X)[k]})")
    lam = np.linalg.eigvals(A)
    mag = np.abs(lam)
    k, j = np.unravel_index(int(np.argmax(mag)), mag.shape)
    h_best, h_where, h_lam = math.inf, -1, 0j
    # only decaying modes that are fast enough to matter for the steps in use are bisected
    cand = np.argwhere((lam.real < 0) & (mag > 1e-9))
    if cand.size:
        order = np.argsort(-mag[cand[:, 0], cand[:, 1]])[:256]
        for a, b in cand[order]:
            h = rk4_stable_step(lam[a, b])
            if h < h_best:
                h_best, h_where, h_lam = h, int(a), complex(lam[a, b])
    w, V = np.linalg.eig(A[k])
    mode = int(np.argmax(np.abs(V[:, int(np.argmin(np.abs(w - lam[k, j])))])))
    return Stiffness(rho=float(mag[k, j]), lam=complex(lam[k, j]), where=int(k), growth=float(lam.real.max()),
                     h_stable=h_best, worst_stable=h_lam, worst_stable_where=h_where, n_points=int(A.shape[0]),
                     mode=mode)


def auto_substeps(rho: float, dt: float, accuracy: float = ACCURACY) -> int:
    """``S = max(1, ⌈dt ρ / c⌉)`` (module docstring)."""
    return max(1, int(math.ceil(dt * rho / accuracy - 1e-12)))


def model_substeps(f: ca.Function, dt: float, X: np.ndarray, U: np.ndarray, max_points: int = 2048) -> int:
    """The RK4 sub-steps that one step ``dt`` of a model ``ẋ = f(x, u)`` needs at the sample points ``(X, U)``
    (:func:`auto_substeps` of :func:`local_stiffness`, on at most ``max_points`` of them, evenly spaced): for the
    one-step predictions of eq. ``augment-dynamics-model`` (training targets, held-out errors, the LQG design's
    input-noise step), where one RK4 step of a mode much faster than ``1/dt`` amplifies it instead of letting it
    decay.  A non-finite Jacobian at some point: 1 (the prediction itself reports that point)."""
    X, U = np.atleast_2d(np.asarray(X, float)), np.atleast_2d(np.asarray(U, float))
    if X.shape[0] == 0:
        return 1
    idx = np.unique(np.linspace(0, X.shape[0] - 1, min(max_points, X.shape[0])).round().astype(int))
    try:
        return auto_substeps(local_stiffness(f, X[idx], U[idx]).rho, dt)
    except FloatingPointError:
        return 1


def _fmt_lam(lam: complex) -> str:
    if abs(lam.imag) <= 1e-9:
        return f"{lam.real:.4g}"
    return f"{lam.real:.4g} {'+' if lam.imag >= 0 else '−'} {abs(lam.imag):.3g}i"


def choose_substeps(f: ca.Function, dt: float, X: np.ndarray, U: np.ndarray, setting: int | str, *, what: str,
                    describe: Callable[[int], str] | None = None, accuracy: float = ACCURACY,
                    warn: Callable[[str], None] | None = None, state_names: Sequence[str] = ()) -> int:
    """The RK4 sub-steps per step ``dt`` of the true plant ``f`` for the simulation ``what`` (module docstring).

    ``setting``: ``"auto"`` or a fixed number ``S ≥ 1``; ``(X, U)``: sample points of where the simulation
    goes; ``describe(k)`` names sample ``k`` in messages (a time along a reference, a corner of the data box).
    A fixed ``S`` whose step ``dt/S`` amplifies a decaying mode raises :class:`~flatres.errors.AdmissionError`;
    one that is stable but inaccurate (``dt ρ / S > accuracy``) is warned about through ``warn`` (default:
    :func:`warnings.warn`).
    """
    from .plant import is_external

    if is_external(f):  # it integrates itself
        return 1
    if not dt > 0:
        raise UsageError(f"{what}: time step must be positive, got {dt}")
    if setting != "auto" and not (isinstance(setting, int) and setting >= 1):
        raise UsageError(f"{what}: substeps must be 'auto' or a whole number >= 1, got {setting!r}")
    st = local_stiffness(f, X, U)
    need = auto_substeps(st.rho, dt, accuracy)
    base = describe or (lambda k: f"sample {k}")

    def where(k: int) -> str:
        txt = base(k)
        if state_names and 0 <= st.mode < len(state_names) and k == st.where:
            txt += (f"; the mode moves mostly {state_names[st.mode]}, which is "
                    f"{float(np.atleast_2d(X)[k, st.mode]):.3g} there")
        return txt
    if setting == "auto":
        if need > MAX_SUBSTEPS:
            raise AdmissionError(
                f"{what}: the true plant is too stiff for RK4: its local eigenvalue λ = {_fmt_lam(st.lam)} /s "
                f"({where(st.where)}) needs {need} sub-steps of the {dt:g} s step (more than {MAX_SUBSTEPS}); "
                "smooth the stiff term of the plant (for an arm: a larger Coulomb smoothing ε or a smaller friction)")
        return need
    S = int(setting)
    h = dt / S
    if h > st.h_stable * (1 + 1e-9):
        lam = st.worst_stable
        raise AdmissionError(
            f"{what}: RK4 at the fixed step {h:g} s ({S} sub-step{'s' if S > 1 else ''} of {dt:g} s) is unstable for "
            f"the true plant: its local eigenvalue λ = {_fmt_lam(lam)} /s ({where(st.worst_stable_where)}) is a "
            f"decaying mode that the step amplifies by |R(hλ)| = {float(rk4_amplification(h * lam)):.3g} per step "
            f"(stable for steps up to {st.h_stable:.3g} s); the simulation would be wrong whatever the model. "
            f"Set substeps = 'auto' (it chooses {need}) or at least {int(math.ceil(dt / st.h_stable))}")
    if dt * st.rho / S > accuracy:
        msg = (f"{what}: RK4 at the fixed step {h:g} s is stable but inaccurate for the true plant's fastest mode "
               f"λ = {_fmt_lam(st.lam)} /s ({where(st.where)}; h |λ| = {h * st.rho:.3g} > {accuracy:g}); "
               f"substeps = 'auto' would use {need}")
        (warn or (lambda s: warnings.warn(s, stacklevel=3)))(msg)
    return S


def box_samples(low: Sequence[float], high: Sequence[float], n: int = 256, seed: int = 0) -> np.ndarray:
    """``n`` points of a box for :func:`choose_substeps`: its centre, the centres of its faces' midlines (each
    coordinate at its bounds, the others at the centre) and uniform points; a box with zero width in a
    coordinate keeps it fixed."""
    lo, hi = np.asarray(low, float), np.asarray(high, float)
    c = 0.5 * (lo + hi)
    pts = [c]
    for j in range(lo.size):
        for v in (lo[j], hi[j]):
            p = c.copy()
            p[j] = v
            pts.append(p)
    rng = np.random.default_rng(seed)
    extra = max(0, n - len(pts))
    if extra:
        pts += list(rng.uniform(lo, hi, size=(extra, lo.size)))
    return np.vstack(pts)


# --------------------------------------------------------------------------- the protocol's simulations
_CHOSEN: dict[tuple, int] = {}


def _true_map(plugin, config, system):
    """The flat map along which the true plant moves on a reference: the true residual's (Theorem 3), or the
    nominal one when the plugin has no true residual or one beyond Definition 1 (no flat map)."""
    from .flatmap import compose, is_lower_triangular
    from .plugins import true_residual_or_none

    true = true_residual_or_none(plugin, config)
    return compose(system, true if true is not None and is_lower_triangular(true) else None)


def data_substeps(plugin, config, warn: Callable[[str], None] | None = None) -> int:
    """Sub-steps of the true plant per sampling step of the data (the paper's Appendix protocol): from its local
    stiffness on the data's ``x(0)`` and ``u`` boxes (:func:`box_samples`), by ``config.data.plant_substeps``."""
    d = config.data
    key = ("data", plugin.name, config.model_dump_json())
    if key not in _CHOSEN:
        system = plugin.build(config)
        X = box_samples(d.x0_low, d.x0_high, 256, seed=0)
        U = box_samples(d.u_low, d.u_high, 256, seed=1)
        names = system.plant_state_names

        def describe(k: int) -> str:
            return "in the data box" if k else "at the centre of the data box"

        from .plugins import real_plant

        _CHOSEN[key] = choose_substeps(real_plant(plugin, config, "sampling training data"), d.dt, X, U,
                                       d.plant_substeps,
                                       what=f"{plugin.name} {config.name}: data sampling at dt = {d.dt:g} s",
                                       describe=describe, warn=warn, state_names=names)
    return _CHOSEN[key]


def reference_substeps(plugin, config, dt: float, setting: int | str, what: str,
                       warn: Callable[[str], None] | None = None, n: int = 401, references=None) -> int:
    """Sub-steps of the true plant per step ``dt`` of a simulation along the configuration's references (open or
    closed loop; ``references``: these instead, e.g. a plan's, not cached): from its local stiffness along
    ``(Φ̂, Ψ̂)(jet_ref(t))`` of the true model (Theorem 3), the largest over the references; ``setting`` is
    ``"auto"`` or a fixed number (:func:`choose_substeps`)."""
    if references is not None:
        return _substeps_along(plugin, config, dt, setting, what, warn, n, references)
    key = ("ref", plugin.name, config.model_dump_json(), float(dt), setting)
    if key not in _CHOSEN:
        _CHOSEN[key] = _substeps_along(plugin, config, dt, setting, what, warn, n, plugin.references(config))
    return _CHOSEN[key]


def _substeps_along(plugin, config, dt, setting, what, warn, n, references) -> int:
    from .plugins import real_plant

    system = plugin.build(config)
    fm = _true_map(plugin, config, system)
    plant = real_plant(plugin, config, what)
    Xs, Us, where = [], [], []
    for ref in references:
        t = np.linspace(0.0, ref.duration, n)
        x, u = fm.along(ref, t)
        xp, up = system.pf_to_plant().map(t.size)(x.T, u.T)
        Xs.append(np.asarray(xp).T)
        Us.append(np.asarray(up).T)
        where += [(ref.name, float(tt)) for tt in t]

    def describe(k: int) -> str:
        return f"along {where[k][0]} at t = {where[k][1]:.3f} s"

    return choose_substeps(plant, dt, np.vstack(Xs), np.vstack(Us), setting, what=what, describe=describe,
                           warn=warn, state_names=system.plant_state_names)
