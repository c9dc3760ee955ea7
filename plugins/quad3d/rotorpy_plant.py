"""RotorPy's multirotor as the real plant of the 3D quadrotor, its SE(3) baseline, and data collection on it.

:class:`RotorPyPlant` is an :class:`~flatres.plant.ExternalPlant`: its native state is RotorPy's state dictionary
(position, velocity, quaternion, body rates, wind, rotor speeds) with the time, the wind profile and the last Euler
angles.  A plant-view input ``u_p = (F, φ̈, θ̈, ψ̈)`` becomes RotorPy's ``cmd_ctbm`` command (collective thrust and
body moment) through the nominal rotational inverse dynamics

    ω = W(η) η̇,   ω̇ = W(η) η̈ + Ẇ(η, η̇) η̇,   M = J ω̇ + ω × J ω,

evaluated once at the start of each step (``W`` and ``Ẇ η̇`` by CasADi from ``[ω]_× = Rᵀ Ṙ``), then held over the
step of RotorPy's own integrator (``Multirotor.step``, ``scipy.integrate.solve_ivp``), with its motor dynamics
(``tau_m``), its aerodynamics (rotor drag, parasitic drag, translational lift) and the wind.

RotorPy draws its randomness (Dryden gusts, motor noise) from numpy's global generator; the plant keeps a
generator state of its own in each native state and swaps it in around RotorPy's calls, so that runs are
reproducible from the plant's ``seed`` and a native state steps to the same result however often it is stepped
(this swap is not thread-safe; flights run in processes).
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections.abc import Mapping, Sequence
from functools import lru_cache

import casadi as ca
import numpy as np

from flatres.data import Dataset
from flatres.errors import UsageError
from flatres.plant import ExternalPlant

from . import (
    PLANT_INPUT_NAMES,
    PLANT_STATE_NAMES,
    UNITS,
    X0_BOX,
    G,
    Quad3DParams,
    euler_zyx,
    nominal_system,
)

try:  # the extra flatres[rotorpy]
    from rotorpy.controllers.quadrotor_control import SE3Control
    from rotorpy.vehicles.multirotor import Multirotor
    from rotorpy.wind.default_winds import ConstantWind
    from rotorpy.wind.dryden_winds import DrydenGust
except ImportError as e:  # pragma: no cover - the plugin refuses before importing this module
    raise UsageError("flatres_quad3d.rotorpy_plant needs RotorPy: pip install 'flatres[rotorpy]'") from e

__all__ = ["RotorPyPlant", "vehicle_params", "plant_input_to_command", "command_to_plant_input", "body_rates",
           "euler_rates", "reference_state", "se3_track", "collect_flights", "random_input_flights"]


def vehicle_params(vehicle: str) -> dict:
    """A copy of RotorPy's parameter dictionary of ``vehicle`` (``rotorpy.vehicles.hummingbird_params`` or
    ``crazyflie_params``)."""
    if vehicle == "hummingbird":
        from rotorpy.vehicles.hummingbird_params import quad_params
    elif vehicle == "crazyflie":
        from rotorpy.vehicles.crazyflie_params import quad_params
    else:
        raise UsageError(f"RotorPy vehicle {vehicle!r}: expected 'hummingbird' or 'crazyflie'")
    return copy.deepcopy(quad_params)


# --------------------------------------------------------------------------- the rotational mapping (CasADi)
def _inertia_key(inertia) -> tuple[float, float, float]:
    J = tuple(float(v) for v in np.asarray(inertia, float).ravel())
    if len(J) != 3 or not all(math.isfinite(v) and v > 0 for v in J):
        raise ValueError(f"inertia must be three positive principal moments (Ixx, Iyy, Izz) in kg m², got {inertia}")
    return J


def _rotation_terms():
    """Symbols ``η, η̇, η̈`` and ``ω = vee(Rᵀ Ṙ)``, ``W = ∂ω/∂η̇``, ``Ẇ η̇ = (∂ω/∂η) η̇`` and ``ω̇`` (all by CasADi)."""
    eta, etad, etadd = ca.SX.sym("eta", 3), ca.SX.sym("etadot", 3), ca.SX.sym("etaddot", 3)
    R = euler_zyx(eta[0], eta[1], eta[2])
    Rdot = ca.reshape(ca.jtimes(ca.vec(R), eta, etad), 3, 3)
    Om = ca.mtimes(R.T, Rdot)
    omega = ca.vertcat(Om[2, 1], Om[0, 2], Om[1, 0])
    W = ca.jacobian(omega, etad)
    Wdot_etad = ca.jtimes(omega, eta, etad)
    omegadot = ca.mtimes(W, etadd) + Wdot_etad
    return eta, etad, etadd, omega, W, Wdot_etad, omegadot


@lru_cache(maxsize=None)
def _rate_functions() -> tuple[ca.Function, ca.Function]:
    eta, etad, _, omega, W, _, _ = _rotation_terms()
    w = ca.SX.sym("omega", 3)
    return (ca.Function("body_rates", [eta, etad], [omega], ["eta", "etadot"], ["omega"]),
            ca.Function("euler_rates", [eta, w], [ca.solve(W, w)], ["eta", "omega"], ["etadot"]))


def body_rates() -> ca.Function:
    """``(η, η̇) ↦ ω = W(η) η̇``: body angular velocity of ZYX Euler rates (``[ω]_× = Rᵀ Ṙ``, by CasADi)."""
    return _rate_functions()[0]


def euler_rates() -> ca.Function:
    """``(η, ω) ↦ η̇ = W(η)⁻¹ ω`` (singular at θ = ±π/2, ZYX gimbal lock: ``det W = cos θ``)."""
    return _rate_functions()[1]


@lru_cache(maxsize=None)
def _mapping(inertia: tuple[float, float, float]) -> tuple[ca.Function, ca.Function]:
    eta, etad, etadd, omega, W, Wdot_etad, omegadot = _rotation_terms()
    J = ca.diag(ca.DM(list(inertia)))
    xp, up = ca.SX.sym("xp", 12), ca.SX.sym("up", 4)
    thrust, moment = ca.SX.sym("thrust"), ca.SX.sym("moment", 3)
    subs_from, subs_to = ca.vertcat(eta, etad), ca.vertcat(xp[6:9], xp[9:12])
    gyro = ca.cross(omega, ca.mtimes(J, omega))
    M = ca.mtimes(J, omegadot) + gyro
    M = ca.substitute(ca.substitute(M, etadd, up[1:4]), subs_from, subs_to)
    fwd = ca.Function("plant_input_to_command", [xp, up], [up[0], M], ["xp", "up"], ["thrust", "moment"])
    wdot = ca.solve(J, moment - gyro)
    etadd_of = ca.solve(W, wdot - Wdot_etad)
    etadd_of = ca.substitute(etadd_of, subs_from, subs_to)
    inv = ca.Function("command_to_plant_input", [xp, thrust, moment], [ca.vertcat(thrust, etadd_of)],
                      ["xp", "thrust", "moment"], ["up"])
    return fwd, inv


def plant_input_to_command(inertia) -> ca.Function:
    """``(x_p, u_p) ↦ (F, M)``: the plant-view input ``(F, φ̈, θ̈, ψ̈)`` at the plant-view state ``x_p`` as
    collective thrust and body moment, ``M = J ω̇ + ω × J ω`` with ``ω = W η̇``, ``ω̇ = W η̈ + Ẇ η̇`` (Euler's
    rigid-body equations in ZYX Euler angles), for the principal inertia ``(Ixx, Iyy, Izz)``."""
    return _mapping(_inertia_key(inertia))[0]


def command_to_plant_input(inertia) -> ca.Function:
    """``(x_p, F, M) ↦ u_p``: the inverse of :func:`plant_input_to_command`,
    ``η̈ = W⁻¹ (J⁻¹ (M − ω × J ω) − Ẇ η̇)`` (defined for θ ≠ ±π/2)."""
    return _mapping(_inertia_key(inertia))[1]


# --------------------------------------------------------------------------- Euler angles of a quaternion
def euler_of_quaternion(q: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
    """ZYX Euler angles ``(φ, θ, ψ)`` of RotorPy's quaternion ``[i, j, k, w]`` (``R = Rz(ψ) Ry(θ) Rx(φ)``), each
    shifted by whole turns to the value nearest ``near`` (the previous angles), so that yaw winds continuously."""
    from scipy.spatial.transform import Rotation

    psi, theta, phi = Rotation.from_quat(np.asarray(q, float)).as_euler("ZYX")
    eta = np.array([phi, theta, psi])
    if near is not None:
        eta = eta + 2 * math.pi * np.round((np.asarray(near, float) - eta) / (2 * math.pi))
    return eta


def quaternion_of_euler(eta: np.ndarray) -> np.ndarray:
    """RotorPy's quaternion ``[i, j, k, w]`` of ZYX Euler angles ``(φ, θ, ψ)``."""
    from scipy.spatial.transform import Rotation

    phi, theta, psi = (float(v) for v in eta)
    return Rotation.from_euler("ZYX", [psi, theta, phi]).as_quat()


