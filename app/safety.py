"""Motion bounds: every target and every joint-interpolated path is checked before the arm moves.

The envelope is a base-frame box that the flange, the emitter and the tool tip must stay within; the
plate clearance keeps them above the receivers. Speeds and accelerations are the configured motion values,
never above the safety caps (the config refuses a motion section above them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from app.geometry import MM, Pose
from app.kinematics import ArmModel

if TYPE_CHECKING:
    from app.config import CellConfig

PATH_CHECK_STEPS = 24  # at least this many checks per move
MAX_STEP_RAD = np.radians(1.0)  # and at most 1° of joint travel between two checks


@dataclass(frozen=True)
class SafetyLimits:
    envelope_min_m: np.ndarray
    envelope_max_m: np.ndarray
    speed_rad_s: float
    accel_rad_s2: float
    clearance_m: float

    @staticmethod
    def from_config(config: CellConfig) -> SafetyLimits:
        speed = min(config.motion.joint_speed_deg_s, config.safety.max_joint_speed_deg_s)
        accel = min(config.motion.joint_accel_deg_s2, config.safety.max_joint_accel_deg_s2)
        return SafetyLimits(
            np.asarray(config.safety.envelope_min_mm, float) * MM,
            np.asarray(config.safety.envelope_max_mm, float) * MM,
            float(np.radians(speed)),
            float(np.radians(accel)),
            config.plan.clearance_mm * MM,
        )


def pose_violation(arm: ArmModel, q: np.ndarray, limits: SafetyLimits, tool_points_m: np.ndarray,
                   rig: Pose | None) -> str | None:
    """Why the arm may not be at ``q`` (joint limits, envelope, plate clearance), or None.

    ``tool_points_m`` are points on the tool in flange axes (the emitter and the TCP), one per row; each
    must stay inside the envelope and above the plate, as must the flange. Anything not finite is refused:
    a NaN would pass every comparison.
    """
    q = np.asarray(q, float)
    tools = np.atleast_2d(np.asarray(tool_points_m, float))
    if not np.all(np.isfinite(q)) or not np.all(np.isfinite(tools)):
        return "the target or the tool is not a finite value"
    if not np.all((q >= arm.lower_limits_rad) & (q <= arm.upper_limits_rad)):
        return "outside the joint limits"
    flange = arm.flange_pose(q)
    points = {"flange": flange.translation_m}
    for k, tool in enumerate(tools):
        points["tool tip" if k == len(tools) - 1 else "emitter"] = flange.rotation @ tool + flange.translation_m
    for name, p in points.items():
        if not np.all((p >= limits.envelope_min_m) & (p <= limits.envelope_max_m)):
            return f"the {name} at {np.round(p / MM, 1).tolist()} mm leaves the safety envelope"
    if rig is not None:
        if not (np.all(np.isfinite(rig.rotation)) and np.all(np.isfinite(rig.translation_m))):
            return "the plate's pose is not a finite value"
        for name, p in points.items():
            height = (rig.inverse().apply(p))[2]
            if not height >= limits.clearance_m:
                return f"the {name} comes {height / MM:.0f} mm above the plate, under the clearance"
    return None


def path_violation(arm: ArmModel, q_from: np.ndarray, q_to: np.ndarray, limits: SafetyLimits,
                   tool_points_m: np.ndarray, rig: Pose | None) -> str | None:
    """Check the joint-interpolated path (what moveJ does) at most ``MAX_STEP_RAD`` of joint travel apart."""
    q_from, q_to = np.asarray(q_from, float), np.asarray(q_to, float)
    travel = float(np.max(np.abs(q_to - q_from))) if np.all(np.isfinite(q_to - q_from)) else 0.0
    steps = max(PATH_CHECK_STEPS, int(np.ceil(travel / MAX_STEP_RAD)))
    for s in np.linspace(0.0, 1.0, steps + 1)[1:]:
        why = pose_violation(arm, q_from + s * (q_to - q_from), limits, tool_points_m, rig)
        if why is not None:
            return f"on the way ({s:.0%}): {why}"
    return None
