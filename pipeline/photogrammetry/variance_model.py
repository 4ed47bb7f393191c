"""The dots' variance model: the a-priori σ of each dot coordinate scaled and widened by what
the adjustment's residuals show (``v = a·σ² + τ²``), estimated on the inlier residuals
(:func:`pipeline.photogrammetry.adjustment.adjust` uses it between its passes)."""

from __future__ import annotations

import numpy as np
import scipy.optimize


def additive_variance(r_px: np.ndarray, sigma: np.ndarray, n_params: int) -> float:
    """τ ≥ 0 (px) with ``Σ |r_i|² / (σ_i² + τ²) = 2N − P`` (0 when the σ already explain
    the residuals). r_px: (N, 2) residuals, sigma: (N,) a-priori σ per coordinate."""
    q = np.sum(r_px ** 2, axis=1)
    dof = max(2 * len(q) - n_params, 1)
    f = lambda t: float(np.sum(q / (sigma ** 2 + t * t))) - dof
    if f(0.0) <= 0:
        return 0.0
    hi = float(np.sqrt(np.mean(q) / 2)) + 1e-12
    while f(hi) > 0:
        hi *= 2
    return float(scipy.optimize.brentq(f, 0.0, hi, xtol=1e-9 * hi))


def variance_components(r_px: np.ndarray, sigma: np.ndarray, n_params: int) -> tuple[float, float]:
    """(a, τ) of the variance model ``v_i = a·σ_i² + τ²`` (per coordinate, px²) by maximum
    likelihood on the residuals.

    Each 2-D residual is taken as N(0, v_i I₂) after scaling by ``2N / (2N − P)`` (the mean
    redundancy); the negative log-likelihood ``Σ log v_i + |r_i|² / (2 v_i)`` is minimized
    over ``log a`` and ``log τ²`` (a → 0 when the a-priori σ carry no information about the
    residuals, τ → 0 when they explain them fully).

    Parameters
    ----------
    r_px : (N, 2) residuals, px
    sigma : (N,) a-priori σ per coordinate, px
    n_params : int
    """
    q = np.sum(r_px ** 2, axis=1) * (2 * len(r_px) / max(2 * len(r_px) - n_params, 1))
    s2 = sigma ** 2
    m = float(np.mean(q)) / 2

    def nll(th: np.ndarray) -> tuple[float, np.ndarray]:
        """The negative log-likelihood and its gradient (analytic: L-BFGS-B's differences cost
        three evaluations a step)."""
        ea, et = np.exp(th[0]), np.exp(th[1])
        v = ea * s2 + et
        w = 1.0 / v - q / (2 * v * v)
        return float(np.sum(np.log(v) + q / (2 * v))), np.array([ea * float(w @ s2), et * float(np.sum(w))])

    lo, hi = np.log(m) - 25, np.log(m) + 5
    th0 = np.array([np.log(0.5 * m / float(np.mean(s2))), np.log(0.5 * m)])
    res = scipy.optimize.minimize(nll, th0, method="L-BFGS-B", jac=True,
                                  bounds=[(th0[0] - 25, th0[0] + 5), (lo, hi)])
    a, t2 = float(np.exp(res.x[0])), float(np.exp(res.x[1]))
    return a, float(np.sqrt(t2))