# --------------------------------------------------------------------------- the plant
def _as_vector(value, n: int, what: str) -> np.ndarray:
    try:
        a = np.asarray(value, float).ravel()
    except (TypeError, ValueError):
        raise UsageError(f"{what}: expected {n} numbers, got {value!r}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise UsageError(f"{what}: expected {n} finite numbers, got {value!r}")
    return a


class RotorPyPlant(ExternalPlant):
    """RotorPy's ``Multirotor`` (``control_abstraction='cmd_ctbm'``) of the Hummingbird or the Crazyflie, stepped
    through the 3D quadrotor's plant view (module docstring).

    Conditions (:meth:`with_conditions`): ``wind`` (constant wind in the world frame, m/s), ``gusts`` (the Dryden
    gust intensity σ, m/s, on every axis; 0: none), ``aero`` (RotorPy's aerodynamic wrenches) and ``motor_noise``
    (RotorPy's rotor-speed noise, rad/s).  ``inertia``: the *nominal* principal inertia of the mapping
    ``η̈ ↦ M`` (default: the vehicle's); ``overrides``: RotorPy parameters replaced in the true vehicle (for
    example ``{"tau_m": 1e-4}``).
    """

    state_names = PLANT_STATE_NAMES
    input_names = PLANT_INPUT_NAMES
    known_conditions = {"wind": [0.0, 0.0, 0.0], "gusts": 0.0, "aero": True, "motor_noise": 0.0}

    def __init__(self, vehicle: str = "hummingbird", conditions: Mapping | None = None, seed: int = 0,
                 inertia: Sequence[float] | None = None, overrides: Mapping | None = None):
        self.vehicle = vehicle
        self.quad_params = vehicle_params(vehicle)
        unknown = sorted(set(overrides or {}) - set(self.quad_params))
        if unknown:
            raise UsageError(f"RotorPy {vehicle}: no parameter {unknown[0]!r} to override; its parameters are "
                             f"{', '.join(sorted(self.quad_params))}")
        self.quad_params.update(dict(overrides or {}))
        qp = self.quad_params
        self.inertia = _inertia_key(inertia if inertia is not None else (qp["Ixx"], qp["Iyy"], qp["Izz"]))
        self._vehicles: dict = {}
        super().__init__(conditions, seed)
        self._check_conditions()

    # ------------------------------------------------------------------ conditions and the RotorPy objects
    @property
    def description(self) -> str:
        """``RotorPy Multirotor, hummingbird, aero on, wind [...] m/s, gusts σ m/s``."""
        c = self.conditions
        text = f"RotorPy Multirotor, {self.vehicle}, aero {'on' if c['aero'] else 'off'}"
        if any(v != 0 for v in c["wind"]):
            text += f", wind {c['wind']} m/s"
        if float(c["gusts"]) > 0:
            text += f", Dryden gusts σ = {float(c['gusts']):g} m/s"
        if float(c["motor_noise"]) > 0:
            text += f", motor noise {float(c['motor_noise']):g} rad/s"
        return text

    def _check_conditions(self) -> None:
        c = self.conditions
        c["wind"] = [float(v) for v in _as_vector(c["wind"], 3, "RotorPy plant condition wind (m/s, world frame)")]
        for key in ("gusts", "motor_noise"):
            v = c[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise UsageError(f"RotorPy plant condition {key}: expected a finite number >= 0, got {v!r}")
            c[key] = float(v)
        if not isinstance(c["aero"], (bool, np.bool_)):
            raise UsageError(f"RotorPy plant condition aero: expected true or false, got {c['aero']!r}")
        c["aero"] = bool(c["aero"])

    def with_conditions(self, conditions: Mapping | None = None, seed: int | None = None) -> "RotorPyPlant":
        """A fresh plant under ``conditions`` (merged over these) and ``seed``; the conditions are checked."""
        new = super().with_conditions(conditions, seed)
        new.conditions = dict(new.conditions)
        new._vehicles = {}
        new._check_conditions()
        return new

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_vehicles"] = {}
        state["_natives"] = type(self._natives)()
        return state

    def _vehicle(self) -> Multirotor:
        key = (self.conditions["aero"], self.conditions["motor_noise"])
        if key not in self._vehicles:
            qp = dict(self.quad_params, motor_noise_std=self.conditions["motor_noise"])
            self._vehicles[key] = Multirotor(qp, control_abstraction="cmd_ctbm", aero=self.conditions["aero"])
        return self._vehicles[key]

    def _wind_profile(self):
        wind = np.asarray(self.conditions["wind"], float)
        if self.conditions["gusts"] > 0:
            return DrydenGust(dt=0.01, avg_wind=wind, sig_wind=np.full(3, self.conditions["gusts"]))
        return ConstantWind(*wind)

    @property
    def hover_rotor_speed(self) -> float:
        """Rotor speed at which the rotors hold the true mass: ``√(m g / (n k_η))``, rad/s."""
        qp = self.quad_params
        return math.sqrt(qp["mass"] * G / (qp["num_rotors"] * qp["k_eta"]))

    @staticmethod
    @contextlib.contextmanager
    def _random(native):
        """numpy's global generator (RotorPy's gusts and motor noise) on the native state's own stream."""
        saved = np.random.get_state()
        try:
            np.random.set_state(native["rng"])
            yield
            native["rng"] = np.random.get_state()
        finally:
            np.random.set_state(saved)

    # ------------------------------------------------------------------ ExternalPlant
    def initial(self, x_p, rng: np.random.Generator) -> dict:
        """RotorPy's state at the plant-view state ``x_p`` (quaternion of ``η``, ``ω = W(η) η̇``), rotors at the
        hover speed, ``t = 0``, the wind profile of the conditions at its first sample."""
        x = _as_vector(x_p, 12, f"{self.description}: plant-view state {list(PLANT_STATE_NAMES)}")
        eta, etad = x[6:9], x[9:12]
        state = {"x": x[0:3].copy(), "v": x[3:6].copy(), "q": quaternion_of_euler(eta),
                 "w": np.asarray(body_rates()(eta, etad), float).ravel(), "wind": np.zeros(3),
                 "rotor_speeds": np.full(int(self.quad_params["num_rotors"]), self.hover_rotor_speed)}
        native = {"state": state, "t": 0.0, "wind_profile": self._wind_profile(), "euler": eta.copy(),
                  "rng": np.random.RandomState(int(rng.integers(2**32))).get_state()}
        with self._random(native):
            state["wind"] = np.asarray(native["wind_profile"].update(0.0, state["x"]), float).copy()
        return native

    def view(self, native: dict) -> np.ndarray:
        """``(p, v, η, η̇)`` with ``η`` the unwrapped ZYX angles kept in the native state and ``η̇ = W(η)⁻¹ ω``."""
        st = native["state"]
        eta = np.asarray(native["euler"], float)
        etad = np.asarray(euler_rates()(eta, st["w"]), float).ravel()
        return np.concatenate([st["x"], st["v"], eta, etad]).astype(float)

    def step(self, native: dict, u_p, dt: float) -> dict:
        """Hold ``u_p = (F, φ̈, θ̈, ψ̈)`` over ``dt``: thrust ``F`` and the moment of the nominal inverse dynamics at
        the step's start (:func:`plant_input_to_command`), through :meth:`step_ctbm`."""
        u = _as_vector(u_p, 4, f"{self.description}: plant-view input {list(PLANT_INPUT_NAMES)}")
        thrust, moment = plant_input_to_command(self.inertia)(self.view(native), u)
        return self.step_ctbm(native, float(thrust), np.asarray(moment, float).ravel(), dt)

    def step_ctbm(self, native: dict, thrust: float, moment, dt: float) -> dict:
        """RotorPy's ``Multirotor.step`` with the collective thrust (N) and body moment (N m) held over ``dt``; the
        wind is updated first at ``t + dt`` as ``rotorpy.simulate`` does.  Returns a new native state."""
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"{self.description}: time step must be positive and finite, got {dt!r}")
        M = _as_vector(moment, 3, f"{self.description}: body moment (N m)")
        if not math.isfinite(float(thrust)):
            raise ValueError(f"{self.description}: thrust must be finite, got {thrust!r}")
        new = copy.deepcopy(native)
        t1 = float(native["t"]) + float(dt)
        profile = new["wind_profile"]
        with self._random(new):
            if hasattr(profile, "dt"):
                profile.dt = float(dt)  # the Dryden filter advances one sample per update
            new["state"]["wind"] = np.asarray(profile.update(t1, new["state"]["x"]), float).copy()
            new["state"] = self._vehicle().step(new["state"], {"cmd_thrust": float(thrust), "cmd_moment": M},
                                                float(dt))
        new["t"] = t1
        new["euler"] = euler_of_quaternion(new["state"]["q"], native["euler"])
        return new


# --------------------------------------------------------------------------- the SE(3) baseline
def _nominal_of(plant: RotorPyPlant):
    return nominal_system(Quad3DParams(vehicle=plant.vehicle, Ixx=plant.inertia[0], Iyy=plant.inertia[1],
                                       Izz=plant.inertia[2]))


def reference_state(plant: RotorPyPlant, reference, t: float = 0.0) -> np.ndarray:
    """The plant-view state of the flat-output reference at ``t``: the nominal flat map (Theorem 3 with Δ̂ = 0)
    of the jet ``y … y⁽⁴⁾``, through the plant view."""
    from flatres.flatmap import compose

    system = _nominal_of(plant)
    jet = reference.jet(float(t), system.r)[0]
    x, u = compose(system).flat(jet)
    xp, _ = system.pf_to_plant()(x, u)
    return np.asarray(xp, float).ravel()


def _flat_output(jet: np.ndarray) -> dict:
    """RotorPy's ``flat_output`` dictionary of a jet row ``[y, ẏ, ÿ, y⁽³⁾, y⁽⁴⁾]`` (each ``(px, py, pz, ψ)``)."""
    d = jet.reshape(5, 4)
    return {"x": d[0, :3], "x_dot": d[1, :3], "x_ddot": d[2, :3], "x_dddot": d[3, :3], "x_ddddot": d[4, :3],
            "yaw": float(d[0, 3]), "yaw_dot": float(d[1, 3]), "yaw_ddot": float(d[2, 3])}


def se3_track(plant: RotorPyPlant, reference, dt: float = 0.01, duration: float | None = None,
              x0: np.ndarray | None = None) -> dict:
    """RotorPy's ``SE3Control`` (Lee, Leok, McClamroch, "Geometric tracking control of a quadrotor UAV on SE(3)",
    2010) flying the flat-output reference ``(p, ψ)`` at ``1/dt`` Hz on the plant, from the reference's state at
    t = 0 (:func:`reference_state`) or ``x0``.

    Returns ``t`` (T+1,), ``positions`` (T+1, 3), ``yaw`` (T+1,), ``states`` (T+1, 12, the plant view),
    ``reference_positions``, ``mean_position_error`` (‖p − p_ref‖ averaged over the samples, m) and
    ``time_per_update_ns`` (median time of one controller update)."""
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"se3_track: dt must be positive, got {dt}")
    duration = float(reference.duration if duration is None else duration)
    n = int(round(duration / dt))
    if n < 1:
        raise ValueError(f"se3_track: duration {duration} s is shorter than one step of {dt} s")
    t = np.arange(n + 1) * dt
    jets = reference.jet(t, 4)
    x0 = reference_state(plant, reference) if x0 is None else _as_vector(x0, 12, "se3_track: x0")
    ctrl = SE3Control(plant.quad_params)
    native = plant.initial(x0, np.random.default_rng(plant.seed))
    states, times = [plant.view(native)], []
    for k in range(n):
        flat = _flat_output(jets[k])
        t0 = time.perf_counter_ns()
        cmd = ctrl.update(t[k], native["state"], flat)
        times.append(time.perf_counter_ns() - t0)
        native = plant.step_ctbm(native, cmd["cmd_thrust"], cmd["cmd_moment"], dt)
        states.append(plant.view(native))
    X = np.array(states)
    err = np.linalg.norm(X[:, 0:3] - jets[:, 0:3], axis=1)
    return {"t": t, "positions": X[:, 0:3], "yaw": X[:, 8], "states": X, "reference_positions": jets[:, 0:3],
            "mean_position_error": float(err.mean()), "time_per_update_ns": float(np.median(times))}


