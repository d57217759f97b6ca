"""Helpers for the CAN tests: configs derived from configs/canopen-sim.yaml, adapters on the virtual bus.

Every test runs on python-can's in-process ``virtual`` interface; each adapter picks a private channel
name, so tests in one process never hear each other.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from app.config import load_config
from drivers.base import AdapterContext, WallClock
from tests.conftest import merge_config as merge

ROOT = Path(__file__).resolve().parents[1]
SIM_CONFIG = ROOT / "configs" / "canopen-sim.yaml"


def write_config(tmp_path: Path, overrides: dict | None = None, name: str = "canopen.yaml") -> Path:
    doc = merge(yaml.safe_load(SIM_CONFIG.read_text()), overrides or {})
    doc.setdefault("storage", {})
    doc["storage"] = {"capture_dir": str(tmp_path / "runs"), "history_db": str(tmp_path / "runs" / "h.sqlite")}
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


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
