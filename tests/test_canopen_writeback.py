"""TCP write-back of the CANopen adapter, asserted on what the device holds: the simulated controller's
memory read back over SDO after a power cycle (it keeps SDO writes in RAM until 0x1010 "save"), or the
file."""

from __future__ import annotations

import json
import uuid

import can
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from app.errors import DeviceFault
from app.geometry import pose_from_mm_rpy
from app.run.writeback import write_checked
from drivers.base import AdapterContext, WallClock
from drivers.canopen_robot import CANopenRobot, CANopenRobotSettings
from drivers.canopen_sim.cell import SimCell
from drivers.canopen_sim.settings import SimulateSettings
from tests.can_fixtures import Cell, PoweredController, write_config

pytestmark = pytest.mark.timeout(30)
TCP_MM, TCP_DEG = [1.25, -2.5, 181.75], [0.5, -0.25, 10.0]
INT32_UM = [{"axis": a, "index": 0x2210, "subindex": s + 1, "type": "int32", "scale": 0.001}
            for s, a in enumerate(("x_mm", "y_mm", "z_mm"))]
SIM_INT32 = [{k: v for k, v in o.items() if k != "scale"} for o in INT32_UM]  # the controller's own objects


def _controller(path) -> dict:
    return yaml.safe_load(path.read_text())["robot"]["simulate"]["controller"]


def _power_cycled(path) -> PoweredController:
    """The controller of the config at ``path``, powered on again from its memory."""
    return PoweredController(_controller(path), f"ctl-{uuid.uuid4().hex[:8]}")


def test_write_back_over_sdo_reads_back_and_is_stored(tmp_path):
    path = write_config(tmp_path)
    c = Cell(path, rig=False)
    try:
        tcp = pose_from_mm_rpy(TCP_MM, TCP_DEG)
        back = c.robot.write_tcp(tcp)
        assert np.allclose(back.translation_m, tcp.translation_m, atol=1e-6)
        assert np.allclose(back.rotation, tcp.rotation, atol=1e-6)
        assert np.allclose(c.robot.read_tcp().translation_m, tcp.translation_m, atol=1e-6)
        assert "stored with 0x1010:01" in c.robot.describe_write()
    finally:
        c.close()
    ctl = _power_cycled(path)  # what survives: the stored values
    try:
        got = [ctl.read(0x2200, s) for s in range(1, 7)]
        assert np.allclose(got, TCP_MM + TCP_DEG, atol=1e-4)
    finally:
        ctl.close()


def test_a_controller_that_keeps_writes_itself_is_not_told_to_store(tmp_path):
    path = write_config(tmp_path)
    doc = yaml.safe_load(path.read_text())
    doc["robot"]["write_back"]["store_subindex"] = None
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    c = Cell(path, rig=False)
    try:
        c.robot.write_tcp(pose_from_mm_rpy(TCP_MM, TCP_DEG))
        assert np.isclose(c.sim.controller.value(0x2200, 3), TCP_MM[2], atol=1e-4)  # in its RAM
    finally:
        c.close()
    ctl = _power_cycled(path)
    try:
        assert [ctl.read(0x2200, s) for s in range(1, 7)] == [0.0] * 6  # never stored
    finally:
        ctl.close()


def test_a_tcp_that_does_not_read_back_is_a_fault_and_never_stored(tmp_path):
    """int32 in 0.1 mm cannot hold 1.25 mm to within 0.01 mm: the read-back catches it before the store."""
    objects = [{**o, "scale": 0.1} for o in INT32_UM]
    path = write_config(tmp_path, {"robot": {"write_back": {"objects": objects},
                                             "simulate": {"controller": {"objects": SIM_INT32}}}})
    c = Cell(path, rig=False)
    try:
        with pytest.raises(DeviceFault, match=r"TCP write-back to node 20: x_mm read back 1\.2000, wrote 1\.2500"):
            c.robot.write_tcp(pose_from_mm_rpy(TCP_MM, [0, 0, 0]))
    finally:
        c.close()
    assert not (tmp_path / "sim-controller-20.json").exists()  # nothing was stored


