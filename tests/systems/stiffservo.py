"""A test-local velocity servo much faster than its control rate (m = 1, r = 2).

Pure-feedback form (Assumption 1): ``x_1 = q``, ``x_2 = q̇``, ``u = c``, ``q̈ = (c − q̇)/τ`` with ``τ = 2 ms`` under a
control period of 0.1 s: the mode ``1/τ`` is 50 times the control rate, and one RK4 step of the period amplifies
it about 2e5 times.  The true residual (Definition 1) is a drag ``Δ_2 = −0.1 q̇``.
"""

from __future__ import annotations

import casadi as ca

from flatres.config import ClosedLoopConfig, DataConfig, ExperimentConfig, ReferenceConfig
from flatres.plugins import SystemPlugin
from flatres.reference import Reference
from flatres.residual import AnalyticResidual, ResidualStructure
from flatres.system import PlantView, PureFeedbackSystem

TAU = 0.002


class StiffServo(SystemPlugin):
    name = "test_stiff_servo"
    description = "velocity servo 50 times faster than the control rate"
    default_config = "default"

    def configs(self):
        return {"default": ExperimentConfig(
            system=self.name, name="default", residual={2: [2]},
            data=DataConfig(n_trajectories=10, duration=1.0, dt=0.1, x0_low=[-1, -1], x0_high=[1, 1],
                            u_low=[-1], u_high=[1]),
            references=[ReferenceConfig(name="sine", period=6.0)],
            closed_loop=ClosedLoopConfig(dt=0.1, meas_noise_std=[1e-4, 1e-4], input_noise_std=[1e-4]))}

    def build(self, config):
        return PureFeedbackSystem(
            name=self.name, m=1, r=2, f_bar=(lambda xs: xs[1], lambda xs: (xs[2] - xs[1]) / TAU),
            h=(lambda xs, xd: xd, lambda xs, xd: xs[1] + TAU * xd), substate_names=(("q",), ("qd",)),
            input_names=("c",), plant=PlantView((0, 1), (("u", 0),), ("q", "qd"), ("c",), (-5.0,), (5.0,)))

    def true_residual(self, config):
        return AnalyticResidual(ResidualStructure(r=2, blocks={2: (2,)}), 1, {2: lambda v: -0.1 * v})

    def reference(self, rc, config):
        return Reference("sine", 1, rc.period, lambda t: 0.5 * ca.sin(2 * ca.pi * t / rc.period))
