"""A 3D quadrotor (ZYX Euler angles) in pure-feedback form, with RotorPy's multirotor as its real plant.

Pure-feedback form (m = 4, r = 4; the paper's Assumption 1), ``η = (φ, θ, ψ)``, ``R = Rz(ψ) Ry(θ) Rx(φ)``:
``x_1 = (p, ψ)``, ``x_2 = (v, ψ̇)``, ``x_3 = (F, φ, θ, ψ̈)``, ``x_4 = (Ḟ, φ̇, θ̇, ψ⃛)``, ``u = (F̈, φ̈, θ̈, ψ⁗)``;
``f̄_1 = x_2``, ``f̄_2 = (F R e_3 / m − g e_3, ψ̈)``, ``f̄_3 = x_4``, ``f̄_4 = u``.  The thrust is extended twice as
in the paper's planar example (eq. ``2dquad``); the yaw, of relative degree 2 in the plant, is brought to
relative degree 4 by dynamic extension (the paper's remark after Assumption 1): ``ψ̈`` and ``ψ⃛`` are extension
states.

Plant view: state ``(p, v, φ, θ, ψ, φ̇, θ̇, ψ̇)``, input ``(F, φ̈, θ̈, ψ̈)``: the rigid body's translation with the
Euler accelerations as inputs.  The rotational dynamics (inertia, gyroscopic terms) are not in the plant view:
the external plant (:mod:`flatres_quad3d.rotorpy_plant`) turns ``η̈`` into body moments with the nominal
inverse dynamics and flies RotorPy's multirotor (motors, rotor drag, wind) with them.

``det D_{x_3} f̄_2 = F² cos φ / m³`` (computed with CasADi, :func:`jacobian_determinant_x3`): the flat map is
singular at ``F = 0`` (no attitude without thrust) and at ``φ = ±π/2`` (the thrust axis horizontal across the
heading: ``θ`` no longer moves it).  The ZYX gimbal lock ``θ = ±π/2`` is *not* a singularity of ``f̄``; it is
that of the Euler-rate map ``ω = W(η) η̇`` (``det W = cos θ``), which only the external plant's adapter uses.
"""

from __future__ import annotations

import math
from typing import Literal

import casadi as ca
from pydantic import BaseModel, ConfigDict, PositiveFloat, model_validator

from flatres.config import (
    ClosedLoopConfig,
    DataConfig,
    ExperimentConfig,
    NMPCConfig,
    OpenLoopConfig,
    ReferenceConfig,
    TrainConfig,
)
from flatres.errors import UsageError
from flatres.plugins import SystemPlugin, hookimpl
from flatres.reference import Reference
from flatres.symmetry import Symmetry
from flatres.system import PlantView, PureFeedbackSystem, SingularSet

#: gravity as RotorPy's Multirotor and SE3Control use it, m/s²
G = 9.81

#: RotorPy 3.0.0's vehicle parameters that the nominal model and its bounds use (copied, so that building the model
#: needs no RotorPy; tests/test_quad3d.py checks them against rotorpy.vehicles.*_params)
VEHICLES: dict[str, dict[str, float]] = {
    "hummingbird": {"mass": 0.500, "Ixx": 3.65e-3, "Iyy": 3.68e-3, "Izz": 7.03e-3, "num_rotors": 4,
                    "k_eta": 5.57e-06, "rotor_speed_max": 1500.0},
    "crazyflie": {"mass": 0.03, "Ixx": 1.43e-5, "Iyy": 1.43e-5, "Izz": 2.89e-5, "num_rotors": 4,
                  "k_eta": 2.3e-08, "rotor_speed_max": 2500.0},
}

SUBSTATE_NAMES = (("px", "py", "pz", "psi"), ("vx", "vy", "vz", "psidot"), ("F", "phi", "theta", "psiddot"),
                  ("Fdot", "phidot", "thetadot", "psi3"))