def test_int16_that_does_not_fit_is_refused_before_anything_is_written(tmp_path):
    objects = [{"axis": a, "index": 0x2220, "subindex": s + 1, "type": "int16", "scale": 0.001}
               for s, a in enumerate(("x_mm", "y_mm", "z_mm"))]
    c = Cell(write_config(tmp_path, {"robot": {"write_back": {"objects": objects}, "simulate": {"controller": {
        "objects": [{k: v for k, v in o.items() if k != "scale"} for o in objects]}}}}), rig=False)
    try:
        with pytest.raises(DeviceFault, match=r"node 20 0x2220:03: z_mm 181\.7500 does not fit int16 at scale 0\.001"):
            c.robot.write_tcp(pose_from_mm_rpy(TCP_MM, [0, 0, 0]))
        assert [c.sim.controller.value(0x2220, s) for s in (1, 2, 3)] == [0, 0, 0]
    finally:
        c.close()


def test_int32_micrometres_are_written_rounded_and_stored(tmp_path):
    path = write_config(tmp_path, {"robot": {"write_back": {"objects": INT32_UM},
                                             "simulate": {"controller": {"objects": SIM_INT32}}}})
    c = Cell(path, rig=False)
    try:
        c.robot.write_tcp(pose_from_mm_rpy([1.2506, -2.5006, 181.75], [0, 0, 0]))  # rounded, not truncated
    finally:
        c.close()
    ctl = _power_cycled(path)
    try:
        assert [ctl.read(0x2210, s) for s in (1, 2, 3)] == [1251, -2501, 181750]
    finally:
        ctl.close()


def test_a_refused_store_is_a_fault_naming_the_controller(tmp_path):
    c = Cell(write_config(tmp_path, {"robot": {"write_back": {"store_subindex": 9}}}), rig=False)
    try:
        with pytest.raises(DeviceFault, match=r"node 20 \(write-back controller\): SDO write 0x1010:09 aborted"):
            c.robot.write_tcp(pose_from_mm_rpy(TCP_MM, TCP_DEG))
    finally:
        c.close()
    assert not (tmp_path / "sim-controller-20.json").exists()


def test_write_back_to_a_file_in_the_documented_format(tmp_path):
    out = tmp_path / "ctl" / "tcp.json"
    c = Cell(write_config(tmp_path, {"robot": {"write_back": {"mode": "file", "path": str(out)}}}), rig=False)
    try:
        tcp = pose_from_mm_rpy([1.0, 2.0, 180.0], [0, 0, 90])
        back = c.robot.write_tcp(tcp)
        assert np.allclose(back.translation_m, tcp.translation_m)
        assert np.allclose(c.robot.read_tcp().rotation, tcp.rotation, atol=1e-9)
    finally:
        c.close()
    doc = json.loads(out.read_text())
    assert doc["format"] == "tcpcal-tcp/1"
    assert np.allclose(doc["tcp"]["xyz_mm"], [1.0, 2.0, 180.0])
    assert np.allclose(doc["tcp"]["rpy_deg"], [0, 0, 90])
    assert not out.with_name("tcp.json.tmp").exists()


def test_a_file_that_cannot_be_written_is_a_fault(tmp_path):
    (tmp_path / "ctl").write_text("a file where the directory should be")
    wb = {"mode": "file", "path": str(tmp_path / "ctl" / "t.json")}
    c = Cell(write_config(tmp_path, {"robot": {"write_back": wb}}), rig=False)
    try:
        with pytest.raises(DeviceFault, match=r"TCP file .*t\.json: File exists$"):
            c.robot.write_tcp(pose_from_mm_rpy(TCP_MM, TCP_DEG))
    finally:
        c.close()


def test_a_file_in_another_format_is_not_read_as_a_tcp(tmp_path):
    out = tmp_path / "tcp.json"
    out.write_text(json.dumps({"format": "other/1", "tcp": {"xyz_mm": [1, 2, 3], "rpy_deg": [0, 0, 0]}}))
    c = Cell(write_config(tmp_path, {"robot": {"write_back": {"mode": "file", "path": str(out)}}}), rig=False)
    try:
        with pytest.raises(DeviceFault, match=r"TCP file .*tcp\.json: unreadable: format is 'other/1'"):
            c.robot.read_tcp()
    finally:
        c.close()


def test_write_back_none_writes_nothing():
    settings = CANopenRobotSettings.model_validate({
        "type": "canopen", "model": "ur5e", "joints": [{"node": 1}], "write_back": {"mode": "none"}})
    robot = CANopenRobot(settings, AdapterContext(WallClock()))  # no bus needed: nothing goes to it
    assert robot.write_tcp(pose_from_mm_rpy([1, 2, 180], [0, 0, 0])) is None
    assert "writes nothing" in robot.describe_write()


