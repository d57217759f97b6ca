"""Turn a capture file into the arrays the solvers take: flange poses, times, nominal speeds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.capture import Capture
from app.kinematics import build_model


@dataclass(frozen=True)
class Observations:
    """All a solver sees, in SI. ``tof_s`` is (samples, bursts, receivers) with NaN for no echo."""

    flange_rotations: np.ndarray  # (n, 3, 3)
    flange_positions_m: np.ndarray  # (n, 3)
    tof_s: np.ndarray  # (n, bursts, m)
    speed_nominal_mps: np.ndarray  # (n,) from the capture's temperature law
    receivers_m: np.ndarray  # (m, 3) in the rig frame
    speed_prior_rel_sigma: float = 0.004
    sample_ids: np.ndarray | None = None  # capture indices, for reports

    @property
    def n_samples(self) -> int:
        return len(self.flange_positions_m)

    @property
    def ids(self) -> np.ndarray:
        return np.arange(self.n_samples) if self.sample_ids is None else np.asarray(self.sample_ids)

    def subset(self, keep: np.ndarray) -> Observations:
        keep = np.asarray(keep)
        return Observations(
            self.flange_rotations[keep], self.flange_positions_m[keep], self.tof_s[keep],
            self.speed_nominal_mps[keep], self.receivers_m, self.speed_prior_rel_sigma, self.ids[keep],
        )


def observations_from_capture(capture: Capture) -> Observations:
    """Flange poses from the controller where the file has them, else from the file's kinematics."""
    arm = build_model(capture.kinematics) if capture.kinematics is not None else None
    rots, poss = [], []
    for s in capture.samples:
        pose = s.flange_pose if s.flange_pose is not None else arm.flange_pose(s.joints_rad)
        rots.append(pose.rotation)
        poss.append(pose.translation_m)
    m = capture.n_receivers
    n_bursts = max((s.tof_s.shape[0] for s in capture.samples), default=1)
    tof = np.full((len(capture.samples), n_bursts, m), np.nan)
    for i, s in enumerate(capture.samples):
        tof[i, : s.tof_s.shape[0]] = s.tof_s
    temps = np.array([s.temperature_degc for s in capture.samples])
    hums = np.array([np.nan if s.humidity_rh is None else s.humidity_rh for s in capture.samples])
    speed = capture.speed_of_sound.speed(temps, hums) if len(temps) else np.zeros(0)
    return Observations(
        np.array(rots).reshape(-1, 3, 3), np.array(poss).reshape(-1, 3), tof, np.asarray(speed, float),
        capture.receivers_m, capture.speed_of_sound.relative_prior_sigma(), np.arange(len(capture.samples)),
    )
