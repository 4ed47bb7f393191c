"""The DEM's σ model (pipeline.photogrammetry.dem.sigma) on cases with a known answer."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.photogrammetry.dem import disparity_precision
from pipeline.photogrammetry.dem.grid import DemGrid
from pipeline.photogrammetry.dem.rectify import Rectification
from pipeline.photogrammetry.dem.sigma import (
    disparity_sigma_map,
    height_per_disparity,
    plane_residual_std,
    slope_standard_error,
    surface_gradient,
)
from pipeline.photogrammetry.geometry import Transform


def _looking_down() -> tuple[Rectification, Transform]:
    """A rectified camera 1000 mm above the OSKM plane Z = 0, looking straight down
    (f = 100 px, B = 100 mm)."""
    empty = (np.zeros((0, 0), np.float32),) * 2
    rect = Rectification((200, 200), 100.0, 99.5, 99.5, 100.0, np.eye(3), np.eye(3), empty, empty)
    return rect, Transform(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1000.0]), "oskm", "rect")


def test_disparity_sigma_recovers_white_noise_on_a_slanted_plane():
    """A slanted disparity plane plus white noise of 0.2 px: σ_d ≈ 0.2 px (median within 10 %);
    the plane alone gives ≈ 0; unknown pixels far from data are NaN."""
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:300, 0:300].astype(np.float32)
    plane = 80.0 + 0.05 * xx - 0.02 * yy
    noisy = plane + rng.normal(0, 0.2, plane.shape).astype(np.float32)
    noisy[:, 200:] = np.nan
    s = disparity_sigma_map(noisy, 4.0)
    assert abs(float(np.median(s[20:-20, 20:180])) - 0.2) <= 0.02
    assert np.all(np.isnan(s[:, 240:]))
    assert float(np.median(disparity_sigma_map(plane, 4.0)[20:-20, 20:-20])) < 1e-3


def test_height_per_disparity_flat_and_tilted():
    """Straight down on flat ground: ρ z / (f B) = 1000² / (f B) at the nadir. On a plane
    tilted towards the camera the height moves more per px (n·r̂ / n_z = r̂_z − ∇z·r̂_xy)."""
    rect, o2r = _looking_down()
    g = DemGrid(-10.0, -10.0, 10.0, 3, 3)
    z = np.zeros(g.shape)
    zero = np.zeros(g.shape)
    s = height_per_disparity(g, z, zero, zero, rect, o2r)
    assert np.isclose(s[1, 1], 1000.0 ** 2 / rect.fb, rtol=1e-9)
    # off nadir at (x, 0): r̂ = (x, 0, −1000)/ρ, depth 1000 → ρ·1000/fB · 1000/ρ: the same
    assert np.allclose(s, 1000.0 ** 2 / rect.fb, rtol=1e-9)
    gx = np.full(g.shape, 0.5)
    st = height_per_disparity(g, z, gx, zero, rect, o2r)
    X = g.centers()[0]
    rho = np.hypot(X, 1000.0)
    expected = rho * 1000.0 / rect.fb * np.abs(-1000.0 / rho - 0.5 * X / rho)
    assert np.allclose(st, expected, rtol=1e-9)


def test_slope_uncertainty_keeps_a_grazing_ray_sensitive():
    """A slope that makes the ray graze the surface gives no height change per px (T = 0); with the
    slope's standard error the tilt is its RMS, √(T² + se_x² r̂_x²), and on a flat cell it only adds
    in quadrature."""
    rect, o2r = _looking_down()
    g = DemGrid(-10.0, -10.0, 10.0, 3, 3)
    z, zero = np.zeros(g.shape), np.zeros(g.shape)
    gx = np.full(g.shape, -100.0)              # at X = 10: r̂_z − gx r̂_x = (−1000 + 100·10)/ρ = 0
    rho = np.hypot(10.0, 1000.0)
    assert height_per_disparity(g, z, gx, zero, rect, o2r)[1, 2] < 1e-9
    se = (np.full(g.shape, 0.5), zero)
    s = height_per_disparity(g, z, gx, zero, rect, o2r, se)
    assert np.isclose(s[1, 2], rho * 1000.0 / rect.fb * 0.5 * 10.0 / rho, rtol=1e-9)
    flat = height_per_disparity(g, z, zero, zero, rect, o2r, se)
    assert np.isclose(flat[1, 2], rho * 1000.0 / rect.fb * np.hypot(1000.0 / rho, 0.5 * 10.0 / rho), rtol=1e-9)


def test_slope_standard_error_of_noisy_heights():
    """A plane has no slope error (< 1e-6 inside: rounding); white height noise of 1 mm on 5 mm cells gives the
    spread of the central differences over 3, 0.047, about 1.2 times the true scatter of the smoothed
    gradient (0.0385 = 1 / (√27 · 5))."""
    rng = np.random.default_rng(7)
    g = DemGrid(0.0, 0.0, 5.0, 120, 120)
    X, Y = g.centers()
    plane = 0.3 * X - 0.1 * Y
    se_x, se_y = slope_standard_error(plane, g.cell_mm)
    assert float(np.max(se_x[3:-3, 3:-3])) < 1e-6 and float(np.max(se_y[3:-3, 3:-3])) < 1e-6
    noisy = plane + rng.normal(0, 1.0, plane.shape)
    se_x, _ = slope_standard_error(noisy, g.cell_mm)
    gx, _ = surface_gradient(noisy, g.cell_mm)
    assert float(np.median(se_x[3:-3, 3:-3])) == pytest.approx(np.sqrt(2) / 10 / 3, rel=0.1)
    assert float(np.std(gx[3:-3, 3:-3])) == pytest.approx(1 / (np.sqrt(27) * 5), rel=0.1)


def test_disparity_precision_takes_the_larger_and_keeps_unknowns():
    """The σ used is the measured scatter or the texture's bound, whichever is larger; an unknown
    scatter stays unknown and a bound that is not finite (no signal) is ignored."""
    measured = np.array([[0.2, 0.2, np.nan, 0.3]], np.float32)
    bound = np.array([[0.1, 0.5, 0.5, np.inf]], np.float32)
    out = disparity_precision(measured, bound)
    assert np.allclose(out[0, [0, 1, 3]], [0.2, 0.5, 0.3]) and np.isnan(out[0, 2])
    assert disparity_precision(measured, None) is measured


def test_surface_gradient_of_a_plane():
    """The smoothed central differences return a plane's slopes, also next to a hole."""
    g = DemGrid(0.0, 0.0, 5.0, 20, 30)
    X, Y = g.centers()
    z = 0.3 * X - 0.1 * Y
    z[8:11, 12:15] = np.nan
    gx, gy = surface_gradient(z, g.cell_mm)
    inner = np.isfinite(z)
    inner[:2] = inner[-2:] = False
    inner[:, :2] = inner[:, -2:] = False
    inner[6:13, 10:17] = False
    assert np.allclose(gx[inner], 0.3) and np.allclose(gy[inner], -0.1)


def test_plane_residual_std_ignores_the_slope():
    """A steep plane has no relief (0 to rounding: < 1e-4 mm); a plane plus white noise σ = 1 mm
    gives ≈ 1 mm."""
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:60, 0:60].astype(float)
    plane = 3.0 * xx + 2.0 * yy
    mask = np.ones(plane.shape, bool)
    assert float(np.max(plane_residual_std(plane, mask, 5)[2:-2, 2:-2])) < 1e-4
    noisy = plane + rng.normal(0, 1.0, plane.shape)
    assert abs(float(np.median(plane_residual_std(noisy, mask, 5)[2:-2, 2:-2])) - 1.0) <= 0.1


def test_plane_residual_std_on_cells_along_one_line():
    """Known cells along one column only (a one-cell-wide strip of the DEM): no plane through
    them, so the plain standard deviation of the window, not a singular solve (it raised
    ``LinAlgError`` and ended build_dem in a traceback)."""
    z = np.full((40, 40), np.nan)
    z[:, 20] = np.arange(40.0) * 0.1
    mask = np.isfinite(z)
    out = plane_residual_std(z, mask, 7)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out[15:18, 20], np.std(z[12:19, 20], ddof=1), rtol=0.3)
