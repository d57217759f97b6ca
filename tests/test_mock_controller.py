"""The mock controller as a strict peer: it refuses what a real one refuses and keeps what it was written.

The run's tests lean on its event log and state file as the truth; these tests hold it to that: a target
outside its joint limits is a fault, nothing is accepted before connect or after close, a written TCP is
what a fresh process reads back (active and in the tool's slot), and each move takes the time its profile
takes.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.config import load_config
from app.errors import DeviceFault
from app.geometry import MM, Pose
from app.motion_timing import trapezoid_duration
from drivers.base import AdapterContext, WallClock
from tests.mock_cell import kinds, move_targets_rad


@pytest.fixture
def controller(make_config, tmp_path):
    """Make mock controllers on one state file (each one is a new process's view of the same arm)."""
    log = tmp_path / "robot.log"
    loaded = load_config(make_config({"robot": {"event_log": str(log)}}))

    def make():
        ctx = AdapterContext(WallClock(), simulation=loaded.config.simulation,
                             extras={"config": loaded.config, "kinematics": loaded.kinematics})
        return loaded.robot_class(loaded.config.robot, ctx)

    make.log = log
    make.config = loaded.config
    return make


@pytest.mark.parametrize("elbow_deg", [181.0, -181.0])
def test_a_target_beyond_the_joint_limits_is_a_fault_and_the_arm_stays(controller, elbow_deg):
    robot = controller()
    robot.connect()
    q0 = robot.read_joints().q_rad
    beyond = q0.copy()
    beyond[2] = np.radians(elbow_deg)  # the elbow's limits are ±180°
    with pytest.raises(DeviceFault, match="outside joint limits"):
        robot.move_joints(beyond, 1.0, 1.0)
    np.testing.assert_allclose(robot.read_joints().q_rad, q0, atol=1e-9)


@pytest.mark.parametrize("elbow_deg", [180.0, -180.0])
def test_a_target_exactly_at_a_joint_limit_is_reached(controller, elbow_deg):
    robot = controller()
    robot.connect()
    at = robot.read_joints().q_rad.copy()
    at[2] = np.radians(elbow_deg)
    robot.move_joints(at, 1.0, 1.0)
    assert robot.read_joints().q_rad[2] == pytest.approx(at[2], abs=1e-3)  # there, still ringing a little


def test_nothing_is_accepted_before_connect_or_after_close(controller):
    robot = controller()
    with pytest.raises(DeviceFault, match="not connected"):
        robot.read_joints()
    robot.connect()
    robot.close()
    with pytest.raises(DeviceFault, match="not connected"):
        robot.move_joints(np.zeros(6), 1.0, 1.0)
    with pytest.raises(DeviceFault, match="not connected"):
        robot.write_tcp(Pose(np.eye(3), np.array([0.0, 0.0, 0.2])))
    assert kinds(controller.log) == ["connect", "close"]


def test_a_written_tcp_is_what_a_fresh_process_reads(controller):
    first = controller()
    first.connect()
    assert np.allclose(first.read_tcp().translation_m / MM, [0, 0, 180])  # factory-fresh: initial_tcp_mm
    tcp = Pose(np.eye(3), np.array([1.5, -2.0, 182.0]) * MM)
    back = first.write_tcp(tcp)
    np.testing.assert_allclose(back.translation_m, tcp.translation_m, atol=1e-12)
    first.close()
    second = controller()
    np.testing.assert_allclose(second.read_tcp().translation_m, tcp.translation_m, atol=1e-9)
    np.testing.assert_allclose(second.tool_slot(controller.config.tool.name).translation_m, tcp.translation_m,
                               atol=1e-9)
    assert second.tool_slot("another tool") is None


def test_a_move_takes_the_time_of_its_profile_and_arrives(controller):
    robot = controller()
    robot.connect()
    q0 = robot.read_joints().q_rad
    target = q0 + np.radians([-20.0, 5.0, 0, 0, 0, 0])
    t0 = robot.clock.now()
    robot.move_joints(target, np.radians(30), np.radians(60))
    took = robot.clock.now() - t0
    assert took == pytest.approx(trapezoid_duration(np.radians(20), np.radians(30), np.radians(60)))
    robot.clock.sleep(2.0)  # rung down
    np.testing.assert_allclose(robot.read_joints().q_rad, target, atol=1e-9)
    robot.stop()
    [sent] = move_targets_rad(controller.log)
    np.testing.assert_allclose(sent, target, atol=1e-8)
    assert kinds(controller.log) == ["connect", "move", "stop"]


def test_a_state_file_that_cannot_be_written_is_a_fault_not_a_silent_loss(make_config, tmp_path):
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("")
    loaded = load_config(make_config({"robot": {"state_file": str(blocker / "mock-controller.json")}}))
    robot = loaded.robot_class(loaded.config.robot, AdapterContext(WallClock(), extras={"config": loaded.config}))
    robot.connect()
    with pytest.raises(DeviceFault, match="cannot keep the TCP") as info:
        robot.write_tcp(Pose(np.eye(3), np.array([0.0, 0.0, 0.2])))
    assert "[Errno" not in str(info.value) and str(info.value).count(str(blocker)) == 1  # the OS's reason, once
    assert np.allclose(robot.read_tcp().translation_m / MM, [0, 0, 180])  # it kept nothing it could not store
