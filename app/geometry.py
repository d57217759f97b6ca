"""Rigid transforms at the boundary: rotation vectors and Euler angles, mm/deg to SI.

Inside tcpcal a pose is a rotation matrix and a translation in metres. Files speak
``{"xyz_mm", "rotvec_rad"}`` (the UR convention) or ``{"xyz_mm", "rpy_deg"}`` (extrinsic x-y-z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

MM = 1e-3  # metres per millimetre


@dataclass(frozen=True)
class Pose:
    """A rigid transform: ``x_parent = rotation @ x_child + translation_m``."""

    rotation: np.ndarray  # (3, 3)
    translation_m: np.ndarray  # (3,)

    @staticmethod
    def identity() -> Pose:
        return Pose(np.eye(3), np.zeros(3))

    def __matmul__(self, other: Pose) -> Pose:
        return Pose(self.rotation @ other.rotation, self.rotation @ other.translation_m + self.translation_m)

    def inverse(self) -> Pose:
        rt = self.rotation.T
        return Pose(rt, -rt @ self.translation_m)

    def apply(self, points_m: np.ndarray) -> np.ndarray:
        return np.asarray(points_m) @ self.rotation.T + self.translation_m

    @property
    def rotvec_rad(self) -> np.ndarray:
        return Rotation.from_matrix(self.rotation).as_rotvec()

    def to_mm_rotvec(self) -> dict[str, list[float]]:
        return {"xyz_mm": (self.translation_m / MM).tolist(), "rotvec_rad": self.rotvec_rad.tolist()}

    def to_mm_rpy(self) -> dict[str, list[float]]:
        rpy = Rotation.from_matrix(self.rotation).as_euler("xyz", degrees=True)
        return {"xyz_mm": (self.translation_m / MM).tolist(), "rpy_deg": rpy.tolist()}


def pose_from_mm_rotvec(xyz_mm, rotvec_rad) -> Pose:
    return Pose(Rotation.from_rotvec(np.asarray(rotvec_rad, float)).as_matrix(), np.asarray(xyz_mm, float) * MM)


def pose_from_mm_rpy(xyz_mm, rpy_deg) -> Pose:
    rot = Rotation.from_euler("xyz", np.asarray(rpy_deg, float), degrees=True).as_matrix()
    return Pose(rot, np.asarray(xyz_mm, float) * MM)


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(rotvec, float)).as_matrix()


def matrix_to_rotvec(rotation: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(np.asarray(rotation, float)).as_rotvec()


def project_to_rotation(m: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius) to a general 3x3 matrix."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt
