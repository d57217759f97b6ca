"""The UR adapter's judgements on their own, with no controller: what in the RTDE state is a fault, when a
silent controller has stalled, when a read-back TCP is another one, and which control script is ours to end.

The adapter applies each of these to what ur_rtde reads from the fake controller in ``test_ur_adapter.py``;
here every input a real controller can send is tried one at a time, also those the fake never produces
(a single stop bit without the others a controller usually sets with it)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from app.geometry import Pose, rotvec_to_matrix
from drivers.base import AdapterContext, WallClock
from drivers.ur_robot import (
    READBACK_TOLERANCE,
    RUNTIME_PLAYING,
    FreshWatch,
    URRobot,
    URRobotSettings,
    pose_difference,
    readback_differs,
    status_fault,
    tcp_script,
    tcp_vector,
    vector_pose,
)

NORMAL = 1  # safety_status_bits bit 0: normal mode
SAFETY_MODE = 1


@pytest.mark.parametrize(("bit", "says"), [
    (7, "emergency stop"), (5, "emergency stop"), (6, "emergency stop"),  # is_emergency_stopped, system, robot
    (2, "protective stop"),
    (4, "safety stop"), (8, "safety stop"), (9, "safety stop"),  # safeguard, violation, fault
])
def test_each_stop_bit_alone_is_a_fault_of_its_kind(bit, says):
    why = status_fault(True, 1 << bit, SAFETY_MODE, RUNTIME_PLAYING)
    assert why is not None and why.startswith(says), why


@pytest.mark.parametrize("runtime", [0, 1, 3, 4, 5])  # stopping, stopped, pausing, paused, resuming
def test_a_control_script_that_does_not_play_is_a_fault(runtime):
    why = status_fault(True, NORMAL, SAFETY_MODE, runtime)
    assert why is not None and "control script stopped" in why


def test_a_healthy_state_is_no_fault_and_a_lost_link_is_one():
    assert status_fault(True, NORMAL, SAFETY_MODE, RUNTIME_PLAYING) is None
    assert status_fault(True, NORMAL | (1 << 1) | (1 << 3), SAFETY_MODE, RUNTIME_PLAYING) is None  # reduced, recovery
    assert status_fault(False, NORMAL, SAFETY_MODE, RUNTIME_PLAYING) == "lost the RTDE connection to the controller"


def test_a_controller_whose_clock_moves_never_stalls_however_long_it_runs():
    watch = FreshWatch(0.5)
    for k in range(2000):  # 20 s of states at 100 Hz, timestamps rising
        assert watch.update(timestamp=1000.0 + k * 0.008, now=k * 0.01) is None


def test_the_same_timestamp_beyond_the_timeout_is_a_stall_of_that_length():
    watch = FreshWatch(0.5)
    assert watch.update(5.0, now=100.0) is None
    assert watch.update(5.0, now=100.5) is None  # at the timeout: not yet
    assert watch.update(5.0, now=100.75) == pytest.approx(0.75)  # the silence is counted from the last change
    assert watch.update(5.008, now=101.0) is None  # a new state ends it
    assert watch.update(5.008, now=101.4) is None


def _turned(rotvec) -> Pose:
    return Pose(rotvec_to_matrix(np.asarray(rotvec, float)), np.zeros(3))


@pytest.mark.parametrize("angle", [0.0, 1e-5, 0.1, 1.0, 2.5, 3.0, math.pi])
def test_pose_difference_is_the_rotation_angle_between_them_whatever_the_axis(angle):
    rng = np.random.default_rng(7)
    for _ in range(20):
        start = rng.normal(size=3)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        a = Pose(rotvec_to_matrix(start), np.array([0.1, 0.2, 0.3]))
        b = Pose(a.rotation @ rotvec_to_matrix(axis * angle), np.array([0.1, 0.2, 0.3]) + axis * 2e-3)
        dt, dr = pose_difference(a, b)
        assert dt == pytest.approx(2e-3, abs=1e-12)
        assert dr == pytest.approx(angle, abs=2e-7)  # near 0 and π acos loses digits, never its domain


def test_a_pose_against_itself_differs_by_nothing_even_with_rounding():
    rng = np.random.default_rng(3)
    for _ in range(500):  # some of these have a trace a rounding error above 3
        a = _turned(rng.normal(size=3) * 2)
        assert pose_difference(a, a) == pytest.approx((0.0, 0.0), abs=1e-7)


def test_a_read_back_differs_by_position_or_by_angle_alone():
    want = Pose(rotvec_to_matrix([0.0, 0.2, 0.6]), np.array([0.0015, -0.002, 0.182]))
    step = 1.5 * READBACK_TOLERANCE
    moved = Pose(want.rotation, want.translation_m + np.array([0.0, 0.0, step]))
    turned = Pose(want.rotation @ rotvec_to_matrix([step, 0.0, 0.0]), want.translation_m)
    close = Pose(want.rotation @ rotvec_to_matrix([0.5 * READBACK_TOLERANCE, 0.0, 0.0]),
                 want.translation_m + np.array([0.5 * READBACK_TOLERANCE, 0.0, 0.0]))
    assert readback_differs(want, moved) and readback_differs(want, turned)
    assert not readback_differs(want, close) and not readback_differs(want, want)


def test_the_tcp_vector_round_trips_and_the_snippet_names_what_it_was_written_for():
    tcp = Pose(rotvec_to_matrix([0.0, 0.2, 0.6]), np.array([0.0015, -0.002, 0.182]))
    back = vector_pose(tcp_vector(tcp))
    assert pose_difference(tcp, back)[0] < 1e-15 and pose_difference(tcp, back)[1] < 1e-9
    assert tcp_script(tcp, "installation a.installation").splitlines()[0].endswith(" — installation a.installation")
    head = tcp_script(tcp).splitlines()[0]
    assert head.startswith("# written by tcpcal ") and " — " not in head


class _Host:
    """Stands in for the host process of ur_rtde (``drivers.ur_client.ClientHost``): records what it is asked."""

    def __init__(self):
        self.alive, self.requests, self.killed = True, [], False

    def wait_idle(self, timeout_s: float) -> bool:
        return True

    def request(self, what, *args, **kwargs):
        self.requests.append(what)
        return True

    def kill(self) -> None:
        self.killed = True


def _robot(handover_host=None) -> URRobot:
    extras = {} if handover_host is None else {"ur_handover": SimpleNamespace(host=handover_host)}
    return URRobot(URRobotSettings(host="127.0.0.1"), AdapterContext(WallClock(), extras=extras))


def test_close_ends_our_control_script_and_its_host():
    robot, host = _robot(), _Host()
    robot._host = host
    robot.close()
    assert host.requests == ["stopScript"] and host.killed and robot._host is None


def test_close_leaves_a_programs_hand_over_to_the_program():
    """The robot program's External Control node gave tcpcal its script: ending it is the hand-over's job."""
    host = _Host()
    robot = _robot(handover_host=host)
    robot._host = host
    robot.close()
    assert host.requests == [] and not host.killed and robot._host is None


def test_a_host_of_our_own_beside_a_hand_over_is_ended():
    ours = _Host()
    robot = _robot(handover_host=_Host())
    robot._host = ours
    robot.close()
    assert ours.requests == ["stopScript"] and ours.killed


def test_stop_with_nothing_connected_does_nothing_and_never_raises():
    robot = _robot()
    robot.stop()  # no host, no control script of ours: nothing to stop, nobody else's program touched
    robot._host = _Host()
    robot._host.alive = False
    robot.stop()
    assert robot._host.requests == []


def test_the_snippet_is_written_whole_into_folders_that_do_not_exist_yet(tmp_path):
    from drivers.ur_fake.controller import parse_tcp_script

    path = tmp_path / "cell" / "programs" / "tcpcal_tcp.script"
    robot = URRobot(URRobotSettings(tcp_write="installation", tcp_script_path=str(path)), AdapterContext(WallClock()))
    tcp = Pose(rotvec_to_matrix([0.0, 0.2, 0.6]), np.array([0.0015, -0.002, 0.182]))
    robot._write_snippet(tcp)
    np.testing.assert_allclose(parse_tcp_script(path.read_text()), tcp_vector(tcp), atol=1e-12)
    assert sorted(p.name for p in path.parent.iterdir()) == ["tcpcal_tcp.script"]  # no temporary file left


def test_a_snippet_that_cannot_be_written_is_a_fault_with_the_systems_reason(tmp_path):
    from app.errors import DeviceFault

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    robot = URRobot(URRobotSettings(tcp_write="installation", tcp_script_path=str(blocker / "tcpcal_tcp.script")),
                    AdapterContext(WallClock()))
    with pytest.raises(DeviceFault, match="cannot write") as info:
        robot._write_snippet(Pose(np.eye(3), np.zeros(3)))
    assert "[Errno" not in str(info.value) and str(info.value).count(str(blocker)) == 1
