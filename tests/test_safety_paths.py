"""The motion bounds line by line: the target itself, the path between, the TCP among the checked points,
and ``Session.move`` refusing (never commanding) what leaves them. The planner's own safety filters are
in ``test_planner.py``.

Scenes are built on the mock cell's UR5e from where the operator left the arm: a base rotation sweeps the
flange along an arc whose two ends are inside a box that the middle of the arc is not.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.config import load_config
from app.geometry import MM
from app.kinematics import build_model
from app.run import RunControl
from app.run.session import Session
from app.safety import SafetyLimits, path_violation, pose_violation
from tests.mock_cell import move_targets_rad

BASE_SWEEP = np.radians([-60.0, 0, 0, 0, 0, 0])  # the flange's arc about the base passes x = -468 mm
#: the documented contract (README, Safety): at least 24 checks per move, at most 1° of joint travel apart
PATH_CHECK_STEPS = 24
MAX_STEP_RAD = np.radians(1.0)


@pytest.fixture(scope="module")
def arm_and_limits():
    loaded = load_config(None)
    cfg = loaded.config
    arm = build_model(loaded.kinematics, joint_limits_rad=cfg.robot.joint_limits_rad())
    return arm, SafetyLimits.from_config(cfg), np.radians(cfg.robot.start_joints_deg), cfg.nominal_tcp_m


def _flange_x(arm, q_from, q_to, s):
    return np.array([arm.flange_pose(q_from + t * (q_to - q_from)).translation_m[0] for t in np.atleast_1d(s)])


def _grid(q_from, q_to, steps):
    return np.linspace(0.0, 1.0, steps + 1)[1:]


def test_the_target_itself_is_checked(arm_and_limits):
    arm, limits, q0, tool = arm_and_limits
    q1 = q0 + np.radians([0.0, -8.0, 0, 0, 0, 0])  # a shoulder lift: the flange rises all the way
    s = _grid(q0, q1, PATH_CHECK_STEPS)
    z = np.array([arm.flange_pose(q0 + t * (q1 - q0)).translation_m[2] for t in s])
    assert np.all(np.diff(z) > 0)  # the premise: the target is the highest point checked
    box = replace(limits, envelope_max_m=np.array([*limits.envelope_max_m[:2], (z[-2] + z[-1]) / 2]))
    why = path_violation(arm, q0, q1, box, tool, None)
    assert why is not None and why.startswith("on the way (100%)") and "the flange" in why, why
    assert "the flange" in pose_violation(arm, q1, box, tool, None)
    assert pose_violation(arm, q0 + s[-2] * (q1 - q0), box, tool, None) is None


def test_the_path_is_checked_at_least_every_degree_of_travel(arm_and_limits):
    arm, limits, q0, tool = arm_and_limits
    q1 = q0 + BASE_SWEEP
    fine = _grid(q0, q1, int(np.ceil(np.max(np.abs(q1 - q0)) / MAX_STEP_RAD)))
    coarse = _grid(q0, q1, PATH_CHECK_STEPS)
    x_fine, x_coarse = _flange_x(arm, q0, q1, fine), _flange_x(arm, q0, q1, coarse)
    edge = (np.min(x_fine) + np.min(x_coarse)) / 2  # the arc leaves between two of 24 checks, not of 1° ones
    assert np.min(x_fine) < edge < np.min(x_coarse) and max(x_fine[-1], x_fine[0]) > edge + 0.05
    box = replace(limits, envelope_min_m=np.array([edge, *limits.envelope_min_m[1:]]))
    assert pose_violation(arm, q0, box, tool, None) is None and pose_violation(arm, q1, box, tool, None) is None
    why = path_violation(arm, q0, q1, box, tool, None)
    assert why is not None and "the flange" in why and "leaves the safety envelope" in why, why


def test_the_tcp_is_a_checked_point(arm_and_limits):
    """The TCP 100 mm beyond the emitter (along the beam) below the box; the emitter and flange inside."""
    arm, limits, q0, tool = arm_and_limits
    f = arm.flange_pose(q0)
    tcp = tool + np.array([0.0, 0.0, 0.1])
    emitter_z, tcp_z = (f.rotation @ tool + f.translation_m)[2], (f.rotation @ tcp + f.translation_m)[2]
    box = replace(limits, envelope_min_m=np.array([*limits.envelope_min_m[:2], (emitter_z + tcp_z) / 2]))
    assert pose_violation(arm, q0, box, tool, None) is None
    why = pose_violation(arm, q0, box, np.vstack([tool, tcp]), None)
    assert why is not None and why.startswith("the tool tip"), why


def test_nan_and_a_plate_of_unknown_pose_are_refused(arm_and_limits):
    arm, limits, q0, tool = arm_and_limits
    assert "not a finite value" in pose_violation(arm, np.full(6, np.nan), limits, tool, None)
    assert "not a finite value" in pose_violation(arm, q0, limits, np.array([np.nan, 0, 0.18]), None)
    assert path_violation(arm, q0, np.full(6, np.nan), limits, tool, None) is not None


# ------------------------------------------------------------------------------------- Session.move


@pytest.fixture
def session(make_config, tmp_path):
    """A connected run session on the mock cell, with the controller's event log."""
    opened = []

    def make(overrides: dict | None = None) -> Session:
        log = tmp_path / "robot.log"
        overrides = dict(overrides or {})
        overrides["robot"] = {"event_log": str(log), **overrides.get("robot", {})}
        s = Session(load_config(make_config(overrides)), None, RunControl(), None)
        s.connect()
        s.q_start = s.robot.read_joints().q_rad
        s.log = log
        opened.append(s)
        return s

    yield make
    for s in opened:
        s.close()


