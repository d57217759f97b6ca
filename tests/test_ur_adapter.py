"""The UR adapter with the real ur_rtde client against the fake controller (its own process)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

pytest.importorskip("rtde_control")

from app.config import load_config
from app.errors import DeviceFault
from app.geometry import MM, Pose, pose_from_mm_rotvec
from app.kinematics import build_model, named_model
from drivers.base import AdapterContext, WallClock
from drivers.ur_fake.controller import parse_tcp_script
from drivers.ur_robot import URRobot, URRobotSettings
from tests.ur_fixtures import FakeUR, cell_config, free_loopback

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ur-adapter")
    host = free_loopback()
    config = cell_config(tmp, host, tcp_script_path=str(tmp / "tcpcal_tcp.script"))
    fake = FakeUR(host, config)
    robot = URRobot(load_config(config).config.robot, AdapterContext(WallClock()))
    try:
        robot.connect()
        yield fake, robot, config, tmp
    finally:
        robot.close()  # the clients first: calls into a stopped fake can block
        fake.stop()


def test_connect_reads_joints_and_the_controllers_own_flange_pose(cell):
    fake, robot, config, _ = cell
    start = np.radians(load_config(config).config.robot.sim_start_joints_deg)
    reading = robot.read_joints()
    assert URRobot.has_own_kinematics
    np.testing.assert_allclose(reading.q_rad, start, atol=1e-12)
    nominal = build_model(named_model("ur5e")).flange_pose(reading.q_rad)
    np.testing.assert_allclose(reading.flange.translation_m, nominal.translation_m, atol=1e-9)
    np.testing.assert_allclose(reading.flange.rotation, nominal.rotation, atol=1e-9)
    assert fake.state()["runtime_state"] == 2  # ur_rtde's control script is playing


def test_move_arrives_and_is_steady(cell):
    _, robot, _, _ = cell
    here = robot.read_joints().q_rad
    target = here + np.radians([4.0, -3.0, 2.0, 0.0, 5.0, -6.0])
    t0 = robot.clock.now()
    robot.move_joints(target, np.radians(120), np.radians(500))
    took = robot.clock.now() - t0
    np.testing.assert_allclose(robot.read_joints().q_rad, target, atol=np.radians(0.01))
    assert robot.is_steady()
    assert took >= 2 * np.sqrt(np.radians(6.0) / np.radians(500))  # a trapezoid, not a jump
    robot.check()


def test_stop_interrupts_a_move(cell):
    fake, robot, _, _ = cell
    here = robot.read_joints().q_rad
    target = here + np.radians([40.0, 0, 0, 0, 0, 0])
    stopper = threading.Timer(0.3, robot.stop)
    stopper.start()
    with pytest.raises(DeviceFault, match="stopped short"):
        robot.move_joints(target, np.radians(60), np.radians(300))
    stopper.join()
    assert fake.state()["counts"]["stopj"] >= 1
    robot.stop()  # again, at rest: harmless
    robot.move_joints(here, np.radians(120), np.radians(500))


def test_write_tcp_reads_back_through_get_tcp_offset(cell):
    fake, robot, _, _ = cell
    tcp = pose_from_mm_rotvec([1.5, -2.0, 182.0], [0.0, 0.01, 0.0])
    back = robot.write_tcp(tcp)
    np.testing.assert_allclose(back.translation_m, tcp.translation_m, atol=1e-9)
    np.testing.assert_allclose(robot.read_tcp().rotation, tcp.rotation, atol=1e-9)
    np.testing.assert_allclose(fake.state()["active_tcp"][:3], np.array([1.5, -2.0, 182.0]) * MM, atol=1e-12)
    assert "running control program only" in robot.describe_write()
    # the flange pose stays the zero-TCP pose whatever TCP is active
    reading = robot.read_joints()
    nominal = build_model(named_model("ur5e")).flange_pose(reading.q_rad)
    np.testing.assert_allclose(reading.flange.translation_m, nominal.translation_m, atol=1e-9)


def test_installation_write_lasts_after_a_program_restart(cell):
    fake, robot, config, tmp = cell
    base = load_config(config).config.robot
    settings = URRobotSettings.model_validate({**base.model_dump(), "tcp_write": "installation",
                                               "installation": "tcpcal.installation"})
    inst = URRobot(settings, AdapterContext(WallClock()))
    inst.connect()
    try:
        tcp = Pose(np.eye(3), np.array([0.002, -0.001, 0.19]))
        back = inst.write_tcp(tcp)
        np.testing.assert_allclose(back.translation_m, tcp.translation_m, atol=1e-9)
        state = fake.state()
        np.testing.assert_allclose(state["installation_tcp"][:3], tcp.translation_m, atol=1e-9)
        assert state["installation"] == "tcpcal.installation"
        assert parse_tcp_script((tmp / "tcpcal_tcp.script").read_text())[:3] == pytest.approx([0.002, -0.001, 0.19])
        assert "installation tcpcal.installation" in inst.describe_write()
        inst.read_joints()  # the restarted control script answers
    finally:
        inst.close()
    robot.close()
    robot.connect()  # the module's adapter again, on the restarted script


def test_installation_mode_needs_a_script_path():
    with pytest.raises(ValueError, match="tcp_script_path"):
        URRobotSettings(type="ur", tcp_write="installation")


def test_dashboard_that_does_not_answer_fails_connect_in_bounded_time(tmp_path):
    host = free_loopback()
    fake = FakeUR(host, cell_config(tmp_path, host), faults=("dashboard_mute",))
    try:
        robot = URRobot(URRobotSettings(type="ur", host=host, connect_timeout_s=1.0), AdapterContext(WallClock()))
        with pytest.raises(DeviceFault, match="dashboard server did not answer"):
            robot.connect()
        robot.stop()
        robot.close()
    finally:
        fake.stop()


def test_no_controller_at_all_is_a_device_fault(tmp_path):
    robot = URRobot(URRobotSettings(type="ur", host=free_loopback(), connect_timeout_s=1.0),
                    AdapterContext(WallClock()))
    with pytest.raises(DeviceFault, match="unreachable"):
        robot.connect()
    robot.stop()
    robot.close()
