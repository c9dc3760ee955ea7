"""Planar quadrotor with drag: the paper's running example (eq. ``2dquad``) and its experiment (Section 6).

Pure-feedback form with the thrust extended twice (m = 2, r = 4):
``x_1 = p``, ``x_2 = v``, ``x_3 = (F, θ)``, ``x_4 = (Ḟ, ω)``, ``u = (F̈, τ)``.
Plant view: state ``(p, v, θ, ω)``, input ``(F, τ)``.

True residual on the velocity block (eq. ``2d-quad-disturbance``):
``Δ_2(v) = Δ^r(v) − C_p ‖v‖ v``, rotor drag ``Δ^r = −C_r v_x e_x`` (configuration
``paper``, the published implementation) or ``−C_r v`` (``paper-text``).
``‖v‖`` is written ``sqrt(v·v + ε²)`` with ``ε = 1e-6`` m/s so that its derivative
exists at ``v = 0`` (CasADi's ``norm_2`` has a NaN derivative there); this
changes the drag by at most ``C_p ε ‖v‖``.
"""

from __future__ import annotations

import math
from typing import Literal

import casadi as ca
from pydantic import BaseModel, ConfigDict, NonNegativeFloat, PositiveFloat

from flatres.config import (
    AdaptationExperimentConfig,
    ClosedLoopConfig,
    DataConfig,
    DriftConfig,
    ExperimentConfig,
    NMPCConfig,
    PaperFigure,
    ReferenceConfig,
    TrainConfig,
)
from flatres.plugins import SystemPlugin, hookimpl
from flatres.residual import AnalyticResidual, ResidualStructure
from flatres.system import PlantView, PureFeedbackSystem, SingularSet

NORM_EPS = 1e-6


def smooth_norm(v, eps: float = NORM_EPS):
    """``sqrt(v·v + ε²)``: ``‖v‖`` with a derivative at ``v = 0`` (CasADi's norm_2 has a NaN derivative at zero)."""
    return ca.sqrt(ca.dot(v, v) + eps**2)


G = 9.81
X0_BOX = [1.0, 1.0, 0.5, 0.5, 0.05, 0.1]  # p_x, p_y, v_x, v_y, θ, ω
#: closed loop as the published implementation ran it: discrete poles per axis of the
#: 4-state chain discretised exactly at 0.01 s, noise on every state and on (F, τ)
CONTROLLER_POLES = [0.99, 0.978, 0.98, 0.991]
OBSERVER_POLES = [0.45, 0.55, 0.4, 0.5]
NOISE = {"meas_noise_std": [1e-3] * 6, "input_noise_std": [1e-2, 1e-3]}


#: the published implementation run on this machine class (float32 torch)
PUBLISHED = {
    "paper": {("circle", "nominal"): 0.3123, ("lemniscate", "nominal"): 0.2382, ("circle", "true"): 6.8e-7,
              ("lemniscate", "true"): 4.4e-6, ("circle", "learned"): (0.0285, 0.0065),
              ("lemniscate", "learned"): (0.0462, 0.0014)},
    "paper-text": {("circle", "nominal"): 0.3203, ("lemniscate", "nominal"): 0.2385, ("circle", "true"): 2.2e-6,
                   ("lemniscate", "true"): 1.4e-5, ("circle", "learned"): 0.0159, ("lemniscate", "learned"): 0.0599},
}


