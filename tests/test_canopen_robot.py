"""The CANopen robot adapter against strict simulated CiA 402 drives and CiA 406 encoders (canopen LocalNodes)
on python-can's virtual bus: SYNC sampling, both motion modes, the count scale, and every stop path,
asserted on the simulated drives' own records (state machine, last set-point, NMT state)."""

from __future__ import annotations

import math
import struct
import threading
import time

import can
import numpy as np
import pytest

from app.errors import DeviceFault, InputError
from app.motion_timing import trapezoid_duration
from drivers.canopen_sim.drive import FAULT, OPERATION_ENABLED, QUICK_STOP, SWITCH_ON_DISABLED
from tests.can_fixtures import Cell, at_nodes, encoders, write_config

pytestmark = pytest.mark.timeout(30)
SPEED, ACCEL = math.radians(60), math.radians(150)
NODES = range(1, 7)


@pytest.fixture
def cell(request, tmp_path):
    overrides = getattr(request, "param", None) or {}
    c = Cell(write_config(tmp_path, overrides), rig=False)
    yield c
    c.close()


def test_connect_reads_the_start_joints(cell):
    start = np.radians([d.start_deg for d in cell.config.robot.simulate.drives])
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
    moves = [sim.nodes[n].moves[-1] for n in NODES]
    assert moves[0].sync is not None and {m.sync for m in moves} == {moves[0].sync}  # one SYNC started all
    # the profiles the host wrote over SDO plan one duration for every joint...
    planned = []
    dmax = float(np.max(np.abs(target - q0)))
    for n, dq in zip(NODES, np.abs(target - q0), strict=True):
        drive = sim.nodes[n]
        v, a, d = (drive.value(i) for i in (0x6081, 0x6083, 0x6084))
        assert a == d
        # the configured speed and acceleration, shared out by distance, in the drive's own counts
        assert v == pytest.approx(SPEED * dq / dmax * drive.counts_per_rad(), abs=1.0)
        assert a == pytest.approx(ACCEL * dq / dmax * drive.counts_per_rad(), abs=1.0)
        planned.append(trapezoid_duration(dq * drive.counts_per_rad(), v, a))  # the drive's own scale
    assert max(planned) - min(planned) < 1e-3 * max(planned)
    # ...and the simulated drives ran them so: the profiles' own durations, in simulated time
    ran = [m.end - m.start for m in moves]
    assert max(ran) - min(ran) < 1e-3 * max(ran)
    assert ran[0] == pytest.approx(max(planned), rel=1e-3)
    assert all(sim.nodes[n].state == OPERATION_ENABLED for n in NODES)




def test_a_move_to_where_the_arm_is_commands_nothing(cell):
    robot, sim = cell.robot, cell.sim
    before = {n: len(sim.nodes[n].moves) for n in NODES}
    robot.move_joints(robot.read_joints().q_rad, SPEED, ACCEL)
    assert {n: len(sim.nodes[n].moves) for n in NODES} == before  # no set-point reached any drive


def test_a_drive_slower_than_its_profile_is_a_fault_at_the_moves_time_limit_naming_it(tmp_path):
    """Drives 3 and 5 limited by their own 0x607F (max profile velocity) to a crawl: the move is given its
    profile's duration × 1.5 plus the margin, then ends as a fault that names the first drive still short of
    its target, and the arm is stopped."""
    margin = 0.3
    slow = {"max_profile_velocity": 100}  # counts/s: about 0.6 °/min at the joint
    c = Cell(write_config(tmp_path, at_nodes(list(NODES), per_drive={2: slow, 4: slow},
                                             move_timeout_margin_s=margin)), rig=False)
    try:
        q0 = c.robot.read_joints().q_rad
        target = q0 + np.radians([20, -10, 15, 5, -30, 40])
        limit = trapezoid_duration(math.radians(40), SPEED, ACCEL) * 1.5 + margin
        t0 = time.monotonic()
        with pytest.raises(DeviceFault, match=rf"node 3 \(joint 3\)\S*: target not reached within {limit:.1f} s"):
            c.robot.move_joints(target, SPEED, ACCEL)
        took = time.monotonic() - t0
        assert limit <= took < limit + 1.0, (took, limit)
        assert np.all(np.abs(c.sim.true_q()[[2, 4]] - target[[2, 4]]) > math.radians(5))  # they really lag
    finally:
        c.close()


