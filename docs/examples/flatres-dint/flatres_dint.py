"""A third-party flatres plugin: a double integrator with a drag residual, m = 1, r = 2.

The tutorial "Writing a system plugin" of the flatres documentation includes this file
section by section; the test suite installs this package (``pip install
docs/examples/flatres-dint``) and runs the command line on it.
"""

# --8<-- [start:imports]
import math

import casadi as ca
from pydantic import BaseModel, ConfigDict, PositiveFloat

from flatres.config import (
    ClosedLoopConfig,
    DataConfig,
    ExperimentConfig,
    NMPCConfig,
    ReferenceConfig,
)
from flatres.plugins import SystemPlugin, hookimpl
from flatres.reference import Reference
from flatres.residual import AnalyticResidual, ResidualStructure
from flatres.system import PureFeedbackSystem

# --8<-- [end:imports]


# --8<-- [start:params]
class DintParams(BaseModel):
    """The parameters of the double integrator: its input gain and the real drag."""

    model_config = ConfigDict(extra="forbid")     # an unknown params.KEY is refused

    gain: PositiveFloat = 2.0                     #: q'' = gain · a in the nominal model
    drag: float = 0.3                             #: the real system's Δ_2 = −drag · q'
# --8<-- [end:params]


# --8<-- [start:class]
class DoubleIntegrator(SystemPlugin):
    """The nominal model q̈ = 2a in pure-feedback form (Assumption 1): x_1 = q,
    x_2 = q̇, u = a; the "real" system has a drag Δ_2(q̇) = −0.3 q̇ on block 2
    (Definition 1)."""

    name = "dint"
    description = "double integrator with linear drag (the plugin tutorial's example)"
    default_config = "default"
    params_model = DintParams                     # typed params, with their defaults
# --8<-- [end:class]

    # --8<-- [start:configs]
    def configs(self):
        return {"default": ExperimentConfig(
            system="dint", name="default",
            residual={2: [2]},                # learn Δ_2(x_2): block 2 reads x_2
            data=DataConfig(n_trajectories=50, duration=0.2,   # dt: 0.01 s by default
                            x0_low=[-1, -1], x0_high=[1, 1],   # plant state box (q, qd)
                            u_low=[-1], u_high=[1]),           # plant input box (a)
            references=[ReferenceConfig(name="sine", period=6.0)],
            # train: the defaults; closed_loop: what --part closed-loop needs
            closed_loop=ClosedLoopConfig(
                continuous_poles=[-2.0, -3.0],   # the chain q'' = nu: 0.5 s and 0.33 s
                flat_state="forward-map",        # the whole state is measured
                meas_noise_std=[1e-3, 1e-3],     # per plant state (q, qd)
                nmpc=NMPCConfig(horizon=20, track=[1.0, 1.0], R=1e-4)))}
    # --8<-- [end:configs]

    # --8<-- [start:build]
    def build(self, config):
        gain = config.params["gain"]              # completed by params_model
        return PureFeedbackSystem(
            name="dint", m=1, r=2,
            f_bar=(lambda xs: xs[1],              # block 1: x_2
                   lambda xs: gain * xs[2]),      # block 2: gain · u
            h=(lambda xs, xd: xd,                 # inverse map 1: x_2 = xdot_1
               lambda xs, xd: xd / gain),         # inverse map 2: u = xdot_2 / gain
            substate_names=(("q",), ("qd",)), input_names=("a",))
    # --8<-- [end:build]

    # --8<-- [start:truth]
    def true_residual(self, config):
        # Δ_2(x_2) = −drag · x_2; the callable gets exactly the sub-states of its block
        drag = config.params["drag"]
        return AnalyticResidual(ResidualStructure(r=2, blocks={2: (2,)}), 1,
                                {2: lambda v: -drag * v})

    def check_region(self, config):
        return {"q": (-1, 1), "qd": (-1, 1), "a": (-1, 1)}
    # --8<-- [end:truth]

    # --8<-- [start:reference]
    def reference(self, rc, config):
        # a reference the framework does not know: y_ref(t) = sin(2π t / period), for
        # the reference's duration (one period, or what --duration sets)
        w = 2 * math.pi / rc.period
        duration = rc.duration if rc.duration is not None else rc.period
        return Reference("sine", 1, duration, lambda t: ca.sin(w * t))
    # --8<-- [end:reference]


# --8<-- [start:hook]
@hookimpl
def flatres_systems():
    return [DoubleIntegrator()]
# --8<-- [end:hook]