def test_peek_reads_what_the_controller_holds_without_taking_the_cell(tmp_path):
    """``tcpcal status`` asks the controller over SDO only: a cell that is running (drives OPERATIONAL) sees
    no NMT command, SYNC or PDO from it."""
    path = write_config(tmp_path)
    ctl = _power_cycled(path)
    try:
        for s, v in enumerate(TCP_MM + TCP_DEG):
            ctl.write(0x2200, s + 1, v)
        ctl.store()
    finally:
        ctl.close()
    robot = yaml.safe_load(path.read_text())["robot"]
    channel = f"cell-{uuid.uuid4().hex[:8]}"
    sim = SimCell(channel, SimulateSettings.model_validate(robot["simulate"]))  # a cell that runs on its own
    seen: list[int] = []
    with can.Bus(interface="virtual", channel=channel) as bus:
        bus.send(can.Message(arbitration_id=0, data=[0x01, 0], is_extended_id=False))  # its master started it
        notifier = can.Notifier(bus, [lambda m: seen.append(m.arbitration_id)], timeout=0.1)
        try:
            settings = CANopenRobotSettings.model_validate(
                {**robot, "simulate": None, "bus": {"interface": "virtual", "channel": channel}})
            pose = CANopenRobot.peek_tcp(settings, AdapterContext(WallClock()))
        finally:
            notifier.stop()
            sim.close()
    assert np.allclose(pose.translation_m, pose_from_mm_rpy(TCP_MM, TCP_DEG).translation_m, atol=1e-7)
    assert np.allclose(pose.rotation, pose_from_mm_rpy(TCP_MM, TCP_DEG).rotation, atol=1e-6)
    rpdos = {0x200 + 0x100 * k + n for k in range(4) for n in sim.nodes}
    commands = {0x000, 0x080} | rpdos | {0x600 + n for n in sim.nodes}  # NMT, SYNC, RPDOs, SDO to a drive
    assert 0x614 in seen and not commands & set(seen), sorted(hex(i) for i in commands & set(seen))  # SDO to 20 only
    assert all(d.local.nmt.state == "OPERATIONAL" for d in sim.nodes.values())


def test_peek_on_a_simulated_cell_powers_its_controller_from_memory(tmp_path):
    path = write_config(tmp_path)
    c = Cell(path, rig=False)
    try:
        c.robot.write_tcp(pose_from_mm_rpy(TCP_MM, TCP_DEG))
    finally:
        c.close()
    loaded = CANopenRobotSettings.model_validate(yaml.safe_load(path.read_text())["robot"])
    pose = CANopenRobot.peek_tcp(loaded, AdapterContext(WallClock()))
    assert np.allclose(pose.translation_m, pose_from_mm_rpy(TCP_MM, TCP_DEG).translation_m, atol=1e-7)


# --- the rotation: its convention, what the controller holds, what it cannot hold ---------------------------

FRAME_RPY_DEG = [20.0, -30.0, 45.0]  # a rotation whose fixed-axis angles and rotation vector differ plainly


def _frame_pose():
    return pose_from_mm_rpy(TCP_MM, FRAME_RPY_DEG)


@pytest.mark.parametrize("rotation", ["rpy_xyz_deg", "rotvec_deg"])
def test_the_rotation_is_stored_in_the_convention_the_config_names(tmp_path, rotation):
    path = write_config(tmp_path, {"robot": {"write_back": {"rotation": rotation}}})
    c = Cell(path, rig=False)
    try:
        back = c.robot.write_tcp(_frame_pose())
        assert np.allclose(back.rotation, _frame_pose().rotation, atol=1e-6)
    finally:
        c.close()
    r = Rotation.from_euler("xyz", FRAME_RPY_DEG, degrees=True)
    expected = r.as_euler("xyz", degrees=True) if rotation == "rpy_xyz_deg" else r.as_rotvec(degrees=True)
    assert np.max(np.abs(r.as_rotvec(degrees=True) - FRAME_RPY_DEG)) > 5  # the two conventions differ here
    ctl = _power_cycled(path)  # what the controller holds after tcpcal's process ended
    try:
        held = [ctl.read(0x2200, s) for s in range(1, 7)]
    finally:
        ctl.close()
    assert np.allclose(held[:3], TCP_MM, atol=1e-4)
    assert np.allclose(held[3:], expected, atol=1e-4)
    c = Cell(path, rig=False)  # and the adapter reads it back as the same pose
    try:
        assert np.allclose(c.robot.read_tcp().rotation, _frame_pose().rotation, atol=1e-6)
    finally:
        c.close()