INPUT_NAMES = ("Fddot", "phiddot", "thetaddot", "psi4")
#: the plant view: a selection of the pure-feedback state (indices into x) and where each plant input lives
PLANT_STATE_NAMES = ("px", "py", "pz", "vx", "vy", "vz", "phi", "theta", "psi", "phidot", "thetadot", "psidot")
PLANT_INPUT_NAMES = ("F", "phiddot", "thetaddot", "psiddot")
PLANT_STATE_INDEX = (0, 1, 2, 4, 5, 6, 9, 10, 3, 13, 14, 7)
PLANT_INPUT_SOURCE = (("x", 8), ("u", 1), ("u", 2), ("x", 11))

UNITS = {"px": "m", "py": "m", "pz": "m", "psi": "rad", "vx": "m/s", "vy": "m/s", "vz": "m/s", "psidot": "rad/s",
         "F": "N", "phi": "rad", "theta": "rad", "psiddot": "rad/s²", "Fdot": "N/s", "phidot": "rad/s",
         "thetadot": "rad/s", "psi3": "rad/s³", "Fddot": "N/s²", "phiddot": "rad/s²", "thetaddot": "rad/s²",
         "psi4": "rad/s⁴"}


def vehicle_thrust_max(vehicle: str) -> float:
    """``F_max = n_rotors k_η ω_max²``: the collective thrust at the rotors' top speed (RotorPy's rotor model)."""
    v = VEHICLES[vehicle]
    return float(v["num_rotors"] * v["k_eta"] * v["rotor_speed_max"] ** 2)


class Quad3DParams(BaseModel):
    """Parameters of the 3D quadrotor: the vehicle (whose RotorPy parameters are the defaults), the nominal mass and
    inertia, gravity and the plant-view input bounds."""

    model_config = ConfigDict(extra="forbid")

    vehicle: Literal["hummingbird", "crazyflie"] = "hummingbird"  #: RotorPy vehicle of the real plant
    mass: PositiveFloat  #: nominal m, kg (default: the vehicle's)
    Ixx: PositiveFloat  #: nominal inertia about body x, kg m² (default: the vehicle's)
    Iyy: PositiveFloat  #: kg m²
    Izz: PositiveFloat  #: kg m²
    g: PositiveFloat = G  #: m/s²
    F_max: PositiveFloat  #: collective thrust limit, N (default n_rotors k_η ω_max²)
    eta_ddot_max: PositiveFloat = 400.0  #: |φ̈|, |θ̈| limit of the plant view, rad/s² (generous: the moments allow more)
    psi_ddot_max: PositiveFloat = 50.0  #: |ψ̈| limit, rad/s² (the rotors' drag torque makes yaw the weak axis)
    #: the training data: ``flights`` (SE3Control flying random min-snap trajectories, ``data.n_trajectories``
    #: flights of ``data.duration`` s) or ``random`` (the paper's random inputs held per step from the data box)
    data_source: Literal["flights", "random"] = "flights"
    #: the flights' average speeds, m/s (the time allocation's), up to the references'
    flight_speed_max: PositiveFloat = 2.5

    @model_validator(mode="before")
    @classmethod
    def _vehicle_defaults(cls, data):
        if not isinstance(data, dict):
            return data
        vehicle = data.get("vehicle", "hummingbird")
        if vehicle not in VEHICLES:
            raise ValueError(f"vehicle {vehicle!r}: expected one of {sorted(VEHICLES)}")
        out = dict(data)
        for key in ("mass", "Ixx", "Iyy", "Izz"):
            out.setdefault(key, VEHICLES[vehicle][key])
        out.setdefault("F_max", vehicle_thrust_max(vehicle))
        return out


# --------------------------------------------------------------------------- rotations (CasADi, any symbolic type)
def rot_x(a):
    """Rotation about x by ``a`` (a CasADi expression)."""
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))


def rot_y(a):
    """Rotation about y by ``a``."""
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))


def rot_z(a):
    """Rotation about z by ``a``."""
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