def test_session_move_refuses_a_path_that_leaves_and_commands_nothing(session):
    s = session({"safety": {"envelope_min_mm": [-460, -700, 50]}})
    far = s.q_start + BASE_SWEEP
    why = s.move(far, s.emitter_m, None, "a sweep about the base")
    assert why is not None and "on the way" in why and "leaves the safety envelope" in why, why
    assert s.skipped == [{"move": "a sweep about the base", "reason": why}]
    assert move_targets_rad(s.log) == []  # the controller was never told to move
    np.testing.assert_allclose(s.robot.read_joints().q_rad, s.q_start, atol=1e-9)


def test_session_move_makes_a_safe_move_with_the_configured_bounds(session):
    s = session()
    s.robot.clock.sleep(3.0)  # some cell time has passed before this move
    target = s.q_start + np.radians([-10.0, 0, 0, 0, 0, 0])
    assert s.move(target, s.emitter_m, None, "a short turn") is None
    [sent] = move_targets_rad(s.log)
    np.testing.assert_allclose(sent, target, atol=1e-8)
    assert f"speed_rad_s={np.radians(45):.9g} accel_rad_s2={np.radians(90):.9g}" in s.log.read_text()
    from app.motion_timing import trapezoid_duration

    travel = float(np.max(np.abs(target - s.q_start)))
    assert s.timing.motion_s == pytest.approx(trapezoid_duration(travel, np.radians(45), np.radians(90)))
    s.robot.clock.sleep(2.0)  # the arm has rung down where it arrived
    assert s.move(target, s.emitter_m, None, "already there") is None  # nothing to command
    assert len(move_targets_rad(s.log)) == 1


def test_session_move_checks_the_tcp_beyond_the_emitter(session):
    """An emitter offset that puts only the TCP outside the box: the move is refused naming the tool tip."""
    s = session({"tool": {"nominal_tcp_mm": [0, 0, 280], "emitter_offset_mm": [0, 0, 100]},
                 "simulation": {"true_tcp_mm": [1.5, -2.0, 282.0]},
                 "safety": {"envelope_min_mm": [-900, -700, 300]}})  # the emitter is at 350 mm, the TCP at 250
    target = s.q_start + np.radians([-5.0, 0, 0, 0, 0, 0])
    why = s.move(target, s.emitter_m, None, "a short turn")
    assert why is not None and "the tool tip" in why and "leaves the safety envelope" in why, why
    assert move_targets_rad(s.log) == []


