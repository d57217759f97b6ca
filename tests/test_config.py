"""Every cell-config error path: exit 2, one line naming the file, the key path and the problem."""

from __future__ import annotations

import pytest

from app.config import load_config
from app.errors import InputError


def _error(path) -> str:
    with pytest.raises(InputError) as exc:
        load_config(path)
    msg = str(exc.value)
    assert "\n" not in msg
    assert str(path) in msg
    return msg


def test_embedded_default_loads():
    loaded = load_config(None)
    assert loaded.config.robot.type == "mock"
    assert loaded.config.simulation is not None
    assert len(loaded.sha256) == 64


CASES = [
    ({"rig": {"bursts": 0}}, "rig.bursts", "greater than or equal to 1"),
    ({"rig": {"receivers_mm": [[0, 0, 0], [1, 0, 0]]}}, "rig.receivers_mm", "at least 3"),
    ({"rig": {"range_mm": [900, 80]}}, "rig.range_mm", "near"),
    ({"rig": {"colour": "red"}}, "rig.colour", "unknown key"),
    ({"robot": {"type": "kuka"}}, "robot.type", "unknown robot adapter"),
    ({"robot": {"model": "ur99"}}, "robot.model", "unknown robot model"),
    ({"robot": {"start_joints_deg": "up"}}, "robot.start_joints_deg", "valid list"),
    ({"tool": {"nominal_tcp_mm": [0, 0]}}, "tool.nominal_tcp_mm", ""),
    ({"tool": {"beam_axis": [0, 0, 0]}}, "tool.beam_axis", "non-zero"),
    ({"motion": {"joint_speed_deg_s": 90}}, "motion.joint_speed_deg_s exceeds safety", ""),
    ({"safety": {"envelope_min_mm": [0, 0, 0], "envelope_max_mm": [0, 1, 1]}}, "envelope_min_mm", "below"),
    ({"simulation": {"latency_s": [1e-5, 1e-5]}}, "simulation.latency_s has 2 values", "4 receivers"),
    ({"simulation": {"latency_s": [1e-5, 1e-5, 2.0, 1e-5]}}, "simulation.latency_s", "0 … 0.001 s"),
    ({"simulation": {"wind_mps": 3}}, "simulation.wind_mps", "unknown key"),
    ({"simulation": {"true_tcp_mm": None}}, "simulation.true_tcp_mm", "missing"),
    ({"plan": {"poses": "many"}}, "plan.poses", ""),
    ({"gates": {"max_sigma_mm": -1}}, "gates.max_sigma_mm", "greater than 0"),
    ({"tool": None}, "tool", "missing"),
    ({"robot": {"joint_limits_deg": [[-1, -1], [1, 1, 1]]}}, "robot.joint_limits_deg", "lower has 2 joints"),
    ({"robot": {"joint_limits_deg": [[0] * 6, [0] * 6]}}, "robot.joint_limits_deg", "below its upper"),
    ({"robot": {"joint_limits_deg": [[-1] * 5, [1] * 5]}}, "robot.joint_limits_deg", "the model has 6"),
    ({"robot": {"start_joints_deg": [0, -90, 90]}}, "robot.start_joints_deg", "has 3 joints, the model has 6"),
    ({"rig": {"temperature": {"source": "fixed"}}}, "rig.temperature", "needs fixed_degc"),
    ({"plan": {"poses": 0}}, "plan.poses", ""),
    ({"plan": {"min_poses": 20, "max_poses": 10}}, "plan.min_poses (20) exceeds plan.max_poses (10)", ""),
]


@pytest.mark.parametrize(("overrides", "key", "problem"), CASES, ids=[c[1] for c in CASES])
def test_config_errors_name_file_key_and_problem(make_config, overrides, key, problem):
    msg = _error(make_config(overrides))
    assert key in msg
    assert problem in msg


def test_unreadable_and_malformed_files(tmp_path):
    assert "no such file" in _error(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("robot: [unclosed\n")
    assert "not valid YAML" in _error(bad) and "line" in _error(bad)
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("42\n")
    assert "expected a mapping" in _error(scalar)
    no_type = tmp_path / "notype.yaml"
    no_type.write_text("robot: {model: ur5e}\nrig: {type: mock}\n")
    assert "robot.type: missing" in _error(no_type)


def test_cli_reports_config_error_with_exit_2(make_config, cli):
    path = make_config({"rig": {"bursts": "eight"}})
    proc = cli("calibrate", "--config", str(path))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "rig.bursts" in lines[0] and str(path) in lines[0]
    assert "Traceback" not in proc.stderr