def _paper_figures(config_name: str) -> list[PaperFigure]:
    if config_name not in PUBLISHED:
        return []
    t1 = "paper, Table 1"
    src = "published implementation, this machine class, seeds 0-2" if config_name == "paper" else \
        "published implementation, this machine class, seeds 0-1"
    pub = []
    for (ref, model), v in PUBLISHED[config_name].items():
        mean, std = v if isinstance(v, tuple) else (v, None)
        pub.append(PaperFigure(reference=ref, model=model, mean=mean, std=std, source=src))
    t2 = "paper, Table 2"
    table2 = [
        PaperFigure(reference="circle", model="flat-nominal", mean=0.0478, source=t2),
        PaperFigure(reference="circle", model="flat-learned", mean=0.0051, std=0.0009, source=t2),
        PaperFigure(reference="circle", model="nmpc-paper", mean=0.0062, std=0.0001, source=t2),
        PaperFigure(reference="lemniscate", model="flat-nominal", mean=0.0258, source=t2),
        PaperFigure(reference="lemniscate", model="flat-learned", mean=0.0061, std=0.0008, source=t2),
        PaperFigure(reference="lemniscate", model="nmpc-paper", mean=0.0063, std=0.0001, source=t2),
        # time per control update (s): the paper's text, and the published implementation measured here
        PaperFigure(reference="*", model="time:flat-learned", mean=3.3e-3, std=0.3e-3, source="paper, Section 6.2"),
        PaperFigure(reference="*", model="time:nmpc-paper", mean=85.2e-3, std=1.74e-3, source="paper, Section 6.2"),
    ]
    if config_name == "paper":
        table2 += [
            PaperFigure(reference="*", model="time:flat-learned", mean=3.89e-3, source=src + " (median)"),
            PaperFigure(reference="*", model="time:nmpc-paper", mean=138e-3,
                        source=src + " (median, 20-step horizon)"),
        ]
    return pub + table2 + [
        PaperFigure(reference="circle", model="nominal", mean=0.312, source=t1),
        PaperFigure(reference="circle", model="learned", mean=0.0265, std=0.0058, source=t1),
        PaperFigure(reference="lemniscate", model="nominal", mean=0.238, source=t1),
        PaperFigure(reference="lemniscate", model="learned", mean=0.0417, std=0.0066, source=t1),
        PaperFigure(reference="circle", model="true", mean=1e-5, source="paper, Section 6.1 (upper bound)"),
        PaperFigure(reference="lemniscate", model="true", mean=1e-5, source="paper, Section 6.1 (upper bound)"),
    ]


#: ``--part adaptation`` (flatres.adapt): the parasitic drag ramping from C_p = 0.1 to 0.3 over the run, a wind
#: step of 1 m/s along x at t = 5 s (drag on the air-relative velocity: still lower-triangular), and no drift
ADAPTATION = AdaptationExperimentConfig(drifts=[
    DriftConfig(name="drag-ramp", before={"C_p": 0.1}, after={"C_p": 0.3}, t_start=0.0, t_end=None),
    DriftConfig(name="wind-step", after={"wind_x": 1.0}, t_start=5.0, t_end=5.0),
    DriftConfig(name="no-drift"),
])


def _config(name: str, description: str, n_traj: int, duration: float, F_low: float, F_high: float,
            rotor_drag: str, targets: str, closed_loop: ClosedLoopConfig) -> ExperimentConfig:
    return ExperimentConfig(
        system="quad2d",
        name=name,
        description=description,
        params={"mass": 1.0, "inertia": 0.1, "g": G, "C_p": 0.1, "C_r": 0.01, "rotor_drag": rotor_drag,
                "F_max": 25.0, "tau_max": 0.5},
        residual={2: [2]},
        data=DataConfig(
            n_trajectories=n_traj, duration=duration, dt=0.01,
            x0_low=[-b for b in X0_BOX], x0_high=list(X0_BOX),
            u_low=[F_low, -0.5], u_high=[F_high, 0.5],
        ),
        train=TrainConfig(hidden=[32], activation="gelu", lr=4e-3, weight_decay=3e-6, batch_size=128,
                          epochs=20, val_fraction=0.2, targets=targets),
        references=[ReferenceConfig(name="circle", period=14.0),
                    ReferenceConfig(name="lemniscate", period=14.0, params={"a": 1.0, "b": 0.6})],
        closed_loop=closed_loop,
        paper_figures=_paper_figures(name),
        adaptation=ADAPTATION,
    )


def _body_drag() -> ExperimentConfig:
    """``body-drag``: the `paper` protocol with the rotor drag in the body frame (a disturbance that reads the
    attitude θ ∈ x_3, so it is not lower-triangular); the learned model is the best lower-triangular one,
    Δ̂_2(x_1, x_2), and the paper's figures do not apply."""
    base = _config(
        "body-drag", "paper protocol, rotor drag in the body frame: the true residual reads the attitude and is not "
        "lower-triangular (Definition 1); learned: the best lower-triangular model Δ̂_2(p, v)",
        5000, 0.3, 0.9 * G, 1.1 * G, "body", "rk4",
        ClosedLoopConfig(controller_poles=CONTROLLER_POLES, observer_poles=OBSERVER_POLES, **NOISE,
                         nmpc=NMPCConfig(horizon=20, dt=0.01, substeps=1, track=[1.0, 1.0], R=1e-3)))
    return base.model_copy(update={"residual": {2: [1, 2]}, "paper_figures": [],
                                   "params": {**base.params, "d_x": 0.3, "d_z": 0.05}})