def se3_controller(vehicle: str, inertia, reference, dt: float):
    """RotorPy's ``SE3Control`` as a controller of the plant view, for the closed loop of Section 6.2: returns
    ``(controller, step_args)`` with ``controller(x_p measured, flat_output_k) ↦ u_p``.  The measured plant-view
    state becomes RotorPy's state (quaternion of ``η``, ``ω = W(η) η̇``), SE3Control's command ``(F, M)`` becomes
    the plant-view input at that state (:func:`command_to_plant_input`), which the plant maps back to the same
    ``(F, M)`` at the true state."""
    ctrl = SE3Control(vehicle_params(vehicle))
    inv = command_to_plant_input(inertia)
    rates = body_rates()
    n = int(round(reference.duration / dt))
    t = np.arange(n + 1) * dt
    jets = reference.jet(t, 4)
    step_args = [(float(t[k]), _flat_output(jets[k])) for k in range(n + 1)]

    def controller(x, arg):
        tk, flat = arg
        x = np.asarray(x, float)
        state = {"x": x[0:3], "v": x[3:6], "q": quaternion_of_euler(x[6:9]),
                 "w": np.asarray(rates(x[6:9], x[9:12]), float).ravel(), "wind": np.zeros(3),
                 "rotor_speeds": np.zeros(4)}
        cmd = ctrl.update(tk, state, flat)
        return np.asarray(inv(x, cmd["cmd_thrust"], cmd["cmd_moment"]), float).ravel()

    return controller, step_args