def test_a_rotation_that_does_not_read_back_is_a_fault_and_never_stored(tmp_path):
    """int16 in 0.1° cannot hold 20.0° ± 0.01° exactly everywhere: the read-back catches it before the store."""
    rot = [{"axis": a, "index": 0x2230, "subindex": s + 1, "type": "int16", "scale": 0.1}
           for s, a in enumerate(("rx_deg", "ry_deg", "rz_deg"))]
    xyz = yaml.safe_load(write_config(tmp_path).read_text())["robot"]["write_back"]["objects"][:3]
    sim_rot = [{k: v for k, v in o.items() if k != "scale"} for o in rot]
    path = write_config(tmp_path, {"robot": {"write_back": {"objects": xyz + rot},
                                             "simulate": {"controller": {"objects": xyz + sim_rot}}}})
    c = Cell(path, rig=False)
    try:
        with pytest.raises(DeviceFault, match=r"TCP write-back to node 20: rx_deg read back 1\.2000, wrote 1\.2345$"):
            c.robot.write_tcp(pose_from_mm_rpy(TCP_MM, [1.2345, 0, 0]))
    finally:
        c.close()
    assert not (tmp_path / "sim-controller-20.json").exists()  # nothing was stored


def test_a_rotation_without_objects_is_refused_before_anything_is_written(tmp_path):
    xyz = yaml.safe_load(write_config(tmp_path).read_text())["robot"]["write_back"]["objects"][:3]
    c = Cell(write_config(tmp_path, {"robot": {"write_back": {"objects": xyz}}}), rig=False)
    try:
        with pytest.raises(DeviceFault, match=r"node 20: no object for rx_deg \(write_back\.objects\), cannot hold "
                                              r"rx_deg 20\.0000 \(rpy_xyz_deg\); nothing written$"):
            c.robot.write_tcp(_frame_pose())
        assert [c.sim.controller.value(0x2200, s) for s in (1, 2, 3)] == [0.0] * 3
        back = c.robot.write_tcp(pose_from_mm_rpy(TCP_MM, [0, 0, 0]))  # a position alone is fine
        assert np.allclose(back.translation_m, pose_from_mm_rpy(TCP_MM, [0, 0, 0]).translation_m, atol=1e-6)
    finally:
        c.close()


def test_the_file_names_its_rotation_convention_by_its_key(tmp_path):
    out = tmp_path / "tcp.json"
    wb = {"mode": "file", "path": str(out), "rotation": "rotvec_deg"}
    c = Cell(write_config(tmp_path, {"robot": {"write_back": wb}}), rig=False)
    try:
        back = c.robot.write_tcp(_frame_pose())
        assert np.allclose(back.rotation, _frame_pose().rotation, atol=1e-9)
    finally:
        c.close()
    doc = json.loads(out.read_text())
    assert doc["format"] == "tcpcal-tcp/1" and "rpy_deg" not in doc["tcp"]
    assert np.allclose(doc["tcp"]["rotvec_deg"], Rotation.from_euler("xyz", FRAME_RPY_DEG, degrees=True)
                       .as_rotvec(degrees=True))
    # a controller that reads rpy_xyz_deg still reads this file as the same pose (the key says which it is)
    c = Cell(write_config(tmp_path, {"robot": {"write_back": {**wb, "rotation": "rpy_xyz_deg"}}}), rig=False)
    try:
        assert np.allclose(c.robot.read_tcp().rotation, _frame_pose().rotation, atol=1e-9)
    finally:
        c.close()
    doc["tcp"]["rpy_deg"] = FRAME_RPY_DEG  # both keys: which one holds?
    out.write_text(json.dumps(doc))
    c = Cell(write_config(tmp_path, {"robot": {"write_back": wb}}), rig=False)
    try:
        with pytest.raises(DeviceFault, match=r"unreadable: tcp needs exactly one of rpy_deg, rotvec_deg$"):
            c.robot.read_tcp()
    finally:
        c.close()


