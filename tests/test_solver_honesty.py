"""Monte-Carlo honesty of ``bundle``'s σ: the truth lies within ±2σ in 88–99 % of axis-trials.

Fixed seeds, fixed pose sets, 200 trials × 3 axes each. The scenarios cover the two ways σ is made:
every parameter free (pure covariance), and nuisance groups held at their priors (the consider
covariance), where the held values are drawn from those priors so that σ is tested for what it claims.
"""

from __future__ import annotations

import numpy as np
from synthetic import PAPER_PLATE_M, SQUARE_4_M, poses, realistic_truth, simulate

from app.acoustics import speed_linear
from app.geometry import pose_from_mm_rpy
from app.solvers import bundle
from app.solvers.bundle import BundleOptions

TRIALS = 200


def _coverage(make_truth, receivers: np.ndarray, n: int, bursts: int, seed: int) -> tuple[float, set]:
    rng = np.random.default_rng(seed)
    flange = poses(make_truth(rng), receivers, n, 30.0, seed)
    inside, held = [], set()
    for t in range(TRIALS):
        truth = make_truth(rng)
        obs, _ = simulate(truth, receivers, bursts=bursts, seed=seed * 1000 + t, flange=flange)
        res = bundle.solve(obs)
        inside.extend(np.abs(res.tcp_m - truth.tcp_m) <= 2 * res.sigma_m)
        held.add(tuple(sorted(res.held_fixed)))
    return float(np.mean(inside)), held


def test_sigma_is_honest_with_every_parameter_free() -> None:
    frac, held = _coverage(lambda rng: realistic_truth(3), PAPER_PLATE_M, n=8, bursts=2, seed=11)
    assert held == {()}
    assert 0.88 <= frac <= 0.99, frac


def test_sigma_is_honest_on_four_receivers_with_few_poses() -> None:
    frac, _ = _coverage(lambda rng: realistic_truth(4), SQUARE_4_M, n=6, bursts=2, seed=12)
    assert 0.88 <= frac <= 0.99, frac


def _prior_truth(rng: np.random.Generator):
    """Rig rotation, speed and latency drawn from the priors ``bundle`` assumes for held groups."""
    opts = BundleOptions()
    rpy = np.degrees(rng.normal(0.0, opts.rig_rotation_prior_rad, 3))
    c = float(speed_linear(22.0)) * (1 + rng.normal(0.0, 0.004))
    latency = rng.normal(0, opts.latency_prior_s, 3)
    return realistic_truth(3, rig=pose_from_mm_rpy([500, -150, 0], rpy), latency_s=latency, speed_of_sound_mps=c,
                           cycle_skip_rate=0.0)


def test_sigma_is_honest_when_nuisance_is_held() -> None:
    frac, held = _coverage(_prior_truth, PAPER_PLATE_M, n=5, bursts=1, seed=13)
    assert any(h for h in held), held  # something was held: this tests the consider covariance
    assert 0.88 <= frac <= 0.99, frac