# --------------------------------------------------------------------------- data collection
def _noise_vector(noise_std) -> np.ndarray:
    s = np.broadcast_to(np.asarray(noise_std, float), (12,)).copy() if np.ndim(noise_std) == 0 else \
        np.asarray(noise_std, float).ravel()
    if s.shape != (12,) or not np.all(np.isfinite(s)) or np.any(s < 0):
        raise UsageError(f"noise_std: expected one standard deviation >= 0 or 12 of them (one per plant state "
                         f"{list(PLANT_STATE_NAMES)}), got {noise_std!r}")
    return s


def _flight_seeds(seed: int, n: int) -> list[int]:
    return [int(s) for s in np.random.SeedSequence(int(seed)).generate_state(n)]


def _waypoints(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, length: float, min_step: float):
    pts = [rng.uniform(lo, hi)]
    total = 0.0
    while total < length:
        p = rng.uniform(lo, hi)
        d = float(np.linalg.norm(p - pts[-1]))
        if d >= min_step:
            pts.append(p)
            total += d
    yaw = np.cumsum(np.r_[rng.uniform(-math.pi, math.pi), rng.uniform(-1.0, 1.0, len(pts) - 1)])
    return np.array(pts), yaw


def _minsnap(rng: np.random.Generator, duration: float, speed, box, accel_max: float, attempts: int = 30):
    """A min-snap trajectory through random waypoints whose acceleration stays below ``accel_max`` (sampled every
    0.02 s): waypoints are drawn again, and after every 5 refusals the average speed lowered by a fifth."""
    from rotorpy.trajectories.minsnap import MinSnap

    lo, hi = np.asarray(box[0], float), np.asarray(box[1], float)
    min_step = 0.25 * float(np.linalg.norm(hi - lo))
    v_avg = float(rng.uniform(*speed))
    for k in range(attempts):
        if k and k % 5 == 0:
            v_avg *= 0.8
        points, yaw = _waypoints(rng, lo, hi, v_avg * (duration + 1.0), min_step)
        traj = MinSnap(points, yaw_angles=yaw, v_max=3 * v_avg, v_avg=v_avg, verbose=False)
        acc = max(float(np.linalg.norm(traj.update(t)["x_ddot"])) for t in np.arange(0.0, duration, 0.02))
        if acc <= accel_max:
            return traj, points[0], yaw[0]
    raise UsageError(f"collect_flights: no min-snap trajectory in {attempts} attempts kept its acceleration below "
                     f"accel_max = {accel_max:g} m/s² (speeds {speed} m/s in the box {box}); raise accel_max or "
                     "lower the speeds")


