"""The UR adapter with the real ur_rtde clients (in their host process) against the fake controller."""

from __future__ import annotations

import logging
import signal
import threading
import time

import numpy as np
import pytest

from app.config import load_config
from app.errors import CellBusy, DeviceFault, InputError
from app.geometry import MM, Pose, pose_from_mm_rotvec
from app.kinematics import build_model, named_model
from drivers.base import AdapterContext, WallClock
from drivers.ur_fake.controller import TCP_SKEW, parse_tcp_script
from drivers.ur_robot import URRobot, URRobotSettings, pose_difference
from tests.conftest import requires
from tests.ur_fixtures import Background, FakeUR, cell_config, free_loopback, state_doc, until

requires("rtde_control")
pytestmark = pytest.mark.timeout(60)
#: liveness, not speed: a stop takes tens of ms (at most STOP_LOCK_S waiting for a call in progress,
#: then one stopJ or one dashboard line); well over 3x that, far under call_timeout_s (3 s here)
STOP_BOUND_S = 2.0
ROTATED_TCP = pose_from_mm_rotvec([1.5, -2.0, 182.0], [0.0, 0.2, 0.6])  # a tool frame turned 36° about z


def _script(tmp):
    """The file tcpcal writes, in a folder that does not exist before its first write."""
    return tmp / "programs" / "tcpcal_tcp.script"


def _installations(tmp) -> dict:
    """The fake's own installations: one that includes the file tcpcal writes, one that does not."""
    return {"default.installation": {"tcp_mm": [0, 0, 150], "tcp_rotvec_deg": [0, 0, 30]},
            "tcpcal.installation": {"tcp_mm": [0, 0, 150], "tcp_rotvec_deg": [0, 0, 30],
                                    "script_file": str(_script(tmp))},
            "forgot.installation": {"tcp_mm": [0, 0, 150], "tcp_rotvec_deg": [0, 0, 30]}}


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ur-adapter")
    host = free_loopback()
    config = cell_config(tmp, host, tcp_script_path=str(_script(tmp)))
    programs = {"busy.urp": {"nodes": [{"type": "wait", "wait_s": 600}]},
                "includes.urp": {"nodes": [{"type": "script_file", "file": str(_script(tmp))},
                                           {"type": "record_tcp"}]},
                "production.urp": {"nodes": [{"type": "record_tcp"}]}}
    fake = FakeUR(host, config, state=state_doc(tmp / "fake-state.json", installations=_installations(tmp),
                                                programs=programs))
    context = AdapterContext(WallClock())
    robot = URRobot(load_config(config).config.robot, context)
    try:
        robot.connect()
        yield fake, robot, config, tmp, context
    finally:
        robot.close()
        fake.stop()


def _settings(config, **changes) -> URRobotSettings:
    return URRobotSettings.model_validate({**load_config(config).config.robot.model_dump(), **changes})


def _reconnected(robot: URRobot) -> None:
    robot.close()
    robot.connect()


def test_connect_reads_joints_and_the_controllers_own_flange_pose(cell):
    fake, robot, config, _, _ = cell
    start = np.radians(load_config(config).config.robot.sim_start_joints_deg)
    reading = robot.read_joints()
    assert URRobot.has_own_kinematics
    np.testing.assert_allclose(reading.q_rad, start, atol=1e-12)
    nominal = build_model(named_model("ur5e")).flange_pose(reading.q_rad)
    np.testing.assert_allclose(reading.flange.translation_m, nominal.translation_m, atol=1e-9)
    np.testing.assert_allclose(reading.flange.rotation, nominal.rotation, atol=1e-9)
    state = fake.state()
    assert state["runtime_state"] == 2  # ur_rtde's control script is playing
    assert state["watchdog_period_s"] == pytest.approx(robot.settings.watchdog_s)  # and its watchdog is set


def test_the_flag_values_are_ur_rtdes():
    import rtde_control

    from drivers import ur_robot

    flags = rtde_control.RTDEControlInterface
    for name in ("FLAG_UPLOAD_SCRIPT", "FLAG_USE_EXT_UR_CAP", "FLAG_NO_WAIT", "FLAG_DISABLE_REMOTE_CONTROL_CHECK"):
        assert getattr(ur_robot, name) == int(getattr(flags, name)), name


