"""A third-party flatres plugin: the double integrator with a drag residual, m = 1, r = 2.

The tutorial "Writing a system plugin" of the flatres documentation includes this file; the test suite installs
this package (``pip install docs/examples/flatres-dint``) and runs the command line on it.
"""

import math

import casadi as ca

from flatres.config import ClosedLoopConfig, DataConfig, ExperimentConfig, NMPCConfig, ReferenceConfig
from flatres.plugins import SystemPlugin, hookimpl
from flatres.reference import Reference
from flatres.residual import AnalyticResidual, ResidualStructure
from flatres.system import PureFeedbackSystem


class DoubleIntegrator(SystemPlugin):
    """The nominal model q̈ = 2a in pure-feedback form (Assumption 1), x_1 = q, x_2 = q̇, u = a; the "real"
    system has a drag Δ_2(q̇) = −0.3 q̇ on block 2 (Definition 1)."""

    name = "dint"
    description = "double integrator with linear drag (the plugin tutorial's example)"
    default_config = "default"

    def configs(self):
        return {"default": ExperimentConfig(
            system="dint", name="default",
            residual={2: [2]},                      # learn Δ_2(x_2): block 2 reads sub-state 2
            data=DataConfig(n_trajectories=50, duration=0.2,          # dt defaults to 0.01 s
                            x0_low=[-1, -1], x0_high=[1, 1],          # plant state box (q, qd)
                            u_low=[-1], u_high=[1]),                  # plant input box (a)
            references=[ReferenceConfig(name="sine", period=6.0)],   # train: the TrainConfig defaults
            closed_loop=ClosedLoopConfig(           # optional: what --part closed-loop needs
                continuous_poles=[-2.0, -3.0],      # the chain q'' = nu, time constants 0.5 s and 0.33 s
                flat_state="forward-map",           # the whole state is measured: no observer
                meas_noise_std=[1e-3, 1e-3],        # per plant state (q, qd)
                nmpc=NMPCConfig(horizon=20, track=[1.0, 1.0], R=1e-4)))}   # 20 steps of 0.01 s

    def build(self, config):
        return PureFeedbackSystem(
            name="dint", m=1, r=2,
            f_bar=(lambda xs: xs[1],                # block 1: x_2
                   lambda xs: 2.0 * xs[2]),         # block 2: 2 u
            h=(lambda xs, xd: xd,                   # inverse map 1: x_2 = xdot_1
               lambda xs, xd: xd / 2.0),            # inverse map 2: u = xdot_2 / 2
            substate_names=(("q",), ("qd",)), input_names=("a",))

    def true_residual(self, config):
        # Δ_2(x_2) = −0.3 x_2; the callable receives exactly the sub-states of its block
        return AnalyticResidual(ResidualStructure(r=2, blocks={2: (2,)}), 1, {2: lambda v: -0.3 * v})

    def check_region(self, config):
        return {"q": (-1, 1), "qd": (-1, 1), "a": (-1, 1)}

    def reference(self, rc, config):
        # a reference the framework does not know: y_ref(t) = sin(2π t / period), for the reference's
        # duration (one period, or what --duration sets), not for its period
        w = 2 * math.pi / rc.period
        duration = rc.duration if rc.duration is not None else rc.period
        return Reference("sine", 1, duration, lambda t: ca.sin(w * t))


@hookimpl
def flatres_systems():
    return [DoubleIntegrator()]
