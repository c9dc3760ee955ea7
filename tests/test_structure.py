"""Definition 1: lower-triangular residual structure is enforced by construction."""

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatres.residual import AnalyticResidual, ResidualStructure

from .conftest import random_residual


def test_residual_on_later_substate_is_refused():
    with pytest.raises(ValueError, match=r"block 2 cannot depend on x_3.*Definition 1"):
        ResidualStructure(r=4, blocks={2: (2, 3)})


@pytest.mark.parametrize("blocks, match", [
    ({0: (1,)}, "block 0 does not exist"),
    ({5: (1,)}, "block 5 does not exist"),
    ({2: ()}, "depends on no sub-state"),
    ({2: (1, 1)}, "lists a sub-state twice"),
    ({}, "at least one block"),
])
def test_malformed_structures_are_refused(blocks, match):
    with pytest.raises(ValueError, match=match):
        ResidualStructure(r=4, blocks=blocks)


@given(r=st.integers(1, 5), data=st.data())
@settings(max_examples=60, deadline=None)
def test_structure_valid_iff_lower_triangular(r, data):
    i = data.draw(st.integers(1, r))
    deps = data.draw(st.lists(st.integers(1, r), min_size=1, max_size=r, unique=True))
    if max(deps) <= i:
        s = ResidualStructure(r=r, blocks={i: tuple(deps)})
        assert s.learned_blocks == [i]
    else:
        with pytest.raises(ValueError, match="cannot depend on"):
            ResidualStructure(r=r, blocks={i: tuple(deps)})


def test_analytic_block_only_sees_its_dependencies():
    seen = []

    def d2(*args):
        seen.append(len(args))
        return -0.1 * args[0]

    res = AnalyticResidual(ResidualStructure(r=3, blocks={2: (2,)}), 2, {2: d2})
    x = ca.SX.sym("x", 6)
    xs = [x[0:2], x[2:4], x[4:6]]
    out = res.block(2, xs)
    assert seen == [1]
    assert not ca.depends_on(out, x[4:6]) and not ca.depends_on(out, x[0:2])
    assert res.block(1, xs) is None


def test_residual_jacobian_is_zero_above_block_diagonal(plugin):
    """D_x Δ̂(x) is block lower-triangular for every registered system, and not trivially zero below."""
    system = plugin.build(plugin.config())
    res = random_residual(system, seed=3)
    f = res.function(system.r, system.symbolic)
    x = ca.SX.sym("x", system.n) if system.symbolic is ca.SX else ca.MX.sym("x", system.n)
    J = ca.Function("J", [x], [ca.jacobian(f(x), x)])
    rng = np.random.default_rng(0)
    m, r = system.m, system.r
    for _ in range(5):
        Jn = np.asarray(J(rng.normal(size=system.n)))
        for i in range(r):
            for j in range(r):
                blk = Jn[i * m:(i + 1) * m, j * m:(j + 1) * m]
                if j > i:
                    assert np.all(blk == 0.0), f"Δ_{i + 1} depends on x_{j + 1}"
                else:
                    assert np.any(blk != 0.0), f"Δ_{i + 1} should depend on x_{j + 1} in this test"