def test_identity_names_the_controller():
    assert URRobotSettings(type="ur", host="192.0.2.7").identity() == "ur:192.0.2.7"


def test_move_arrives_and_is_steady(cell):
    _, robot, _, _, _ = cell
    here = robot.read_joints().q_rad
    target = here + np.radians([4.0, -3.0, 2.0, 0.0, 5.0, -6.0])
    t0 = robot.clock.now()
    robot.move_joints(target, np.radians(120), np.radians(500))
    took = robot.clock.now() - t0
    np.testing.assert_allclose(robot.read_joints().q_rad, target, atol=np.radians(0.01))
    assert robot.is_steady()
    assert took >= 2 * np.sqrt(np.radians(6.0) / np.radians(500))  # a trapezoid, not a jump
    robot.check()


def test_move_sends_the_speed_and_acceleration_it_is_given(cell):
    fake, robot, _, _, _ = cell
    here = robot.read_joints().q_rad
    for step_deg, speed, accel in ((2.0, np.radians(97.0), np.radians(433.0)),
                                   (-2.0, np.radians(141.5), np.radians(612.25))):
        target = here + np.radians([step_deg, 0.0, 0.0, 0.0, -step_deg, 0.0])
        robot.move_joints(target, speed, accel)
        last = fake.state()["last_movej"]
        assert last["speed_rad_s"] == pytest.approx(speed, rel=1e-12)
        assert last["accel_rad_s2"] == pytest.approx(accel, rel=1e-12)
        np.testing.assert_allclose(last["q_rad"], target, atol=1e-12)
        assert last["asynchronous"]  # so that stop() can interrupt it


def _start_long_move(fake, robot) -> tuple[np.ndarray, Background]:
    """A 40° move on another thread, returned once the fake reports the arm moving."""
    here = robot.read_joints().q_rad
    mover = Background(robot.move_joints, here + np.radians([40.0, 0, 0, 0, 0, 0]), np.radians(60), np.radians(300))
    until(lambda: fake.state()["moving"], "the arm to start moving")
    return here, mover


def test_stop_from_another_thread_interrupts_a_move_at_once(cell):
    fake, robot, _, _, _ = cell
    before = fake.state()["counts"]
    here, mover = _start_long_move(fake, robot)
    t0 = time.monotonic()
    robot.stop()  # from this thread, while the move's calls go on in the mover's
    took = time.monotonic() - t0
    assert took < STOP_BOUND_S
    with pytest.raises(DeviceFault, match="stopped short"):
        mover.result(timeout=10)
    counts = fake.state()["counts"]
    assert counts["stopj"] == before["stopj"] + 1  # the control script took it: no dashboard stop
    assert counts["dashboard_stop"] == before["dashboard_stop"]
    robot.stop()  # again, at rest: harmless
    robot.move_joints(here, np.radians(120), np.radians(500))


def test_abort_ends_the_move_wait_at_once(cell):
    fake, robot, _, _, context = cell
    here, mover = _start_long_move(fake, robot)
    try:
        t0 = time.monotonic()
        context.cancel.set()  # as the run does on Ctrl-C or the screen's Abort, then it stops the robot
        with pytest.raises(DeviceFault, match="aborted"):
            mover.result(timeout=10)
        took = time.monotonic() - t0
        robot.stop()
    finally:
        context.cancel.clear()
    assert took < STOP_BOUND_S  # not the arrival (0.9 s away) nor the move's timeout
    assert not fake.state()["moving"] or fake.state()["motion"] == "braking"
    robot.move_joints(here, np.radians(120), np.radians(500))


