"""Motion bounds: every target and every joint-interpolated path is checked before the arm moves.

The envelope is a base-frame box that the flange and the tool tip must stay within; the plate
clearance keeps both above the receivers. Speeds and accelerations are the configured motion values,
never above the safety caps (the config refuses a motion section above them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.geometry import MM, Pose
from app.kinematics import ArmModel

PATH_CHECK_STEPS = 24


@dataclass(frozen=True)
class SafetyLimits:
    envelope_min_m: np.ndarray
    envelope_max_m: np.ndarray
    speed_rad_s: float
    accel_rad_s2: float
    clearance_m: float

    @staticmethod
    def from_config(config) -> SafetyLimits:
        speed = min(config.motion.joint_speed_deg_s, config.safety.max_joint_speed_deg_s)
        accel = min(config.motion.joint_accel_deg_s2, config.safety.max_joint_accel_deg_s2)
        return SafetyLimits(
            np.asarray(config.safety.envelope_min_mm, float) * MM,
            np.asarray(config.safety.envelope_max_mm, float) * MM,
            float(np.radians(speed)),
            float(np.radians(accel)),
            config.plan.clearance_mm * MM,
        )


def pose_violation(arm: ArmModel, q: np.ndarray, limits: SafetyLimits, tcp_m: np.ndarray,
                   rig: Pose | None) -> str | None:
    """Why the arm may not be at ``q`` (joint limits, envelope, plate clearance), or None."""
    if np.any(q < arm.lower_limits_rad) or np.any(q > arm.upper_limits_rad):
        return "outside the joint limits"
    flange = arm.flange_pose(q)
    points = {"flange": flange.translation_m, "tool tip": flange.rotation @ tcp_m + flange.translation_m}
    for name, p in points.items():
        if np.any(p < limits.envelope_min_m) or np.any(p > limits.envelope_max_m):
            return f"the {name} at {np.round(p / MM, 1).tolist()} mm leaves the safety envelope"
    if rig is not None:
        for name, p in points.items():
            height = (rig.inverse().apply(p))[2]
            if height < limits.clearance_m:
                return f"the {name} comes {height / MM:.0f} mm above the plate, under the clearance"
    return None


def path_violation(arm: ArmModel, q_from: np.ndarray, q_to: np.ndarray, limits: SafetyLimits, tcp_m: np.ndarray,
                   rig: Pose | None) -> str | None:
    """Check the joint-interpolated path (what moveJ does) at evenly spaced points."""
    for s in np.linspace(0.0, 1.0, PATH_CHECK_STEPS + 1)[1:]:
        why = pose_violation(arm, q_from + s * (q_to - q_from), limits, tcp_m, rig)
        if why is not None:
            return f"on the way ({s:.0%}): {why}"
    return None
