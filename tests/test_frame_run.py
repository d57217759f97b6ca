"""The whole tool frame through the run: a two-emitter torch calibrated, gated, written as a frame and kept
by the controller; verify catches a bent neck that barely moves the tip; one-emitter runs stay as they were."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from app.capture import read_capture
from app.config import load_config
from app.geometry import MM, rotvec_to_matrix
from app.history import drift_rows, list_runs
from app.run import calibrate, verify
from app.tool_frame import axis_angle_rad, tool_pose
from tests.conftest import ROOT, merge_config

TORCH = ROOT / "configs" / "mock-torch.yaml"


@pytest.fixture
def torch(tmp_path):
    def make(overrides: dict | None = None, name: str = "torch.yaml") -> Path:
        doc = yaml.safe_load(TORCH.read_text())
        doc["storage"] = {"capture_dir": str(tmp_path / "runs"), "history_db": str(tmp_path / "history.sqlite")}
        path = tmp_path / name
        path.write_text(yaml.safe_dump(merge_config(doc, overrides or {}), sort_keys=False))
        return path

    return make


def _truth(path):
    cfg = load_config(path).config
    return tool_pose(cfg.simulation.true_emitters_m(cfg.tool), cfg.tool.tool_model())


def _held(path) -> dict:
    return json.loads(Path(load_config(path).config.robot.state_file).read_text())["active_tcp"]


def test_the_torch_cell_is_calibrated_within_3_sigma_and_its_frame_written(torch, cli, tmp_path):
    path = torch()
    proc = cli("calibrate", "--config", str(path), "--json", str(tmp_path / "out.json"))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((tmp_path / "out.json").read_text())
    res, truth = doc["result"], _truth(path)
    err = np.abs(np.asarray(res["tcp_mm"]) - truth.translation_m / MM)
    assert np.all(err <= 3 * np.asarray(res["sigma_mm"])), (err, res["sigma_mm"])
    axis = rotvec_to_matrix(res["tool_frame"]["rotvec_rad"])[:, 2]
    assert np.degrees(axis_angle_rad(axis, truth.rotation[:, 2])) <= 3 * res["axis_sigma_deg"]
    assert res["axis_sigma_deg"] <= 0.2 and "axis_sigma" in [g["name"] for g in doc["gates"]]
    # the controller keeps the frame after tcpcal's process ended: the bent axis, not the flange's z
    held = _held(path)
    assert np.allclose(held["xyz_mm"], res["tcp_mm"])
    assert np.allclose(held["rotvec_rad"], res["tool_frame"]["rotvec_rad"])
    assert np.degrees(np.linalg.norm(held["rotvec_rad"])) > 1.0  # the 1.5° bend made it into the controller
    capture = read_capture(doc["capture_file"])
    assert capture.tool is not None and capture.tool.names == ("tip", "rear")
    assert capture.tool_extra == {"name": "torch"} and "tool" not in capture.extra  # version 2 carries the tool
    assert json.loads(Path(doc["capture_file"]).read_text())["format"] == "tcpcal-capture/2"


def test_write_position_keeps_the_controllers_rotation(torch):
    path = torch({"tool": {"write": "position"}})
    out = calibrate(load_config(path))
    assert out.exit_code == 0 and out.written, out.message
    assert np.allclose(_held(path)["rotvec_rad"], 0.0)


def test_an_axis_known_too_poorly_is_not_written(torch):
    path = torch({"gates": {"max_axis_sigma_deg": 0.001}})
    out = calibrate(load_config(path))
    assert out.exit_code == 4 and "axis_sigma" in out.message and not out.written
    assert not Path(load_config(path).config.robot.state_file).exists()


def test_verify_catches_a_bent_neck_that_barely_moves_the_tip(torch):
    straight = torch({"simulation": {"tool_bend": None}})
    assert calibrate(load_config(straight)).exit_code == 0
    # the check hears its own noise, not the calibration's (seed 7); a verify's σ is about 0.12–0.15 mm per
    # axis, so with the 0.5 mm tolerance about one unchanged tool in a hundred is flagged (scripts/bench)
    same = verify(load_config(torch({"simulation": {"tool_bend": None, "seed": 8}}, name="same.yaml")))
    assert same.exit_code == 0, same.message
    assert same.axis_change_deg is not None and same.axis_change_deg < 0.5
    # the neck bent 1.5° about a point 7 mm behind the TCP: the TCP moves under 0.2 mm
    bent = torch({"simulation": {"tool_bend": {"angle_deg": 1.5, "axis": [1, 0, 0], "pivot_mm": [1.5, -2.0, 190]}}},
                 name="bent.yaml")
    moved = np.linalg.norm(_truth(bent).translation_m - _truth(straight).translation_m) / MM
    assert moved < 0.2
    out = verify(load_config(bent))
    assert (out.exit_code, out.status) == (4, "drifted"), out.message
    assert 1.0 < out.axis_change_deg < 2.0 and "axis" in out.message
    assert out.deviation_mm < 0.5  # the position alone would have passed
    runs = list_runs(load_config(bent).config.storage.history_db)
    assert runs[-1].status == "drifted" and runs[-1].details["axis_change_deg"] == pytest.approx(out.axis_change_deg)
    rows = drift_rows(runs)  # the history shows the axis over time: the bend as a turn of about 1.5°
    assert all(r["axis_sigma_deg"] is not None for r in rows)
    assert rows[-1]["axis_drift_deg"] == pytest.approx(out.axis_change_deg, abs=0.3)


def test_frame_write_needs_an_axis_in_the_config(make_config, cli):
    path = make_config({"tool": {"write": "frame"}})
    proc = cli("calibrate", "--config", str(path))
    assert (proc.returncode == 2 and "tool.write" in proc.stderr) or "write: frame" in proc.stderr