def test_stop_does_not_queue_behind_a_call_that_hangs(cell):
    fake, robot, _, _, _ = cell
    before = fake.state()["counts"]["dashboard_stop"]
    fake.control("fault script_hang")  # the control script takes no command: the next call hangs
    held = Background(robot.read_tcp)
    try:
        until(lambda: robot._host.busy, "the call to be in progress")
        t0 = time.monotonic()
        robot.stop()
        took = time.monotonic() - t0
        with pytest.raises(DeviceFault):
            held.result(timeout=10)  # the stopped script fails it (else its own bound would)
    finally:
        fake.control("fault reset")
    assert took < STOP_BOUND_S  # not the hanging call's bound (call_timeout_s)
    assert fake.state()["counts"]["dashboard_stop"] == before + 1  # the dashboard took it at once
    _reconnected(robot)  # the dashboard's stop ended the control script: start it again
    robot.read_joints()


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(), reason="signals need the main thread")
def test_ctrl_c_while_waiting_for_a_call_leaves_the_client_usable(cell):
    fake, robot, _, _, _ = cell
    before = fake.state()["counts"]

    def ctrl_c(signum, frame):
        raise KeyboardInterrupt

    def interrupt_when_in_flight() -> None:
        until(lambda: robot._host.busy, "the call to be in flight")
        signal.pthread_kill(threading.main_thread().ident, signal.SIGUSR1)

    previous = signal.signal(signal.SIGUSR1, ctrl_c)
    fake.control("fault script_hang")
    try:
        interrupter = Background(interrupt_when_in_flight)
        with pytest.raises(KeyboardInterrupt):
            robot.read_tcp()  # Ctrl-C lands in the caller's wait while the call is still in the client
        interrupter.result(timeout=5)
    finally:
        signal.signal(signal.SIGUSR1, previous)
        fake.control("fault reset")  # the script takes the command again: the call ends in the host
    until(lambda: not robot._host.busy, "the interrupted call to end", timeout=5.0)
    assert robot._host.alive
    t0 = time.monotonic()
    robot.stop()
    took = time.monotonic() - t0
    assert took < STOP_BOUND_S
    counts = fake.state()["counts"]
    assert counts["stopj"] == before["stopj"] + 1  # through the control script: the client was free
    assert counts["dashboard_stop"] == before["dashboard_stop"]
    robot.read_joints()


@pytest.mark.parametrize(("fault", "message"), [
    ("estop", "emergency stop"),
    ("system_estop", "emergency stop"),
    ("protective_stop", "protective stop"),
    ("safeguard_stop", r"safety stop \(safety mode SAFEGUARD_STOP"),
    ("violation", r"safety stop \(safety mode VIOLATION"),
    ("safety_fault", r"safety stop \(safety mode FAULT"),
    ("script_stop", "control script stopped"),
])
def test_check_names_each_safety_state(cell, fault, message):
    fake, robot, _, _, _ = cell
    robot.check()
    fake.control(f"fault {fault}")
    try:
        until(lambda: _sees_trouble(robot), "the receive side to see the fault")
        with pytest.raises(DeviceFault, match=message):
            robot.check()  # the first check that can see it says so
        with pytest.raises(DeviceFault, match=message):
            robot.check()  # latched: the same fault until a new connection
    finally:
        fake.control("fault reset")
    _reconnected(robot)
    robot.check()


def _sees_trouble(robot: URRobot) -> bool:
    """The RTDE state the adapter reads shows a safety stop or a program that no longer plays."""
    bits, runtime = robot._batch("status", [("receive", "getSafetyStatusBits", []), ("receive", "getRuntimeState", [])])
    return bits != 1 or runtime != 2


def test_a_stalled_controller_is_a_fault_not_an_arm_at_rest(cell):
    fake, robot, _, _, _ = cell
    robot.read_joints()
    fake.pause()  # SIGSTOP: the sockets stay open, nothing new arrives
    paused = time.monotonic()
    seen: list[tuple[float, DeviceFault]] = []

    def sees_the_stall() -> bool:
        try:
            robot.check()
        except DeviceFault as exc:
            seen.append((time.monotonic(), exc))
            return True
        return False

    try:
        robot.check()  # the last state that arrived: nothing wrong in it
        # states the fake sent before it stopped may still be in the socket, read late on a busy machine:
        # silence counts from the last new state the adapter saw, so wait for the fault rather than the clock
        until(sees_the_stall, "a check to report the stall", timeout=robot.settings.stall_timeout_s + 10)
        raised_at, fault = seen[0]
        assert "stopped sending its state" in str(fault)
        # never long before the silence is long enough (it counts from the last new state seen, which may
        # have come a little before the pause)
        assert raised_at - paused > robot.settings.stall_timeout_s / 2
        stalled_at = _timestamp(robot)
    finally:
        fake.resume()
    until(lambda: _timestamp(robot) != stalled_at, "fresh state from the controller again")
    with pytest.raises(DeviceFault, match="stopped sending its state"):
        robot.check()  # latched: a controller that comes back does not make this connection good again
    _reconnected(robot)
    robot.read_joints()


