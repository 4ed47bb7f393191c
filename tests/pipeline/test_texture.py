"""Image noise and matching texture (pipeline.photogrammetry.dem.texture) on synthetic images with a known answer."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.photogrammetry.dem import texture_support
from pipeline.photogrammetry.dem.dense import MatchParams, refine_subpixel
from pipeline.photogrammetry.dem.texture import (
    NoiseModel,
    disparity_bound,
    epipolar_texture,
    estimate_noise,
    interpolated_noise_factors,
    signal_significance,
)

H, W = 200, 240


def _maps(shift_x: float, shift_y: float, turn_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps of a turn by ``turn_deg`` and a sub-pixel shift (rectified → raw pixel)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    c, s = np.cos(np.radians(turn_deg)), np.sin(np.radians(turn_deg))
    return ((c * xx - s * yy + shift_x).astype(np.float32), (s * xx + c * yy + shift_y).astype(np.float32))


def _texture(rng: np.random.Generator, shape: tuple[int, int], std: float, blur_px: float = 1.5) -> np.ndarray:
    """A smooth random texture of standard deviation ``std`` about 0.4."""
    t = cv2.GaussianBlur(rng.normal(0, 1, shape).astype(np.float32), (0, 0), blur_px)
    return (0.4 + std * t / t.std()).astype(np.float32)


def _sensor(rng: np.random.Generator, blur_px: float, a: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    """A smooth random scene in [0.05, 0.85] (features of ``blur_px``) and its image with read
    noise of variance ``a`` and shot noise of ``b`` per unit intensity."""
    f = cv2.GaussianBlur(rng.normal(0, 1, (400, 400)).astype(np.float32), (0, 0), blur_px)
    clean = (0.45 + 0.4 * np.tanh(f / f.std())).astype(np.float32)
    noise = rng.normal(0, 1, clean.shape).astype(np.float32) * np.sqrt(a + b * clean).astype(np.float32)
    return clean, clean + noise


def test_estimate_noise_recovers_a_poisson_gaussian_sensor():
    """A smooth scene with read noise (σ 0.002) and shot noise (1 / 2000 per unit): the fitted σ is
    within 3 % of the truth at intensities 0.2 and 0.6."""
    a, b = 0.002 ** 2, 1 / 2000
    _, noisy = _sensor(np.random.default_rng(1), 4.0, a, b)
    nm = estimate_noise(noisy)
    for i in (0.2, 0.6):
        assert np.sqrt(nm.variance(np.float32(i))) == pytest.approx(np.sqrt(a + b * i), rel=0.03)


def test_fine_texture_only_inflates_the_noise_estimate():
    """Texture finer than the operator can suppress (features of 1 px, 20× the noise) leaks into
    it: the estimate comes out larger, never smaller (measured 2.3–3.6×)."""
    a, b = 0.002 ** 2, 1 / 2000
    _, noisy = _sensor(np.random.default_rng(1), 1.0, a, b)
    nm = estimate_noise(noisy)
    for i in (0.2, 0.6):
        assert np.sqrt(nm.variance(np.float32(i))) > 1.5 * np.sqrt(a + b * i)


@pytest.mark.parametrize("fx, fy", [(0.0, 0.0), (0.5, 0.5), (0.3, 0.8)])
def test_interpolated_noise_factors_match_resampled_white_noise(fx, fy):
    """The epipolar gradient (Sobel / 8) of white noise resampled bilinearly at a fractional
    offset has the variance ``k0 σ²`` (0.1875 σ² at whole pixels, 0.078 σ² halfway), within 3 %."""
    rng = np.random.default_rng(2)
    noise = rng.normal(0, 1, (H + 4, W + 4)).astype(np.float32)
    mx, my = _maps(1 + fx, 1 + fy)
    g = cv2.Sobel(cv2.remap(noise, mx, my, cv2.INTER_LINEAR), cv2.CV_32F, 1, 0, ksize=3) / 8
    k0, _ = interpolated_noise_factors(mx, my)
    assert float(np.var(g[5:-5, 5:-5])) == pytest.approx(float(np.median(k0)), rel=0.03)
    if (fx, fy) == (0.0, 0.0):
        assert float(np.median(k0)) == pytest.approx(0.1875, rel=1e-4)


def test_pure_noise_is_not_significant():
    """On a flat grey image with white noise (resampled with a 2° turn, as rectification does) the
    significance has mean ≈ 0 and standard deviation ≈ 1 (0.92 measured), and few pixels reach 3."""
    rng = np.random.default_rng(3)
    raw = (0.4 + rng.normal(0, 0.01, (H + 40, W + 40))).astype(np.float32)
    maps = _maps(20.3, 10.7, 2.0)
    nm = estimate_noise(raw)
    z = signal_significance(epipolar_texture(cv2.remap(raw, *maps, cv2.INTER_LINEAR), maps, nm, nm), 4.0)
    zz = z[20:-20, 20:-20]
    assert abs(float(zz.mean())) < 0.15
    assert 0.8 < float(zz.std()) < 1.1
    assert float(np.mean(zz >= 3.0)) < 0.02


def test_weak_texture_is_significant_and_epipolar_only():
    """A texture of 1.5 times the noise's standard deviation is significant everywhere over the 4 px
    window (the DEM's σ-map scale), but over the refinement's 2 px window only at a speckle of about
    two thirds of the pixels (the test's own sampling noise); stripes along the epipolar lines
    (intensity varying with y only) carry no disparity and are not significant, however strong."""
    rng = np.random.default_rng(4)
    maps = _maps(0.0, 0.0)
    sig_n = 0.01
    tex = _texture(rng, (H, W), 1.5 * sig_n) + rng.normal(0, sig_n, (H, W)).astype(np.float32)
    nm = NoiseModel(sig_n ** 2, 0.0)
    et = epipolar_texture(tex, maps, nm, nm)
    assert float(np.mean(signal_significance(et, 4.0)[10:-10, 10:-10] >= 3.0)) > 0.99
    assert 0.5 < float(np.mean(signal_significance(et, 2.0)[10:-10, 10:-10] >= 3.0)) < 0.8
    stripes = (0.4 + 0.2 * np.sin(np.arange(H, dtype=np.float32) / 3.0))[:, None] * np.ones((1, W), np.float32)
    stripes = stripes + rng.normal(0, sig_n, (H, W)).astype(np.float32)
    zs = signal_significance(epipolar_texture(stripes, maps, nm, nm), 4.0)[10:-10, 10:-10]
    assert float(np.mean(zs >= 3.0)) < 0.02


@pytest.mark.parametrize("contrast", [1.5, 4.0])
def test_disparity_bound_predicts_the_refinement_scatter(contrast):
    """The refinement started at the true disparity of a noisy shifted pair scatters by at least
    the bound and by at most 35 % more (measured: 1.15× at a texture of 1.5 noise σ, 1.25× at 4:
    each pixel's second iteration sees its neighbours' first steps)."""
    rng = np.random.default_rng(5)
    sig_n, d_true = 0.01, 7.3
    base = _texture(rng, (H, W + 40), contrast * sig_n)
    xs = np.arange(W, dtype=np.float32)[None, :]
    ys = np.broadcast_to(np.arange(H, dtype=np.float32)[:, None], (H, W)).astype(np.float32)

    def view(d: float) -> np.ndarray:
        return cv2.remap(base, np.broadcast_to(xs + 20 + d, (H, W)).astype(np.float32), ys, cv2.INTER_CUBIC)

    clean_l, clean_r = view(0.0), view(d_true)
    maps = (np.broadcast_to(xs + 20, (H, W)).astype(np.float32), ys)
    nm = NoiseModel(sig_n ** 2, 0.0)
    errs, bounds = [], []
    for _ in range(20):
        left = clean_l + rng.normal(0, sig_n, (H, W)).astype(np.float32)
        right = clean_r + rng.normal(0, sig_n, (H, W)).astype(np.float32)
        d = refine_subpixel(left, right, np.full((H, W), d_true, np.float32), iterations=2, sigma_px=2.0)
        errs.append((d - d_true)[30:-30, 30:-30])
        bounds.append(disparity_bound(epipolar_texture(left, maps, nm, nm), np.ones((H, W), bool), 2.0)[30:-30, 30:-30])
    scatter = float(np.median(np.stack(errs).std(0)))
    bound = float(np.median(np.stack(bounds)))
    assert bound <= scatter <= 1.35 * bound


def test_disparity_bound_grows_where_the_window_loses_pixels():
    """Only pixels with a disparity take part in the refinement: beside a hole the bound is larger
    than in the open, and it is NaN where the window holds none."""
    rng = np.random.default_rng(6)
    tex = _texture(rng, (H, W), 0.02) + rng.normal(0, 0.01, (H, W)).astype(np.float32)
    nm = NoiseModel(1e-4, 0.0)
    t = epipolar_texture(tex, _maps(0.0, 0.0), nm, nm)
    valid = np.ones((H, W), bool)
    valid[:, 120:] = False
    b_open = disparity_bound(t, np.ones((H, W), bool), 2.0)
    b_hole = disparity_bound(t, valid, 2.0)
    with np.errstate(invalid="ignore"):
        ratio = b_hole[20:-20, 119] / b_open[20:-20, 119]
    assert float(np.median(ratio[np.isfinite(ratio)])) > 1.1       # measured 1.24 (1.0 were the hole ignored)
    assert np.all(np.isnan(b_hole[:, 150:]))


def test_texture_support_refuses_a_plain_patch_beside_texture():
    """The DEM's rule (:func:`pipeline.photogrammetry.dem.texture_support`, default settings): on an
    image whose right half is plain grey with noise, at most 0.1 % of the pixels more than 8 px into
    the plain half keep their disparity (measured 1 of 18,360; the textured edge's reach ends 7 px in),
    and at least 97 % of the textured half (1.5 noise σ) do (98.7 %); ``-inf`` keeps all."""
    rng = np.random.default_rng(8)
    sig_n = 0.01
    img = _texture(rng, (H, W), 1.5 * sig_n)
    img[:, W // 2:] = 0.4
    img = img + rng.normal(0, sig_n, (H, W)).astype(np.float32)
    nm = NoiseModel(sig_n ** 2, 0.0)
    tex = epipolar_texture(img, _maps(0.0, 0.0), nm, nm)
    ok = texture_support(tex, MatchParams(), 3.0)
    assert float(np.mean(ok[10:-10, W // 2 + 8:-10])) <= 0.001
    assert float(np.mean(ok[10:-10, 10:W // 2 - 10])) >= 0.97
    assert np.all(texture_support(tex, MatchParams(), float("-inf")))