def test_session_move_checks_the_plate_clearance(session):
    s = session({"plan": {"clearance_mm": 400}})  # the tip starts about 350 mm above the plate
    rig = s.cfg.simulation.rig_pose.pose()
    target = s.q_start + np.radians([-5.0, 0, 0, 0, 0, 0])
    why = s.move(target, s.emitter_m, rig, "a short turn")
    assert why is not None and "under the clearance" in why, why
    assert move_targets_rad(s.log) == []
    assert s.move(target, s.emitter_m, None, "before the plate is located") is None  # no plate, no clearance


def test_a_cancelled_run_moves_no_more(session):
    from app.run import Cancelled

    s = session()
    s.control.cancel.set()
    with pytest.raises(Cancelled):
        s.move(s.q_start + np.radians([-5.0, 0, 0, 0, 0, 0]), s.emitter_m, None, "after the Abort")
    assert move_targets_rad(s.log) == []


def test_limits_never_exceed_the_safety_caps(make_config):
    cfg = load_config(make_config({"motion": {"joint_speed_deg_s": 30, "joint_accel_deg_s2": 70}})).config
    lim = SafetyLimits.from_config(cfg)
    assert lim.speed_rad_s == pytest.approx(np.radians(30)) and lim.accel_rad_s2 == pytest.approx(np.radians(70))
    capped = cfg.model_copy(update={"motion": cfg.motion.model_copy(update={"joint_speed_deg_s": 90,
                                                                            "joint_accel_deg_s2": 400})})
    lim = SafetyLimits.from_config(capped)  # the config refuses this; the limits cap it anyway
    assert lim.speed_rad_s == pytest.approx(np.radians(60)) and lim.accel_rad_s2 == pytest.approx(np.radians(150))
    np.testing.assert_allclose(lim.envelope_min_m / MM, cfg.safety.envelope_min_mm)
    np.testing.assert_allclose(lim.envelope_max_m / MM, cfg.safety.envelope_max_mm)
    assert lim.clearance_m == pytest.approx(cfg.plan.clearance_mm * MM)


def test_the_first_step_off_the_start_is_checked(arm_and_limits):
    """The arc's outermost point just after the start: only the first check (1° on) sees it leave."""
    arm, limits, q0, tool = arm_and_limits
    here = arm.flange_pose(q0).translation_m
    theta = np.arctan2(here[1], here[0]) % (2 * np.pi)  # the flange's bearing about the base (≈ 196°)
    q_from = q0.copy()
    q_from[0] -= theta - np.radians(180.75)  # 0.75° before the arc reaches x = -r
    q_to = q_from + BASE_SWEEP  # 60 checks, 1° apart: the first lands 0.25° past the outermost point
    checks = _grid(q_from, q_to, int(np.ceil(np.max(np.abs(q_to - q_from)) / MAX_STEP_RAD)))
    points = np.vstack([tool, tool])  # the emitter and the TCP (no offset): the flange's radius is the largest

    def outermost_x(q):
        f = arm.flange_pose(q)
        return min(f.translation_m[0], (f.rotation @ tool + f.translation_m)[0])

    xs = [outermost_x(q_from + s * (q_to - q_from)) for s in checks]
    start_x = outermost_x(q_from)
    assert xs[0] < min(start_x, *xs[1:])  # the premise: the first check is the farthest out of all
    edge = (xs[0] + min(start_x, *xs[1:])) / 2
    box = replace(limits, envelope_min_m=np.array([edge, *limits.envelope_min_m[1:]]))
    why = path_violation(arm, q_from, q_to, box, points, None)
    assert why is not None and why.startswith(f"on the way ({checks[0]:.0%})"), why


