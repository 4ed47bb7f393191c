"""Variance components of the dot observations (pipeline.photogrammetry.variance_model.variance_components):
the model a·σ_i² + τ² recovers a and τ from residuals, and a → 0 when the a-priori σ carry
no information."""

from __future__ import annotations

import numpy as np

from pipeline.photogrammetry.variance_model import variance_components


def _residuals(rng: np.random.Generator, sigma: np.ndarray, a: float, tau: float) -> np.ndarray:
    v = a * sigma ** 2 + tau ** 2
    return rng.normal(size=(len(sigma), 2)) * np.sqrt(v)[:, None]


def test_recovers_a_and_tau():
    """4000 points, σ_i spread 0.005–0.03 px: a = 1.5 and τ = 0.01 px recovered within 15 %."""
    rng = np.random.default_rng(1)
    sigma = rng.uniform(0.005, 0.03, 4000)
    a, tau = variance_components(_residuals(rng, sigma, 1.5, 0.01), sigma, 0)
    assert abs(a / 1.5 - 1) < 0.15 and abs(tau / 0.01 - 1) < 0.15, (a, tau)


def test_uninformative_sigma_gives_uniform_weights():
    """Residuals of one common σ (0.02 px) whatever the a-priori σ_i: a·σ_i² is negligible
    against τ² (the weights become uniform) and τ ≈ 0.02 px."""
    rng = np.random.default_rng(2)
    sigma = rng.uniform(0.01, 0.02, 3000)
    a, tau = variance_components(_residuals(rng, sigma, 0.0, 0.02), sigma, 40)
    assert a * 0.02 ** 2 < 0.05 * tau ** 2, (a, tau)
    assert abs(tau / 0.02 - 1) < 0.05, tau


def test_redundancy_correction():
    """Residuals shrunk by the redundancy (2N − P)/2N are scaled back: τ from 200 points and
    P = 100 parameters is the noise σ, not √(300/400) of it."""
    rng = np.random.default_rng(3)
    sigma = np.full(200, 0.01)
    r = _residuals(rng, sigma, 0.0, 0.02) * np.sqrt((400 - 100) / 400)
    a, tau = variance_components(r, sigma, 100)
    v = a * 0.01 ** 2 + tau ** 2
    assert abs(np.sqrt(v) / 0.02 - 1) < 0.1, (a, tau)
