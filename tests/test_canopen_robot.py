"""The CANopen robot adapter against simulated CiA 402 drives and CiA 406 encoders (canopen LocalNodes)
on python-can's virtual bus: connect, SYNC sampling, both motion modes, write-back, and every fault."""

from __future__ import annotations

import json
import math
import struct
import threading
import time

import can
import numpy as np
import pytest

from app.errors import DeviceFault, InputError
from app.geometry import pose_from_mm_rpy
from app.motion_timing import trapezoid_duration
from drivers.base import AdapterContext, WallClock
from drivers.canopen_robot import CANopenRobot, CANopenRobotSettings
from drivers.canopen_sim.nodes import FAULT, OPERATION_ENABLED, QUICK_STOP
from tests.can_fixtures import Cell, write_config

pytestmark = pytest.mark.timeout(30)
SPEED, ACCEL = math.radians(60), math.radians(150)
ENCODERS = [{"node": 11 + i, "profile": "cia406", "counts_per_rev": 1 << 20, "gear_ratio": 1, "sign": s,
             "zero_offset_deg": z} for i, (s, z) in enumerate([(1, 0), (-1, -90), (1, 0), (1, -90), (-1, 0), (1, 0)])]


@pytest.fixture
def cell(request, tmp_path):
    overrides = getattr(request, "param", None) or {}
    c = Cell(write_config(tmp_path, overrides), rig=False)
    yield c
    c.close()


def test_connect_reads_the_start_joints(cell):
    start = np.radians(cell.config.robot.simulate.start_joints_deg)
    reading = cell.robot.read_joints()
    assert np.allclose(reading.q_rad, start, atol=math.radians(0.002))
    assert np.allclose(reading.q_rad, cell.sim.true_q(), atol=4e-5)  # one count of the coarsest joint
    assert cell.robot.is_steady()  # SYNC latency: scripts/bench/canopen_sync.py


def test_pp_move_starts_together_and_arrives_together(cell):
    robot, sim = cell.robot, cell.sim
    q0 = robot.read_joints().q_rad
    target = q0 + np.radians([20, -10, 15, 5, -30, 40])
    robot.move_joints(target, SPEED, ACCEL)
    assert np.allclose(robot.read_joints().q_rad, target, atol=math.radians(0.003))
    assert np.allclose(sim.true_q(), target, atol=math.radians(0.003))
    moves = [sim.nodes[n].moves[-1] for n in range(1, 7)]
    assert moves[0].sync is not None and {m.sync for m in moves} == {moves[0].sync}  # one SYNC started all
    # the profiles the host wrote over SDO plan one duration for every joint...
    planned = []
    for n, joint, dq in zip(range(1, 7), robot.settings.joints, np.abs(target - q0), strict=True):
        sdo = sim.nodes[n].local.sdo
        v, a, d = (sdo[i].raw for i in (0x6081, 0x6083, 0x6084))
        assert a == d
        planned.append(trapezoid_duration(dq * joint.counts_per_rad, v, a))
    assert max(planned) - min(planned) < 1e-3 * max(planned)
    # ...and the simulated drives ran them so: the profiles' own durations, in simulated time
    ran = [m.end - m.start for m in moves]
    assert max(ran) - min(ran) < 1e-3 * max(ran)
    assert ran[0] == pytest.approx(max(planned), rel=1e-3)
    assert all(sim.nodes[n].state == OPERATION_ENABLED for n in range(1, 7))


def _move_on_thread(robot, target) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def move():
        try:
            robot.move_joints(target, SPEED, ACCEL)
        except DeviceFault as exc:
            out["fault"] = exc

    thread = threading.Thread(target=move, daemon=True)
    thread.start()
    return thread, out


def _until_steady(robot) -> np.ndarray:
    """SYNC (as the rig would) until every joint is at rest; the joints then."""
    for _ in range(2000):
        reading = robot.read_joints()
        if robot.is_steady():
            return reading.q_rad
    raise AssertionError("the arm never came to rest")


def test_stop_during_a_move_ends_it_at_once_and_the_drives_stay_stopped(cell):
    robot, sim = cell.robot, cell.sim
    robot.stop()
    robot.stop()  # idle, twice: harmless; the next move re-enables the drives
    q0 = robot.read_joints().q_rad
    target = q0 + np.radians(60)
    sim.motion_started.clear()
    thread, out = _move_on_thread(robot, target)
    assert sim.motion_started.wait(10), "the drives never started"
    robot.stop()
    thread.join(timeout=2.0)  # at once, not at the move's deadline (~4 s here)
    assert not thread.is_alive()
    assert "quick stop before arrival" in str(out.get("fault")) and "\n" not in str(out["fault"])
    q_stop = _until_steady(robot)
    for _ in range(5):  # later SYNCs (the rig's, say) actuate nothing that moves the arm again
        robot.read_joints()
    assert np.allclose(robot.read_joints().q_rad, q_stop, atol=1e-6)
    assert all(sim.nodes[n].state == QUICK_STOP for n in range(1, 7))
    assert not np.allclose(sim.true_q(), target, atol=0.01)
    robot.move_joints(q0, SPEED, ACCEL)  # a new move after the stop re-enables and moves
    assert np.allclose(sim.true_q(), q0, atol=math.radians(0.003))


