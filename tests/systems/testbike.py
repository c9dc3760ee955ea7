"""A test-local kinematic bicycle (m = 2, r = 3) whose heading comes from ``atan2`` inside ``h_1``.

Pure-feedback form (Assumption 1): ``x_1 = p``, ``x_2 = (v, θ)``, ``x_3 = (a, φ)``, ``u = (j, σ)``:

* ``ṗ = v (cos θ, sin θ)``, ``(v̇, θ̇) = (a, v tan φ / L)``, ``(ȧ, φ̇) = (j, σ)``;
* ``h_1(ṗ) = (‖ṗ‖, atan2(ṗ_y, ṗ_x))``, ``h_2 = (v̇, atan(L θ̇ / v))``, ``h_3 = ẋ_3``;
* regularity (Assumption 2): ``det D_{x_2} f̄_1 = v``, ``det D_{x_3} f̄_2 = v / (L cos² φ)``: singular at
  ``v = 0`` and where ``|φ| → π/2``.

The heading is declared periodic; the true residual (Definition 1) is rolling resistance and a heading
drift on block 2, actuator lag and steering self-alignment on block 3.
"""

from __future__ import annotations

import math

import casadi as ca

from flatres.config import ClosedLoopConfig, DataConfig, ExperimentConfig, NMPCConfig, ReferenceConfig, TrainConfig
from flatres.plugins import SystemPlugin
from flatres.reference import Reference
from flatres.residual import AnalyticResidual, ResidualStructure
from flatres.system import PlantView, PureFeedbackSystem, SingularSet

WHEELBASE = 0.5
EPS = 1e-6


def line(period: float, v0: float = 1.0, accel: float = 0.0, duration: float | None = None) -> Reference:
    """A straight line ``p(t) = (v0 t + accel t²/2)(cos 0.3, sin 0.3)``: it stops and reverses at ``t = −v0/accel``."""
    c, s = math.cos(0.3), math.sin(0.3)

    def expr(t):
        d = v0 * t + 0.5 * accel * t**2
        return ca.vertcat(c * d, s * d)

    return Reference("line", 2, duration if duration is not None else period, expr, f"line v0={v0}, accel={accel}")


class TestBike(SystemPlugin):
    """The test-local bicycle (module docstring)."""

    name = "testbike"
    description = "kinematic bicycle, m = 2, r = 3, heading through atan2 (test-local)"
    default_config = "default"

    def configs(self):
        """One configuration, ``default``."""
        return {"default": ExperimentConfig(
            system="testbike", name="default",
            params={"c_r": 0.1, "c_d": 0.05, "kappa": 0.06, "k_a": 0.5, "k_phi": 0.3},
            residual={2: [1, 2], 3: [2, 3]},
            data=DataConfig(n_trajectories=600, duration=0.5, dt=0.01,
                            x0_low=[-3, -3, 0.3, -math.pi, -1, -0.5], x0_high=[3, 3, 2.0, math.pi, 1, 0.5],
                            u_low=[-2, -1], u_high=[2, 1]),
            train=TrainConfig(hidden=[16], epochs=5, targets="rk4"),
            references=[ReferenceConfig(name="circle", period=12.0, params={"radius": 2.0}),
                        ReferenceConfig(name="line", period=4.0, params={"v0": 1.0, "accel": 0.2})],
            closed_loop=ClosedLoopConfig(continuous_poles=[-4.0, -5.0, -6.0], observer_poles=[0.3, 0.35, 0.4],
                                         nmpc=NMPCConfig(horizon=20, dt=0.05, track=[1.0], R=1e-5, terminal=1.0)),
        )}

    def build(self, config):
        """The nominal bicycle (module docstring)."""

        def f1(xs):
            v, th = xs[1][0], xs[1][1]
            return ca.vertcat(v * ca.cos(th), v * ca.sin(th))

        def f2(xs):
            v, a, phi = xs[1][0], xs[2][0], xs[2][1]
            return ca.vertcat(a, v * ca.tan(phi) / WHEELBASE)

        def f3(xs):
            return xs[3]

        def h1(xs, xd):
            return ca.vertcat(ca.sqrt(ca.dot(xd, xd) + EPS**2), ca.atan2(xd[1], xd[0]))

        def h2(xs, xd):
            return ca.vertcat(xd[0], ca.atan(WHEELBASE * xd[1] / xs[1][0]))

        def h3(xs, xd):
            return xd

        plant = PlantView(state_index=tuple(range(6)), input_source=(("u", 0), ("u", 1)),
                          state_names=("px", "py", "v", "theta", "a", "phi"), input_names=("jerk", "sigma"),
                          input_lower=(-20.0, -5.0), input_upper=(20.0, 5.0))
        return PureFeedbackSystem(
            name="testbike", m=2, r=3, f_bar=(f1, f2, f3), h=(h1, h2, h3),
            substate_names=(("px", "py"), ("v", "theta"), ("a", "phi")), input_names=("jerk", "sigma"),
            plant=plant,
            units={"px": "m", "py": "m", "v": "m/s", "theta": "rad", "a": "m/s²", "phi": "rad",
                   "jerk": "m/s³", "sigma": "rad/s"},
            periodic={"theta": 2 * math.pi},
            singular_sets=(SingularSet({"v": 0.0}, margin=0.05, reason="det D_x2 f̄_1 = v"),
                           SingularSet({"phi": math.pi / 2}, reason="tan φ"),
                           SingularSet({"phi": -math.pi / 2}, reason="tan φ")))

    def true_residual(self, config):
        """Rolling resistance and drift on block 2, actuator lag and self-alignment on block 3 (Definition 1)."""
        P = config.params

        def d2(p, x2):
            v = x2[0]
            return ca.vertcat(-P["c_r"] * v - P["c_d"] * v * ca.sqrt(v**2 + EPS**2),
                              P["kappa"] * v * (1 + 0.3 * ca.sin(p[0])))

        def d3(x2, x3):
            return ca.vertcat(-P["k_a"] * x3[0], -P["k_phi"] * x3[1])

        return AnalyticResidual(ResidualStructure(r=3, blocks={2: (1, 2), 3: (2, 3)}), 2, {2: d2, 3: d3},
                                name="testbike-drag-lag")

    def check_region(self, config):
        """``v > 0``, ``|φ| < π/2``, the heading over a period."""
        return {"px": (-3, 3), "py": (-3, 3), "v": (0.2, 2.5), "theta": (-math.pi, math.pi), "a": (-2, 2),
                "phi": (-1.2, 1.2), "jerk": (-5, 5), "sigma": (-2, 2)}

    def reference(self, rc, config):
        """``circle`` (built in) or :func:`line`."""
        if rc.name == "line":
            return line(rc.period, duration=rc.duration, **rc.params)
        return super().reference(rc, config)


def flatres_systems():
    """Entry-point hook (when packaged for a subprocess test)."""
    return [TestBike()]
