"""The product's solver: one joint least-squares estimate on the raw times of all samples and bursts.

Unknowns: the TCP in the flange frame, the rig's full pose in the base frame, a speed-of-sound scale on
the temperature law, and one latency per receiver. Which nuisance groups are estimated is decided by
an observability test (``choose_free``): for each choice, the TCP's mean squared error is predicted as
its covariance with the free parameters plus the bias that the held ones may cause within their prior
(a Schmidt "consider" covariance); the smallest wins. The reported σ includes that consider term, so a
held parameter does not make the answer look better than it is.

Outliers (cycle skips, late echoes) are found per burst from the residuals of a robust fit, excluded,
and reported; a sample most of whose times are outliers is rejected whole (a bad joint reading).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np
import pinocchio as pin
from scipy.optimize import least_squares

from app.errors import DegenerateError
from app.geometry import Pose, project_to_rotation
from app.ranging import burst_median, multilaterate, tip_positions
from app.solvers.observations import Observations
from app.solvers.pose_set import check_pose_set
from app.solvers.result import Outlier, SolveResult

NUISANCE = ("rig rotation", "speed of sound", "receiver latency")
MIN_DOF = 3  # redundant equations a choice of free parameters must leave
PRIOR_DOF = 2.0  # weight of the a-priori jitter in the noise estimate, in equations


@dataclass(frozen=True)
class BundleOptions:
    """Priors and thresholds; the defaults suit a bench-top rig at 0.3–0.6 m range."""

    rig_rotation_prior_rad: float = np.radians(2.0)  # how well a plate is squared to the base by eye
    latency_prior_s: float = 20e-6  # typical threshold-detector delay
    timing_noise_s: float = 1e-6  # a-priori jitter, used until the residuals say otherwise
    outlier_sigmas: float = 5.0
    outlier_floor_s: float = 2e-8
    max_rounds: int = 6


class _Layout:
    """Index ranges of the parameter vector [tcp 3, rig position 3, rig rotation 3, scale 1, latency m]."""

    def __init__(self, m: int):
        self.m = m
        self.size = 10 + m
        self.groups = {
            "tcp": np.arange(0, 3),
            "rig position": np.arange(3, 6),
            "rig rotation": np.arange(6, 9),
            "speed of sound": np.array([9]),
            "receiver latency": np.arange(10, 10 + m),
        }

    def mask(self, free_nuisance: tuple[str, ...]) -> np.ndarray:
        mask = np.zeros(self.size, bool)
        for g in ("tcp", "rig position", *free_nuisance):
            mask[self.groups[g]] = True
        return mask

    def held_values(self, x: np.ndarray, free_nuisance: tuple[str, ...]) -> np.ndarray:
        """Held groups sit at their priors: rig parallel to the base, the law's speed, no latency."""
        x = x.copy()
        for g, value in (("rig rotation", 0.0), ("speed of sound", 1.0), ("receiver latency", 0.0)):
            if g not in free_nuisance:
                x[self.groups[g]] = value
        return x

    def prior_sigmas(self, opts: BundleOptions, speed_rel_sigma: float) -> np.ndarray:
        s = np.full(self.size, np.inf)
        s[self.groups["rig rotation"]] = opts.rig_rotation_prior_rad
        s[self.groups["speed of sound"]] = speed_rel_sigma
        s[self.groups["receiver latency"]] = opts.latency_prior_s
        return s


def predict(x: np.ndarray, obs: Observations, jacobian: bool = False):
    """Predicted times (n, m) and optionally their Jacobian (n, m, p) with respect to all parameters."""
    tcp, t_rig, phi, scale, tau = x[0:3], x[3:6], x[6:9], x[9], x[10:]
    rot = pin.exp3(phi)
    y = (tip_positions(obs.flange_rotations, obs.flange_positions_m, tcp) - t_rig) @ rot
    e = y[:, None, :] - obs.receivers_m[None, :, :]
    d = np.linalg.norm(e, axis=2)
    inv_c = 1.0 / (scale * obs.speed_nominal_mps)[:, None]
    pred = d * inv_c + tau[None, :]
    if not jacobian:
        return pred
    u = e / d[..., None]
    v = u @ rot.T  # R·u
    jac = np.empty((*d.shape, len(x)))
    jac[..., 0:3] = np.einsum("nmk,nkl->nml", v, obs.flange_rotations) * inv_c[..., None]
    jac[..., 3:6] = -v * inv_c[..., None]
    jac[..., 6:9] = (np.cross(u, y[:, None, :]) @ pin.Jexp3(phi)) * inv_c[..., None]
    jac[..., 9] = -d * inv_c / scale
    jac[..., 10:] = np.eye(len(tau))[None, :, :]
    return pred, jac


