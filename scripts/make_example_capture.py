"""Regenerate ``configs/examples/ur5e-12-poses.json``: a simulated UR5e capture with realistic errors.

Joints come from ur-analytic-ik (a test extra), so the file exercises the kinematics path of
``tcpcal solve``. Run: ``.venv/bin/python scripts/make_example_capture.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import ur_analytic_ik

from app.acoustics import SpeedOfSoundModel
from app.capture import Capture, Sample, write_capture
from app.geometry import pose_from_mm_rpy
from app.kinematics import NAMED_MODELS, build_model
from app.simulate import Truth, simulate_tof, tilted_flange_poses

OUT = Path(__file__).resolve().parents[1] / "configs" / "examples" / "ur5e-12-poses.json"
RECEIVERS_M = np.array([[0, 0, 0], [0.3, 0, 0], [0, 0.3, 0], [0.3, 0.3, 0.0]])


def main() -> None:
    rng = np.random.default_rng(2026)
    truth = Truth(
        tcp_m=np.array([0.012, -0.004, 0.185]), rig=pose_from_mm_rpy([350, -150, -100], [0.2, -0.3, 1.0]),
        temperature_degc=22.0, humidity_rh=0.45, sensor_bias_degc=0.5,
        latency_s=np.array([9e-6, 11e-6, 10e-6, 8e-6]), tof_noise_s=1e-6, cycle_skip_rate=0.02,
    )
    arm = build_model(NAMED_MODELS["ur5e"])
    samples = []
    while len(samples) < 12:
        rots, poss = tilted_flange_poses(truth, RECEIVERS_M, 1, 30.0, rng, height_m=0.35)
        target = np.eye(4)
        target[:3, :3], target[:3, 3] = rots[0], poss[0]
        solutions = ur_analytic_ik.ur5e.inverse_kinematics(target)
        if not len(solutions):
            continue
        q = min(solutions, key=lambda s: np.abs(np.asarray(s) - [0, -1.6, 1.6, -1.6, -1.6, 0]).sum())
        q = np.asarray(q, float)
        pose = arm.flange_pose(q)
        sim = simulate_tof(pose.rotation[None], pose.translation_m[None], RECEIVERS_M, truth, 4, rng)
        samples.append(Sample(sim.tof_s[0], float(sim.reported_temperature_degc[0]), joints_rad=q,
                              humidity_rh=truth.humidity_rh, time_unix_s=1797154200.0 + 9.0 * len(samples)))
    capture = Capture(RECEIVERS_M, samples, SpeedOfSoundModel(), "ur5e", NAMED_MODELS["ur5e"],
                      created_utc="2026-12-13T09:30:00Z",
                      extra={"comment": "simulated: true TCP (12, -4, 185) mm"})
    write_capture(capture, OUT)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