def _minsnap_flight(args) -> tuple[np.ndarray, np.ndarray]:
    plant, duration, dt, flight_seed, speed, box, accel_max, noise = args
    rng = np.random.default_rng(flight_seed)
    n = int(round(duration / dt))
    traj, p0, yaw0 = _minsnap(rng, duration, speed, box, accel_max)
    fp = plant.with_conditions(seed=flight_seed)
    ctrl = SE3Control(fp.quad_params)
    inv = command_to_plant_input(fp.inertia)
    x0 = np.r_[p0, np.zeros(3), 0.0, 0.0, yaw0, np.zeros(3)]
    native = fp.initial(x0, rng)
    X = np.empty((n + 1, 12))
    U = np.empty((n, 4))
    X[0] = fp.view(native) + noise * rng.standard_normal(12)
    for k in range(n):
        cmd = ctrl.update(k * dt, native["state"], traj.update(k * dt))
        U[k] = np.asarray(inv(X[k], cmd["cmd_thrust"], cmd["cmd_moment"]), float).ravel()
        native = fp.step_ctbm(native, cmd["cmd_thrust"], cmd["cmd_moment"], dt)
        X[k + 1] = fp.view(native) + noise * rng.standard_normal(12)
    return X, U


def _random_flight(args) -> tuple[np.ndarray, np.ndarray]:
    plant, duration, dt, flight_seed, x0_box, u_box, noise = args
    rng = np.random.default_rng(flight_seed)
    n = int(round(duration / dt))
    fp = plant.with_conditions(seed=flight_seed)
    native = fp.initial(rng.uniform(*x0_box), rng)
    X = np.empty((n + 1, 12))
    U = rng.uniform(u_box[0], u_box[1], size=(n, 4))
    X[0] = fp.view(native) + noise * rng.standard_normal(12)
    for k in range(n):
        native = fp.step(native, U[k], dt)
        X[k + 1] = fp.view(native) + noise * rng.standard_normal(12)
    return X, U