def test_a_count_scale_twice_the_drives_gives_joints_off_by_exactly_that(tmp_path):
    """The simulated drives' scale is their own 0x608F × 0x6091: a config claiming 8192 counts per motor turn
    where the drives have 4096 reads every joint's distance from its zero at half its true value, and a
    move goes twice as far from the zero as commanded."""
    wrong = [{**j, "counts_per_rev": 8192} for j in at_nodes(list(NODES))["robot"]["joints"]]
    c = Cell(write_config(tmp_path, {"robot": {"joints": wrong}}), rig=False)
    try:
        zero = np.radians([j.zero_offset_deg for j in c.config.robot.joints])
        true = c.sim.true_q()
        read = c.robot.read_joints().q_rad
        assert np.allclose(read - zero, (true - zero) / 2, atol=1e-4)
        assert np.max(np.abs(read - true)) > math.radians(40)  # joint 2 and 4: about 45° and 3° off...
        target = read + np.radians(2)
        c.robot.move_joints(target, SPEED, ACCEL)
        assert np.allclose(c.sim.true_q() - zero, 2 * (target - zero), atol=1e-4)  # ...and it moved 4°
    finally:
        c.close()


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


def _holds_where_it_stopped(sim, far: dict[int, float]) -> None:
    """Every drive's last set-point (0x607A) is where it stopped (the quick-stop RPDO's target: within the
    braking distance), not the target of the move it was on."""
    for n in NODES:
        drive = sim.nodes[n]
        here = drive.position()[0]
        assert abs(drive.target - here) < 0.5 * abs(far[n] - here), (n, drive.target, here, far[n])