def _timestamp(robot: URRobot) -> float:
    return robot._batch("timestamp", [("receive", "getTimestamp", [])])[0]


def test_a_receive_link_that_drops_is_a_lost_connection(cell):
    fake, robot, _, _, _ = cell
    robot.check()
    fake.control("fault drop_receive")  # the receive client's link closes; the control script's stays
    try:
        until(lambda: not robot._batch("link", [("receive", "isConnected", [])])[0], "the link to drop")
        with pytest.raises(DeviceFault, match="lost the RTDE connection"):
            robot.check()
    finally:
        fake.control("fault reset")
    _reconnected(robot)
    robot.read_joints()


def test_write_tcp_reads_back_the_whole_tool_frame(cell):
    fake, robot, _, tmp, _ = cell
    before = _script(tmp).read_text() if _script(tmp).exists() else None
    back = robot.write_tcp(ROTATED_TCP)
    assert (_script(tmp).read_text() if _script(tmp).exists() else None) == before  # active: no file is written
    dt, dr = pose_difference(back, ROTATED_TCP)
    assert dt < 1e-9 and dr < 1e-9
    dt, dr = pose_difference(robot.read_tcp(), ROTATED_TCP)
    assert dt < 1e-9 and dr < 1e-9
    np.testing.assert_allclose(fake.state()["active_tcp"][:3], np.array([1.5, -2.0, 182.0]) * MM, atol=1e-12)
    np.testing.assert_allclose(fake.state()["active_tcp"][3:], [0.0, 0.2, 0.6], atol=1e-12)
    assert "setTcp" in robot.describe_write()
    # the flange pose stays the zero-TCP pose whatever TCP is active
    reading = robot.read_joints()
    nominal = build_model(named_model("ur5e")).flange_pose(reading.q_rad)
    np.testing.assert_allclose(reading.flange.translation_m, nominal.translation_m, atol=1e-9)


def test_a_controller_that_holds_another_tcp_than_written_is_a_fault(cell):
    fake, robot, _, _, _ = cell
    fake.control("fault tcp_skew")
    try:
        with pytest.raises(DeviceFault, match=r"reads back TCP .* not the .* written"):
            robot.write_tcp(ROTATED_TCP)
    finally:
        fake.control("fault reset")
    held = np.array(fake.state()["active_tcp"])
    np.testing.assert_allclose(held - [*ROTATED_TCP.translation_m, 0.0, 0.2, 0.6], TCP_SKEW, atol=1e-12)


def test_installation_write_is_read_back_from_the_reloaded_installation(cell):
    fake, robot, config, tmp, _ = cell
    robot.close()  # one arm, one control script: the module's adapter lets go first
    inst = URRobot(_settings(config, tcp_write="installation", installation="tcpcal.installation"),
                   AdapterContext(WallClock()))
    inst.connect()
    try:
        set_before = fake.state()["counts"]["set_tcp"]
        back = inst.write_tcp(ROTATED_TCP)
        dt, dr = pose_difference(back, ROTATED_TCP)
        assert dt < 1e-9 and dr < 1e-9
        state = fake.state()
        assert state["installation"] == "tcpcal.installation"
        np.testing.assert_allclose(state["installation_tcp"], [*ROTATED_TCP.translation_m, 0.0, 0.2, 0.6], atol=1e-11)
        written = parse_tcp_script(_script(tmp).read_text())
        np.testing.assert_allclose(written, [*ROTATED_TCP.translation_m, 0.0, 0.2, 0.6], atol=1e-11)
        assert _script(tmp).read_text().splitlines()[0].endswith(" — installation tcpcal.installation")
        assert state["counts"]["set_tcp"] == set_before  # the reloaded installation alone made it active
        assert "installation tcpcal.installation reloaded" in inst.describe_write()
        inst.read_joints()  # the new control script answers
    finally:
        inst.close()
        robot.connect()