def _run(worker, tasks: list, jobs: int) -> list:
    if not (isinstance(jobs, int) and jobs >= 1):
        raise UsageError(f"jobs: expected a whole number >= 1, got {jobs!r}")
    if jobs == 1 or len(tasks) == 1:
        return [worker(t) for t in tasks]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(min(jobs, len(tasks)), mp_context=mp.get_context("spawn")) as pool:
        return list(pool.map(worker, tasks))


def _dataset(results, dt: float, meta: dict) -> Dataset:
    X = np.stack([r[0] for r in results])
    U = np.stack([r[1] for r in results])
    t = np.arange(X.shape[1]) * dt
    return Dataset(t, X, U, meta, state_names=PLANT_STATE_NAMES, input_names=PLANT_INPUT_NAMES, units=UNITS)


def _check_run(n_flights, duration, dt) -> int:
    if not (isinstance(n_flights, int) and n_flights >= 1):
        raise UsageError(f"n_flights: expected a whole number >= 1, got {n_flights!r}")
    if not (math.isfinite(dt) and dt > 0 and math.isfinite(duration) and duration > 0):
        raise UsageError(f"duration and dt must be positive, got duration={duration!r}, dt={dt!r}")
    n = int(round(duration / dt))
    if n < 1 or abs(n * dt - duration) > 1e-9 * max(1.0, duration):
        raise UsageError(f"duration {duration} s is not a whole number of steps of {dt} s")
    return n


