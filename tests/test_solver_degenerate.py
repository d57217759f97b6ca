"""Pose sets that cannot determine the TCP: every solver says which kind of poses are missing."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import ideal_truth, one_axis_poses, poses, realistic_truth, simulate, translation_poses

from app.errors import DegenerateError
from app.solvers import bundle, paper
from app.solvers.pose_set import check_pose_set, rotation_spread

SOLVERS = {"bundle": bundle.solve, "paper": paper.solve}


@pytest.mark.parametrize("method", list(SOLVERS))
def test_pure_translations(method: str) -> None:
    truth = realistic_truth()
    obs, _ = simulate(truth, flange=translation_poses(truth, n=10))
    with pytest.raises(DegenerateError, match=r"pure translations.*tilt the tool about two non-parallel axes"):
        SOLVERS[method](obs)


@pytest.mark.parametrize("method", list(SOLVERS))
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_rotations_about_one_axis_only(method: str, axis: int) -> None:
    truth = ideal_truth(tof_noise_s=1e-7)
    flange = one_axis_poses(truth, n=8, axis=axis)
    obs, _ = simulate(truth, flange=flange)
    with pytest.raises(DegenerateError, match="about one axis only") as err:
        SOLVERS[method](obs)
    # The message names the flange axis the poses turn about.
    expected = np.zeros(3)
    expected[axis] = 1.0
    named = np.array([float(v) for v in str(err.value).split("[")[1].split("]")[0].split(",")])
    np.testing.assert_allclose(np.abs(named), expected, atol=0.01)


@pytest.mark.parametrize("method", list(SOLVERS))
def test_two_samples_are_too_few(method: str) -> None:
    obs, _ = simulate(ideal_truth(), n=2)
    with pytest.raises(DegenerateError, match="only 2 usable sample"):
        SOLVERS[method](obs)


def test_bundle_needs_three_located_samples() -> None:
    obs, _ = simulate(ideal_truth(), n=6)
    obs.tof_s[1:5, :, 1:] = np.nan  # four samples heard by one receiver only
    with pytest.raises(DegenerateError, match="at least 3"):
        bundle.solve(obs)


def test_samples_without_any_echo_do_not_count() -> None:
    obs, _ = simulate(ideal_truth(), n=4)
    obs.tof_s[1:3] = np.nan
    with pytest.raises(DegenerateError, match="only 2 usable"):
        bundle.solve(obs)


def test_rotation_spread_of_tilted_poses() -> None:
    rots, _ = poses(ideal_truth(), n=20, tilt_deg=30)
    spread, axes = rotation_spread(rots)
    assert spread[2] > np.radians(5)
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-12)
    check_pose_set(rots)  # no error: this is a good pose set
