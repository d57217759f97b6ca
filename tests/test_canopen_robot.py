"""The CANopen robot adapter against simulated CiA 402 drives and CiA 406 encoders (canopen LocalNodes)
on python-can's virtual bus: connect, SYNC sampling, both motion modes, write-back, and every fault."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from app.errors import DeviceFault, InputError
from app.geometry import pose_from_mm_rpy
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


def test_connect_reads_the_start_joints_and_samples_quickly(cell):
    start = np.radians(cell.config.robot.simulate.start_joints_deg)
    reading = cell.robot.read_joints()
    assert np.allclose(reading.q_rad, start, atol=math.radians(0.002))
    assert np.allclose(reading.q_rad, cell.sim.true_q(), atol=4e-5)  # one count of the coarsest joint
    times = []
    for _ in range(30):
        t = time.perf_counter()
        cell.robot.read_joints()
        times.append(time.perf_counter() - t)
    assert np.median(times) < 0.02  # SYNC → six TPDO1 + six TPDO2, in-process
    assert cell.robot.is_steady()


def test_pp_move_starts_together_and_arrives_together(cell):
    robot = cell.robot
    q0 = robot.read_joints().q_rad
    target = q0 + np.radians([20, -10, 15, 5, -30, 40])
    arrivals = {}
    original = robot.sync_sample

    def watching(*args, **kwargs):
        reading = original(*args, **kwargs)
        for node, sw in robot._status.items():
            if sw & 0x1000:
                arrivals.setdefault(node, None)
            elif node in arrivals and arrivals[node] is None and sw & 0x0400:
                arrivals[node] = time.monotonic()
        return reading

    robot.sync_sample = watching
    robot.move_joints(target, SPEED, ACCEL)
    robot.sync_sample = original
    assert np.allclose(robot.read_joints().q_rad, target, atol=math.radians(0.003))
    assert np.allclose(cell.sim.true_q(), target, atol=math.radians(0.003))
    done = [t for t in arrivals.values() if t is not None]
    assert len(done) == 6 and max(done) - min(done) < 0.05  # scaled profiles: one arrival
    assert all(cell.sim.nodes[n].state == OPERATION_ENABLED for n in range(1, 7))


def test_stop_is_safe_any_time_and_quick_stops_the_drives(cell):
    robot = cell.robot
    robot.stop()
    robot.stop()
    q0 = robot.read_joints().q_rad
    cell.sim.inject_later(0.05, "bus_error", count=0)  # no-op timer: exercises cancellation in close
    import threading

    threading.Timer(0.08, robot.stop).start()
    with pytest.raises(DeviceFault, match=r"target not reached|drive fault"):
        robot.settings = robot.settings.model_copy(update={"move_timeout_margin_s": 0.3})
        robot.move_joints(q0 + np.radians(60), SPEED, ACCEL)
    assert all(cell.sim.nodes[n].state == QUICK_STOP for n in range(1, 7))
    assert not np.allclose(cell.sim.true_q(), q0 + np.radians(60), atol=0.01)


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