@pytest.mark.parametrize(("installation", "fault", "message"), [
    ("forgot.installation", None, "after reloading installation forgot.installation the controller reads back"),
    ("tcpcal.installation", "tcp_skew", "after reloading installation tcpcal.installation the controller reads back"),
    ("missing.installation", None, "did not load installation missing.installation: 'File not found"),
])
def test_an_installation_that_does_not_make_the_tcp_active_is_a_fault(cell, installation, fault, message):
    fake, robot, config, _, _ = cell
    robot.close()
    inst = URRobot(_settings(config, tcp_write="installation", installation=installation), AdapterContext(WallClock()))
    inst.connect()
    if fault:
        fake.control(f"fault {fault}")
    try:
        set_before = fake.state()["counts"]["set_tcp"]
        with pytest.raises(DeviceFault, match=message):
            inst.write_tcp(pose_from_mm_rotvec([0.5, 0.5, 170.0], [0, 0, 0.1]))
        assert fake.state()["counts"]["set_tcp"] == set_before  # only the installation set it: nothing else
    finally:
        fake.control("fault reset")
        inst.close()
        fake.dashboard("load installation default.installation")
        robot.connect()


def test_a_dashboard_silent_at_the_installation_write_leaves_the_script_to_take_the_stop(cell):
    fake, robot, config, _, _ = cell
    robot.close()
    inst = URRobot(_settings(config, tcp_write="installation", installation="tcpcal.installation"),
                   AdapterContext(WallClock()))
    inst.connect()
    fake.control("fault dashboard_mute")
    try:
        with pytest.raises(DeviceFault, match="dashboard server did not answer"):
            inst.write_tcp(ROTATED_TCP)
        before = fake.state()["counts"]["stopj"]
        inst.stop()
        assert fake.state()["counts"]["stopj"] == before + 1  # the control script still runs and took it
        assert fake.state()["installation"] == "default.installation"  # nothing was loaded
    finally:
        fake.control("fault reset")
        inst.close()
        robot.connect()


def test_a_faulted_controller_gets_nothing_written_not_even_the_file(cell):
    fake, robot, config, tmp, _ = cell
    robot.close()
    path = _script(tmp)
    path.parent.mkdir(exist_ok=True)
    path.write_text("# untouched\n")
    inst = URRobot(_settings(config, tcp_write="installation", installation="tcpcal.installation"),
                   AdapterContext(WallClock()))
    inst.connect()
    fake.control("fault protective_stop")
    try:
        until(lambda: _sees_trouble(inst), "the receive side to see the protective stop")
        with pytest.raises(DeviceFault, match="protective stop"):
            inst.write_tcp(ROTATED_TCP)
        assert path.read_text() == "# untouched\n"
    finally:
        fake.control("fault reset")
        inst.close()
        robot.connect()


def test_a_snippet_that_cannot_be_written_is_a_fault_before_anything_is_set(cell, tmp_path):
    fake, robot, config, _, _ = cell
    robot.close()
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    inst = URRobot(_settings(config, tcp_write="installation", tcp_script_path=str(blocker / "tcpcal_tcp.script")),
                   AdapterContext(WallClock()))
    inst.connect()
    try:
        set_before = fake.state()["counts"]["set_tcp"]
        with pytest.raises(DeviceFault, match="cannot write"):
            inst.write_tcp(ROTATED_TCP)
        assert fake.state()["counts"]["set_tcp"] == set_before
    finally:
        inst.close()
        robot.connect()


def test_a_set_tcp_that_never_returns_says_the_controller_may_hold_either(cell):
    fake, robot, _, _, _ = cell
    fake.control("hang_at set_tcp")  # the script takes setTcp and never finishes it
    try:
        with pytest.raises(DeviceFault, match=r"may hold the new TCP or the previous one"):
            robot.write_tcp(ROTATED_TCP)
    finally:
        fake.control("fault reset")
    robot.stop()
    _reconnected(robot)


@pytest.mark.parametrize(("fault", "message"), [
    ("local_control", "not in remote control"),
    ("rtde_refuse", "RTDE \\(port 30004\\) not answering"),
])
def test_connect_refuses_a_controller_it_cannot_drive(cell, fault, message):
    fake, robot, config, _, _ = cell
    robot.close()
    before = fake.state()["counts"]["scripts"]
    fake.control(f"fault {fault}")
    try:
        other = URRobot(_settings(config), AdapterContext(WallClock()))
        with pytest.raises(DeviceFault, match=message):
            other.connect()
        other.close()
        assert fake.state()["counts"]["scripts"] == before  # refused before any script was uploaded
    finally:
        fake.control("fault reset")
        robot.connect()


