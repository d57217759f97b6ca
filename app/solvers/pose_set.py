"""Can a set of flange rotations determine the TCP at all?

The TCP is seen only through rotations: with R_i the flange rotations, the tip moves by
(R_i − R̄)·tcp beyond what the flange itself does. If every R_i is the same (pure translations) nothing
is seen; if they all differ by rotations about one axis a, tcp along a is invisible.
"""

from __future__ import annotations

import numpy as np

from app.errors import DegenerateError

MIN_ROTATION_RAD = np.radians(0.5)  # RMS chord below this counts as no rotation at all


def rotation_spread(flange_rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RMS rotation (rad, ~chord) of the pose set about its three principal flange axes, largest first."""
    dev = flange_rotations - flange_rotations.mean(axis=0)
    _, s, vt = np.linalg.svd(dev.reshape(-1, 3), full_matrices=False)
    return s / np.sqrt(len(flange_rotations)), vt


def check_pose_set(flange_rotations: np.ndarray, min_samples: int = 3) -> None:
    """Raise :class:`DegenerateError` saying what kind of poses are missing."""
    n = len(flange_rotations)
    if n < min_samples:
        raise DegenerateError(
            f"only {n} usable sample(s): at least {min_samples} poses with echoes at 3 or more receivers are needed"
        )
    spread, axes = rotation_spread(flange_rotations)
    if spread[0] < MIN_ROTATION_RAD:
        raise DegenerateError(
            "the poses are pure translations (the tool never rotates): the TCP is seen only through "
            "rotations; add poses that tilt the tool about two non-parallel axes"
        )
    if spread[2] < MIN_ROTATION_RAD:
        axis = ", ".join(f"{v:+.2f}" for v in axes[2])
        raise DegenerateError(
            f"the poses rotate the tool about one axis only (flange axis [{axis}]): the TCP along it is "
            "undetermined; add poses that tilt the tool about a second, non-parallel axis"
        )