def euler_zyx(phi, theta, psi):
    """``R = Rz(ψ) Ry(θ) Rx(φ)``: body to world for ZYX (yaw–pitch–roll) Euler angles."""
    return ca.mtimes(rot_z(psi), ca.mtimes(rot_y(theta), rot_x(phi)))


def yaw_rotation(xp, alpha):
    """The plant view rotated about the world vertical by ``α``: ``p ↦ R_z(α) p``, ``v ↦ R_z(α) v``,
    ``ψ ↦ ψ + α`` (``R_z(α) R(φ, θ, ψ) = R(φ, θ, ψ + α)`` for ZYX angles, so roll, pitch and the Euler rates are
    unchanged); the inputs are invariant."""
    Rz = rot_z(alpha)
    out = ca.vertcat(ca.mtimes(Rz, xp[0:3]), ca.mtimes(Rz, xp[3:6]), xp[6:8], xp[8] + alpha, xp[9:12])
    return out


#: the rotation about the vertical (:func:`yaw_rotation`); ``train.augment`` adds rotated copies of the flights
YAW_SYMMETRY = Symmetry(
    "yaw", yaw_rotation,
    reason="gravity is vertical and RotorPy's forces and moments (rotor drag, lift, parasitic drag, motors) are "
           "computed in the body frame, so that a rotated flight is a flight; a wind breaks it, and the training "
           "flights have none")


def _params(config_or_params) -> Quad3DParams:
    P = config_or_params.params if isinstance(config_or_params, ExperimentConfig) else config_or_params
    return P if isinstance(P, Quad3DParams) else Quad3DParams.model_validate(dict(P))


def nominal_system(params) -> PureFeedbackSystem:
    """The 3D quadrotor in pure-feedback form (module docstring; Assumption 1), its inverse maps ``h_k``
    (Assumption 3), plant view and singular sets, from :class:`Quad3DParams` (or a mapping of them)."""
    P = _params(params)
    mass, g = float(P.mass), float(P.g)
    e3 = ca.DM([0.0, 0.0, 1.0])

    def f1(xs):
        """f̄_1: (ṗ, ψ̇) = x_2."""
        return xs[1]

    def f2(xs):
        """f̄_2: v̇ = F R(φ, θ, ψ) e_3 / m − g e_3, and ψ̈ passed on (yaw's dynamic extension)."""
        F, phi, th, psidd = xs[2][0], xs[2][1], xs[2][2], xs[2][3]
        psi = xs[0][3]
        acc = F * ca.mtimes(euler_zyx(phi, th, psi), e3) / mass - g * e3
        return ca.vertcat(acc, psidd)

    def f3(xs):
        """f̄_3 = x_4 (thrust and Euler angles extended: their rates)."""
        return xs[3]

    def f4(xs):
        """f̄_4 = u (the second derivatives of the thrust and roll/pitch rates, yaw's fourth derivative)."""
        return xs[4]

    def h_identity(xs, xd):
        """h_k(x_1 … x_k, ẋ_k) = ẋ_k (blocks 1, 3 and 4)."""
        return xd

    def h2(xs, xd):
        """h_2: with ``t = v̇ + g e_3`` and ``w = Rz(ψ)ᵀ t``: ``F = m ‖t‖``, ``φ = atan2(−w_y, √(w_x² + w_z²))``,
        ``θ = atan2(w_x, w_z)``, ``ψ̈`` passed on; valid for F > 0 and |φ| < π/2 (Assumption 3)."""
        t = xd[0:3] + g * e3
        w = ca.mtimes(rot_z(xs[0][3]).T, t)
        F = mass * ca.sqrt(ca.dot(t, t))
        phi = ca.atan2(-w[1], ca.sqrt(w[0] ** 2 + w[2] ** 2))
        theta = ca.atan2(w[0], w[2])
        return ca.vertcat(F, phi, theta, xd[3])

    F_max, a_max, y_max = float(P.F_max), float(P.eta_ddot_max), float(P.psi_ddot_max)
    plant = PlantView(
        state_index=PLANT_STATE_INDEX, input_source=PLANT_INPUT_SOURCE,
        state_names=PLANT_STATE_NAMES, input_names=PLANT_INPUT_NAMES,
        input_lower=(0.0, -a_max, -a_max, -y_max), input_upper=(F_max, a_max, a_max, y_max),
    )
    mg = mass * g
    return PureFeedbackSystem(
        name="quad3d", m=4, r=4,
        f_bar=(f1, f2, f3, f4), h=(h_identity, h2, h_identity, h_identity),
        substate_names=SUBSTATE_NAMES, input_names=INPUT_NAMES, plant=plant,
        description=Quad3D.description, units=dict(UNITS),
        periodic={"phi": 2 * math.pi, "theta": 2 * math.pi, "psi": 2 * math.pi},
        singular_sets=(
            SingularSet({"F": 0.0}, margin=0.1 * mg,
                        reason="det D_(F,φ,θ,ψ̈) f̄_2 = F² cos φ / m³: no attitude without thrust"),
            SingularSet({"phi": math.pi / 2}, margin=0.3,
                        reason="det D_(F,φ,θ,ψ̈) f̄_2 = F² cos φ / m³: with the thrust axis across the heading, "
                               "θ does not move it"),
            SingularSet({"phi": -math.pi / 2}, margin=0.3,
                        reason="det D_(F,φ,θ,ψ̈) f̄_2 = F² cos φ / m³: with the thrust axis across the heading, "
                               "θ does not move it"),
        ),
        symmetries=(YAW_SYMMETRY,),
    )


