"""The arm-mark centre σ (pipeline.photogrammetry.marks.center_covariance): propagated from the four border
lines' offset and angle, with the residual autocorrelation along each side; checked by Monte
Carlo on synthetic edge points (independent and correlated noise)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.photogrammetry.marks.arm import _center_of_lines, _LineFit, center_covariance

# a slightly projective square in normalized coordinates (TL, TR, BR, BL)
CORNERS = np.array([[0.00, 0.00], [0.052, 0.002], [0.050, 0.049], [0.001, 0.051]])


def _fits(rng: np.random.Generator, sigma: float, rho: float, n: int = 40) -> list[_LineFit]:
    """TLS line fits to n edge points per side with AR(1) noise (lag-1 correlation rho) across
    the line."""
    fits = []
    s = np.linspace(0.15, 0.85, n)
    for k in range(4):
        a, b = CORNERS[k], CORNERS[(k + 1) % 4]
        t = (b - a) / np.linalg.norm(b - a)
        nrm = np.array([-t[1], t[0]])
        w = rng.normal(0, sigma * np.sqrt(1 - rho ** 2), n)
        e = np.empty(n)
        e[0] = rng.normal(0, sigma)
        for i in range(1, n):
            e[i] = rho * e[i - 1] + w[i]
        q = a + s[:, None] * (b - a) + e[:, None] * nrm
        c = q.mean(0)
        _, _, Vt = np.linalg.svd(q - c)
        nv = Vt[1]
        fits.append(_LineFit(c, nv, (q - c) @ np.array([-nv[1], nv[0]]), (q - c) @ nv))
    return fits


@pytest.mark.parametrize("rho, tol", [(0.0, 0.15), (0.8, 0.3)])
def test_center_sigma_matches_monte_carlo(rho, tol):
    """Propagated σ of the centre (mean over trials) within ``tol`` (relative) of the Monte
    Carlo spread of the centre: 15 % for independent noise (measured +4 %), 30 % for strongly
    correlated noise (ρ = 0.8, measured −23 %: the σ there is 3× the independent-noise one)."""
    rng = np.random.default_rng(3)
    centres, sig = [], []
    for _ in range(500):
        f = _fits(rng, 2e-4, rho)
        centres.append(_center_of_lines(np.array([x.line for x in f])))
        sig.append(np.sqrt(np.trace(center_covariance(f)) / 2))
    centres = np.array(centres)
    mc = np.sqrt(np.trace(np.cov(centres.T)) / 2)
    assert abs(np.mean(sig) / mc - 1) <= tol, (np.mean(sig), mc)


def test_correlated_noise_raises_sigma():
    """With the same noise level, correlated edge noise (a wiggle) gives a larger σ than
    independent noise: neighbouring edge points do not average out."""
    rng = np.random.default_rng(4)
    s_iid = np.mean([np.trace(center_covariance(_fits(rng, 2e-4, 0.0))) for _ in range(100)])
    s_cor = np.mean([np.trace(center_covariance(_fits(rng, 2e-4, 0.8))) for _ in range(100)])
    assert s_cor > 3 * s_iid
