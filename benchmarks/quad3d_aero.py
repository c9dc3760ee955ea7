"""What a learned lower-triangular residual captures of RotorPy's aerodynamics along quad3d's references.

    python benchmarks/quad3d_aero.py MODEL.pt [--config hummingbird] [--points 60]

``MODEL.pt`` is a checkpoint of ``flatres train quad3d`` or of ``flatres reproduce quad3d`` (``DIR/models/``).
Along each reference, at ``--points`` times, the script evaluates RotorPy's aerodynamic acceleration at the
reference's own state (the nominal flat map of the jet, Theorem 3 with Δ̂ = 0; rotor speeds at the thrust
``F``, body rates zero): the body-frame wrench of ``Multirotor.compute_body_wrench`` minus the rotors' thrust,
rotated to the world and divided by the mass.  Against it, the learned residual's velocity block
``Δ̂_2``.  It prints, per reference, the rms of RotorPy's aerodynamic acceleration, the rms of what the learned
residual leaves of it, and both at the reference's first point, then the learned yaw-acceleration residual at
yaw rates of ±0.5 and ±1 rad/s (RotorPy's rotor drag damps a yaw rate).
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv=None) -> int:
    """Run the comparison of the module docstring and print it."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("--config", default="hummingbird")
    ap.add_argument("--points", type=int, default=60)
    args = ap.parse_args(argv)
    from scipy.spatial.transform import Rotation

    from flatres.checkpoints import load_checkpoint
    from flatres.flatmap import compose
    from flatres.plugins import get_system, real_plant

    plugin = get_system("quad3d")
    cfg = plugin.config(args.config)
    system = plugin.build(cfg)
    vehicle = real_plant(plugin, cfg, "the comparison")._vehicle()
    res, _ = load_checkpoint(args.model)
    delta = res.function(system.r)
    nominal = compose(system, None)
    for ref in plugin.references(cfg):
        t = np.linspace(0.0, ref.duration, args.points)
        X, _ = nominal.state_and_input(ref.jet(t, system.r))
        true, learned = [], []
        for x in X:
            v, psi, F, phi, theta = x[4:7], x[3], x[8], x[9], x[10]
            R = Rotation.from_euler("ZYX", [psi, theta, phi]).as_matrix()
            w = np.sqrt(F / (vehicle.num_rotors * vehicle.k_eta))
            FB, _ = vehicle.compute_body_wrench(np.zeros(3), np.full(vehicle.num_rotors, w), R.T @ v)
            true.append((R @ FB - R @ np.array([0.0, 0.0, vehicle.num_rotors * vehicle.k_eta * w ** 2]))
                        / vehicle.mass)
            learned.append(np.asarray(delta(x)).ravel()[4:7])
        A, D = np.array(true), np.array(learned)
        rms = float(np.sqrt((A ** 2).sum(1).mean()))
        left = float(np.sqrt(((A - D) ** 2).sum(1).mean()))
        print(f"{ref.name}: RotorPy's aerodynamic acceleration rms {rms:.3g} m/s², the learned residual leaves "
              f"{left:.3g} m/s² ({left / rms:.0%}); at t = 0 RotorPy {np.round(A[0], 3).tolist()}, learned "
              f"{np.round(D[0], 3).tolist()} m/s²")
    x = np.zeros(system.n)
    x[2], x[8] = 1.0, vehicle.mass * 9.81
    for rate in (-1.0, -0.5, 0.5, 1.0):
        x[7] = rate
        print(f"learned yaw-acceleration residual at psidot = {rate:+.1f} rad/s: "
              f"{float(np.asarray(delta(x)).ravel()[7]):+.3f} rad/s²")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