def jacobian_determinant_x3(system: PureFeedbackSystem) -> ca.Function:
    """``(x_1, x_3) ↦ det D_{x_3} f̄_2`` by CasADi (Assumption 2's block determinant of the velocity block); for this
    model it equals ``F² cos φ / m³`` (tests/test_quad3d.py)."""
    xs, _ = system.symbols()
    d = ca.det(ca.jacobian(system.f_bar[1](xs[:3]), xs[2]))
    return ca.Function("det_Dx3_f2", [xs[0], xs[2]], [d], ["x1", "x3"], ["det"])


# --------------------------------------------------------------------------- references
def circle3d(period: float, radius: float = 1.5, yaw_amplitude: float = 0.5, altitude: float = 1.0,
             duration: float | None = None) -> Reference:
    """A horizontal circle ``p = (R cos ωt, R sin ωt, z_0)``, ``ω = 2π/T``, at the speed ``v = R ω``, with the yaw
    ``ψ = a sin ωt`` (a 3D form of the paper's Section 6 circle); ``duration`` defaults to two periods."""
    if not radius > 0:
        raise UsageError(f"quad3d circle: radius must be positive, got {radius}")
    w = 2 * math.pi / period

    def expr(t):
        return ca.vertcat(radius * ca.cos(w * t), radius * ca.sin(w * t), altitude + 0 * t,
                          yaw_amplitude * ca.sin(w * t))

    return Reference("circle", 4, duration if duration is not None else 2 * period, expr,
                     f"horizontal circle of radius {radius} m at {radius * w:.3g} m/s (period {period:g} s), "
                     f"altitude {altitude} m, yaw {yaw_amplitude} sin(2πt/T) rad")


def lissajous3d(period: float, A: float = 1.5, B: float = 0.75, C: float = 0.2, yaw_amplitude: float = 0.5,
                altitude: float = 1.0, duration: float | None = None) -> Reference:
    """A 3D Lissajous figure ``p = (A sin ωt, B sin 2ωt, z_0 + C sin 3ωt)``, ``ω = 2π/T``, with the yaw
    ``ψ = a sin ωt``; its peak speed is ``ω √(A² + 4B² + 9C²)`` (at t = 0); ``duration`` defaults to one period."""
    w = 2 * math.pi / period

    def expr(t):
        return ca.vertcat(A * ca.sin(w * t), B * ca.sin(2 * w * t), altitude + C * ca.sin(3 * w * t),
                          yaw_amplitude * ca.sin(w * t))

    vmax = w * math.sqrt(A**2 + 4 * B**2 + 9 * C**2)
    return Reference("lissajous", 4, duration if duration is not None else period, expr,
                     f"Lissajous (A sin ωt, B sin 2ωt, z0 + C sin 3ωt), A={A}, B={B}, C={C} m, period {period} s, "
                     f"peak speed {vmax:.3g} m/s, yaw {yaw_amplitude} sin ωt rad")