#: where the min-snap flights fly (m): around the references (|x|, |y| ≤ 1.5 m, z ≈ 1 m), with room to turn
FLIGHT_BOX = ((-2.5, -2.5, 0.0), (2.5, 2.5, 2.0))


def collect_flights(plant: RotorPyPlant, n_flights: int, duration: float, dt: float = 0.01, seed: int = 0,
                    speed: tuple[float, float] = (0.5, 2.5), box=FLIGHT_BOX, accel_max: float = 7.0,
                    noise_std=0.0, jobs: int = 1) -> Dataset:
    """Data as a user records it: RotorPy's ``SE3Control`` flies minimum-snap trajectories (Mellinger, Kumar,
    "Minimum snap trajectory generation and control for quadrotors", 2011; ``rotorpy.trajectories.minsnap``)
    through random waypoints in ``box`` with random yaw waypoints, at an average speed uniform in ``speed`` m/s
    (the time allocation's; curved paths fly faster), with the acceleration kept below ``accel_max`` m/s² (the
    references need up to 5.2), from hover at the first waypoint.  Recorded every ``dt``: the plant-view state
    with Gaussian measurement noise (``noise_std``: one or 12 standard deviations) and the plant-view input held
    over the step, the SE3 command ``(F, M)`` mapped at the *measured* state
    (:func:`command_to_plant_input`).  Flight ``i`` is seeded from ``seed`` (waypoints, noise, gusts); ``jobs > 1``
    flies them in that many processes."""
    _check_run(n_flights, duration, dt)
    lo, hi = (np.asarray(b, float) for b in box)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(hi - lo <= 0):
        raise UsageError(f"box: expected ((x, y, z) low, (x, y, z) high) with low < high, got {box!r}")
    if not (0 < speed[0] <= speed[1]):
        raise UsageError(f"speed: expected 0 < low <= high (m/s), got {speed!r}")
    if not (math.isfinite(accel_max) and accel_max > 0):
        raise UsageError(f"accel_max: expected a positive acceleration in m/s², got {accel_max!r}")
    noise = _noise_vector(noise_std)
    tasks = [(plant, float(duration), float(dt), s, tuple(speed), (lo, hi), float(accel_max), noise)
             for s in _flight_seeds(seed, n_flights)]
    results = _run(_minsnap_flight, tasks, jobs)
    return _dataset(results, dt, {"seed": int(seed), "dt": float(dt),
                                  "source": "rotorpy SE3Control min-snap flights"})


