"""The tool frame from emitter positions (``app.tool_frame``): the spec's definition, its Jacobian, write-back."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from synthetic import TORCH_MM, TRIPLE_MM, tool_model

from app.geometry import MM
from app.tool_frame import (
    ToolDefinitionError,
    build_tool,
    frame_jacobian,
    frame_rotation,
    frame_uncertainty,
    pose_to_write,
    smallest_rotation,
    tool_pose,
)

FAST = settings(max_examples=60, deadline=None)
rotvecs = st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(lambda v: np.array(v) * 1.2)
shifts = st.tuples(*[st.floats(-3.0, 3.0)] * 9).map(lambda v: np.array(v).reshape(3, 3) * MM)
seeds = st.integers(0, 2**16)


def test_the_spec_frame_from_three_emitters() -> None:
    tool = tool_model(TRIPLE_MM, x_toward="side", tcp_offset_mm=(0, 0, 12))
    pts = np.array([[1.0, 2.0, 180.0], [0.0, 0.0, 110.0], [41.0, 5.0, 150.0]]) * MM
    pose = tool_pose(pts, tool)
    r = pose.rotation
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    z = (pts[0] - pts[1]) / np.linalg.norm(pts[0] - pts[1])  # from z_from ("rear") to the origin ("tip")
    np.testing.assert_allclose(r[:, 2], z, atol=1e-12)
    v = pts[2] - pts[0]
    np.testing.assert_allclose(r[:, 0], (v - (v @ z) * z) / np.linalg.norm(v - (v @ z) * z), atol=1e-12)
    np.testing.assert_allclose(r[:, 1], np.cross(z, r[:, 0]), atol=1e-12)  # y = z × x
    np.testing.assert_allclose(pose.translation_m, pts[0] + 12 * MM * z, atol=1e-12)  # TCP = origin + R·offset


@FAST
@given(ref=rotvecs, shift=shifts)
@example(ref=np.array([0.0, 7.152557373046875e-08, 0.0]), shift=np.zeros((3, 3)))  # a turn of 7e-8 rad (CI found it)
def test_without_x_toward_the_reference_turns_by_the_smallest_rotation(ref, shift) -> None:
    tool = tool_model(TORCH_MM, tcp_offset_mm=(3, -2, 12))
    pts = np.array(list(TORCH_MM.values())) * MM + shift[:2]
    current = Rotation.from_rotvec(ref).as_matrix()
    r = frame_rotation(pts, tool, current)
    z = (pts[0] - pts[1]) / np.linalg.norm(pts[0] - pts[1])
    np.testing.assert_allclose(r[:, 2], z, atol=1e-12)
    turn = Rotation.from_matrix(r @ current.T)
    # The turn is about an axis perpendicular to both z axes, by the angle between them: the smallest one.
    expected, _ = Rotation.align_vectors([z], [current[:, 2]])
    np.testing.assert_allclose(turn.as_matrix(), expected.as_matrix(), atol=1e-9)
    # the angle between them by atan2 (arccos of a dot product near 1 is off by ~1e-8 rad for tiny turns)
    between = np.arctan2(np.linalg.norm(np.cross(z, current[:, 2])), z @ current[:, 2])
    assert turn.magnitude() == pytest.approx(between, abs=1e-9)
    pose = pose_to_write(pts, tool, current)
    np.testing.assert_allclose(pose.translation_m, pts[0] + r @ np.array([3, -2, 12]) * MM, atol=1e-12)


@FAST
@given(ref=rotvecs, shift=shifts)
def test_with_x_toward_the_written_rotation_is_the_measured_frame(ref, shift) -> None:
    tool = tool_model(TRIPLE_MM, x_toward="side", tcp_offset_mm=(1, 0, 12))
    pts = np.array(list(TRIPLE_MM.values())) * MM + shift
    current = Rotation.from_rotvec(ref).as_matrix()
    written = pose_to_write(pts, tool, current)
    np.testing.assert_allclose(written.rotation, frame_rotation(pts, tool), atol=1e-12)  # independent of current
    np.testing.assert_allclose(written.translation_m, tool_pose(pts, tool).translation_m, atol=1e-12)


def test_without_z_from_the_rotation_is_kept_and_the_offset_follows_it() -> None:
    tool = build_tool(["tip"], np.array([[1.0, 2.0, 180.0]]) * MM, "tip", tcp_offset_m=np.array([0, 0, 12]) * MM)
    current = Rotation.from_rotvec([0.2, -0.1, 0.5]).as_matrix()
    pose = pose_to_write(tool.nominal_m, tool, current)
    np.testing.assert_allclose(pose.rotation, current)
    np.testing.assert_allclose(pose.translation_m, tool.nominal_m[0] + current @ np.array([0, 0, 12]) * MM)
    assert frame_jacobian(tool.nominal_m, tool).axis is None


def test_smallest_rotation_handles_opposite_directions() -> None:
    r = smallest_rotation(np.array([0, 0, 1.0]), np.array([0, 0, -1.0]))
    np.testing.assert_allclose(r @ [0, 0, 1], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)


def _roll(r_new: np.ndarray, r: np.ndarray) -> float:
    """Rotation about z of r_new relative to r (first order)."""
    return float(Rotation.from_matrix(r_new @ r.T).as_rotvec() @ r[:, 2])


@FAST
@given(ref=rotvecs, shift=shifts, seed=seeds, roll=st.booleans())
def test_frame_jacobian_matches_finite_differences(ref, shift, seed, roll) -> None:
    tool = tool_model(TRIPLE_MM, x_toward="side" if roll else None, tcp_offset_mm=(4, -3, 12))
    pts = np.array(list(TRIPLE_MM.values())) * MM + shift
    reference = Rotation.from_rotvec(ref).as_matrix()
    jac = frame_jacobian(pts, tool, reference)
    base = tool_pose(pts, tool, reference)
    h = 1e-7
    for k in range(9):
        d = np.zeros(9)
        d[k] = h
        plus = tool_pose(pts + d.reshape(3, 3), tool, reference)
        minus = tool_pose(pts - d.reshape(3, 3), tool, reference)
        np.testing.assert_allclose((plus.translation_m - minus.translation_m) / (2 * h), jac.tcp[:, k], atol=1e-6)
        np.testing.assert_allclose((plus.rotation[:, 2] - minus.rotation[:, 2]) / (2 * h), jac.axis[:, k],
                                   atol=1e-6)
        if roll:
            got = (_roll(plus.rotation, base.rotation) - _roll(minus.rotation, base.rotation)) / (2 * h)
            assert got == pytest.approx(jac.roll[k], abs=1e-6)
    assert (jac.roll is not None) == roll


def test_axis_sigma_is_the_rms_angle() -> None:
    """Two emitters 70 mm apart, each known to σ in every direction: the axis wobbles by σ·√2/70 per
    tilt direction, so its RMS angle (both directions) is 2σ/70."""
    tool = tool_model(TORCH_MM)
    pts = np.array(list(TORCH_MM.values())) * MM
    sigma = 0.05 * MM
    unc = frame_uncertainty(pts, tool, np.eye(6) * sigma**2)
    assert unc.axis_sigma_rad == pytest.approx(2 * sigma / (70 * MM), rel=1e-9)
    assert unc.roll_sigma_rad is None
    np.testing.assert_allclose(np.sqrt(np.diag(unc.tcp_covariance_m2)), sigma, rtol=1e-9)  # offset zero


BAD_TOOLS = {
    "no emitters": (dict(names=[], nominal=[]), "emitters", "at least one"),
    "bad name": (dict(names=["tip", "re ar"]), "emitters[1].name", "letters, digits"),
    "duplicate": (dict(names=["tip", "tip"]), "emitters[1].name", "duplicate name 'tip'"),
    "no origin": (dict(origin=None), "frame.origin", "missing"),
    "origin missing": (dict(origin="nozzle"), "frame.origin", "'nozzle', which is not one of the emitters"),
    "z_from missing": (dict(z_from="back"), "frame.z_from", "not one of the emitters"),
    "z_from is origin": (dict(z_from="tip"), "frame.z_from", "is the origin"),
    "x_toward without z": (dict(z_from=None, x_toward="rear"), "frame.x_toward", "needs frame.z_from"),
    "x_toward on axis role": (dict(x_toward="rear"), "frame.x_toward", "already defines the axis"),
    "coincident": (dict(nominal=[[0, 0, 180], [0, 0, 180.5]]), "frame.z_from", "same place"),
    "collinear": (dict(names=["tip", "rear", "side"], nominal=[[0, 0, 180], [0, 0, 110], [0.5, 0, 150]],
                       x_toward="side"), "frame.x_toward", "collinear"),
    "spacing names": (dict(spacing={"tip-side": 70.0}), "spacing_mm.tip-side", "naming two emitters"),
    "spacing twice": (dict(spacing={"tip-tip": 70.0}), "spacing_mm.tip-tip", "the same emitter twice"),
    "spacing negative": (dict(spacing={"tip-rear": -70.0}), "spacing_mm.tip-rear", "positive distance"),
    "spacing repeated": (dict(spacing={"tip-rear": 70.0, "rear-tip": 70.0}), "spacing_mm.rear-tip", "given twice"),
}


@pytest.mark.parametrize("case", sorted(BAD_TOOLS))
def test_bad_tool_definitions_name_the_key(case: str) -> None:
    changes, key, problem = BAD_TOOLS[case]
    names = changes.get("names", ["tip", "rear"])
    nominal = np.array(changes.get("nominal", [[0, 0, 180], [0, 0, 110], [40, 0, 150]][: len(names)]), float)
    with pytest.raises(ToolDefinitionError) as err:
        build_tool(names, nominal.reshape(-1, 3) * MM, changes.get("origin", "tip"), changes.get("z_from", "rear"),
                   changes.get("x_toward"), None, {k: v * MM for k, v in changes.get("spacing", {}).items()})
    assert err.value.key == key and problem in err.value.problem, str(err.value)


def test_names_with_hyphens_split_where_both_sides_are_emitters() -> None:
    tool = build_tool(["tip-a", "rear"], np.array([[0, 0, 180], [0, 0, 110]]) * MM, "tip-a", "rear",
                      spacing_m={"tip-a-rear": 70 * MM})
    (sp,) = tool.spacing
    assert (tool.names[sp.a], tool.names[sp.b], sp.key) == ("tip-a", "rear", "tip-a-rear")
