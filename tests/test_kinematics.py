"""Kinematics on Pinocchio against independent implementations: a numpy DH product and ur-analytic-ik."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import ur_analytic_ik

from app.errors import InputError
from app.geometry import MM, Pose, pose_from_mm_rotvec
from app.kinematics import NAMED_MODELS, build_model, named_model, parse_spec

RNG = np.random.default_rng(20261213)
Q = RNG.uniform(-np.pi, np.pi, (25, 6))


def rz(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def rx(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def tz(d: float) -> np.ndarray:
    m = np.eye(4)
    m[2, 3] = d
    return m


def tx(a: float) -> np.ndarray:
    m = np.eye(4)
    m[0, 3] = a
    return m


def dh_product(rows: list[tuple[float, float, float, float]], q: np.ndarray) -> np.ndarray:
    """Standard DH as the spec writes it: Rz(θ + offset)·Tz(d)·Tx(a)·Rx(α), SI."""
    m = np.eye(4)
    for (off, d, a, alpha), qi in zip(rows, q, strict=True):
        m = m @ rz(qi + off) @ tz(d) @ tx(a) @ rx(alpha)
    return m


def mdh_product(rows: list[tuple[float, float, float, float]], q: np.ndarray) -> np.ndarray:
    """Modified DH as the spec writes it: Rx(α)·Tx(a)·Rz(θ + offset)·Tz(d), SI."""
    m = np.eye(4)
    for (off, d, a, alpha), qi in zip(rows, q, strict=True):
        m = m @ rx(alpha) @ tx(a) @ rz(qi + off) @ tz(d)
    return m


def homogeneous(p: Pose) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = p.rotation, p.translation_m
    return m


def _rows_doc(rows) -> list[dict]:
    return [{"theta_offset_deg": float(np.degrees(o)), "d_mm": d / MM, "a_mm": a / MM,
             "alpha_deg": float(np.degrees(al))} for o, d, a, al in rows]


UR5E_ROWS = [(0, 0.1625, 0, np.pi / 2), (0, 0, -0.425, 0), (0, 0, -0.3922, 0), (0, 0.1333, 0, np.pi / 2),
             (0, 0.0997, 0, -np.pi / 2), (0, 0.0996, 0, 0)]


@pytest.mark.parametrize("name", ["ur3e", "ur5e", "ur10e", "ur16e"])
def test_named_models_match_ur_analytic_ik(name: str) -> None:
    arm = build_model(named_model(name))
    peer = getattr(ur_analytic_ik, name)
    for q in Q:
        np.testing.assert_allclose(homogeneous(arm.flange_pose(q)), peer.forward_kinematics(*q), atol=1e-9)


def test_ur5e_matches_numpy_dh_product() -> None:
    arm = build_model(NAMED_MODELS["ur5e"])
    for q in Q:
        np.testing.assert_allclose(homogeneous(arm.flange_pose(q)), dh_product(UR5E_ROWS, q), atol=1e-9)
    # The arm's zero pose: everything stretched out along −x, as UR documents it.
    np.testing.assert_allclose(arm.flange_pose(np.zeros(6)).translation_m, [-0.8172, -0.2329, 0.0628], atol=1e-9)


def _random_rows(rng: np.random.Generator, n: int = 6) -> list[tuple[float, float, float, float]]:
    return [(rng.uniform(-1, 1), rng.uniform(-0.4, 0.4), rng.uniform(-0.6, 0.6),
             rng.choice([-1, 0, 1, 0.3]) * np.pi / 2) for _ in range(n)]


@pytest.mark.parametrize("convention, product", [("dh", dh_product), ("mdh", mdh_product)])
def test_dh_and_mdh_with_offsets_match_the_spec_formula(convention: str, product) -> None:
    rng = np.random.default_rng(5)
    for _ in range(5):
        rows = _random_rows(rng, int(rng.integers(2, 8)))
        arm = build_model(parse_spec({"convention": convention, "joints": _rows_doc(rows)}))
        assert arm.dof == len(rows)
        for q in rng.uniform(-np.pi, np.pi, (5, len(rows))):
            np.testing.assert_allclose(homogeneous(arm.flange_pose(q)), product(rows, q), atol=1e-12)


def test_mdh_and_dh_differ_for_the_same_table() -> None:
    rows = _random_rows(np.random.default_rng(9))
    q = np.full(6, 0.3)
    dh = build_model(parse_spec({"convention": "dh", "joints": _rows_doc(rows)})).flange_pose(q)
    mdh = build_model(parse_spec({"convention": "mdh", "joints": _rows_doc(rows)})).flange_pose(q)
    assert np.linalg.norm(dh.translation_m - mdh.translation_m) > 1e-3


def ur5e_urdf(continuous: bool = False) -> str:
    """A 6-joint URDF equal to UR5e's DH: joint i+1 sits at row i's constant part Tz(d)·Tx(a)·Rx(α)."""
    kind = "continuous" if continuous else "revolute"
    limit = "" if continuous else '<limit lower="-6.2832" upper="6.2832" effort="1" velocity="1"/>'
    links = "".join(f'<link name="l{i}"/>' for i in range(7)) + '<link name="tool0"/>'
    joints = []
    origin = "0 0 0", "0 0 0"
    for i, (_, d, a, alpha) in enumerate(UR5E_ROWS):
        joints.append(f'<joint name="j{i + 1}" type="{kind}"><parent link="l{i}"/><child link="l{i + 1}"/>'
                      f'<origin xyz="{origin[0]}" rpy="{origin[1]}"/><axis xyz="0 0 1"/>{limit}</joint>')
        origin = f"{a!r} 0 {d!r}", f"{alpha!r} 0 0"
    joints.append(f'<joint name="flange" type="fixed"><parent link="l6"/><child link="tool0"/>'
                  f'<origin xyz="{origin[0]}" rpy="{origin[1]}"/></joint>')
    return f'<?xml version="1.0"?><robot name="ur5e_dh">{links}{"".join(joints)}</robot>'


@pytest.mark.parametrize("continuous", [False, True])
def test_urdf_equal_to_ur5e_dh(continuous: bool) -> None:
    arm = build_model(parse_spec({"convention": "urdf", "urdf": ur5e_urdf(continuous), "tip_frame": "tool0"}))
    assert arm.dof == 6
    for q in Q:
        np.testing.assert_allclose(homogeneous(arm.flange_pose(q)), dh_product(UR5E_ROWS, q), atol=1e-9)
    assert arm.lower_limits_rad.shape == arm.upper_limits_rad.shape == (6,)
    assert np.all(arm.lower_limits_rad < arm.upper_limits_rad)


def test_urdf_from_a_relative_path_and_base_frame(tmp_path: Path) -> None:
    (tmp_path / "arm.urdf").write_text(ur5e_urdf())
    spec = parse_spec({"convention": "urdf", "urdf": "arm.urdf", "tip_frame": "tool0", "base_frame": "l1"},
                      base_dir=tmp_path)
    arm = build_model(spec)
    q = Q[0]
    expected = np.linalg.inv(rz(q[0])) @ dh_product(UR5E_ROWS, q)  # l1 is the frame after joint 1 turned
    np.testing.assert_allclose(homogeneous(arm.flange_pose(q)), expected, atol=1e-9)


def test_base_and_flange_wrap_the_chain() -> None:
    base = {"xyz_mm": [100.0, -20.0, 300.0], "rotvec_rad": [0.1, -0.2, 0.3]}
    flange = {"xyz_mm": [0.0, 5.0, 12.5], "rotvec_rad": [0.0, 0.0, np.pi / 4]}
    doc = {"convention": "dh", "joints": _rows_doc(UR5E_ROWS), "base_mm": base, "flange_mm": flange}
    arm = build_model(parse_spec(doc))
    b = homogeneous(pose_from_mm_rotvec(base["xyz_mm"], base["rotvec_rad"]))
    f = homogeneous(pose_from_mm_rotvec(flange["xyz_mm"], flange["rotvec_rad"]))
    for q in Q[:5]:
        np.testing.assert_allclose(homogeneous(arm.flange_pose(q)), b @ dh_product(UR5E_ROWS, q) @ f, atol=1e-12)
    # to_json and parse_spec are inverse, wrapping included.
    again = build_model(parse_spec(parse_spec(doc).to_json()))
    np.testing.assert_allclose(homogeneous(again.flange_pose(Q[0])), homogeneous(arm.flange_pose(Q[0])), atol=1e-12)


def test_flange_poses_stacks_flange_pose() -> None:
    arm = build_model(NAMED_MODELS["ur10e"])
    rots, pos = arm.flange_poses(Q[:4])
    for k in range(4):
        p = arm.flange_pose(Q[k])
        np.testing.assert_array_equal(rots[k], p.rotation)
        np.testing.assert_array_equal(pos[k], p.translation_m)


@pytest.mark.parametrize("wrapped", [False, True])
def test_flange_jacobian_matches_finite_differences(wrapped: bool) -> None:
    doc = {"convention": "dh", "joints": _rows_doc(UR5E_ROWS)}
    if wrapped:
        doc["base_mm"] = {"xyz_mm": [100.0, -20.0, 300.0], "rotvec_rad": [0.1, -0.2, 0.3]}
        doc["flange_mm"] = {"xyz_mm": [10.0, 5.0, 120.0], "rotvec_rad": [0.2, 0.0, 0.1]}
    arm = build_model(parse_spec(doc))
    q, h = Q[3], 1e-6
    jac = arm.flange_jacobian(q)
    p0 = arm.flange_pose(q)
    for k in range(6):
        dq = np.zeros(6)
        dq[k] = h
        p1 = arm.flange_pose(q + dq)
        lin = (p1.translation_m - p0.translation_m) / h
        w = p1.rotation @ p0.rotation.T
        ang = np.array([w[2, 1] - w[1, 2], w[0, 2] - w[2, 0], w[1, 0] - w[0, 1]]) / (2 * h)
        np.testing.assert_allclose(jac[:3, k], lin, atol=1e-5)
        np.testing.assert_allclose(jac[3:, k], ang, atol=1e-5)


@pytest.mark.parametrize("doc, key", [
    ({"convention": "DH", "joints": []}, "robot.kinematics.convention"),
    ({"convention": "dh", "joints": []}, "robot.kinematics.joints"),
    ({"convention": "dh", "joints": [{"d_mm": "x"}]}, "robot.kinematics.joints[0].d_mm"),
    ({"convention": "urdf", "urdf": "<robot name='x'><link name='a'/>", "tip_frame": "a"}, "robot.kinematics.urdf"),
    ({"convention": "urdf", "urdf": ur5e_urdf(), "tip_frame": "nope"}, "robot.kinematics.tip_frame"),
    ({"convention": "urdf", "urdf": ur5e_urdf()}, "robot.kinematics.tip_frame"),
    ({"convention": "urdf", "urdf": "missing.urdf", "tip_frame": "tool0"}, "robot.kinematics.urdf"),
    ({"convention": "dh", "joints": _rows_doc(UR5E_ROWS), "base_mm": {"xyz_mm": [0, 0]}}, "robot.kinematics.base_mm"),
])
def test_bad_kinematics_names_the_key(doc: dict, key: str, tmp_path: Path) -> None:
    with pytest.raises(InputError) as err:
        parse_spec(doc, "f.json", base_dir=tmp_path)
    msg = str(err.value)
    assert msg.startswith(f"f.json: {key}"), msg
    assert "\n" not in msg


def test_unknown_named_model_lists_the_known_ones() -> None:
    with pytest.raises(InputError, match="ur10e, ur16e, ur3e, ur5e"):
        named_model("ur99")
