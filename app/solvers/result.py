"""What a solver returns, and its JSON form exactly as the capture-format spec's solve output."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.geometry import MM, Pose


@dataclass(frozen=True)
class Outlier:
    """One rejected time of flight: a cycle skip, a late echo, or part of a rejected sample."""

    sample: int
    receiver: int
    burst: int
    residual_s: float


@dataclass
class SolveResult:
    method: str
    tcp_m: np.ndarray
    samples_used: int
    samples_rejected: list[int] = field(default_factory=list)
    sigma_m: np.ndarray | None = None
    covariance_m2: np.ndarray | None = None
    residual_rms_s: float | None = None
    rig_pose: Pose | None = None
    speed_of_sound_mps: float | None = None
    speed_scale: float | None = None  # estimated speed over the temperature law's (1 when held)
    receiver_latency_s: np.ndarray | None = None
    held_fixed: dict[str, str] = field(default_factory=dict)  # parameter group → why
    outliers: list[Outlier] = field(default_factory=list)
    residuals_s: np.ndarray | None = None  # (samples, receivers) of the burst means, NaN where unused

    def to_json(self) -> dict:
        """The spec's solve output: fields a method does not estimate are omitted."""
        out: dict = {"tcp_mm": (self.tcp_m / MM).tolist()}
        if self.sigma_m is not None:
            out["sigma_mm"] = (self.sigma_m / MM).tolist()
        out["method"] = self.method
        out["samples_used"] = int(self.samples_used)
        out["samples_rejected"] = [int(i) for i in self.samples_rejected]
        if self.residual_rms_s is not None:
            out["residual_rms_s"] = float(self.residual_rms_s)
        if self.rig_pose is not None:
            out["rig_pose"] = self.rig_pose.to_mm_rotvec()
        # A group held at its prior was not estimated: the spec says such fields are omitted.
        if self.speed_of_sound_mps is not None and "speed of sound" not in self.held_fixed:
            out["speed_of_sound_mps"] = float(self.speed_of_sound_mps)
        if self.receiver_latency_s is not None and "receiver latency" not in self.held_fixed:
            out["receiver_latency_s"] = np.asarray(self.receiver_latency_s, float).tolist()
        return out