def test_a_snippet_write_reaches_the_programs_that_include_it(cell):
    fake, robot, config, tmp, _ = cell
    robot.close()
    # an installation that does not include the file, whatever an earlier test on this fake loaded
    assert fake.dashboard("load installation default.installation") == ["Loading installation: default.installation"]
    snippet = URRobot(_settings(config, tcp_write="installation"), AdapterContext(WallClock()))  # no installation
    snippet.connect()
    try:
        snippet.write_tcp(ROTATED_TCP)
    finally:
        snippet.close()
    assert " — " not in _script(tmp).read_text().splitlines()[0]  # no installation to name
    want = [*ROTATED_TCP.translation_m, 0.0, 0.2, 0.6]
    np.testing.assert_allclose(fake.state()["active_tcp"], want, atol=1e-9)  # set for now, and it stays
    try:
        assert fake.dashboard("load includes.urp", "play")[1] == "Starting program"
        until(lambda: any(e["type"] == "end" for e in fake.state()["program_log"]), "includes.urp to end")
        np.testing.assert_allclose(fake.state()["program_log"][0]["tcp"], want, atol=1e-9)  # the file's TCP
        installation = fake.state()["installation_tcp"]
        assert fake.dashboard("load production.urp", "play")[1] == "Starting program"
        until(lambda: any(e["type"] == "end" for e in fake.state()["program_log"]), "production.urp to end")
        np.testing.assert_allclose(fake.state()["program_log"][0]["tcp"], installation, atol=1e-12)
        assert pose_difference(_pose(installation), ROTATED_TCP)[0] > 1e-3  # not the file's: the installation's
    finally:
        robot.connect()


def test_installation_mode_needs_a_script_path():
    with pytest.raises(ValueError, match="tcp_script_path"):
        URRobotSettings(type="ur", tcp_write="installation")


def test_peek_reads_the_active_tcp_without_taking_control(cell):
    fake, robot, _, _, _ = cell
    robot.write_tcp(ROTATED_TCP)
    robot.close()  # the control script ends; the TCP it set stays active
    assert fake.dashboard("load busy.urp", "play") == ["Loading program: busy.urp", "Starting program"]
    try:
        before = fake.state()
        assert before["runtime_state"] == 2 and before["program"] == "busy.urp"
        peeked = URRobot.peek_tcp(robot.settings, AdapterContext(WallClock()))
        after = fake.state()
        # the program opened with the installation's TCP, and peek reads what is active now
        dt, dr = pose_difference(peeked, _pose(after["active_tcp"]))
        assert dt < 1e-12 and dr < 1e-12
        np.testing.assert_allclose(after["active_tcp"], after["installation_tcp"], atol=1e-12)
        assert after["runtime_state"] == 2 and after["program"] == "busy.urp"  # still running
        assert after["counts"]["scripts"] == before["counts"]["scripts"]  # no control script uploaded
        assert after["counts"]["dashboard_stop"] == before["counts"]["dashboard_stop"]
    finally:
        fake.dashboard("stop")
        robot.connect()


def _pose(v) -> Pose:
    from drivers.ur_robot import vector_pose

    return vector_pose(v)


def test_a_running_program_is_never_stopped_unannounced(cell, caplog):
    fake, robot, config, _, _ = cell
    robot.close()
    assert fake.dashboard("load busy.urp", "play")[1] == "Starting program"
    try:
        before = fake.state()["counts"]
        idle_only = URRobot(_settings(config), AdapterContext(WallClock()))
        with pytest.raises(CellBusy, match="a program is running on the robot; nothing was moved"):
            idle_only.connect()
        idle_only.close()
        state = fake.state()
        assert state["runtime_state"] == 2 and state["program"] == "busy.urp"
        assert state["counts"]["scripts"] == before["scripts"] and state["counts"]["movej"] == before["movej"]

        always = URRobot(_settings(config, take_over="always"), AdapterContext(WallClock()))
        with caplog.at_level(logging.WARNING, logger="tcpcal.ur"):
            always.connect()
        try:
            assert "stopping it to take control" in caplog.text and "busy.urp" in caplog.text
            assert fake.state()["program"] == "rtde_control"
        finally:
            always.close()
    finally:
        fake.dashboard("stop")
        robot.connect()


