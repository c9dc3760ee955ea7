"""Every case of the bad-input catalogue (tests/catalogue.py) gives its exit code or exception and message;
the docs page "What flatres refuses, and how" is generated from the same table."""

import json
import os
import socket
import time
from pathlib import Path

import casadi as ca
import pytest

from flatres import errors
from flatres.cli import main
from flatres.config import DataConfig, ExperimentConfig, ReferenceConfig
from flatres.plugins import SystemPlugin, register, registry, unregister
from flatres.residual import AnalyticResidual, ResidualStructure
from flatres.system import PureFeedbackSystem

from .catalogue import CASES, render


class DoubleIntegrator(SystemPlugin):
    """q̈ = 2a with a drag residual (m = 1, r = 2); ``wrong_h`` breaks h_2 (Assumption 3)."""

    def __init__(self, name="dint", wrong_h=False):
        self.name, self.wrong_h = name, wrong_h
        self.description = "double integrator (test)"

    def configs(self):
        return {"default": ExperimentConfig(
            system=self.name, name="default", residual={2: [2]},
            data=DataConfig(n_trajectories=30, duration=0.2, x0_low=[-1, -1], x0_high=[1, 1], u_low=[-1],
                            u_high=[1]),
            references=[ReferenceConfig(name="polynomial", period=2.0, params={"c1_2": 0.2, "c1_3": -0.05})])}

    def build(self, config):
        h2 = (lambda xs, xd: xd / 3.0) if self.wrong_h else (lambda xs, xd: xd / 2.0)
        return PureFeedbackSystem(name=self.name, m=1, r=2, f_bar=(lambda xs: xs[1], lambda xs: 2.0 * xs[2]),
                                  h=(lambda xs, xd: xd, h2), substate_names=(("q",), ("qd",)), input_names=("a",))

    def true_residual(self, config):
        return AnalyticResidual(ResidualStructure(r=2, blocks={2: (2,)}), 1, {2: lambda v: -0.3 * v * ca.cos(v)})

    def check_region(self, config):
        return {"q": (-1, 1), "qd": (-1, 1), "a": (-1, 1)}


def wrong_h_plugin():
    """The double integrator with a wrong h_2."""
    return DoubleIntegrator("dintbad", wrong_h=True)


@pytest.fixture(scope="module", autouse=True)
def _test_systems():
    """dint and dintbad exist while this module runs (the registry-wide tests elsewhere do not see them)."""
    for sp in (DoubleIntegrator(), wrong_h_plugin()):
        register(sp, replace=True)
    yield
    for name in ("dint", "dintbad"):
        unregister(name)


def _error_class(error):
    if isinstance(error, str):
        if error == "ValidationError":
            from pydantic import ValidationError

            return ValidationError
        return getattr(errors, error)
    return error


def test_the_catalogue_is_large_and_unique():
    assert len(CASES) >= 40
    assert len({c.id for c in CASES}) == len(CASES)
    for c in CASES:
        assert (c.argv is None) != (c.call is None), c.id
        assert (c.code is None) == (c.argv is None), c.id


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_refusal(case, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("FLATRES_NMPC_JIT", "0")
    (tmp_path / "afile").write_text("not a folder")
    if "locked" in case.tags:
        d = tmp_path / "locked"
        d.mkdir()
        (d / ".flatres.lock").write_text(json.dumps({
            "pid": os.getppid(), "host": socket.gethostname(), "command": "flatres reproduce quad2d (the first run)",
            "started": "now", "started_epoch": time.time(), "token": "other"}))
    if case.argv is not None:
        argv = [a.replace("{tmp}", str(tmp_path)) for a in case.argv]
        code = main(argv)
        cap = capsys.readouterr()
        text = cap.out + cap.err
        assert code == case.code, text
        assert case.fragment.replace("{tmp}", str(tmp_path)) in text
        err_lines = [ln for ln in cap.err.splitlines() if ln.startswith("flatres: error:")]
        if code not in (0, 3) or err_lines:
            assert len(err_lines) == 1 and "Traceback" not in cap.err, cap.err
        if "wrong-h" in case.tags:
            assert not (tmp_path / "o" / "models").exists()  # refused before training
    else:
        with pytest.raises(_error_class(case.error)) as info:
            case.call(tmp_path)
        assert case.fragment in str(info.value)


def test_the_docs_page_is_generated_from_the_catalogue():
    page = Path(__file__).resolve().parents[1] / "docs" / "refusals.md"
    assert page.read_text() == render(), "regenerate with: python -m tests.catalogue > docs/refusals.md"


def test_the_test_systems_are_registered():
    assert {"dint", "dintbad", "testbike"} <= set(registry())
