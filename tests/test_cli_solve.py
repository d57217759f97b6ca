"""``tcpcal solve``: the spec's JSON, the table, and the exit codes with one stderr line and no traceback."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from synthetic import (
    SQUARE_4_M,
    capture,
    capture_doc,
    ideal_truth,
    one_axis_poses,
    realistic_truth,
    simulate,
    translation_poses,
    write_doc,
)
from test_capture import BAD, _break

from app.capture import Sample, write_capture
from app.cli import main
from app.geometry import Pose

TCPCAL = Path(sys.executable).with_name("tcpcal")
EXAMPLE = Path(__file__).resolve().parents[1] / "configs" / "examples" / "ur5e-12-poses.json"
SPEC_KEYS = ["tcp_mm", "sigma_mm", "method", "samples_used", "samples_rejected", "residual_rms_s", "rig_pose",
             "speed_of_sound_mps", "receiver_latency_s"]


def run(argv: list[str], capsys) -> tuple[int, str, str]:
    """``tcpcal`` in-process: exit code, stdout, stderr."""
    try:
        main(argv)
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def _one_line(err: str) -> str:
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("tcpcal: ")
    return lines[0]


@pytest.fixture
def good(tmp_path: Path) -> Path:
    path = tmp_path / "good.json"
    write_capture(capture(realistic_truth(4), SQUARE_4_M, n=12, bursts=4), path)
    return path


def test_json_is_the_spec_solve_output(good: Path, capsys) -> None:
    code, out, err = run(["solve", str(good), "--json"], capsys)
    assert code == 0 and err == ""
    doc = json.loads(out)
    assert list(doc) == SPEC_KEYS
    assert doc["method"] == "bundle" and doc["samples_used"] == 12 and doc["samples_rejected"] == []
    np.testing.assert_allclose(doc["tcp_mm"], [50.0, 0.0, 200.0], atol=3 * max(doc["sigma_mm"]) + 0.05)
    assert set(doc["rig_pose"]) == {"xyz_mm", "rotvec_rad"}
    np.testing.assert_allclose(doc["rig_pose"]["xyz_mm"], [500, -150, 0], atol=2.0)
    assert 340 < doc["speed_of_sound_mps"] < 350 and len(doc["receiver_latency_s"]) == 4
    assert 0 < doc["residual_rms_s"] < 3e-6


def test_paper_json_omits_what_it_does_not_estimate(tmp_path: Path, capsys) -> None:
    path = tmp_path / "plate.json"
    write_capture(capture(ideal_truth(tof_noise_s=1e-7), n=6), path)
    code, out, err = run(["solve", str(path), "--method", "paper", "--json"], capsys)
    doc = json.loads(out)
    assert code == 4  # solved, but with no uncertainty it cannot pass the σ gate
    assert "sigma not estimated" in _one_line(err)
    assert list(doc) == ["tcp_mm", "method", "samples_used", "samples_rejected", "residual_rms_s", "rig_pose"]
    np.testing.assert_allclose(doc["tcp_mm"], [50.0, 0.0, 200.0], atol=0.2)


def test_table_says_what_was_held_fixed(tmp_path: Path, capsys) -> None:
    path = tmp_path / "four.json"
    write_capture(capture(realistic_truth(3, cycle_skip_rate=0.0), n=4), path)
    code, out, _ = run(["solve", str(path), "--max-sigma-mm", "100"], capsys)
    assert code == 0
    assert "TCP in the flange frame (bundle)" in out
    assert "held fixed: speed of sound" in out and "held fixed: receiver latency" in out
    # In JSON, what was not estimated is omitted (the spec's rule), not reported as a prior value.
    code, out, _ = run(["solve", str(path), "--max-sigma-mm", "100", "--json"], capsys)
    assert code == 0
    assert list(json.loads(out)) == ["tcp_mm", "sigma_mm", "method", "samples_used", "samples_rejected",
                                     "residual_rms_s", "rig_pose"]


def test_outliers_and_rejected_samples_are_listed(tmp_path: Path, capsys) -> None:
    c = capture(ideal_truth(tof_noise_s=3e-7), n=10, bursts=2)
    c.samples[3].tof_s[1, 2] += 25e-6
    p = c.samples[6].flange_pose
    off = Pose(p.rotation, p.translation_m + np.array([0, 0.02, 0]))  # a pose reading 20 mm off
    c.samples[6] = Sample(c.samples[6].tof_s, 22.0, flange_pose=off)
    path = tmp_path / "skips.json"
    write_capture(c, path)
    code, out, _ = run(["solve", str(path)], capsys)
    assert code == 0
    assert re.search(r"s3/r2/b1 \(\+2[4-6]\.\d µs\)", out), out  # one 40 kHz period late
    assert "samples rejected" in out and "│ 6 " in out
    code, out, _ = run(["solve", str(path), "--json"], capsys)
    assert json.loads(out)["samples_rejected"] == [6]


@pytest.mark.parametrize("case", sorted(BAD))
def test_malformed_input_exits_2_naming_the_key(case: str, tmp_path: Path, capsys) -> None:
    mutate, key, problem = BAD[case]
    path = write_doc(tmp_path / "bad.json", _break(mutate))
    code, out, err = run(["solve", str(path)], capsys)
    assert code == 2 and out == ""
    line = _one_line(err)
    assert f"{path}: {key}: " in line and problem in line


@pytest.mark.parametrize("text, problem", [("not json at all", "not JSON"), ("", "not JSON")])
def test_not_json_exits_2(text: str, problem: str, tmp_path: Path, capsys) -> None:
    path = write_doc(tmp_path / "x.json", text)
    code, _, err = run(["solve", str(path)], capsys)
    assert code == 2 and problem in _one_line(err)


def test_missing_file_exits_2(tmp_path: Path, capsys) -> None:
    code, _, err = run(["solve", str(tmp_path / "nope.json")], capsys)
    assert code == 2 and "no such file" in _one_line(err)


def test_paper_on_another_rig_exits_2_and_says_why(good: Path, capsys) -> None:
    code, out, err = run(["solve", str(good), "--method", "paper"], capsys)
    line = _one_line(err)
    assert code == 2 and out == ""
    assert f"{good}: rig.receivers_mm: " in line and "exactly 3 receivers" in line and "--method bundle" in line


def test_pure_translations_exit_3(tmp_path: Path, capsys) -> None:
    truth = ideal_truth(tof_noise_s=1e-7)
    rots, pos = translation_poses(truth, n=6)
    obs, _ = simulate(truth, flange=(rots, pos))
    doc = capture_doc(n=6)
    for i, s in enumerate(doc["samples"]):
        s["flange_pose"] = Pose(rots[i], pos[i]).to_mm_rotvec()
        s["tof_s"] = obs.tof_s[i, 0].tolist()
    path = write_doc(tmp_path / "flat.json", doc)
    for method in ("bundle", "paper"):
        code, out, err = run(["solve", str(path), "--method", method], capsys)
        assert code == 3 and out == ""
        assert "pure translations" in _one_line(err) and "tilt the tool" in err


def test_rotations_about_one_axis_exit_3(tmp_path: Path, capsys) -> None:
    truth = ideal_truth(tof_noise_s=1e-7)
    c = capture(truth, n=6)
    rots, pos = one_axis_poses(truth, n=6, axis=2)
    obs, _ = simulate(truth, flange=(rots, pos))
    for i, s in enumerate(c.samples):
        s.flange_pose, s.tof_s = Pose(rots[i], pos[i]), obs.tof_s[i]
    write_capture(c, tmp_path / "spin.json")
    code, out, err = run(["solve", str(tmp_path / "spin.json")], capsys)
    assert code == 3 and out == ""
    assert "about one axis only" in _one_line(err) and "second, non-parallel axis" in err


@pytest.mark.filterwarnings("error")  # a warning would be a second stderr line for the operator
def test_missing_echoes_do_not_print_warnings(tmp_path: Path, capsys) -> None:
    c = capture(ideal_truth(tof_noise_s=1e-7), n=6)
    c.samples[2].tof_s[:, 1] = np.nan  # receiver 2 heard nothing at pose 2
    write_capture(c, tmp_path / "dead.json")
    for method in ("paper", "bundle"):
        argv = ["solve", str(tmp_path / "dead.json"), "--method", method, "--json", "--max-sigma-mm", "5"]
        code, out, err = run(argv, capsys)
        if method == "paper":  # no σ: the uncertainty gate fails, and that one line is all stderr says
            assert code == 4 and "Warning" not in err and "sigma not estimated" in _one_line(err)
        else:
            assert code == 0 and err == ""
        assert json.loads(out)["samples_rejected"] == ([2] if method == "paper" else [])


def test_quality_failure_exits_4_after_printing_the_result(good: Path, capsys) -> None:
    code, out, err = run(["solve", str(good), "--json", "--max-sigma-mm", "0.001"], capsys)
    assert code == 4
    assert json.loads(out)["method"] == "bundle"
    line = _one_line(err)
    assert "failed its quality checks" in line and "sigma" in line
    code, out, err = run(["solve", str(good), "--max-residual-rms-s", "1e-9"], capsys)
    assert code == 4 and "residual_rms" in _one_line(err) and "FAIL" in out


def test_unknown_method_is_a_usage_error(good: Path, capsys) -> None:
    code, _, err = run(["solve", str(good), "--method", "magic"], capsys)
    assert code == 2 and "Traceback" not in err and "magic" in err


# A few through the installed entry point, as the operator runs it.


def _tcpcal(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(TCPCAL), *args], capture_output=True, text=True, timeout=60)


def test_entry_point_solves_the_example_capture() -> None:
    proc = _tcpcal("solve", str(EXAMPLE), "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    # The example's truth is written in the file: TCP (12, -4, 185) mm.
    assert "(12, -4, 185)" in json.loads(EXAMPLE.read_text())["comment"]
    err = np.array(doc["tcp_mm"]) - [12.0, -4.0, 185.0]
    assert np.all(np.abs(err) < 3 * np.array(doc["sigma_mm"]))


def test_entry_point_malformed_input_is_one_line(tmp_path: Path) -> None:
    doc = capture_doc(n=3)
    doc["samples"][1]["tof_s"][0] = float("nan")
    path = write_doc(tmp_path / "nan.json", doc)
    proc = _tcpcal("solve", str(path))
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip() == f"tcpcal: {path}: samples[1].tof_s[0]: not a finite number (nan)"


def test_entry_point_degenerate_is_exit_3(tmp_path: Path) -> None:
    c = capture(ideal_truth(), n=2)
    write_capture(c, tmp_path / "two.json")
    proc = _tcpcal("solve", str(tmp_path / "two.json"))
    assert proc.returncode == 3 and "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1 and "only 2 usable sample" in proc.stderr



def test_solve_adds_the_tools_emitter_offset_that_calibrate_recorded(make_config, cli, tmp_path):
    from app.config import load_config
    from app.run import calibrate

    path = make_config({"tool": {"emitter_offset_mm": [0, 0, 12.0]}, "simulation": {"seed": 3}})
    out = calibrate(load_config(path), write=False)
    assert out.exit_code == 0, out.message
    proc = cli("solve", out.capture_file, "--json")
    assert proc.returncode == 0, proc.stderr
    tcp = np.asarray(json.loads(proc.stdout)["tcp_mm"])
    truth = np.asarray(load_config(path).config.simulation.true_tcp_mm)
    assert np.all(np.abs(tcp - truth) < 0.35)  # all samples, hold-outs too: close to the run's own answer
    doc = json.loads(Path(out.capture_file).read_text())
    doc["tool"]["emitter_offset_mm"] = [0, "twelve", 0]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    proc = cli("solve", str(bad))
    assert proc.returncode == 2 and "tool.emitter_offset_mm" in proc.stderr
