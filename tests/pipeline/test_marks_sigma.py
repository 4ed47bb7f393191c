"""The arm-mark centre σ (pipeline.photogrammetry.marks.center_covariance): propagated from the four border
lines' offset and angle, with the residual autocorrelation along each side; checked by Monte
Carlo on synthetic edge points (independent and correlated noise)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.photogrammetry.marks import DetectorParams
from pipeline.photogrammetry.marks.arm import (
    SideSystematics,
    _center_of_lines,
    _LineFit,
    blur_sigma_px,
    center_covariance,
    edge_width_px,
    lattice_sigma_px,
    lattice_sweep_px,
    neighbour_tail_sigma_px,
)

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


# --------------------------------------------------------------------------- errors of a whole side


def _fits_with_side_errors(rng: np.random.Generator, end: float, offset: float, n: int = 40,
                           noise: float = 1e-7) -> list[_LineFit]:
    """TLS line fits to n edge points per side, each side moved by an error that is linear along
    the fitted stretch with independent N(0, end) values at its two ends, plus a N(0, offset)
    shift of the whole side (normalized units), plus a little independent noise."""
    fits = []
    s = np.linspace(0.15, 0.85, n)
    u = (s - s[0]) / (s[-1] - s[0])
    for k in range(4):
        a, b = CORNERS[k], CORNERS[(k + 1) % 4]
        t = (b - a) / np.linalg.norm(b - a)
        nrm = np.array([-t[1], t[0]])
        ea, eb = rng.normal(0, end, 2)
        e = ea * (1 - u) + eb * u + rng.normal(0, offset) + rng.normal(0, noise, n)
        q = a + s[:, None] * (b - a) + e[:, None] * nrm
        c = q.mean(0)
        _, _, Vt = np.linalg.svd(q - c)
        nv = Vt[1]
        fits.append(_LineFit(c, nv, (q - c) @ np.array([-nv[1], nv[0]]), (q - c) @ nv))
    return fits


@pytest.mark.parametrize("end, offset", [(2e-4, 0.0), (0.0, 2e-4), (1.5e-4, 1e-4)])
def test_side_systematics_match_monte_carlo(end, offset):
    """The centre σ from :class:`SideSystematics` (end errors and a common offset, which the
    residuals do not show) within 10 % of the Monte Carlo spread of the centre (measured within
    3 %), and the residual-only σ far below it."""
    rng = np.random.default_rng(5)
    centres, sig, sig_res = [], [], []
    systematics = [SideSystematics(end, offset)] * 4
    for _ in range(1000):
        f = _fits_with_side_errors(rng, end, offset)
        centres.append(_center_of_lines(np.array([x.line for x in f])))
        sig.append(np.sqrt(np.trace(center_covariance(f, systematics)) / 2))
        sig_res.append(np.sqrt(np.trace(center_covariance(f)) / 2))
    mc = np.sqrt(np.trace(np.cov(np.array(centres).T)) / 2)
    assert abs(np.mean(sig) / mc - 1) <= 0.1, (np.mean(sig), mc)
    assert np.mean(sig_res) < 0.1 * mc


@pytest.mark.parametrize("d, sweep", [((30.0, 0.0), 0.0), ((0.2, -30.0), 0.2), ((21.0, -21.0), 0.0),
                                      ((21.0, 20.6), 0.4), ((30.0, 9.0), 9.0), ((30.0, 20.0), 10.0)])
def test_lattice_sweep(d, sweep):
    """A side's sweep across the nearest row, column or diagonal of the pixel lattice (px)."""
    assert lattice_sweep_px(np.array(d)) == pytest.approx(sweep)


def test_lattice_sigma_tapers():
    """The lattice term is mark_lattice_px for a side along the lattice, half that at half the
    taper sweep, and nothing from there on."""
    p = DetectorParams()
    assert lattice_sigma_px(0.0, p) == pytest.approx(p.mark_lattice_px)
    assert lattice_sigma_px(0.5 * p.mark_lattice_sweep_px, p) == pytest.approx(0.5 * p.mark_lattice_px)
    assert lattice_sigma_px(p.mark_lattice_sweep_px, p) == 0.0
    assert lattice_sigma_px(5.0, p) == 0.0


@pytest.mark.parametrize("blur, half_window", [(0.6, 4.0), (1.0, 4.0), (1.0, 1.5), (1.1, 1.75), (0.7, 2.3)])
def test_blur_of_a_step_from_its_window(blur, half_window):
    """edge_width_px gives the σ of a Gaussian-blurred step within 1 % when the window holds the
    blur and 29 % less in ±1.5 σ (the levels at the window's ends are not yet the step's);
    blur_sigma_px undoes that within 1 %, whatever the levels and a small offset of the edge."""
    from scipy.special import ndtr
    rho = np.arange(-half_window, half_window + 1e-9, 0.25)
    shift = np.array([[0.0], [0.07], [-0.05]])
    vals = 0.05 + 0.8 * ndtr((rho[None] - shift) / blur)
    w = edge_width_px(vals, np.tile(rho, (3, 1)))
    assert np.all(w <= blur * 1.01)
    if half_window >= 4 * blur:
        assert np.all(np.abs(w / blur - 1) <= 0.01), w
    if half_window == 1.5 * blur:
        assert np.all(np.abs(w / blur - 0.71) <= 0.01), w
    assert abs(blur_sigma_px(float(np.median(w)), rho) / blur - 1) <= 0.01


def test_neighbour_tail_grows_with_blur():
    """The neighbour-edge term: negligible for a sharp edge one cell (4.6 px) from its neighbour,
    tens of mpx once the blur is a fifth of the cell, and larger for smaller cells."""
    p = DetectorParams()
    sharp = neighbour_tail_sigma_px(4.6, 2.3, 0.7, p)
    blurred = neighbour_tail_sigma_px(4.6, 2.3, 1.0, p)
    assert sharp < 0.003 < 0.01 < blurred < 0.1
    assert neighbour_tail_sigma_px(3.5, 1.75, 1.0, p) > blurred
    assert neighbour_tail_sigma_px(4.6, 2.3, float("nan"), p) == 0.0
