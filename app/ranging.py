"""The acoustic measurement model, shared by the solvers and the simulators.

A transmitter at the tool tip, ``tip = R_flange @ tcp + p_flange`` in the base frame, is heard by
receiver j (position ``r_j`` in the rig frame) after ``|R_rig.T @ (tip - t_rig) - r_j| / c + latency_j``.
Pure functions on arrays in SI.
"""

from __future__ import annotations

import warnings

import numpy as np

CYCLE_40KHZ_S = 25e-6  # one period of a 40 kHz burst: the size of a cycle skip


def tip_positions(flange_rotations: np.ndarray, flange_positions_m: np.ndarray, tcp_m: np.ndarray) -> np.ndarray:
    """Tip in the base frame for each flange pose, (n, 3)."""
    return np.einsum("nij,j->ni", flange_rotations, tcp_m) + flange_positions_m


def ranges(tips_base_m: np.ndarray, rig_rotation: np.ndarray, rig_translation_m: np.ndarray,
           receivers_m: np.ndarray) -> np.ndarray:
    """Distance from each tip to each receiver, (n, m)."""
    tips_rig = (tips_base_m - rig_translation_m) @ rig_rotation
    return np.linalg.norm(tips_rig[:, None, :] - receivers_m[None, :, :], axis=2)


def predict_tof(tips_base_m, rig_rotation, rig_translation_m, receivers_m, speed_mps, latency_s=None):
    """Time of flight (n, m) for tips in the base frame; ``speed_mps`` is per sample (n,)."""
    t = ranges(tips_base_m, rig_rotation, rig_translation_m, receivers_m) / np.asarray(speed_mps)[:, None]
    return t if latency_s is None else t + np.asarray(latency_s)[None, :]


def _plane_basis(receivers_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Centroid, orthonormal axes (rows) and rank of the receiver layout; the third axis points to +z."""
    centroid = receivers_m.mean(axis=0)
    _, s, vt = np.linalg.svd(receivers_m - centroid)
    rank = int(np.sum(s > 1e-6))
    if vt[2] @ np.array([0.0, 0.0, 1.0]) < 0:
        vt = vt.copy()
        vt[2] = -vt[2]
        vt[1] = -vt[1]
    return centroid, vt, rank


def multilaterate(distances_m: np.ndarray, receivers_m: np.ndarray) -> np.ndarray:
    """Closed-form position in the rig frame from ranges (n, m), NaN for a missing range.

    Coplanar receivers: least squares in the plane, then the height on the +z side. Receivers in 3D:
    least squares in 3D. A sample with too few ranges to fix a point gives NaN.
    """
    centroid, axes, rank = _plane_basis(receivers_m)
    local = (receivers_m - centroid) @ axes.T  # receivers in the layout's own axes
    dims = 2 if rank == 2 else 3
    out = np.full((len(distances_m), 3), np.nan)
    for i, row in enumerate(np.atleast_2d(distances_m)):
        ok = np.isfinite(row)
        if ok.sum() < dims + 1:
            continue
        r = local[ok, :dims]
        if np.linalg.matrix_rank(r - r.mean(axis=0), tol=1e-6) < dims:
            continue
        l2 = row[ok] ** 2
        rr = np.sum(local[ok] ** 2, axis=1)
        a = 2 * (r - r.mean(axis=0))
        b = (rr - rr.mean()) - (l2 - l2.mean())
        xy = np.linalg.lstsq(a, b, rcond=None)[0]
        if dims == 2:
            h2 = np.mean(l2 - np.sum((local[ok, :2] - xy) ** 2, axis=1))
            p_local = np.array([xy[0], xy[1], np.sqrt(max(h2, 0.0))])
        else:
            p_local = xy
        out[i] = centroid + p_local @ axes
    return out


def tip_from_bursts(tof_s: np.ndarray, speed_mps: float, receivers_m: np.ndarray,
                    latency_s: np.ndarray | float = 0.0) -> np.ndarray:
    """The tip in the rig frame from one sample's bursts (k, m); NaN where too few receivers heard it."""
    return multilaterate(((burst_median(tof_s) - latency_s) * speed_mps)[None], receivers_m)[0]


def burst_median(tof_s: np.ndarray, axis: int = 0) -> np.ndarray:
    """Median over bursts per receiver, robust to a cycle skip; NaN where a receiver never heard."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN receiver gives NaN, as intended
        return np.nanmedian(tof_s, axis=axis)
