"""Inverse kinematics on the Pinocchio model: damped least squares from a seed configuration.

Seeding from the start pose keeps every solution on the same arm configuration branch (elbow,
wrist), so the planned moves stay short and predictable.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from app.geometry import Pose
from app.kinematics import ArmModel


def solve_ik(arm: ArmModel, target: Pose, q_seed: np.ndarray, tol_m: float = 1e-6, tol_rad: float = 1e-6,
             max_iter: int = 80, damping: float = 1e-3) -> np.ndarray | None:
    """Joint vector reaching ``target`` with the flange, or None (unreachable or outside joint limits)."""
    q = np.array(q_seed, float)
    lo, hi = arm.lower_limits_rad, arm.upper_limits_rad
    for _ in range(max_iter):
        cur = arm.flange_pose(q)
        err_p = target.translation_m - cur.translation_m
        err_r = pin.log3(target.rotation @ cur.rotation.T)
        if np.linalg.norm(err_p) < tol_m and np.linalg.norm(err_r) < tol_rad:
            return q if np.all(q >= lo) and np.all(q <= hi) else None
        jac = arm.flange_jacobian(q)
        err = np.concatenate([err_p, err_r])
        step = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(6), err)
        norm = np.linalg.norm(step)
        if norm > 0.5:
            step *= 0.5 / norm
        q = q + step
    return None
