"""References started from rest (``Reference.from_rest``, ``closed_loop.lead_in``) and where the closed loops use
them."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatres.reference import circle, lemniscate


@settings(max_examples=20, deadline=None)
@given(T=st.floats(0.2, 5.0), period=st.floats(2.0, 20.0), which=st.sampled_from(["circle", "lemniscate"]))
def test_from_rest_starts_at_rest_and_then_flies_the_reference_shifted_by_half_the_lead_in(T, period, which):
    ref = (circle if which == "circle" else lemniscate)(period)
    warped = ref.from_rest(T)
    m = ref.m
    assert warped.duration == pytest.approx(ref.duration + T / 2)
    assert warped.name == ref.name and "from rest" in warped.description
    j0 = warped.jet(0.0, 5)[0]
    np.testing.assert_allclose(j0[:m], ref.jet(0.0, 0)[0], atol=1e-14)  # where the reference starts
    np.testing.assert_allclose(j0[m:], 0.0, atol=1e-12)  # every derivative up to the fifth vanishes: at rest
    # after the lead-in: the reference's own pace, every derivative, σ(t) = t − T/2
    t = np.array([T + 1e-6, T + 0.3 * period, warped.duration])
    np.testing.assert_allclose(warped.jet(t, 4), ref.jet(t - T / 2, 4), atol=1e-9)
    # C^5 across the end of the lead-in: the jump of the jet up to y^(5) across t = T shrinks with the gap
    # (a discontinuity would not; the ramp's side has a steep y^(6))
    def jump(h):
        lo, hi = warped.jet(np.array([T - h, T + h]), 5)
        return np.abs(hi - lo).max()

    assert jump(1e-8) < 0.2 * jump(1e-7) + 1e-7
    # within the lead-in the path moves forward only: σ̇ ≥ 0, so the speed along it is at most the reference's
    ts = np.linspace(0.0, T, 41)
    v_w = np.linalg.norm(warped.jet(ts, 1)[:, m:], axis=1)
    v_r = np.linalg.norm(ref.jet(np.linspace(0.0, T / 2, 41), 1)[:, m:], axis=1)
    assert np.all(v_w <= np.max(v_r) * (1 + 1e-9) + 1e-12)


def test_from_rest_without_a_lead_in_is_the_reference_and_a_bad_one_is_refused():
    ref = circle(14.0)
    assert ref.from_rest(None) is ref and ref.from_rest(0) is ref
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"lead_in = .* expected a positive finite time"):
            ref.from_rest(bad)


def test_the_closed_loops_fly_the_references_from_rest_when_the_configuration_says_so():
    from flatres.config import ExperimentConfig
    from flatres.plugins import closed_loop_references, get_system, plant_cases, real_plant

    plugin = get_system("quad2d")
    cfg = plugin.config()
    assert cfg.closed_loop.lead_in is None
    plain = closed_loop_references(plugin, cfg)
    assert [r.duration for r in plain] == [r.duration for r in plugin.references(cfg)]
    data = cfg.model_dump()
    data["closed_loop"]["lead_in"] = 3.0
    with_lead = ExperimentConfig.model_validate(data)
    refs = closed_loop_references(plugin, with_lead)
    assert [r.duration for r in refs] == [r.duration + 1.5 for r in plugin.references(cfg)]
    system = plugin.build(with_lead)
    for ref in refs:
        np.testing.assert_allclose(ref.jet(0.0, system.r)[0][system.m:], 0.0, atol=1e-12)
    cases = plant_cases(plugin, with_lead, real_plant(plugin, with_lead, "the test"), references=refs)
    assert [c[0].duration for c in cases] == [r.duration for r in refs]
    data["closed_loop"]["lead_in"] = -1.0
    with pytest.raises(ValueError, match="lead_in"):
        ExperimentConfig.model_validate(data)


def test_admission_checks_the_lead_in_too():
    """A lead-in so short that the start from rest needs more than the inputs allow is refused, naming it."""
    from flatres.admission import admit_experiment
    from flatres.config import ExperimentConfig
    from flatres.errors import AdmissionError
    from flatres.plugins import get_system

    plugin = get_system("quad2d")
    data = plugin.config().model_dump()
    admit_experiment(plugin, ExperimentConfig.model_validate(data), check_model_region=False)
    data["closed_loop"]["lead_in"] = 0.05
    with pytest.raises(AdmissionError, match=r"reference circle \(from rest\) \(nominal model\) fails"):
        admit_experiment(plugin, ExperimentConfig.model_validate(data), check_model_region=False)