def test_a_refusal_says_which_point_and_where(arm_and_limits):
    """The operator reads where the arm would have been: the numbers in the reason are the arm's own."""
    import re

    arm, limits, q0, tool = arm_and_limits
    f = arm.flange_pose(q0)
    tip = f.rotation @ tool + f.translation_m
    rig = load_config(None).config.simulation.rig_pose.pose()
    height_mm = rig.inverse().apply(tip)[2] / MM
    high = replace(limits, clearance_m=(height_mm + 20) * MM)
    why = pose_violation(arm, q0, high, np.vstack([tool, tool]), rig)
    got = re.fullmatch(r"the (\w+) comes (-?\d+) mm above the plate, under the clearance", why)
    assert got and got.group(1) == "emitter" and int(got.group(2)) == round(height_mm), why
    # a pose whose flange is far from whole millimetres, so that the tenths in the reason mean something
    turns = (q0 + np.radians([a, b, 0, 0, 0, 0]) for a in np.arange(0.0, 3.0, 0.1) for b in np.arange(0.0, 3.0, 0.1))
    q = next(q for q in turns if np.all(np.abs(arm.flange_pose(q).translation_m / MM % 1 - 0.5) < 0.3))
    f = arm.flange_pose(q)
    tip = f.rotation @ tool + f.translation_m
    low_ceiling = replace(limits, envelope_max_m=np.array([*limits.envelope_max_m[:2], tip[2] + 0.01]))
    why = pose_violation(arm, q, low_ceiling, tool, None)
    got = re.fullmatch(r"the flange at \[(-?\d+\.\d), (-?\d+\.\d), (-?\d+\.\d)\] mm leaves the safety envelope", why)
    assert got, why
    np.testing.assert_allclose(np.array(got.groups(), float), f.translation_m / MM, atol=0.051)


def test_a_move_across_zero_is_checked_as_finely(arm_and_limits):
    """Joint travel is the change of each joint, not of its value: +30° → -30° is 60° of travel."""
    arm, limits, _, tool = arm_and_limits
    q_from, q_to = np.radians([30.0, 0, 0, 0, 0, 0]), np.radians([-30.0, 0, 0, 0, 0, 0])

    def outermost_x(s):
        f = arm.flange_pose(q_from + s * (q_to - q_from))
        return min(f.translation_m[0], (f.rotation @ tool + f.translation_m)[0])

    fine = [outermost_x(s) for s in _grid(q_from, q_to, 60)]
    coarse = [outermost_x(s) for s in _grid(q_from, q_to, PATH_CHECK_STEPS)]
    assert min(fine) < min(coarse) < min(outermost_x(0.0), outermost_x(1.0))  # the premise
    edge = (min(fine) + min(coarse)) / 2
    box = replace(limits, envelope_min_m=np.array([edge, -2.0, -1.0]), envelope_max_m=np.array([1.0, 2.0, 2.0]))
    why = path_violation(arm, q_from, q_to, box, tool, None)
    assert why is not None and "leaves the safety envelope" in why, why


def test_the_joint_limits_are_inclusive(arm_and_limits):
    _, limits, q0, tool = arm_and_limits
    lo, hi = q0 - np.radians(10), q0 + np.radians(10)
    hi[2] = q0[2]  # the elbow exactly at its upper limit
    lo[3] = q0[3]  # a wrist exactly at its lower limit
    bounded = build_model(load_config(None).kinematics, joint_limits_rad=(lo, hi))
    assert pose_violation(bounded, q0, limits, tool, None) is None
    over = q0.copy()
    over[2] += 1e-6
    assert pose_violation(bounded, over, limits, tool, None) == "outside the joint limits"
    under = q0.copy()
    under[3] -= 1e-6
    assert pose_violation(bounded, under, limits, tool, None) == "outside the joint limits"


@pytest.mark.parametrize("turn_deg", [3.0, 24.0, 60.0, 137.5])
def test_checks_are_at_most_one_degree_apart_from_start_to_target(arm_and_limits, monkeypatch, turn_deg):
    """The contract itself: at least 24 checks, none more than 1° of joint travel from the last, the last
    one the target, none at the start (where the arm already is)."""
    import app.safety as safety

    arm, limits, q0, tool = arm_and_limits
    checked = []

    def recording(arm_, q, *args):
        checked.append(np.asarray(q, float).copy())
        return None

    monkeypatch.setattr(safety, "pose_violation", recording)
    q1 = q0 + np.radians([-turn_deg, turn_deg / 2, 0, 0, 0, 0])
    assert path_violation(arm, q0, q1, limits, tool, None) is None
    hops = np.abs(np.diff(np.vstack([q0, *checked]), axis=0)).max(axis=1)
    assert len(checked) >= PATH_CHECK_STEPS
    assert np.all(hops <= MAX_STEP_RAD + 1e-12) and np.all(hops > 0)
    np.testing.assert_allclose(checked[-1], q1, atol=1e-12)
    assert len(checked) <= max(PATH_CHECK_STEPS, np.ceil(np.radians(turn_deg) / MAX_STEP_RAD)) + 1e-9


