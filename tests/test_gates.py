"""The quality gates alone: each limit, its boundary, and the worst axis deciding σ."""

from __future__ import annotations

import numpy as np
import pytest

from app.geometry import MM
from app.quality import GateCheck, Gates, all_passed, check_result, failed_summary
from app.solvers.result import SolveResult

GATES = Gates(max_sigma_mm=0.5, max_residual_rms_s=5e-6, max_rejected_fraction=0.25, max_holdout_error_mm=1.0)


def _result(sigma_mm=(0.1, 0.1, 0.1), rms_s: float | None = 1e-6, rejected=()) -> SolveResult:
    return SolveResult("bundle", np.zeros(3), samples_used=10, samples_rejected=list(rejected),
                       sigma_m=None if sigma_mm is None else np.asarray(sigma_mm, float) * MM, residual_rms_s=rms_s)


def _by_name(checks: list[GateCheck]) -> dict[str, GateCheck]:
    return {c.name: c for c in checks}


@pytest.mark.parametrize("sigma_mm", [(0.6, 0.1, 0.1), (0.1, 0.6, 0.1), (0.1, 0.1, 0.6)])
def test_sigma_is_judged_on_the_worst_axis(sigma_mm):
    sigma = _by_name(check_result(_result(sigma_mm), GATES, 10))["sigma"]
    assert not sigma.passed and sigma.value == pytest.approx(0.6) and sigma.limit == 0.5 and sigma.unit == "mm"


def test_every_gate_passes_on_a_good_result_and_at_its_limits():
    checks = check_result(_result((0.5, 0.2, 0.3), rms_s=5e-6, rejected=[1, 2]), GATES, 8)  # 2 of 8 = 0.25
    assert [c.name for c in checks] == ["sigma", "residual_rms", "rejected_fraction"]
    assert all(c.passed for c in checks) and all_passed(checks)
    assert failed_summary(checks) == ""
    assert _by_name(checks)["rejected_fraction"].value == pytest.approx(0.25)


def test_a_method_without_sigma_cannot_pass_the_sigma_gate():
    checks = check_result(_result(None), GATES, 10)
    sigma = _by_name(checks)["sigma"]
    assert sigma.value is None and not sigma.passed and not all_passed(checks)
    assert failed_summary(checks) == "sigma not estimated"


def test_residuals_beyond_their_limit_fail():
    checks = check_result(_result(rms_s=5.1e-6), GATES, 10)
    assert [c.name for c in checks if not c.passed] == ["residual_rms"]
    assert failed_summary(checks) == "residual_rms 5.1e-06 > 5e-06"


def test_a_method_without_residuals_has_no_residual_gate():
    assert [c.name for c in check_result(_result(rms_s=None), GATES, 10)] == ["sigma", "rejected_fraction"]


def test_too_many_rejected_samples_fail():
    checks = check_result(_result(rejected=[0, 3, 5]), GATES, 10)  # 0.3 > 0.25
    frac = _by_name(checks)["rejected_fraction"]
    assert not frac.passed and frac.value == pytest.approx(0.3) and not all_passed(checks)
    assert failed_summary(checks) == "rejected_fraction 0.3 > 0.25"


def test_no_samples_at_all_is_not_a_division_by_zero():
    frac = _by_name(check_result(_result(rejected=[]), GATES, 0))["rejected_fraction"]
    assert frac.value == 0.0 and frac.passed


def test_one_failed_gate_fails_them_all_and_is_named():
    checks = [GateCheck("a", 1.0, 2.0, True, ""), GateCheck("b", 3.0, 2.0, False, "mm")]
    assert not all_passed(checks) and all_passed(checks[:1]) and all_passed([])
    assert failed_summary(checks) == "b 3 > 2"
    assert checks[1].to_json() == {"name": "b", "value": 3.0, "limit": 2.0, "passed": False, "unit": "mm"}


def test_one_sample_rejected_of_one_is_all_of_them():
    frac = _by_name(check_result(_result(rejected=[0]), GATES, 1))["rejected_fraction"]
    assert frac.value == 1.0 and not frac.passed


def test_limits_and_verdicts_cannot_be_changed_once_made():
    """Nothing in a run can loosen a gate or turn a failed check into a passed one after the fact."""
    from dataclasses import FrozenInstanceError

    check = check_result(_result((0.6, 0.1, 0.1)), GATES, 10)[0]
    with pytest.raises(FrozenInstanceError):
        GATES.max_sigma_mm = 10.0
    with pytest.raises(FrozenInstanceError):
        check.passed = True


def test_the_gate_defaults_are_the_documented_ones():
    assert Gates() == Gates(max_sigma_mm=0.5, max_residual_rms_s=5e-6, max_rejected_fraction=0.25,
                            max_holdout_error_mm=1.0, max_axis_sigma_deg=0.5, max_roll_sigma_deg=1.0)
    from app.config import GateSettings

    assert GateSettings().max_axis_sigma_deg == 0.5 and GateSettings().max_roll_sigma_deg == 1.0


def _frame_result(axis_deg: float | None, roll_deg: float | None) -> SolveResult:
    r = _result()
    r.axis_sigma_rad = None if axis_deg is None else np.radians(axis_deg)
    r.roll_sigma_rad = None if roll_deg is None else np.radians(roll_deg)
    return r


@pytest.mark.parametrize(("axis_deg", "roll_deg", "axis_ok", "roll_ok"), [
    (0.5, 1.0, True, True),  # at the limits: pass
    (0.5001, 1.0, False, True),
    (0.5, 1.0001, True, False),
    (0.2, 0.3, True, True),
])
def test_a_tool_frames_axis_and_roll_sigma_are_gated_at_their_limits(axis_deg, roll_deg, axis_ok, roll_ok):
    gates = Gates(max_axis_sigma_deg=0.5, max_roll_sigma_deg=1.0)
    checks = _by_name(check_result(_frame_result(axis_deg, roll_deg), gates, 10))
    axis, roll = checks["axis_sigma"], checks["roll_sigma"]
    assert (axis.passed, roll.passed) == (axis_ok, roll_ok)
    assert axis.value == pytest.approx(axis_deg) and axis.limit == 0.5 and axis.unit == "deg"
    assert roll.value == pytest.approx(roll_deg) and roll.limit == 1.0 and roll.unit == "deg"
    assert all_passed(list(checks.values())) == (axis_ok and roll_ok)


def test_a_two_emitter_tool_has_an_axis_gate_and_no_roll_gate():
    checks = check_result(_frame_result(0.7, None), Gates(), 10)
    assert [c.name for c in checks] == ["sigma", "residual_rms", "axis_sigma", "rejected_fraction"]
    assert not all_passed(checks) and failed_summary(checks) == "axis_sigma 0.7 > 0.5"