def test_a_buffered_rpdo_cannot_re_enable_a_quick_stopped_drive(cell):
    """A synchronous RPDO1 a drive still holds (enable + new set-point, sent just before the stop) is
    actuated on the next SYNC. With quick stop option code 6 the drive stays in QUICK STOP ACTIVE, where
    that controlword would enable it again; stop() sends its own RPDO1 (quick stop) that replaces it."""
    robot, sim = cell.robot, cell.sim
    assert all(d.quick_stop_option() == 6 for d in sim.drives())
    q0 = robot.read_joints().q_rad
    started = [len(sim.nodes[n].moves) for n in range(1, 7)]
    with can.Bus(interface="virtual", channel=robot.channel) as host_side:  # the RPDOs of the move before
        for n in range(1, 7):
            far = round(sim.axes[n - 1].counts(q0[n - 1] + math.radians(90)))
            host_side.send(can.Message(arbitration_id=0x200 + n, is_extended_id=False,
                                       data=struct.pack("<Hi", 0x3F, far)))
    robot.stop()
    for _ in range(3):
        robot.read_joints()  # SYNCs: each drive actuates the RPDO it holds
    assert all(sim.nodes[n].state == QUICK_STOP for n in range(1, 7))
    assert [len(sim.nodes[n].moves) for n in range(1, 7)] == started  # no new set-point taken
    assert np.allclose(robot.read_joints().q_rad, q0, atol=1e-6)


def test_abort_ends_a_pp_move_at_once_and_stops_the_drives(cell):
    robot, sim = cell.robot, cell.sim
    q0 = robot.read_joints().q_rad
    sim.motion_started.clear()
    thread, out = _move_on_thread(robot, q0 + np.radians(60))
    assert sim.motion_started.wait(10), "the drives never started"
    cell.context.cancel.set()  # the operator's Abort (the run then calls stop() as well)
    thread.join(timeout=2.0)
    assert not thread.is_alive()
    assert "move aborted by the operator" in str(out.get("fault"))
    assert all(sim.nodes[n].state == QUICK_STOP for n in range(1, 7))


@pytest.mark.parametrize(("fault", "node", "pattern"), [
    ("heartbeat_stop", 3, r"node 3 \(joint 3\): heartbeat lost"),
    ("tpdo_missing", 4, r"node 4 \(joint 4\): no TPDO1 .* of SYNC"),
    ("emcy", 2, r"node 2 \(joint 2\): EMCY 0x8611"),
    ("bus_error", None, r"bus virtual:tcpcal-sim: 10 error frames|bus virtual:tcpcal-sim: 5 error frames"),
])
def test_fault_during_motion_stops_every_drive_and_names_the_node(tmp_path, fault, node, pattern):
    # a short heartbeat timeout so the loss is seen within the move (the sim config is generous for load)
    path = write_config(tmp_path, {"robot": {"heartbeat_timeout_s": 0.3, "simulate": {
        "start_joints_deg": [-0.42, -95.45, 89.01, -83.56, -90.0, -0.42], "time_scale": 2,
        "faults": [{"fault": fault, "node": node, "at_move": 2, "delay_s": 0.03}]}}})
    c = Cell(path, rig=False)
    try:
        q0 = c.robot.read_joints().q_rad
        c.robot.move_joints(q0 + np.radians(5), SPEED, ACCEL)  # move 1: clean
        with pytest.raises(DeviceFault, match=pattern) as info:
            c.robot.move_joints(q0 + np.radians(60), SPEED, ACCEL)
        assert "\n" not in str(info.value)
        states = {n: c.sim.nodes[n].state for n in range(1, 7)}
        assert all(s in (QUICK_STOP, FAULT) for s in states.values()), states
        assert not np.allclose(c.sim.true_q(), q0 + np.radians(60), atol=0.01)  # stopped short
    finally:
        c.close()