REFERENCES = {"circle": circle3d, "lissajous": lissajous3d}

#: the references of each vehicle: the Crazyflie (30 g, motors of 72 ms) flies smaller, slower ones (tilt < 20°)
REFERENCE_PARAMS = {
    "hummingbird": {"circle": ({"radius": 1.5, "yaw_amplitude": 0.5}, 3.4),  # 2.77 m/s
                    "lissajous": ({"A": 1.5, "B": 0.75, "C": 0.2, "yaw_amplitude": 0.5}, 6.0)},
    "crazyflie": {"circle": ({"radius": 0.5, "yaw_amplitude": 0.3}, 3.2),  # 0.98 m/s
                  "lissajous": ({"A": 0.5, "B": 0.25, "C": 0.1, "yaw_amplitude": 0.3}, 4.0)},
}


def _references(vehicle: str) -> list[ReferenceConfig]:
    rp = REFERENCE_PARAMS[vehicle]
    c, T = rp["circle"]
    lp, lT = rp["lissajous"]
    return [ReferenceConfig(name="circle", period=T, duration=2 * T, params=dict(c)),
            ReferenceConfig(name="lissajous", period=lT, params=dict(lp))]


#: the flatness controller's largest bandwidth per vehicle, rad/s (ClosedLoopConfig.bandwidth_max)
BANDWIDTH_MAX = {"hummingbird": 15.0, "crazyflie": 4.0}  # the Crazyflie: 6 rad/s diverged (72 ms motors)

#: random-input data around hover (the paper's Appendix): the state box over the plant view (p, v, η, η̇)
X0_BOX = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2, math.pi, 0.5, 0.5, 0.5]