def initial_guess(obs: Observations, tof_median: np.ndarray, layout: _Layout) -> np.ndarray:
    """Closed-form start: trilaterate each sample, then a linear rigid fit of tip and rig.

    With five or more located samples the rig rotation comes from a relaxed linear solve (any 3×3 M,
    then projected onto SO(3)); with fewer the rig is assumed parallel to the base, as in the paper.
    """
    pts = multilaterate(tof_median * obs.speed_nominal_mps[:, None], obs.receivers_m)
    ok = np.all(np.isfinite(pts), axis=1)
    if ok.sum() < 3:
        raise DegenerateError(
            f"only {int(ok.sum())} sample(s) have echoes at enough receivers to locate the tip; at least 3 are needed"
        )
    rots, pos, c = obs.flange_rotations[ok], obs.flange_positions_m[ok], pts[ok]
    d_rot, d_pos, d_c = rots - rots.mean(axis=0), pos - pos.mean(axis=0), c - c.mean(axis=0)
    rig_rot = np.eye(3)
    if ok.sum() >= 5:
        a = np.concatenate([np.einsum("kl,nq->nklq", np.eye(3), d_c).reshape(-1, 3, 9), -d_rot], axis=2)
        sol = np.linalg.lstsq(a.reshape(-1, 12), d_pos.reshape(-1), rcond=None)[0]
        m = sol[:9].reshape(3, 3)
        sv = np.linalg.svd(m, compute_uv=False)
        if sv[-1] > 0.7 and sv[0] < 1.4:
            rig_rot = project_to_rotation(m)
    rhs = (d_c @ rig_rot.T - d_pos).reshape(-1)
    tcp = np.linalg.lstsq(d_rot.reshape(-1, 3), rhs, rcond=None)[0]
    t_rig = np.mean(tip_positions(rots, pos, tcp) - c @ rig_rot.T, axis=0)
    x = np.zeros(layout.size)
    x[0:3], x[3:6], x[6:9], x[9] = tcp, t_rig, pin.log3(rig_rot), 1.0
    return x


def _weighted_jacobian(x, obs, weight):
    _, jac = predict(x, obs, jacobian=True)
    ok = weight > 0
    return jac[ok] * weight[ok][:, None]


def tcp_covariance(jac_w: np.ndarray, free: np.ndarray, sigma_t: float, prior_sigma: np.ndarray) -> np.ndarray:
    """TCP covariance with ``free`` estimated and the rest held at their priors (consider covariance)."""
    jf, jh = jac_w[:, free], jac_w[:, ~free]
    norms = np.linalg.norm(jf, axis=0)
    if np.any(norms == 0):
        return np.full((3, 3), np.inf)
    jn = jf / norms
    sv = np.linalg.svd(jn, compute_uv=False)
    if len(sv) < jn.shape[1] or sv[-1] < 1e-9 * sv[0]:
        return np.full((3, 3), np.inf)
    info_inv = np.linalg.inv(jn.T @ jn) / np.outer(norms, norms)
    cov = sigma_t**2 * info_inv[:3, :3]
    if jh.shape[1]:
        sens = (info_inv @ jf.T @ jh)[:3]
        cov = cov + (sens * prior_sigma[~free] ** 2) @ sens.T
    return cov