def test_a_rotation_off_as_a_whole_is_a_fault_even_when_each_angle_is_within_tolerance(tmp_path):
    """int32 in 0.02° steps: each angle reads back 0.008° off (within tolerance_deg 0.01), but the rotation as a
    whole is 0.014° off."""
    rot = [{"axis": a, "index": 0x2240, "subindex": s + 1, "type": "int32", "scale": 0.02}
           for s, a in enumerate(("rx_deg", "ry_deg", "rz_deg"))]
    xyz = yaml.safe_load(write_config(tmp_path).read_text())["robot"]["write_back"]["objects"][:3]
    path = write_config(tmp_path, {"robot": {"write_back": {"objects": xyz + rot}, "simulate": {"controller": {
        "objects": xyz + [{k: v for k, v in o.items() if k != "scale"} for o in rot]}}}})
    c = Cell(path, rig=False)
    try:
        with pytest.raises(DeviceFault, match=r"node 20: the rotation read back is 0\.01\d+° from the one written "
                                              r"\(rpy_xyz_deg\)$"):
            c.robot.write_tcp(pose_from_mm_rpy(TCP_MM, [0.008, 0.028, 0.048]))
    finally:
        c.close()
    assert not (tmp_path / "sim-controller-20.json").exists()


def test_the_run_accepts_what_the_controller_verified_and_stored_at_its_resolution(tmp_path):
    """int32 in millidegrees rounds a frame's angles by up to 0.0005° (9 µrad): within tolerance_deg, so the
    adapter stores it, and the run's own read-back check (app.run.writeback) must not then call it a fault."""
    rot = [{"axis": a, "index": 0x2250, "subindex": s + 1, "type": "int32", "scale": 0.001}
           for s, a in enumerate(("rx_deg", "ry_deg", "rz_deg"))]
    xyz = yaml.safe_load(write_config(tmp_path).read_text())["robot"]["write_back"]["objects"][:3]
    path = write_config(tmp_path, {"robot": {"write_back": {"objects": xyz + rot}, "simulate": {"controller": {
        "objects": xyz + [{k: v for k, v in o.items() if k != "scale"} for o in rot]}}}})
    angles = [1.93456, 0.33012, 12.50049]
    c = Cell(path, rig=False)
    try:
        back = write_checked(c.robot, pose_from_mm_rpy(TCP_MM, angles))
        assert back is not None
    finally:
        c.close()
    ctl = _power_cycled(path)
    try:
        assert [ctl.read(0x2250, s) for s in (1, 2, 3)] == [1935, 330, 12500]
    finally:
        ctl.close()


# ------------------------------------------------------------------ the write-back's own checks, no bus needed
def _writeback(**settings):
    from drivers.canopen_robot.settings import WriteBackSettings
    from drivers.canopen_robot.tcp import TcpWriteBack

    base = {"mode": "sdo", "node": 20, "rotation": "rpy_xyz_deg", "store_subindex": None,
            "objects": [{"axis": a, "index": 0x2200, "subindex": k + 1} for k, a in enumerate(
                ("x_mm", "y_mm", "z_mm", "rx_deg", "ry_deg", "rz_deg"))]}
    return TcpWriteBack(WriteBackSettings.model_validate({**base, **settings}))


@pytest.mark.parametrize(("value", "fits"), [(327.67, True), (-327.68, True), (327.68, False), (-327.69, False)])
def test_an_int16_object_takes_exactly_its_range(value, fits):
    from drivers.canopen_robot.settings import WriteObject

    wb = _writeback()
    obj = WriteObject(axis="x_mm", index=0x2200, subindex=1, type="int16", scale=0.01)
    if fits:
        assert wb._raw(obj, value) == round(value / 0.01)
    else:
        with pytest.raises(DeviceFault, match="does not fit int16"):
            wb._raw(obj, value)


def test_a_read_back_is_judged_per_axis_in_its_own_unit():
    """mm against tolerance_mm, degrees against tolerance_deg (here 100× apart); an axis the controller has
    no object for is skipped, the ones after it still judged."""
    from app.geometry import Pose

    wb = _writeback(tolerance_mm=0.001, tolerance_deg=0.1)
    values = {"x_mm": 1.5, "y_mm": -2.0, "z_mm": 182.0, "rx_deg": 0.0, "ry_deg": 0.0, "rz_deg": 0.0}
    same = Pose.identity()
    wb._compare(values, {**values, "rx_deg": 0.05}, same, same, "node 20")  # 0.05° is within 0.1°
    with pytest.raises(DeviceFault, match="x_mm read back"):
        wb._compare(values, {**values, "x_mm": 1.505}, same, same, "node 20")  # 5 µm is not within 1 µm
    no_x = {k: v for k, v in values.items() if k != "x_mm"}
    with pytest.raises(DeviceFault, match="z_mm read back"):
        wb._compare(values, {**no_x, "z_mm": 182.01}, same, same, "node 20")