def test_an_idle_connection_is_kept_alive_by_its_kicks(cell):
    fake, robot, _, _, _ = cell
    robot.check()
    before = fake.state()["counts"]["watchdog_stops"]
    t0 = time.monotonic()
    # idle for three watchdog periods: nothing but the kicks updates the watched register (the stimulus is time)
    until(lambda: time.monotonic() > t0 + 3 * robot.settings.watchdog_s, "three watchdog periods", timeout=30)
    robot.check()
    assert fake.state()["counts"]["watchdog_stops"] == before
    assert robot._host.request("kicks", "kicks", timeout=5) >= 3


def test_the_watchdog_halts_the_arm_when_tcpcal_stops_kicking(cell):
    fake, robot, config, _, _ = cell
    robot.close()
    quick = URRobot(_settings(config, watchdog_s=0.2), AdapterContext(WallClock()))
    quick.connect()
    try:
        here, mover = _start_long_move(fake, quick)
        quick._host.stop_lease()  # as if this process hung: the host stops kicking the watchdog
        until(lambda: fake.state()["counts"]["watchdog_stops"] >= 1, "the watchdog to fire", timeout=5)
        state = fake.state()
        # the control script's own clock: it fired one watchdog period after the last kick, not later
        assert state["watchdog_fired_at"] - state["last_input_at"] <= 0.2 + 0.05
        until(lambda: not fake.state()["moving"], "the arm to come to rest")
        assert np.max(np.abs(np.array(fake.state()["q_rad"]) - here)) < np.radians(39.0)  # stopped short of 40°
        assert fake.state()["runtime_state"] == 1  # the watchdog's action: the program stopped
        with pytest.raises(DeviceFault):
            mover.result(timeout=10)
    finally:
        quick.close()
    robot.connect()
    robot.move_joints(here, np.radians(120), np.radians(500))


def test_io_outputs_over_rtde_with_the_real_clients(cell):
    fake, _, _, _, _ = cell
    from drivers.ur_client import ClientHost

    host = ClientHost("io test")
    try:
        host.request("io", "open", "io", [fake.host], timeout=5)
        host.request("receive", "open", "receive", [fake.host, 125.0, ["actual_digital_output_bits"]], timeout=5)
        for method, index in (("setStandardDigitalOut", 2), ("setConfigurableDigitalOut", 1),
                              ("setToolDigitalOut", 0)):
            assert host.request(method, "call", "io", method, [index, True], timeout=5)
        want = (1 << 2) | (1 << 9) | (1 << 16)
        until(lambda: host.request("bits", "call", "receive", "getActualDigitalOutputBits", [], timeout=5) == want,
              "the outputs in actual_digital_output_bits")
        assert fake.state()["digital_outputs"] == want
        assert host.request("clear", "call", "io", "setConfigurableDigitalOut", [1, False], timeout=5)
        until(lambda: fake.state()["digital_outputs"] == want & ~(1 << 9), "configurable output 1 to clear")
    finally:
        host.kill()


class _DeadHost:
    """A host whose link is gone (its every request fails), for the hand-back's own fallback."""

    alive = False
    death = "the controller link was lost"
    killed = False

    def request(self, what, *args, timeout):
        raise DeviceFault(f"host: {what}: {self.death}")

    def kill(self, why: str = "") -> None:
        self.killed = True


def test_a_hand_back_that_fails_stops_the_program_rather_than_leave_it_in_the_node(cell):
    from drivers.ur_program import ProgramHandover

    fake, robot, config, _, _ = cell
    before = fake.state()["counts"]["dashboard_stop"]
    host = _DeadHost()
    note = ProgramHandover(host, _settings(config), "UR test").release(continue_program=True)
    assert "could not be handed back" in note and "the robot program was stopped" in note
    assert fake.state()["counts"]["dashboard_stop"] == before + 1
    assert host.killed
    _reconnected(robot)  # the dashboard's stop ended the module's control script too


def test_external_control_needs_a_program_to_hand_over():
    robot = URRobot(URRobotSettings(type="ur", control="external_control"), AdapterContext(WallClock()))
    with pytest.raises(InputError, match="tcpcal await-program"):
        robot.connect()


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
