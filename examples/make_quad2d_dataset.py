"""Write the example recorded dataset ``examples/data/quad2d_recorded.csv``.

    .venv/bin/python examples/make_quad2d_dataset.py            # the shipped file
    .venv/bin/python examples/make_quad2d_dataset.py --help     # sizes, noise, output

It plays the part of a recording of the planar quadrotor (the paper's eq. ``2dquad`` with its drag
residual, configuration ``paper``): ``--n-trajectories`` runs of ``--steps`` samples each, started
in the configuration's box ``x(0) ~ U[x_lb, x_ub]``, a fresh input ``u ~ U[u_lb, u_ub]`` held over
each step (the paper's Appendix protocol), but with the irregular clock of a real logger (each step
drawn from ``U[dt (1 − jitter), dt (1 + jitter)]``) and measurement noise on the recorded states:
``σ = 1e-3`` on the positions ``px, py`` (m) and on the angle ``theta`` (rad) by default, none on the
velocities and the rate unless ``--sigma-velocity`` is given.  The plant is integrated with RK4 at
each step's own length; the inputs are recorded as applied (clipped to the plant's limits).

Train on it with ``flatres train quad2d --data examples/data/quad2d_recorded.csv --smoothing savgol``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from flatres.data import Dataset, Trajectory
from flatres.plugins import get_system, real_plant
from flatres.simulate import rk4_step_dt

HERE = Path(__file__).resolve().parent


def make(n_trajectories: int = 20, steps: int = 30, seed: int = 0, jitter: float = 0.1,
         sigma_position: float = 1e-3, sigma_angle: float = 1e-3, sigma_velocity: float = 0.0) -> Dataset:
    """The recorded-like dataset described in the module docstring."""
    plugin = get_system("quad2d")
    cfg = plugin.config("paper")
    system = plugin.build(cfg)
    d = cfg.data
    step = rk4_step_dt(real_plant(plugin, cfg, "making the example dataset"))
    lo, hi = system.plant_input_bounds
    names = system.plant_state_names
    sigma = np.array([{"px": sigma_position, "py": sigma_position, "theta": sigma_angle}.get(n, sigma_velocity)
                      for n in names])
    rng = np.random.default_rng(seed)
    trajectories = []
    for i in range(n_trajectories):
        t = np.round(np.concatenate([[0.0], np.cumsum(d.dt * rng.uniform(1 - jitter, 1 + jitter, size=steps))]), 6)
        dt = np.diff(t)  # a logger's clock of 1 µs resolution
        x = np.empty((steps + 1, len(names)))
        x[0] = rng.uniform(d.x0_low, d.x0_high)
        u = np.clip(rng.uniform(d.u_low, d.u_high, size=(steps, len(d.u_low))), lo, hi)
        for k in range(steps):
            x[k + 1] = np.asarray(step(x[k], u[k], dt[k])).ravel()
        measured = x + sigma * rng.standard_normal(x.shape)
        trajectories.append(Trajectory(t, measured, u, name=str(i)))
    meta = {"system": "quad2d", "config": cfg.name, "seed": seed, "jitter": jitter,
            "sigma": dict(zip(names, sigma.tolist()))}
    return Dataset.from_trajectories(trajectories, meta, state_names=names, input_names=system.plant_input_names,
                                     units=system.units)


def main(argv: list[str] | None = None) -> int:
    """Parse the options and write the file."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(HERE / "data" / "quad2d_recorded.csv"),
                    help="file to write, .csv or .npz (default: examples/data/quad2d_recorded.csv)")
    ap.add_argument("--n-trajectories", type=int, default=20, help="trajectories (default: %(default)s)")
    ap.add_argument("--steps", type=int, default=30, help="steps per trajectory (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    ap.add_argument("--jitter", type=float, default=0.1,
                    help="relative spread of the step lengths around the configuration's dt (default: %(default)s)")
    ap.add_argument("--sigma-position", type=float, default=1e-3, help="noise on px, py in m (default: %(default)s)")
    ap.add_argument("--sigma-angle", type=float, default=1e-3, help="noise on theta in rad (default: %(default)s)")
    ap.add_argument("--sigma-velocity", type=float, default=0.0,
                    help="noise on vx, vy (m/s) and omega (rad/s) (default: %(default)s)")
    a = ap.parse_args(argv)
    data = make(a.n_trajectories, a.steps, a.seed, a.jitter, a.sigma_position, a.sigma_angle, a.sigma_velocity)
    path = data.save(a.out)
    print(f"wrote {path}: {data.n_trajectories} trajectories, {data.n_transitions} transitions")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