class Quad2DParams(BaseModel):
    """Parameters of the planar quadrotor (eq. ``2dquad``) and its true residual (eq. ``2d-quad-disturbance``)."""

    model_config = ConfigDict(extra="forbid")

    mass: PositiveFloat = 1.0  #: m, kg
    inertia: PositiveFloat = 0.1  #: I, kg m²
    g: PositiveFloat = G  #: m/s²
    C_p: NonNegativeFloat = 0.1  #: parasitic drag coefficient, 1/m
    C_r: NonNegativeFloat = 0.01  #: rotor drag coefficient, 1/s
    rotor_drag: Literal["x", "isotropic", "body"] = "x"  #: Δ^r on v_x only (published code), on v, or body frame
    d_x: NonNegativeFloat = 0.3  #: body-frame rotor drag across the thrust axis (``rotor_drag = "body"``), 1/s
    d_z: NonNegativeFloat = 0.05  #: body-frame rotor drag along the thrust axis, 1/s
    wind_x: float = 0.0  #: wind velocity w along x, m/s: the drag acts on the air-relative velocity v − w
    wind_y: float = 0.0  #: wind velocity w along y (up), m/s
    F_max: PositiveFloat = 25.0  #: thrust limit of the plant, N
    tau_max: PositiveFloat = 0.5  #: torque limit of the plant, N m