def choose_free(jac_w, layout: _Layout, sigma_t: float, prior_sigma: np.ndarray) -> tuple[tuple[str, ...], np.ndarray]:
    """The nuisance groups whose estimation gives the smallest predicted TCP error.

    A choice that leaves fewer than ``MIN_DOF`` redundant equations is not considered: with no
    redundancy nothing checks the fit, and the noise level could not be estimated.
    """
    best: tuple[float, tuple[str, ...], np.ndarray] | None = None
    for flags in product((True, False), repeat=len(NUISANCE)):
        free_groups = tuple(g for g, f in zip(NUISANCE, flags, strict=True) if f)
        mask = layout.mask(free_groups)
        if len(jac_w) - int(mask.sum()) < MIN_DOF:
            continue
        cov = tcp_covariance(jac_w, mask, sigma_t, prior_sigma)
        score = float(np.trace(cov))
        if np.isfinite(score) and (best is None or score < best[0] * (1 - 1e-9)):
            best = (score, free_groups, cov)
    if best is None:
        raise DegenerateError(
            "too few echoes to determine the TCP and the rig position with any redundancy; add tilted poses"
        )
    return best[1], best[2]


def pooled_sigma(ss: float, dof: int, prior_sigma_t: float, prior_dof: float = PRIOR_DOF) -> float:
    """Timing noise from the residuals, shrunk towards the a-priori jitter when redundancy is small."""
    return float(np.sqrt((ss + prior_dof * prior_sigma_t**2) / (max(dof, 0) + prior_dof)))


