"""Shared fixtures: every registered system, and random lower-triangular residuals for it."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from flatres.plugins import register, registry
from flatres.residual import NeuralResidual, ResidualStructure, periodic_inputs

from .systems.testbike import TestBike

#: every C build of the suite (and of the commands it starts) at -O0 (flatres.ccode.opt_level): gcc -O2 on a learned
#: quad2d model's flat-MPC update took 97 s against 9.5 s at -O0, and each test's freshly trained model is a new build
#: (on a machine whose cache is empty, the suite took 17 min 47 s with the levels asked for).  The code is slower,
#: which no test times; tests of the levels themselves remove the variable
os.environ.setdefault("FLATRES_CC_OPT", "0")

register(TestBike(), replace=True)  # a system of the tests only: every registry-wide test runs on it too
SYSTEMS = sorted(registry())


@pytest.fixture(params=SYSTEMS)
def plugin(request):
    """Each registered system plugin (the tests iterate the registry, not a list of plugins)."""
    return registry()[request.param]


def random_residual(system, seed: int = 0, scale: float = 0.05, activation: str = "tanh",
                    hidden=(8,), structure: ResidualStructure | None = None) -> NeuralResidual:
    """A random lower-triangular residual, by default full (block i reads x_1 … x_i, Definition 1), outputs of
    size ``scale``; the system's angles enter through (cos, sin) features, as the trainer does."""
    if structure is None:
        structure = ResidualStructure(r=system.r,
                                      blocks={i: tuple(range(1, i + 1)) for i in range(1, system.r + 1)})
    torch.manual_seed(seed)
    res = NeuralResidual(structure, system.m, list(hidden), activation, periodic_inputs(system, structure))
    res.module.double()
    rng = np.random.default_rng(seed)
    for blk in res.module.values():
        n_in = blk.n_features
        blk.set_normalisation(rng.normal(0, 0.1, n_in), rng.uniform(0.5, 2.0, n_in),
                              rng.normal(0, scale, system.m), np.full(system.m, scale))
    return res


#: the test files that take longest, in the order they start (``./run test`` hands whole files to the pytest-xdist
#: workers in collection order, ``--dist loadfile --no-loadscope-reorder``: a long file collected late would run
#: alone at the end).  Measured with ``./run test --durations=0`` on 2 cores; the other files follow in their order.
LONG_FIRST = ("test_properties.py", "test_docs_examples.py", "test_manipulator_arms.py", "test_cli_plugins.py",
              "test_sweep.py", "test_curves.py", "test_baselines.py", "test_planning.py", "test_data.py",
              "test_quad3d_rotorpy.py", "test_external_plant.py", "test_manipulator_mujoco.py")


def pytest_collection_modifyitems(session, config, items):
    """Collect the files of :data:`LONG_FIRST` first (a stable sort: each file keeps its own order)."""
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