def test_a_controller_without_rotation_objects_takes_a_tcp_within_the_degree_tolerance():
    wb = _writeback(tolerance_mm=0.001, tolerance_deg=0.1,
                    objects=[{"axis": a, "index": 0x2200, "subindex": k + 1} for k, a in enumerate(
                        ("x_mm", "y_mm", "z_mm"))])
    values = {"x_mm": 1.5, "y_mm": -2.0, "z_mm": 182.0, "rx_deg": 0.05, "ry_deg": 0.0, "rz_deg": 0.0}
    wb._check_holdable(values, "node 20")  # a 0.05° turn it cannot hold is within 0.1°
    with pytest.raises(DeviceFault, match="no object for rx_deg"):
        wb._check_holdable({**values, "rx_deg": 0.2}, "node 20")


@pytest.mark.parametrize(("doc", "says"), [
    ({"format": "tcpcal-tcp/2", "tcp": {"xyz_mm": [1, 2, 3], "rpy_deg": [0, 0, 0]}}, "format is 'tcpcal-tcp/2'"),
    ({"format": "tcpcal-tcp/1", "tcp": {"xyz_mm": [1, 2, 3]}}, "tcp needs exactly one of"),
    ({"format": "tcpcal-tcp/1", "tcp": {"xyz_mm": [1, 2, 3], "rpy_deg": [0, 0, 0], "rotvec_deg": [0, 0, 0]}},
     "tcp needs exactly one of"),
])
def test_a_tcp_file_of_a_newer_format_or_without_one_rotation_is_refused(tmp_path, doc, says):
    from drivers.canopen_robot.tcp import read_tcp_file

    path = tmp_path / "tcp.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(DeviceFault, match=f"unreadable: {says}"):
        read_tcp_file(path)


def test_a_tcp_file_is_written_into_folders_that_do_not_exist_yet_and_read_back(tmp_path):
    from drivers.canopen_robot.tcp import read_tcp_file, write_tcp_file

    path = tmp_path / "controller" / "share" / "tcp.json"
    values = {"x_mm": 1.5, "y_mm": -2.0, "z_mm": 182.0, "rx_deg": 1.0, "ry_deg": -2.0, "rz_deg": 30.0}
    write_tcp_file(path, values, "rotvec_deg")
    assert read_tcp_file(path) == (values, "rotvec_deg")


def test_axes_a_controller_does_not_hold_read_as_zero():
    from drivers.canopen_robot.tcp import tcp_pose

    pose = tcp_pose({"z_mm": 182.0})
    assert np.allclose(pose.translation_m, [0.0, 0.0, 0.182]) and np.allclose(pose.rotation, np.eye(3))


def test_without_a_file_or_objects_the_tcp_reads_as_the_flange_and_the_file_mode_says_where(tmp_path):
    none = _writeback(mode="none", node=None, objects=[])
    assert np.allclose(none.read().translation_m, 0.0) and "writes nothing" in none.describe()
    path = tmp_path / "tcp.json"
    file = _writeback(mode="file", path=str(path), node=None, objects=[])
    assert np.allclose(file.read().translation_m, 0.0)  # nothing written yet
    assert file.describe() == f"written to {path} for the controller to load"


def test_a_controller_whose_tcp_objects_are_plain_variables_is_written_and_read_back(tmp_path):
    """Objects 0x2300–0x2302 are single variables (no sub-indices), as many controllers define them: they are
    addressed as such, not as sub-index 0 of a record."""
    plain = [{"axis": a, "index": 0x2300 + k, "type": "real32"} for k, a in enumerate(("x_mm", "y_mm", "z_mm"))]
    path = write_config(tmp_path, {"robot": {"write_back": {"objects": plain},
                                             "simulate": {"controller": {"objects": plain}}}})
    c = Cell(path, rig=False)
    try:
        back = c.robot.write_tcp(pose_from_mm_rpy([1.5, -2.0, 182.0], [0, 0, 0]))
        assert np.allclose(back.translation_m, [0.0015, -0.002, 0.182], atol=1e-7)
    finally:
        c.close()
    ctl = _power_cycled(path)
    try:
        assert np.allclose([ctl.read(0x2300 + k) for k in range(3)], [1.5, -2.0, 182.0], atol=1e-4)
    finally:
        ctl.close()