def _config(vehicle: str, description: str) -> ExperimentConfig:
    v = VEHICLES[vehicle]
    mg = v["mass"] * G
    return ExperimentConfig(
        system="quad3d", name=vehicle, description=description,
        params={"vehicle": vehicle},
        # the lower-triangular residual on the velocity block, reading x_2 = (v, ψ̇): rotor drag, induced drag and
        # translational lift seen as functions of the velocity, the rotors' yaw damping of ψ̇ (their attitude and
        # thrust dependence is what Definition 1 cannot represent)
        residual={2: [2]},
        # 40 SE3Control flights of 10 s (data_source "flights"); the boxes are the random-input option's
        data=DataConfig(
            n_trajectories=40, duration=10.0, dt=0.01, measurement_noise=1e-3,
            x0_low=[-b for b in X0_BOX], x0_high=list(X0_BOX),
            u_low=[0.8 * mg, -5.0, -5.0, -2.0], u_high=[1.2 * mg, 5.0, 5.0, 2.0],
        ),
        # every reference with no wind and in a constant 2 m/s wind with Dryden gusts
        plant_conditions={"wind": {"wind": [2.0, 0.0, 0.0], "gusts": 1.0}},
        all_parts=["open-loop", "closed-loop", "baselines"],
        # 4 inputs (v, ψ̇), 4 outputs: a wider network than quad2d's [32].  Every flight is also added rotated about
        # the vertical three times (the yaw symmetry, train.augment): without it the fit depends on the heading of
        # the velocity, which RotorPy's aerodynamics do not, and flies a circle with an oscillating vertical force
        train=TrainConfig(hidden=[64, 64], activation="gelu", lr=3e-3, weight_decay=3e-6, batch_size=256,
                          epochs=40, val_fraction=0.2, targets="rk4", augment=3),
        references=_references(vehicle),
        # the open loop of a free-flying quadrotor: an acceleration error grows as t² in position and the attitude
        # drifts under the held moments; over the first second the learned model's error grew tenfold after 0.5 s
        # (0.008 m at 0.5 s, 0.076 m at 1 s on the circle, 5 seeds), so the stated horizon is 0.5 s
        open_loop=OpenLoopConfig(duration=0.5, horizons=[0.25]),
        closed_loop=ClosedLoopConfig(
            meas_noise_std=[1e-3] * 12, input_noise_std=[1e-2 * mg, 1e-2, 1e-2, 1e-2],
            # RotorPy's motors lag (τ_m = 5 ms on the Hummingbird) and the plant view holds η̈ while the simulator
            # holds the moment: in a sweep (seed 0, both references) 20 rad/s diverged with learned models and
            # 31 rad/s (the reference rule's floor) with the nominal one; 15 rad/s kept every run stable
            bandwidth_max=BANDWIDTH_MAX[vehicle],
            # every closed loop starts at a hover and accelerates onto the reference over 2 s (Reference.from_rest).
            # Started on the moving reference, the plant's state is the nominal model's (RotorPy has no analytic
            # flat map), which RotorPy's drag does not hold: the learned model saw an acceleration error of about
            # 0.8 m/s² at its first update, answered it with 150 rad/s² of angular acceleration (a scratch probe of
            # seed 0), and with a filter as fast as the controller lost the Lissajous figure in the wind on 4 of 5 seeds
            lead_in=2.0,
            # the Kalman filter as fast as the controller (the design's own pick, 0.5 of the bandwidth, minimises
            # the spread of the noise alone; the model's error, which a faster filter rejects sooner, sets the
            # error here: docs/quad3d.md, "The Kalman filter's speed")
            estimator_speed=1.0,
            # Gauss-Newton Hessian, the step and its Jacobian compiled to C with the network's weights as parameters
            # (one build for every seed): 79 ms per update (5 seeds, whole references) against 1.09 s for the exact
            # Hessian interpreted (one-second run; a scratch comparison on the circle's first 0.3 s gave the same
            # tracking error to 7 digits).  The C build of the exact Hessian (a 64×64 network
            # through RK4 differentiated twice) took more than 20 GB of memory at -O0 and was stopped.  The paper's
            # NMPC (row nmpc-paper: its 0.2 s horizon and its cost on the raw input) does not converge with this
            # Hessian (191-352 solver failures over 5 seeds per reference, and lost loops, in the run at 7cf89e7);
            # interpreted with the exact one it took 1.71 s per update, which 12,800 updates per row cannot afford
            nmpc=NMPCConfig(horizon=20, dt=0.01, substeps=1, track=[1.0, 1.0], R=1e-3, hessian="gauss-newton",
                            jit="on"),
            # the fast NMPC of a Gauss-Newton NMPC is one real-time iteration per update, which diverged on the
            # circle; the strong NMPC above is the fast one here
            fast_nmpc=False,
        ),
    )