def default_boxes(plant: RotorPyPlant) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """The random-input boxes of the plugin's configuration: the state box ``X0_BOX`` and inputs
    ``F ∈ [0.8, 1.2] m g``, ``φ̈, θ̈ ∈ ±5 rad/s²``, ``ψ̈ ∈ ±2 rad/s²``."""
    mg = plant.quad_params["mass"] * G
    x = np.asarray(X0_BOX, float)
    return (-x, x), (np.array([0.8 * mg, -5.0, -5.0, -2.0]), np.array([1.2 * mg, 5.0, 5.0, 2.0]))


def random_input_flights(plant: RotorPyPlant, n_flights: int, duration: float = 0.3, dt: float = 0.01,
                         seed: int = 0, x0_box=None, u_box=None, noise_std=0.0, jobs: int = 1) -> Dataset:
    """The paper's data (Appendix): short rollouts from ``x(0) ~ U[x0_box]`` with a fresh ``u_p ~ U[u_box]`` held
    over each step (defaults :func:`default_boxes`, around hover), recorded with Gaussian noise ``noise_std``."""
    _check_run(n_flights, duration, dt)
    dx, du = default_boxes(plant)
    x0_box = dx if x0_box is None else tuple(_as_vector(b, 12, "x0_box") for b in x0_box)
    u_box = du if u_box is None else tuple(_as_vector(b, 4, "u_box") for b in u_box)
    noise = _noise_vector(noise_std)
    tasks = [(plant, float(duration), float(dt), s, x0_box, u_box, noise) for s in _flight_seeds(seed, n_flights)]
    results = _run(_random_flight, tasks, jobs)
    return _dataset(results, dt, {"seed": int(seed), "dt": float(dt),
                                  "source": "rotorpy random-input rollouts around hover"})
