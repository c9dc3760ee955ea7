"""A third-party flatres plugin whose real plant is a Python step function, not a CasADi model.

A cart on a rail, ``q̈ = a / mass`` nominally; the real cart (``cart_step``, plain numpy) also feels quadratic air
drag on its speed relative to a wind, ``−c |q̇ − w| (q̇ − w)``, integrated by its own sub-steps.  The plugin has no
analytic true residual: flatres learns the drag from the cart's data and reports no ``true`` rows.  The
configuration runs every reference with no wind and again in a wind of 0.5 m/s (``plant_conditions``).
"""

# --8<-- [start:plant]
import math

import casadi as ca
import numpy as np

from flatres.config import (
    ClosedLoopConfig,
    DataConfig,
    ExperimentConfig,
    NMPCConfig,
    ReferenceConfig,
)
from flatres.plant import FunctionPlant
from flatres.plugins import SystemPlugin, hookimpl
from flatres.reference import Reference
from flatres.symmetry import Symmetry
from flatres.system import PureFeedbackSystem

MASS, DRAG = 2.0, 0.4  # kg, and the real cart's drag coefficient c (kg/m)


def cart_step(x, u, dt, wind=0.0):
    """The real cart over ``dt``, the force ``u`` held: 20 semi-implicit Euler steps."""
    q, v = float(x[0]), float(x[1])
    h = dt / 20
    for _ in range(20):
        rel = v - wind
        v += h * (u[0] / MASS - DRAG / MASS * abs(rel) * rel)
        q += h * v
    return np.array([q, v])
# --8<-- [end:plant]


class WindCart(SystemPlugin):
    """A cart, ``x_1 = q``, ``x_2 = q̇``, ``u = a`` (Assumption 1, m = 1, r = 2), whose real plant steps itself."""

    name = "windcart"
    description = "cart with air drag and wind, real plant a Python step function (external plant example)"
    default_config = "default"

    def configs(self):
        """One configuration: the drag is learned on block 2 from x_2; references run without and with wind."""
        return {"default": ExperimentConfig(
            system="windcart", name="default", residual={2: [2]},
            data=DataConfig(n_trajectories=60, duration=0.3, x0_low=[-1, -1.5], x0_high=[1, 1.5],
                            u_low=[-3], u_high=[3]),
            references=[ReferenceConfig(name="sine", period=4.0)],
            plant_conditions={"wind": {"wind": 0.5}},
            closed_loop=ClosedLoopConfig(continuous_poles=[-4.0, -5.0], flat_state="forward-map",
                                         meas_noise_std=[1e-3, 1e-3],
                                         nmpc=NMPCConfig(horizon=20, track=[1.0, 1.0], R=1e-4)))}

    def build(self, config):
        """The nominal cart ``q̈ = a / mass`` in pure-feedback form with its inverse maps (Assumption 3)."""
        return PureFeedbackSystem(
            name="windcart", m=1, r=2,
            f_bar=(lambda xs: xs[1], lambda xs: xs[2] / MASS),
            h=(lambda xs, xd: xd, lambda xs, xd: MASS * xd),
            substate_names=(("q",), ("qd",)), input_names=("a",),
            units={"q": "m", "qd": "m/s", "a": "N"},
            # the rail is the same everywhere: a shifted run is a run (flatres check verifies it on cart_step)
            symmetries=(Symmetry("rail", lambda x, a: ca.vertcat(x[0] + a, x[1]), low=-1.0, high=1.0,
                                 reason="neither the drag nor the wind depends on where the cart is"),))

    # --8<-- [start:true_plant]
    def true_plant(self, config):
        """The real cart: ``cart_step`` as an external plant, the wind its condition."""
        return FunctionPlant(cart_step, ("q", "qd"), ("a",),
                             description="numpy cart with air drag",
                             conditions={"wind": 0.0})
    # --8<-- [end:true_plant]

    def check_region(self, config):
        """The whole box: the nominal model is linear."""
        return {"q": (-1, 1), "qd": (-1.5, 1.5), "a": (-3, 3)}

    def reference(self, rc, config):
        """``y_ref(t) = 0.8 sin(2π t / period)``."""
        w = 2 * math.pi / rc.period
        return Reference("sine", 1, rc.duration or rc.period, lambda t: 0.8 * ca.sin(w * t))


@hookimpl
def flatres_systems():
    """Register the cart."""
    return [WindCart()]