def test_a_stop_or_close_that_fails_does_not_stop_the_cleanup(session, monkeypatch):
    """A controller that faults on stop (or a rig on close): the run still closes everything it opened."""
    from app.errors import DeviceFault
    from tests.mock_cell import kinds

    s = session()

    def failing():
        raise DeviceFault("robot: the stop command timed out")

    monkeypatch.setattr(s.robot, "stop", failing)
    monkeypatch.setattr(s.rig, "close", failing)
    s.stop_robot()  # must not raise: the caller is already handling a fault
    s.close()
    assert kinds(s.log)[-1] == "close"  # the robot was closed after the rig failed to


def test_the_limits_cannot_be_loosened_during_a_run(arm_and_limits):
    from dataclasses import FrozenInstanceError

    _, limits, _, _ = arm_and_limits
    with pytest.raises(FrozenInstanceError):
        limits.clearance_m = 0.0


def test_the_envelope_and_the_clearance_are_inclusive(arm_and_limits):
    """A point exactly on the box's face, or exactly at the clearance, is allowed; a hair beyond is not."""
    arm, limits, q0, tool = arm_and_limits
    f = arm.flange_pose(q0)
    tip = f.rotation @ tool + f.translation_m
    on_top = replace(limits, envelope_max_m=np.array([*limits.envelope_max_m[:2], f.translation_m[2]]))
    on_floor = replace(limits, envelope_min_m=np.array([*limits.envelope_min_m[:2], tip[2]]))
    assert pose_violation(arm, q0, on_top, tool, None) is None
    assert pose_violation(arm, q0, on_floor, tool, None) is None
    hair = 1e-9
    assert pose_violation(arm, q0, replace(on_top, envelope_max_m=on_top.envelope_max_m - hair), tool, None)
    assert pose_violation(arm, q0, replace(on_floor, envelope_min_m=on_floor.envelope_min_m + hair), tool, None)
    rig = load_config(None).config.simulation.rig_pose.pose()
    height = rig.inverse().apply(tip)[2]
    assert pose_violation(arm, q0, replace(limits, clearance_m=height), tool, rig) is None
    assert "under the clearance" in pose_violation(arm, q0, replace(limits, clearance_m=height + hair), tool, rig)


@pytest.mark.parametrize("broken", ["rotation", "translation"])
def test_a_plate_pose_with_any_nan_is_refused(arm_and_limits, broken):
    from app.geometry import Pose

    arm, limits, q0, tool = arm_and_limits
    rig = load_config(None).config.simulation.rig_pose.pose()
    rot, t = rig.rotation.copy(), rig.translation_m.copy()
    (rot if broken == "rotation" else t)[0] = np.nan
    assert pose_violation(arm, q0, limits, tool, Pose(rot, t)) == "the plate's pose is not a finite value"


def test_every_emitter_of_a_tool_frame_and_its_tcp_are_checked_points():
    """A torch with a third emitter 120 mm to the side: the points the path check keeps inside the bounds are
    each emitter where it sits relative to emitter 0, and the TCP beyond emitter 0."""
    from app.run.session import tool_points_m

    emitters = np.array([[0.0, 0.0, 0.18], [0.0, 0.0, 0.11], [0.12, 0.0, 0.15]])
    offset = np.array([0.0, 0.0, 0.015])
    placed = np.array([0.002, -0.001, 0.183])  # emitter 0 as measured, 3 mm from its nominal place
    points = tool_points_m(emitters, offset, placed)
    expected = np.vstack([emitters + (placed - emitters[0]), placed + offset])
    assert points.shape == (4, 3) and np.allclose(points, expected, atol=1e-12)