def test_identity_mismatch_is_a_fault_naming_the_node(tmp_path, monkeypatch):
    import drivers.canopen_sim.cell as sim_cell

    real = sim_cell.generic_od

    def other_product_on_node_5(profile, node_id):
        od = real(profile, node_id)
        if node_id == 5:
            od[0x1018][2].default = 0x1234  # someone swapped in another drive
        return od

    monkeypatch.setattr(sim_cell, "generic_od", other_product_on_node_5)
    with pytest.raises(DeviceFault, match=r"node 5 \(joint 5\): identity .* product 0x00001234, expected .*0x04020001"):
        Cell(write_config(tmp_path), rig=False)


def test_pp_mode_refuses_encoders(tmp_path):
    with pytest.raises(InputError, match="cia402-pp needs every joint"):
        Cell(write_config(tmp_path, {"robot": {"joints": ENCODERS}}), rig=False)


@pytest.mark.parametrize("cell", [{"robot": {"motion": "external", "joints": ENCODERS}}], indirect=True)
def test_external_motion_waits_until_the_arm_is_steady_near_the_target(cell):
    robot = cell.robot
    q0 = robot.read_joints().q_rad
    target = q0 + np.radians([10, 5, -5, 8, -12, 20])
    shown = []
    robot.prompt = lambda q: (shown.append(q), cell.sim.guide(q + np.radians(0.1)))
    t = time.monotonic()
    robot.move_joints(target, SPEED, ACCEL)
    assert time.monotonic() - t >= robot.settings.external.steady_time_s
    assert np.allclose(shown[0], target)
    q = robot.read_joints().q_rad
    assert np.allclose(q, target + np.radians(0.1), atol=math.radians(0.01))  # where the arm really is
    assert robot.is_steady()


@pytest.mark.parametrize("cell", [{"robot": {"motion": "external", "joints": ENCODERS,
                                             "external": {"timeout_s": 0.3}}}], indirect=True)
def test_external_motion_times_out_when_nobody_moves_the_arm(cell):
    cell.robot.prompt = lambda q: None
    q0 = cell.robot.read_joints().q_rad
    with pytest.raises(DeviceFault, match=r"not steady at the target within 0\.3 s"):
        cell.robot.move_joints(q0 + np.radians(10), SPEED, ACCEL)


@pytest.mark.parametrize("cell", [{"robot": {"motion": "external", "joints": ENCODERS,
                                             "external": {"timeout_s": 600}}}], indirect=True)
def test_abort_ends_the_wait_for_an_external_move_at_once(cell):
    robot = cell.robot
    prompted = threading.Event()
    robot.prompt = lambda q: prompted.set()  # nobody moves the arm: without an abort, a 600 s wait
    thread, out = _move_on_thread(robot, robot.read_joints().q_rad + np.radians(10))
    assert prompted.wait(10)
    cell.context.cancel.set()
    thread.join(timeout=2.0)
    assert not thread.is_alive()
    assert "motion external: waiting for the arm at the target aborted" in str(out.get("fault"))


def test_write_back_over_sdo_reads_back(cell):
    tcp = pose_from_mm_rpy([1.25, -2.5, 181.75], [0.5, -0.25, 10.0])
    back = cell.robot.write_tcp(tcp)
    assert np.allclose(back.translation_m, tcp.translation_m, atol=1e-6)
    assert np.allclose(back.rotation, tcp.rotation, atol=1e-6)
    stored = cell.sim.controller.local.sdo[0x2200][3].raw
    assert stored == pytest.approx(181.75, abs=1e-4)
    assert np.allclose(cell.robot.read_tcp().translation_m, tcp.translation_m, atol=1e-6)


def test_write_back_to_a_file_in_the_documented_format(tmp_path):
    out = tmp_path / "ctl" / "tcp.json"
    c = Cell(write_config(tmp_path, {"robot": {"write_back": {"mode": "file", "path": str(out)}}}), rig=False)
    try:
        tcp = pose_from_mm_rpy([1.0, 2.0, 180.0], [0, 0, 90])
        back = c.robot.write_tcp(tcp)
        doc = json.loads(out.read_text())
        assert doc["format"] == "tcpcal-tcp/1"
        assert np.allclose(doc["tcp"]["xyz_mm"], [1.0, 2.0, 180.0])
        assert np.allclose(doc["tcp"]["rpy_deg"], [0, 0, 90])
        assert np.allclose(back.translation_m, tcp.translation_m)
    finally:
        c.close()


def test_write_back_none_writes_nothing():
    settings = CANopenRobotSettings.model_validate({
        "type": "canopen", "model": "ur5e", "joints": [{"node": 1}], "write_back": {"mode": "none"}})
    robot = CANopenRobot(settings, AdapterContext(WallClock()))  # no bus needed: nothing goes to it
    assert robot.write_tcp(pose_from_mm_rpy([1, 2, 180], [0, 0, 0])) is None
    assert "writes nothing" in robot.describe_write()