class Quad2D(SystemPlugin):
    """The planar quadrotor of the paper (eq. ``2dquad``), thrust dynamically extended twice."""

    name = "quad2d"
    params_model = Quad2DParams
    description = "planar quadrotor with rotor and parasitic drag (Yang, Welde, Matni, eq. 2dquad)"
    default_config = "paper"

    def configs(self) -> dict[str, ExperimentConfig]:
        """``paper`` (the published implementation's settings, which produced the tables) and ``paper-text``."""
        return {
            "paper": _config(
                "paper", "settings of the published implementation, which produced the paper's tables",
                5000, 0.3, 0.9 * G, 1.1 * G, "x", "rk4",
                ClosedLoopConfig(
                    design="paper", controller_poles=CONTROLLER_POLES, observer_poles=OBSERVER_POLES, **NOISE,
                    nmpc=NMPCConfig(horizon=20, dt=0.01, substeps=1, track=[1.0, 1.0], R=1e-3),
                )),
            "paper-text": _config(
                "paper-text", "settings as the paper's text describes them", 3000, 0.5, 8.98, 10.98,
                "isotropic", "euler",
                ClosedLoopConfig(
                    design="paper", gains=[3.96, 12.08, 13.16, 6.03], observer_poles=OBSERVER_POLES, **NOISE,
                    nmpc=NMPCConfig(horizon=100, dt=0.01, substeps=1, track=[1.0], R=1e-3, terminal=1.0),
                )),
            "body-drag": _body_drag(),
        }

    def build(self, config: ExperimentConfig) -> PureFeedbackSystem:
        """The planar quadrotor in pure-feedback form (eq. 2dquad), thrust extended twice, with its plant view."""
        P = config.params
        mass, inertia, g = float(P["mass"]), float(P["inertia"]), float(P["g"])
        if mass <= 0 or inertia <= 0:
            raise ValueError(f"quad2d: mass and inertia must be positive, got {mass}, {inertia}")

        def f1(xs):
            """f̄_1: ṗ = v (eq. 2dquad)."""
            return xs[1]

        def f2(xs):
            """f̄_2: v̇ = (−F sin θ, F cos θ − m g) / m (eq. 2dquad)."""
            F, th = xs[2][0], xs[2][1]
            return ca.vertcat(-F * ca.sin(th), F * ca.cos(th) - mass * g) / mass

        def f3(xs):
            """f̄_3: (Ḟ, θ̇) = x_4 (eq. 2dquad)."""
            return xs[3]

        def f4(xs):
            """f̄_4: (F̈, ω̇) = (u_1, τ / I) (eq. 2dquad)."""
            return ca.vertcat(xs[4][0], xs[4][1] / inertia)

        def h1(xs, xd):
            """h_1(x_1, ẋ_1) = ẋ_1 (Section 4 example)."""
            return xd

        def h2(xs, xd):
            """h_2: (F, θ) = (m ‖v̇ + g e_y‖, atan2(−v̇_x, v̇_y + g)), valid for F > 0 (Section 4 example)."""
            return ca.vertcat(mass * ca.sqrt(xd[0] ** 2 + (xd[1] + g) ** 2), ca.atan2(-xd[0], xd[1] + g))

        def h3(xs, xd):
            """h_3(x_1 … x_3, ẋ_3) = ẋ_3 (Section 4 example)."""
            return xd

        def h4(xs, xd):
            """h_4: u = (F̈, I ω̇) from ẋ_4 = (F̈, ω̇) (Section 4 example)."""
            return ca.vertcat(xd[0], inertia * xd[1])

        plant = PlantView(
            state_index=(0, 1, 2, 3, 5, 7),
            input_source=(("x", 4), ("u", 1)),
            state_names=("px", "py", "vx", "vy", "theta", "omega"),
            input_names=("F", "tau"),
            input_lower=(0.0, -float(P["tau_max"])),
            input_upper=(float(P["F_max"]), float(P["tau_max"])),
        )
        return PureFeedbackSystem(
            name="quad2d", m=2, r=4,
            f_bar=(f1, f2, f3, f4), h=(h1, h2, h3, h4),
            substate_names=(("px", "py"), ("vx", "vy"), ("F", "theta"), ("Fdot", "omega")),
            input_names=("Fddot", "tau"),
            plant=plant,
            description=self.description,
            units={"px": "m", "py": "m", "vx": "m/s", "vy": "m/s", "F": "N", "theta": "rad",
                   "Fdot": "N/s", "omega": "rad/s", "Fddot": "N/s²", "tau": "N m"},
            periodic={"theta": 2 * math.pi},
            singular_sets=(SingularSet({"F": 0.0}, reason="det D_(F,θ) f̄_2 = F / m²: no attitude without thrust"),),
        )

    def true_residual(self, config: ExperimentConfig) -> AnalyticResidual:
        """Δ_2(v) = Δ^r(v) − C_p ‖v‖ v (eq. 2d-quad-disturbance) on the velocity block.

        With ``rotor_drag = "body"`` the rotor drag acts in the body frame,
        ``Δ^r = −R(θ) diag(d_x, d_z) R(θ)ᵀ v`` (``R(θ)`` from body to world, body z along the thrust): it reads
        θ, which is in ``x_3``, so this residual is *not* lower-triangular (Definition 1) — the real system is
        simulated with it, but no flat map of ``f̄ + Δ`` exists.
        """
        P = config.params
        C_r, C_p = float(P["C_r"]), float(P["C_p"])
        w = ca.DM([float(P.get("wind_x", 0.0)), float(P.get("wind_y", 0.0))])
        mode = P["rotor_drag"]
        if mode not in ("x", "isotropic", "body"):
            raise ValueError(f"quad2d: rotor_drag must be 'x', 'isotropic' or 'body', got {mode!r}")
        if mode == "body":
            dx, dz = float(P.get("d_x", 0.3)), float(P.get("d_z", 0.05))

            def delta2_body(v, x3):
                """Δ_2 = −R(θ) diag(d_x, d_z) R(θ)ᵀ v_a − C_p ‖v_a‖ v_a, ``v_a = v − w``: body-frame rotor drag (not
                Definition 1)."""
                v = v - w
                c, s_ = ca.cos(x3[1]), ca.sin(x3[1])
                R = ca.vertcat(ca.horzcat(c, -s_), ca.horzcat(s_, c))
                D = ca.diag(ca.vertcat(dx, dz))
                return -ca.mtimes(R, ca.mtimes(D, ca.mtimes(R.T, v))) - C_p * smooth_norm(v) * v

            return AnalyticResidual(ResidualStructure(r=4, blocks={2: (2, 3)}, lower_triangular=False), 2,
                                    {2: delta2_body}, name="quad2d-body-drag")
        mask = ca.DM([1.0, 0.0]) if mode == "x" else ca.DM([1.0, 1.0])

        def delta2(v):
            """Δ_2(v) = −C_r v_a (masked to x for ``rotor_drag='x'``) − C_p ‖v_a‖ v_a (eq. 2d-quad-disturbance) on
            the air-relative velocity ``v_a = v − w`` (``w`` = ``(params.wind_x, params.wind_y)``, zero by default):
            still a function of ``v`` alone, so lower-triangular (Definition 1) for any constant wind."""
            v = v - w
            return -C_r * mask * v - C_p * smooth_norm(v) * v

        return AnalyticResidual(ResidualStructure(r=4, blocks={2: (2,)}), 2, {2: delta2}, name="quad2d-drag")

    def check_region(self, config: ExperimentConfig) -> dict[str, tuple[float, float]]:
        """A box where F > 0 and |θ| < π/2: the region where h_2 inverts f̄_2 (Assumptions 2, 3)."""
        g = float(config.params["g"])
        return {"px": (-1, 1), "py": (-1, 1), "vx": (-1, 1), "vy": (-1, 1),
                "F": (0.5 * g, 2.0 * g), "theta": (-math.pi / 2, math.pi / 2),
                "Fdot": (-5, 5), "omega": (-2, 2), "Fddot": (-10, 10), "tau": (-0.5, 0.5)}


@hookimpl
def flatres_systems():
    """Register the planar quadrotor."""
    return [Quad2D()]
