"""The seed paper's method, exactly: trilateration on the paper's plate, first-pose differencing, A⁺.

It assumes the plate's axes are parallel to the base's, the temperature law is right and the receivers
have no latency; it is kept as the published reference (see ``bundle`` for the product's solver).
"""

from __future__ import annotations

import warnings

import numpy as np

from app.errors import InputError
from app.geometry import Pose
from app.ranging import predict_tof, tip_positions
from app.solvers.observations import Observations
from app.solvers.pose_set import check_pose_set
from app.solvers.result import SolveResult

PLATE_TOLERANCE_M = 1e-6


def plate_sides(receivers_m: np.ndarray) -> tuple[float, float]:
    """d1, d2 of the paper's plate [[0,0,0],[d1,0,0],[0,d2,0]]; InputError on any other rig."""
    r = np.asarray(receivers_m)
    tol = PLATE_TOLERANCE_M
    if len(r) != 3:
        raise InputError(
            f"rig.receivers_mm: the paper method needs the paper's plate of exactly 3 receivers, this rig has "
            f"{len(r)}; use --method bundle"
        )
    d1, d2 = r[1, 0], r[2, 1]
    ok = (np.abs(r[0]).max() < tol and abs(r[1, 1]) < tol and abs(r[1, 2]) < tol and abs(r[2, 0]) < tol
          and abs(r[2, 2]) < tol and d1 > tol and d2 > tol)
    if not ok:
        raise InputError(
            "rig.receivers_mm: the paper method needs the paper's plate [[0,0,0],[d1,0,0],[0,d2,0]] "
            "(R1 at the origin, R2 on +x, R3 on +y); use --method bundle for any other layout"
        )
    return float(d1), float(d2)


def trilaterate_plate(lengths_m: np.ndarray, d1: float, d2: float) -> np.ndarray:
    """The paper's closed form, (n, 3) in the plate frame; NaN where the three ranges do not meet."""
    l1, l2, l3 = lengths_m.T
    x = (l1**2 - l2**2 + d1**2) / (2 * d1)
    y = (l1**2 - l3**2 + d2**2) / (2 * d2)
    z2 = l1**2 - x**2 - y**2
    z = np.where(z2 >= 0, np.sqrt(np.abs(z2)), np.nan)
    return np.column_stack([x, y, z])


def solve(obs: Observations) -> SolveResult:
    d1, d2 = plate_sides(obs.receivers_m)
    with warnings.catch_warnings():  # a receiver with no echo in a sample gives NaN, as intended, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        tof = np.nanmean(obs.tof_s, axis=1)  # the paper takes one burst; several are averaged
    lengths = tof * obs.speed_nominal_mps[:, None]
    c = trilaterate_plate(lengths, d1, d2)
    usable = np.all(np.isfinite(c), axis=1)
    rejected = [int(i) for i in obs.ids[~usable]]
    rots, pos, c = obs.flange_rotations[usable], obs.flange_positions_m[usable], c[usable]
    check_pose_set(rots)
    a = (rots[1:] - rots[0]).reshape(-1, 3)
    b = ((c[1:] - c[0]) - (pos[1:] - pos[0])).reshape(-1)
    tcp = np.linalg.pinv(a) @ b
    origin = np.mean(tip_positions(rots, pos, tcp) - c, axis=0)
    pred = predict_tof(tip_positions(rots, pos, tcp), np.eye(3), origin, obs.receivers_m,
                       obs.speed_nominal_mps[usable])
    resid = obs.tof_s[usable] - pred[:, None, :]
    rms = float(np.sqrt(np.nanmean(resid**2)))
    return SolveResult(
        method="paper",
        tcp_m=tcp,
        samples_used=int(usable.sum()),
        samples_rejected=rejected,
        residual_rms_s=rms,
        rig_pose=Pose(np.eye(3), origin),
        held_fixed={
            "rig rotation": "assumed parallel to the base (paper)",
            "speed of sound": "temperature law (paper)",
            "receiver latency": "assumed zero (paper)",
        },
    )