def _wait_for(condition, timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


@pytest.mark.parametrize("cell", [{}, {"robot": {"simulate": {"quick_stop_option": 2}}}], indirect=True,
                         ids=["option-6-stays-quick-stopped", "option-2-falls-to-switch-on-disabled"])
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
    option = sim.drives()[0].quick_stop_option()
    for n in NODES:
        drive = sim.nodes[n]
        assert drive.state == (QUICK_STOP if option >= 5 else SWITCH_ON_DISABLED)
        assert QUICK_STOP in [s for _, s in drive.history[-3:]]  # it went through QUICK STOP ACTIVE
    _holds_where_it_stopped(sim, {n: sim.nodes[n].moves[-1].target for n in NODES})
    assert not np.allclose(sim.true_q(), target, atol=0.01)
    robot.move_joints(q0, SPEED, ACCEL)  # a new move after the stop re-enables and moves
    assert np.allclose(sim.true_q(), q0, atol=math.radians(0.003))
    assert all(sim.nodes[n].state == OPERATION_ENABLED for n in NODES)


def test_stop_takes_effect_at_once_without_waiting_for_a_sync(cell):
    """Quick stop over SDO is confirmed by every drive before stop() returns; no SYNC is needed."""
    robot, sim = cell.robot, cell.sim
    syncs = [len(sim.nodes[n].sync_counters) for n in NODES]
    assert all(sim.nodes[n].state == OPERATION_ENABLED for n in NODES)
    robot.stop()
    assert [len(sim.nodes[n].sync_counters) for n in NODES] == syncs  # no SYNC went out
    assert all(sim.nodes[n].state == QUICK_STOP for n in NODES)


def test_a_buffered_rpdo_cannot_re_enable_a_quick_stopped_drive(cell):
    """A synchronous RPDO1 a drive still holds (enable + new set-point, sent just before the stop) is
    actuated on the next SYNC. With quick stop option code 6 the drive stays in QUICK STOP ACTIVE, where
    that controlword would enable it again; stop() sends its own RPDO1 (quick stop) that replaces it."""
    robot, sim = cell.robot, cell.sim
    assert all(d.quick_stop_option() == 6 for d in sim.drives())
    q0 = robot.read_joints().q_rad
    started = [len(sim.nodes[n].moves) for n in NODES]
    far = {n: round(sim.nodes[n].counts(q0[n - 1] + math.radians(90))) for n in NODES}
    with can.Bus(interface="virtual", channel=robot.channel) as host_side:  # the RPDOs of the move before
        for n in NODES:
            host_side.send(can.Message(arbitration_id=0x200 + n, is_extended_id=False,
                                       data=struct.pack("<Hi", 0x3F, far[n])))
    robot.stop()
    for _ in range(3):
        robot.read_joints()  # SYNCs: each drive actuates the RPDO it holds
    assert all(sim.nodes[n].state == QUICK_STOP for n in NODES)
    assert [len(sim.nodes[n].moves) for n in NODES] == started  # no new set-point taken
    assert all(sim.nodes[n].target == round(sim.nodes[n].position()[0]) for n in NODES)  # held where it is
    assert np.allclose(robot.read_joints().q_rad, q0, atol=1e-6)


def test_abort_ends_a_pp_move_at_once_and_stops_the_drives(cell):
    robot, sim = cell.robot, cell.sim
    q0 = robot.read_joints().q_rad
    sim.motion_started.clear()
    thread, out = _move_on_thread(robot, q0 + np.radians(60))
    assert sim.motion_started.wait(10), "the drives never started"
    cell.context.cancel.set()  # the operator's Abort: the adapter stops the drives itself
    thread.join(timeout=2.0)
    assert not thread.is_alive()
    assert "move aborted by the operator" in str(out.get("fault"))
    assert all(sim.nodes[n].state == QUICK_STOP for n in NODES)
    cell.context.cancel.clear()
    _until_steady(robot)
    _holds_where_it_stopped(sim, {n: sim.nodes[n].moves[-1].target for n in NODES})


@pytest.mark.parametrize("cell", [{"robot": {"sdo_timeout_s": 0.3}}], indirect=True)
def test_stop_falls_back_to_nmt_stop_when_a_drive_does_not_answer_sdo(cell):
    robot, sim = cell.robot, cell.sim
    sim.inject("sdo_mute", node=3)
    robot.stop()  # never raises; node 3's SDO quick stop times out
    assert _wait_for(lambda: all(n.local.nmt.state == "STOPPED" for n in sim.all_nodes()))
    assert sim.nodes[3].state == FAULT  # it stopped on leaving OPERATIONAL (0x6007 = 1: fault)
    assert all(sim.nodes[n].state == QUICK_STOP for n in NODES if n != 3)


@pytest.mark.parametrize("channel", ["rpdo", "sdo"])
def test_stop_falls_back_to_nmt_stop_when_a_channel_is_busy(cell, channel):
    """Another thread's RPDO or SDO exchange holds the channel: stop() waits briefly, never uses the channel
    concurrently, and stops every node by NMT instead."""
    robot, sim = cell.robot, cell.sim
    lock = robot.pp.rpdo_lock if channel == "rpdo" else robot.link.sdo_locks[3]
    with lock:
        t = time.monotonic()
        robot.stop()
        assert time.monotonic() - t < 2.0
        assert lock.locked()  # still ours: stop() did not take it from the thread holding it
    assert _wait_for(lambda: all(n.local.nmt.state == "STOPPED" for n in sim.all_nodes()))
    # node 3 without its SDO quick stop stopped on leaving OPERATIONAL (0x6007 = 1: fault)
    assert all(sim.nodes[n].state == (FAULT if channel == "sdo" and n == 3 else QUICK_STOP) for n in NODES)


def test_close_quick_stops_the_drives_before_it_takes_them_out_of_operational(tmp_path):
    """Leaving OPERATIONAL while enabled would be a communication abort (0x6007 = 1: FAULT, EMCY 0x8100)."""
    c = Cell(write_config(tmp_path), rig=False)
    sim = c.sim
    c.close()
    assert all(sim.nodes[n].state == QUICK_STOP for n in NODES)
    assert all(sim.nodes[n].emcy_log == [] for n in NODES)


def test_an_abort_while_the_move_sets_up_its_profiles_sends_no_set_point(cell):
    """The abort arrives after the profiles went out over SDO and before the RPDOs: none is sent."""
    robot, sim = cell.robot, cell.sim
    q0 = robot.read_joints().q_rad
    started = [len(sim.nodes[n].moves) for n in NODES]

    def abort_on_the_last_profile_write(index, subindex, od, data):
        if index == 0x6084:
            cell.context.cancel.set()  # before the drive confirms the write
    sim.nodes[6].local.add_write_callback(abort_on_the_last_profile_write)
    rpdos = []
    with can.Bus(interface="virtual", channel=robot.channel) as bus:
        notifier = can.Notifier(bus, [lambda m: 0x201 <= m.arbitration_id <= 0x206 and rpdos.append(bytes(m.data))],
                                timeout=0.1)
        try:
            with pytest.raises(DeviceFault, match="move aborted by the operator"):
                robot.move_joints(q0 + np.radians(30), SPEED, ACCEL)
        finally:
            notifier.stop()
    enabling = [d for d in rpdos if struct.unpack_from("<H", d)[0] & 0x0F == 0x0F]
    assert enabling == [], [d.hex() for d in rpdos]  # only stop()'s quick-stop RPDOs went out
    assert [len(sim.nodes[n].moves) for n in NODES] == started
    assert all(sim.nodes[n].state == QUICK_STOP for n in NODES)


def test_a_stop_that_races_the_re_enable_of_a_new_move_wins(cell):
    """A stop() that lands while a new move re-enables the drives after an earlier stop must leave every
    drive stopped, not re-enabled by the rest of that enable sequence."""
    robot, sim = cell.robot, cell.sim
    robot.stop()  # the earlier stop: the next move re-enables

    def stop_lands_on_enable(index, subindex, od, data):
        if index == 0x6040 and od.decode_raw(data) == 0x0F and robot.pp.needs_enable:
            robot._stop_gen += 1  # a stop() from another thread has begun (its quick stop is on its way)
    sim.nodes[3].local.add_write_callback(stop_lands_on_enable)
    with pytest.raises(DeviceFault, match="quick stop before arrival"):
        robot.move_joints(robot.read_joints().q_rad + np.radians(10), SPEED, ACCEL)
    assert all(sim.nodes[n].state == QUICK_STOP for n in NODES), {n: sim.nodes[n].state for n in NODES}


def test_stop_never_raises_when_the_bus_is_gone(cell):
    cell.robot.link.bus.shutdown()  # the CAN interface went away
    cell.robot.stop()
    cell.robot.stop()


@pytest.mark.parametrize(("fault", "node", "pattern"), [
    ("heartbeat_stop", 3, r"node 3 \(joint 3\): heartbeat lost"),
    ("tpdo_missing", 4, r"node 4 \(joint 4\): no TPDO1 .* of SYNC"),
    ("emcy", 2, r"node 2 \(joint 2\): EMCY 0x8611"),
    ("drive_fault_quiet", 5, r"node 5 \(joint 5\)\S*: drive fault during motion \(statusword 0x\w{4}\)"),
    ("bus_error", None, r"bus virtual:tcpcal-sim: 10 error frames|bus virtual:tcpcal-sim: 5 error frames"),
])
def test_fault_during_motion_stops_every_drive_and_names_the_node(tmp_path, fault, node, pattern):
    # a short heartbeat timeout so the loss is seen within the move (the sim config is generous for load)
    path = write_config(tmp_path, {"robot": {"heartbeat_timeout_s": 0.3, "simulate": {
        "time_scale": 2, "faults": [{"fault": fault, "node": node, "at_move": 2, "delay_s": 0.03}]}}})
    c = Cell(path, rig=False)
    try:
        q0 = c.robot.read_joints().q_rad
        c.robot.move_joints(q0 + np.radians(5), SPEED, ACCEL)  # move 1: clean
        with pytest.raises(DeviceFault, match=pattern) as info:
            c.robot.move_joints(q0 + np.radians(60), SPEED, ACCEL)
        assert "\n" not in str(info.value)
        states = {n: c.sim.nodes[n].state for n in NODES}
        assert all(s in (QUICK_STOP, FAULT) for s in states.values()), states
        assert not np.allclose(c.sim.true_q(), q0 + np.radians(60), atol=0.01)  # stopped short
        latched = dict(c.robot.pp.counts)  # the last position the adapter latched from each drive
        with can.Bus(interface="virtual", channel=c.robot.channel) as other:
            other.send(can.Message(arbitration_id=0x80, is_extended_id=False, data=b""))  # a later SYNC (the rig's)
        assert _wait_for(lambda: all(c.sim.nodes[n].target == latched[n] for n in NODES)), (
            {n: (c.sim.nodes[n].target, latched[n]) for n in NODES})  # the quick-stop RPDO's set-point
    finally:
        c.close()


def test_identity_mismatch_is_a_fault_naming_the_node(tmp_path):
    swapped = at_nodes(list(NODES), per_drive={4: {"product_code": 0x1234}})  # someone swapped in another drive
    with pytest.raises(DeviceFault, match=r"node 5 \(joint 5\): identity .* product 0x00001234, expected .*0x04020001"):
        Cell(write_config(tmp_path, swapped), rig=False)


def test_pp_mode_refuses_encoders(tmp_path):
    overrides = encoders()
    overrides["robot"]["motion"] = "cia402-pp"
    with pytest.raises(InputError, match="cia402-pp needs every joint"):
        Cell(write_config(tmp_path, overrides), rig=False)


@pytest.mark.parametrize("cell", [encoders()], indirect=True)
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
    assert np.allclose(q, cell.sim.true_q(), atol=1e-5)
    assert robot.is_steady()


@pytest.mark.parametrize("cell", [{**encoders(), "robot": {**encoders()["robot"], "external": {"timeout_s": 0.3}}}],
                         indirect=True)
def test_external_motion_times_out_when_nobody_moves_the_arm(cell):
    cell.robot.prompt = lambda q: None
    q0 = cell.robot.read_joints().q_rad
    with pytest.raises(DeviceFault, match=r"not steady at the target within 0\.3 s"):
        cell.robot.move_joints(q0 + np.radians(10), SPEED, ACCEL)


@pytest.mark.parametrize("cell", [{**encoders(), "robot": {**encoders()["robot"], "external": {"timeout_s": 600}}}],
                         indirect=True)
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


@pytest.mark.parametrize("cell", [{**encoders(), "robot": {**encoders()["robot"], "external": {"timeout_s": 600}}}],
                         indirect=True)
def test_stop_ends_the_wait_for_an_external_move_at_once(cell):
    robot = cell.robot
    prompted = threading.Event()
    robot.prompt = lambda q: prompted.set()
    thread, out = _move_on_thread(robot, robot.read_joints().q_rad + np.radians(10))
    assert prompted.wait(10)
    robot.stop()  # the run's stop (a fault elsewhere, a signal)
    thread.join(timeout=2.0)
    assert not thread.is_alive()
    assert "waiting for the arm at the target ended by stop()" in str(out.get("fault"))
