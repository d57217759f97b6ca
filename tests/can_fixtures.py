"""Helpers for the CAN tests: configs derived from configs/canopen-sim.yaml, adapters on the virtual bus.

Every test runs on python-can's in-process ``virtual`` interface; each adapter picks a private channel
name, so tests in one process never hear each other. A config describes the cell twice, as a real one
would be: ``robot.joints`` (what the adapter believes) and ``robot.simulate.drives`` (the simulated
devices' own data); the helpers keep the two in step unless a test wants them apart.
"""

from __future__ import annotations

from pathlib import Path

import canopen
import yaml

from app.config import load_config
from drivers.base import AdapterContext, WallClock
from tests.conftest import merge_config as merge

ROOT = Path(__file__).resolve().parents[1]
SIM_CONFIG = ROOT / "configs" / "canopen-sim.yaml"
TORCH_CONFIG = ROOT / "configs" / "canopen-torch-sim.yaml"  # the same cell with a two-emitter torch
#: node ids as an outside tester set them: every CAN-ID range of the pre-defined connection set
TESTER_NODES = [5, 9, 17, 33, 65, 127]
START_DEG = [-0.42, -95.45, 89.01, -83.56, -90.0, -0.42]
ENCODER_MOUNTING = [(1, 0), (-1, -90), (1, 0), (1, -90), (-1, 0), (1, 0)]


def shipped(base: Path = SIM_CONFIG) -> dict:
    return yaml.safe_load(base.read_text())


def write_config(tmp_path: Path, overrides: dict | None = None, name: str = "canopen.yaml",
                 base: Path = SIM_CONFIG) -> Path:
    doc = merge(shipped(base), overrides or {})
    doc["storage"] = {"capture_dir": str(tmp_path / "runs"), "history_db": str(tmp_path / "runs" / "h.sqlite")}
    controller = doc["robot"].get("simulate", {}).get("controller")
    if controller and controller.get("state_file"):  # the simulated controller's memory: this test's own
        controller["state_file"] = str(tmp_path / Path(controller["state_file"]).name)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def at_nodes(nodes: list[int], drive: dict | None = None, per_drive: dict[int, dict] | None = None,
             **robot) -> dict:
    """Overrides moving the shipped cell's six drives to ``nodes``, joints and simulated drives alike;
    ``drive`` is merged into every simulated drive, ``per_drive[i]`` into the i-th; ``robot`` into robot:."""
    base = shipped()["robot"]
    joints = [{**j, "node": n} for j, n in zip(base["joints"], nodes, strict=True)]
    drives = [{**d, "node": n, **(drive or {}), **(per_drive or {}).get(i, {})}
              for i, (d, n) in enumerate(zip(base["simulate"]["drives"], nodes, strict=True))]
    return {"robot": {"joints": joints, "simulate": {"drives": drives}, **robot}}


def encoders(first_node: int = 11) -> dict:
    """Six CiA 406 encoders (motion external), in the config and in the simulation."""
    joints = [{"node": first_node + i, "profile": "cia406", "counts_per_rev": 1 << 20, "gear_ratio": 1, "sign": s,
               "zero_offset_deg": z} for i, (s, z) in enumerate(ENCODER_MOUNTING)]
    drives = [{"node": first_node + i, "profile": "cia406", "encoder_increments": 1 << 20, "sign": s,
               "zero_offset_deg": z, "start_deg": q} for i, ((s, z), q) in enumerate(zip(ENCODER_MOUNTING, START_DEG,
                                                                                       strict=True))]
    return {"robot": {"motion": "external", "joints": joints, "simulate": {"drives": drives}}}


class Cell:
    """A connected CANopen robot and CAN rig from a config, closed by ``close``."""

    def __init__(self, path: Path, rig: bool = True):
        loaded = load_config(path)
        self.config = loaded.config
        self.context = AdapterContext(WallClock(), simulation=loaded.config.simulation,
                                      extras={"config": loaded.config, "kinematics": loaded.kinematics})
        self.robot = loaded.robot_class(loaded.config.robot, self.context)
        self.context.robot = self.robot
        self.rig = None
        try:
            self.robot.connect()
            if rig:
                self.rig = loaded.rig_class(loaded.config.rig, self.context)
                self.rig.connect()
        except BaseException:
            self.close()
            raise

    @property
    def sim(self):
        return self.robot.sim

    def close(self) -> None:
        if self.rig is not None:
            self.rig.close()
        self.robot.close()


class PoweredController:
    """The simulated controller alone, powered on from its state file, read over SDO by a RemoteNode:
    what the device holds, e.g. after the process that wrote it has ended."""

    def __init__(self, controller: dict, channel: str):
        from drivers.canopen_od import controller_od
        from drivers.canopen_sim.cell import SimCell
        from drivers.canopen_sim.settings import SimulateSettings

        objects = controller.get("objects") or [{"axis": a, "index": 0x2200, "subindex": s + 1, "type": "real32"}
                                                for s, a in enumerate(("x", "y", "z", "rx", "ry", "rz"))]
        settings = SimulateSettings(drives=[{"node": 1}], controller=controller)
        self.sim = SimCell(channel, settings)
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel)
        self.node = canopen.RemoteNode(controller["node"], controller_od(
            controller["node"], [(o["index"], o.get("subindex", 0), o.get("type", "real32")) for o in objects]))
        self.network.add_node(self.node)

    def read(self, index: int, subindex: int | None = None) -> float:
        """An entry of a record or an array, or (``subindex`` None) a plain variable."""
        entry = self.node.sdo[index]
        return (entry if subindex is None else entry[subindex]).raw

    def write(self, index: int, subindex: int, value: float) -> None:
        self.node.sdo[index][subindex].raw = value

    def store(self, subindex: int = 1) -> None:
        self.node.sdo.download(0x1010, subindex, (0x6576_6173).to_bytes(4, "little"))

    def close(self) -> None:
        self.network.disconnect()
        self.sim.close()