def _fit(x0, obs, mean, weight, free, loss="linear", sigma_t=1e-6):
    ok = weight > 0

    def fun(z):
        x = x0.copy()
        x[free] = z
        return ((predict(x, obs) - mean)[ok] * weight[ok]) / sigma_t

    def jac(z):
        x = x0.copy()
        x[free] = z
        return _weighted_jacobian(x, obs, weight)[:, free] / sigma_t

    res = least_squares(fun, x0[free], jac=jac, method="trf", loss=loss, f_scale=3.0, x_scale="jac",
                        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    x = x0.copy()
    x[free] = res.x
    return x


def _burst_residual_scale(x, obs, inlier, layout: _Layout, free_groups) -> np.ndarray:
    """sqrt(1 − leverage) of each burst's residual, so residuals are compared as studentized values.

    With little redundancy a fit absorbs much of each measurement's noise (a residual's variance is
    σ²(1 − h)); an unscaled median-based threshold then flags ordinary measurements as outliers. A burst
    in a cell of c inlier bursts has leverage h_cell / c; a burst outside the fit has none.
    """
    _, weight = _means(obs.tof_s, inlier)
    ok = weight > 0
    jac = _weighted_jacobian(x, obs, weight)[:, layout.mask(free_groups)]
    norms = np.linalg.norm(jac, axis=0)
    q = np.linalg.qr(jac / np.where(norms > 0, norms, 1.0))[0]
    h_cell = np.zeros(weight.shape)
    h_cell[ok] = np.clip(np.sum(q**2, axis=1), 0.0, 1.0 - 1e-6)
    count = np.where(ok, weight**2, 1.0)
    h = np.where(inlier, (h_cell / count)[:, None, :], 0.0)
    return np.sqrt(1.0 - np.clip(h, 0.0, 1.0 - 1e-6))


def _means(tof: np.ndarray, inlier: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    count = inlier.sum(axis=1)
    total = np.where(inlier, tof, 0.0).sum(axis=1)
    mean = np.divide(total, count, out=np.zeros_like(total), where=count > 0)
    return mean, np.sqrt(count)


def solve(obs: Observations, options: BundleOptions | None = None) -> SolveResult:
    opts = options or BundleOptions()
    n, _, m = obs.tof_s.shape
    layout = _Layout(m)
    valid = np.isfinite(obs.tof_s)
    has_data = valid.any(axis=(1, 2))
    check_pose_set(obs.flange_rotations[has_data])
    median = burst_median(obs.tof_s, axis=1)
    x = initial_guess(obs, median, layout)
    prior = layout.prior_sigmas(opts, obs.speed_prior_rel_sigma)
    sigma_t = opts.timing_noise_s

    # Robust first pass on the per-receiver medians: a single-burst cycle skip must not pull the fit.
    med_weight = np.sqrt(valid.sum(axis=1)) * np.isfinite(median)
    med_values = np.nan_to_num(median)
    free_groups, _ = choose_free(_weighted_jacobian(x, obs, med_weight), layout, sigma_t, prior)
    x = _fit(layout.held_values(x, free_groups), obs, med_values, med_weight, layout.mask(free_groups),
             loss="soft_l1", sigma_t=sigma_t)

    inlier = valid
    rejected = np.zeros(n, bool)
    min_inliers = int(layout.mask(()).sum()) + MIN_DOF  # below this no outlier can be told from noise
    for _ in range(opts.max_rounds):
        resid = obs.tof_s - predict(x, obs)[:, None, :]
        abs_r = np.abs(np.where(valid, resid, np.nan)) / _burst_residual_scale(x, obs, inlier, layout,
                                                                                 free_groups)
        scale = 1.4826 * np.nanmedian(abs_r[inlier & ~rejected[:, None, None]])
        threshold = max(opts.outlier_sigmas * scale, opts.outlier_floor_s)
        new_inlier = valid & (np.nan_to_num(abs_r, nan=np.inf) <= threshold)
        n_valid, n_in = valid.sum(axis=(1, 2)), new_inlier.sum(axis=(1, 2))
        new_rejected = (n_valid - n_in) * 2 > n_valid
        new_inlier &= ~new_rejected[:, None, None]
        if int(np.count_nonzero(_means(obs.tof_s, new_inlier)[1])) < min_inliers:
            new_inlier, new_rejected = valid, np.zeros(n, bool)  # too little redundancy to reject anything
        mean, weight = _means(obs.tof_s, new_inlier)
        keep = weight.sum(axis=1) > 0
        check_pose_set(obs.flange_rotations[keep])
        jac_w = _weighted_jacobian(x, obs, weight)
        dof = int(new_inlier.sum()) - int(layout.mask(free_groups).sum())
        ss = float(np.sum(np.where(new_inlier, resid, 0.0) ** 2))
        sigma_t = pooled_sigma(ss, dof, opts.timing_noise_s)
        new_free, _ = choose_free(jac_w, layout, sigma_t, prior)
        x_new = _fit(layout.held_values(x, new_free), obs, mean, weight, layout.mask(new_free), sigma_t=sigma_t)
        converged = (np.array_equal(new_inlier, inlier) and new_free == free_groups
                     and np.array_equal(new_rejected, rejected))
        x, inlier, rejected, free_groups = x_new, new_inlier, new_rejected, new_free
        if converged:
            break

    # Final statistics at the solution.
    pred = predict(x, obs)
    resid = obs.tof_s - pred[:, None, :]
    free = layout.mask(free_groups)
    n_in = int(inlier.sum())
    ss = float(np.sum(np.where(inlier, resid, 0.0) ** 2))
    sigma_t = pooled_sigma(ss, n_in - int(free.sum()), opts.timing_noise_s)
    mean, weight = _means(obs.tof_s, inlier)
    cov = tcp_covariance(_weighted_jacobian(x, obs, weight), free, sigma_t, prior)
    used = weight.sum(axis=1) > 0
    outliers = [
        Outlier(int(obs.ids[i]), int(j), int(b), float(resid[i, b, j]))
        for i, b, j in zip(*np.nonzero(valid & ~inlier), strict=True)
    ]
    mean_resid = np.where(weight > 0, mean - pred, np.nan)
    held = {
        g: "held at its prior: the poses cannot support it" for g in NUISANCE if g not in free_groups
    }
    return SolveResult(
        method="bundle",
        tcp_m=x[0:3].copy(),
        samples_used=int(used.sum()),
        samples_rejected=[int(i) for i in obs.ids[~used]],
        sigma_m=np.sqrt(np.diag(cov)),
        covariance_m2=cov,
        residual_rms_s=float(np.sqrt(ss / max(n_in, 1))),
        rig_pose=Pose(pin.exp3(x[6:9]), x[3:6].copy()),
        speed_of_sound_mps=float(x[9] * np.mean(obs.speed_nominal_mps[used])),
        speed_scale=float(x[9]),
        receiver_latency_s=x[10:].copy(),
        held_fixed=held,
        outliers=outliers,
        residuals_s=mean_resid,
    )