class Quad3D(SystemPlugin):
    """A 3D quadrotor, thrust extended twice and yaw extended to relative degree 4, flown on RotorPy."""

    name = "quad3d"
    params_model = Quad3DParams
    description = "3D quadrotor (ZYX Euler angles), real plant RotorPy's Multirotor (motors, rotor drag, wind)"
    default_config = "hummingbird"

    def configs(self) -> dict[str, ExperimentConfig]:
        """``hummingbird`` (the default; RotorPy's AscTec Hummingbird, 0.5 kg) and ``crazyflie`` (30 g)."""
        return {
            "hummingbird": _config("hummingbird", "RotorPy's AscTec Hummingbird (0.5 kg), aerodynamics on; "
                                                  "references at up to 2.8 m/s"),
            "crazyflie": _config("crazyflie", "RotorPy's Crazyflie 2.0 (30 g, motors of 72 ms), aerodynamics on; "
                                              "smaller, slower references"),
        }

    def build(self, config: ExperimentConfig) -> PureFeedbackSystem:
        """The nominal model (module docstring) from the configuration's parameters; needs no RotorPy."""
        return nominal_system(config.params)

    def reference(self, rc: ReferenceConfig, config: ExperimentConfig) -> Reference:
        """``circle`` (:func:`circle3d`) and ``lissajous`` (:func:`lissajous3d`); other names as the base class."""
        if rc.name not in REFERENCES:
            return super().reference(rc, config)
        import inspect

        builder = REFERENCES[rc.name]
        takes = [n for n in inspect.signature(builder).parameters if n not in ("period", "duration")]
        unknown = sorted(set(rc.params) - set(takes))
        if unknown:
            raise UsageError(f"system quad3d: reference {rc.name!r} takes no parameter {unknown[0]!r}; "
                             f"{rc.name} takes {', '.join(takes)} (besides period and duration)")
        return builder(rc.period, duration=rc.duration, **rc.params)

    def true_plant(self, config: ExperimentConfig):
        """RotorPy's Multirotor flown through the plant view (:class:`flatres_quad3d.rotorpy_plant.RotorPyPlant`),
        with the configuration's nominal inertia in the mapping ``η̈ ↦`` body moment."""
        try:
            import rotorpy  # noqa: F401
        except ImportError:
            raise UsageError("system quad3d: its real plant is RotorPy's multirotor, which is not installed; "
                             "install it with pip install 'flatres[rotorpy]'") from None
        from .rotorpy_plant import RotorPyPlant

        P = _params(config)
        return RotorPyPlant(vehicle=P.vehicle, inertia=(P.Ixx, P.Iyy, P.Izz))

    def collect_data(self, config: ExperimentConfig, seed: int):
        """The training data as a user records it (``params.data_source = "flights"``): RotorPy's ``SE3Control``
        flies ``data.n_trajectories`` random minimum-snap trajectories of ``data.duration`` s each
        (:func:`flatres_quad3d.rotorpy_plant.collect_flights`), recorded every ``data.dt`` with
        ``data.measurement_noise``; ``"random"``: ``None``, the framework's random-input protocol on the data box."""
        P = _params(config)
        if P.data_source == "random":
            return None
        from .rotorpy_plant import collect_flights

        d = config.data
        lo = min(0.5, P.flight_speed_max)
        return collect_flights(self.true_plant(config), d.n_trajectories, d.duration, dt=d.dt, seed=int(seed),
                               speed=(lo, P.flight_speed_max), noise_std=d.measurement_noise)

    def baseline_controllers(self, config: ExperimentConfig) -> dict:
        """``se3``: RotorPy's own geometric controller ``SE3Control`` (Lee, Leok, McClamroch 2010) on the same
        reference, plant, noise and start (:func:`flatres_quad3d.rotorpy_plant.se3_controller`)."""
        from .rotorpy_plant import se3_controller

        P = _params(config)

        def make(system, reference, dt):
            return se3_controller(P.vehicle, (P.Ixx, P.Iyy, P.Izz), reference, dt)

        return {"se3": make}

    def check_region(self, config: ExperimentConfig) -> dict[str, tuple[float, float]]:
        """A box where F > 0 and |φ|, |θ| < π/3: h_2 inverts f̄_2 there (Assumptions 2, 3)."""
        P = _params(config)
        mg = float(P.mass * P.g)
        a = math.pi / 3
        return {"px": (-2, 2), "py": (-2, 2), "pz": (-2, 2), "psi": (-math.pi, math.pi),
                "vx": (-3, 3), "vy": (-3, 3), "vz": (-3, 3), "psidot": (-2, 2),
                "F": (0.5 * mg, 2.0 * mg), "phi": (-a, a), "theta": (-a, a), "psiddot": (-5, 5),
                "Fdot": (-5 * mg, 5 * mg), "phidot": (-3, 3), "thetadot": (-3, 3), "psi3": (-10, 10),
                "Fddot": (-20 * mg, 20 * mg), "phiddot": (-20, 20), "thetaddot": (-20, 20), "psi4": (-20, 20)}


@hookimpl
def flatres_systems():
    """Register the 3D quadrotor."""
    return [Quad3D()]
