"""How long a rest-to-rest move takes with limited speed and acceleration (a trapezoidal profile).

Used by the mock arm to advance its clock, by the UR adapter to bound a move in time, and by the plan
preview to estimate the cycle.
"""

from __future__ import annotations

import math


def trapezoid_duration(distance: float, speed: float, accel: float) -> float:
    """Time to travel ``distance`` from rest to rest (same units for distance, speed and acceleration)."""
    if distance <= 0:
        return 0.0
    if distance >= speed**2 / accel:
        return distance / speed + speed / accel
    return 2.0 * math.sqrt(distance / accel)
