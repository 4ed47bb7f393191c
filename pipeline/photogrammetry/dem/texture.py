"""Image noise and matching texture: which disparities the images can carry, and how precisely.

A disparity is measured only where the rectified left image around a pixel carries a signal along
the epipolar lines (the rectified X) that stands out from the image noise. On a plain surface (the
LAZMA box's grey top, smooth regolith under a high sun, a dim low-contrast 16-bit frame) the window
holds noise only: the semi-global matcher then fills the disparity from its neighbours by its
smoothness penalties, and the disparity map's own scatter, on which the DEM's σ is measured, is
small there because the fill is smooth. This module measures, per rectified pixel, from the images
and their noise alone (no constant tuned to a renderer):

* the noise: a Poisson–Gaussian model ``σ_n²(I) = a + b I`` (read noise and shot noise of a linear
  sensor, [0, 1] units) fitted on the raw image (:func:`estimate_noise`), where the noise is white;
* the signal: the Gaussian-weighted variance of the epipolar gradient over a window, less what the
  noise puts into it (the noise's share depends on where each rectified pixel falls between the raw
  pixels: :func:`interpolated_noise_factors`), and its significance ``z`` in standard deviations of
  that share (:func:`signal_significance`);
* the precision that the sub-pixel refinement's window allows
  (:func:`pipeline.photogrammetry.dem.dense.refine_subpixel`, whose estimate is the disparity the DEM
  uses): the Cramér–Rao bound of its windowed least squares (:func:`disparity_bound`), a floor
  under the σ measured on the disparity map.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from pipeline.common.errors import StageFailure

if TYPE_CHECKING:
    from pipeline.photogrammetry.dem.rectify import Rectification

IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32) / 6.0
"""Immerkær's noise operator (the second difference along both axes, normalised so that white noise
of variance σ² gives a response of variance σ²): it passes almost nothing of a smooth image."""
SAMPLES = 2 ** 18
"""Pixels :func:`estimate_noise` fits on (every pixel of images up to 512², every other of every
other row at 1024²: 0.09 instead of 0.5 s per image, the same σ within 1.2 % on bench_small, dim16,
lowtex10_small and lowtex10_flat16)."""
CHI2_1_MEDIAN = 0.45493642311957283
"""Median of a χ² variable with one degree of freedom: ``median(h²) = 0.4549 σ²`` for Gaussian h."""


@dataclass(frozen=True)
class NoiseModel:
    """Image noise as a function of intensity: ``σ_n²(I) = a + b I``.

    Attributes
    ----------
    a : float
        Variance at zero intensity (read noise and quantisation), [0, 1]² units.
    b : float
        Variance per unit intensity (shot noise: 1 / full well in [0, 1] units).
    """

    a: float
    b: float

    def variance(self, intensity: np.ndarray | float) -> np.ndarray:
        """(…) noise variance at ``intensity`` ([0, 1]), same shape, float32."""
        return (self.a + self.b * np.clip(np.asarray(intensity, np.float32), 0, 1)).astype(np.float32)


def estimate_noise(img: np.ndarray, n_bins: int = 16) -> NoiseModel:
    """Fit the Poisson–Gaussian noise model of a raw image.

    The response ``h`` of :data:`IMMERKAER` is the noise (the operator removes the image's smooth
    content); in ``n_bins`` equal-count classes of the local (3×3) mean intensity its variance is
    ``median(h²) / 0.4549`` (the median, so that the few textured pixels of a class do not inflate
    it), and ``a + b I`` is fitted to these by least squares with ``a, b ≥ 0``, over a regular
    subsample of about :data:`SAMPLES` pixels. Pixels whose 3×3 neighbourhood touches 0 or full
    scale (clipped, where the noise is cut) take no part.
    On a strongly textured image the fine texture leaks into ``h`` and the noise comes out too
    large; there the texture stands far above it anyway.

    Parameters
    ----------
    img : (H, W) float array
        Raw (not resampled: resampling correlates the noise) image, [0, 1].
    n_bins : int
        Intensity classes.

    Returns
    -------
    NoiseModel
    """
    I = np.asarray(img, np.float32)
    step = max(1, int(np.sqrt(I.size / SAMPLES)))
    mu, h, ok = _sampled_3x3(I, step)
    m, v = mu[ok], h[ok] ** 2
    if m.size < 100 * n_bins:
        raise ValueError(f"too few unclipped pixels ({int(ok.sum())} of {ok.size} sampled) to estimate the "
                         "image noise")
    order = np.argsort(m, kind="stable")
    parts = np.array_split(order, n_bins)
    xm = np.array([float(np.median(m[p])) for p in parts])
    yv = np.array([float(np.median(v[p])) / CHI2_1_MEDIAN for p in parts])
    return _fit_nonnegative_line(xm, yv)


def _sampled_3x3(I: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At the pixels of every ``step``-th row and column (from 0) inside the one-pixel border:
    the 3×3 mean, the :data:`IMMERKAER` response and whether the 3×3 neighbourhood is unclipped
    (every value above 0 and below 1); each (h, w) float32 / bool, the samples in row-major
    order. The filters at the samples only (at 2048² a sixteenth of the pixels), from nine
    strided views of the image."""
    H, W = I.shape
    r0 = 1 if step == 1 else step    # the multiples of step but the border rows 0 and H − 1
    r1, c1 = H - 1, W - 1
    c0 = r0

    def view(dy: int, dx: int) -> np.ndarray:
        return I[r0 + dy:r1 + dy:step, c0 + dx:c1 + dx:step]

    total = np.zeros(view(0, 0).shape, np.float32)
    h = np.zeros_like(total)
    lo = np.full(total.shape, np.inf, np.float32)
    hi = np.full(total.shape, -np.inf, np.float32)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            v = view(dy, dx)
            total += v
            h += IMMERKAER[dy + 1, dx + 1] * v
            np.minimum(lo, v, out=lo)
            np.maximum(hi, v, out=hi)
    return total * np.float32(1 / 9), h, (lo > 0) & (hi < 1)


def _fit_nonnegative_line(x: np.ndarray, y: np.ndarray) -> NoiseModel:
    """Least-squares ``y ≈ a + b x`` with ``a, b ≥ 0`` (x ≥ 0)."""
    A = np.stack([np.ones_like(x), x], 1)
    a, b = np.linalg.lstsq(A, y, rcond=None)[0]
    if a >= 0 and b >= 0:
        return NoiseModel(float(a), float(b))
    only_b = float(np.dot(x, y) / max(np.dot(x, x), 1e-30))
    only_a = float(np.mean(y))
    err_b = float(np.sum((y - only_b * x) ** 2))
    err_a = float(np.sum((y - only_a) ** 2))
    return NoiseModel(0.0, max(only_b, 0.0)) if err_b < err_a else NoiseModel(max(only_a, 0.0), 0.0)


# the 1-D autocorrelations (lags −2…2) of the two factors of the Sobel X kernel / 8
_ACF_DERIVATIVE = np.array([-0.25, 0.0, 0.5, 0.0, -0.25])   # [-1, 0, 1] / 2
_ACF_SMOOTHING = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16   # [1, 2, 1] / 4


def _acf_after_bilinear(acf: np.ndarray) -> tuple[tuple[float, float], tuple[float, float, float]]:
    """The autocorrelation (lags −3…3) of a 1-D kernel with autocorrelation ``acf`` (lags −2…2)
    applied after a linear interpolation at fractional offset ``f``: the interpolation's own
    autocorrelation is ``s [1, 0, 1] + c [0, 1, 0]`` with ``s = f(1−f)``, ``c = (1−f)² + f²``, so the
    result is ``s P + c Q`` (``P``, ``Q`` the convolutions of ``acf`` with those). Returns its value
    at lag 0 as ``(P₀, Q₀)`` and its sum of squares over the lags as the coefficients of
    ``s², 2 s c, c²``."""
    P = np.convolve(acf, [1.0, 0.0, 1.0])
    Q = np.convolve(acf, [0.0, 1.0, 0.0])
    return (float(P[3]), float(Q[3])), (float(P @ P), float(P @ Q), float(Q @ Q))


def interpolated_noise_factors(map_x: np.ndarray, map_y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How white noise of the raw image (variance σ²) enters the epipolar gradient of the
    rectified one (bilinear resampling, then the Sobel X kernel / 8).

    The combined kernel depends on the fractional position of each rectified pixel's source
    (the map): at whole pixels the gradient's noise variance is ``0.1875 σ²``, halfway between
    four pixels ``0.078 σ²``. Returns ``k0`` (the gradient's variance per σ²) and ``k2`` (the sum
    of its squared autocorrelation over all lags per σ⁴: the variance of a windowed mean of the
    squared gradient is ``2 σ⁴ k2 Σw²`` for a smooth window ``w``). Separable: along x the
    derivative's autocorrelation after the interpolation, along y the smoothing's
    (:func:`_acf_after_bilinear`, closed forms in the interpolation's ``s = f(1 − f)``).

    Parameters
    ----------
    map_x, map_y : (H, W) float32
        ``cv2.remap`` maps: rectified pixel → raw pixel.

    Returns
    -------
    k0, k2 : (H, W) float32
    """
    parts = []
    for m, acf in ((map_x, _ACF_DERIVATIVE), (map_y, _ACF_SMOOTHING)):
        f = np.asarray(m, np.float32)
        f = f - np.floor(f)
        side = f * (1 - f)                        # s; c = (1 − f)² + f² = 1 − 2 s
        centre = 1 - 2 * side
        (p0, q0), (pp, pq, qq) = _acf_after_bilinear(acf)
        lag0 = np.float32(p0) * side + np.float32(q0) * centre
        sq = (np.float32(pp) * side + np.float32(2 * pq) * centre) * side + np.float32(qq) * centre * centre
        parts.append((lag0, sq))
    (ax0, ax2), (ay0, ay2) = parts
    return (ax0 * ay0).astype(np.float32), (ax2 * ay2).astype(np.float32)


@dataclass(frozen=True)
class EpipolarTexture:
    """The rectified left image's epipolar gradient and what the noise puts into it.

    Attributes
    ----------
    g : (H, W) float32
        Gradient along the rectified X (Sobel / 8), [0, 1] per px.
    var_left, var_right : (H, W) float32
        Noise variance of the left and the right raw image at each left pixel's intensity
        ([0, 1]² units; the functions average it over their windows).
    k0, k2 : (H, W) float32
        :func:`interpolated_noise_factors` of the left image's rectification.
    """

    g: np.ndarray
    var_left: np.ndarray
    var_right: np.ndarray
    k0: np.ndarray
    k2: np.ndarray


def epipolar_texture(left: np.ndarray, maps_left: tuple[np.ndarray, np.ndarray], noise_left: NoiseModel,
                     noise_right: NoiseModel) -> EpipolarTexture:
    """The pieces of :func:`signal_significance` and :func:`disparity_bound` for one rectified pair
    (the noise variance at each pixel's own intensity: the model is linear, so its window mean is
    the model at the window's mean intensity).

    Parameters
    ----------
    left : (H, W) float32
        Rectified left image, [0, 1].
    maps_left : (map_x, map_y)
        Its rectification maps (rectified pixel → raw pixel).
    noise_left, noise_right : NoiseModel
        The raw images' noise (:func:`estimate_noise`).
    """
    L = np.asarray(left, np.float32)
    g = cv2.Sobel(L, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT) * np.float32(1 / 8)
    k0, k2 = interpolated_noise_factors(*maps_left)
    return EpipolarTexture(g, noise_left.variance(L), noise_right.variance(L), k0, k2)


def _blur(a: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(np.asarray(a, np.float32), (0, 0), sigma, borderType=cv2.BORDER_REFLECT)


def signal_significance(tex: EpipolarTexture, window_px: float) -> np.ndarray:
    """(H, W) float32 ``z``: how far each pixel's window carries an epipolar signal above the noise.

    With ``w`` the normalised Gaussian window (σ ``window_px``) and ``Ḡ = Σ w G``, the signal
    is the window's centred gradient energy less the noise's expected share,
    ``S₁ = Σ w (G − Ḡ)² − Σ w k0 σ_L²`` (centred, as the refinement removes the window means: a
    brightness ramp carries no disparity), and ``z = S₁ / √(2 Σw² Σ w k2 σ_L⁴)`` divides it by the
    share's own standard deviation over the window (:func:`interpolated_noise_factors`). On pure
    noise ``z`` has mean 0 and standard deviation 0.92, and 0.8 % of the pixels reach 3 (measured
    on a 400² image of white noise resampled with a 2° turn; ``tests/pipeline/test_texture.py``
    checks a smaller one).
    """
    s = float(window_px)
    sw2 = 1.0 / (4.0 * np.pi * s * s)
    gm = _blur(tex.g, s)
    s1 = _blur(tex.g * tex.g, s) - gm * gm - _blur(tex.k0 * tex.var_left, s)
    spread = np.sqrt(np.maximum(2.0 * sw2 * _blur(tex.k2 * tex.var_left ** 2, s / np.sqrt(2.0)), 1e-30))
    return (s1 / spread).astype(np.float32)


def disparity_bound(tex: EpipolarTexture, valid: np.ndarray, window_px: float) -> np.ndarray:
    """(H, W) float32: the disparity's 1σ (px) that each pixel's window allows against the noise.

    The refinement (:func:`pipeline.photogrammetry.dem.dense.refine_subpixel`) moves a disparity by
    ``δd = Σ w Gc e / Σ w Gc²`` over the window's ``valid`` pixels (``Gc`` the gradient less its window
    mean, ``e`` the left–right intensity difference, which carries the noise of both images); its
    variance, the Cramér–Rao bound of the windowed least squares for Gaussian noise, is
    ``(σ_L² + σ_R²) S₂ / S₁²`` with ``S₁ = Σ w Gc²`` and ``S₂ = Σ w² Gc²``, each less the noise's
    share of it. Window sums over the resampled noise keep the raw variance, so the raw models
    serve for ``σ_L², σ_R²``. ``inf`` where ``S₁ ≤ 0`` (no signal among the valid pixels), NaN
    where the window holds no valid pixel.

    Parameters
    ----------
    tex : EpipolarTexture
    valid : (H, W) bool
        Pixels with a disparity (only they take part in the refinement's window sums).
    window_px : float
        The refinement's Gaussian window σ, px.
    """
    s = float(window_px)
    s2 = s / np.sqrt(2.0)          # w² ∝ a Gaussian of σ s/√2
    sw2 = 1.0 / (4.0 * np.pi * s * s)
    v = valid.astype(np.float32)
    g, gv = tex.g, tex.g * v
    w1 = _blur(v, s)
    gm = _blur(gv, s) / np.maximum(w1, 1e-6)
    s1 = _blur(g * gv, s) - gm * gm * w1 - _blur(tex.k0 * tex.var_left * v, s)
    q2 = sw2 * (_blur(g * gv, s2) - 2 * gm * _blur(gv, s2) + gm * gm * _blur(v, s2))
    s2_sig = np.maximum(q2 - sw2 * _blur(tex.k0 * tex.var_left * v, s2), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(s1 > 0, np.sqrt((tex.var_left + tex.var_right) * s2_sig) / s1, np.inf)
    return np.where(w1 > 1e-3, out, np.nan).astype(np.float32)


def survey_noise(left_img: np.ndarray, right_img: np.ndarray) -> tuple[NoiseModel, NoiseModel]:
    """The raw survey images' noise models (:func:`estimate_noise`), left and right.

    Raises
    ------
    StageFailure
        An image with too few unclipped pixels to estimate its noise from.
    """
    models = []
    for rel, img in (("survey/left.png", left_img), ("survey/right.png", right_img)):
        try:
            models.append(estimate_noise(img))
        except ValueError as exc:
            raise StageFailure(rel, str(exc)) from None
    return models[0], models[1]


def survey_texture(left_img: np.ndarray, right_img: np.ndarray, L: np.ndarray, rect: Rectification,
                   noise: tuple[NoiseModel, NoiseModel] | None = None
                   ) -> tuple[EpipolarTexture, dict[str, float]]:
    """The rectified left image's epipolar texture against the noise of the raw survey images
    (:func:`pipeline.photogrammetry.dem.texture.estimate_noise`,
    :func:`~pipeline.photogrammetry.dem.texture.epipolar_texture`); ``noise``: the images' noise models
    when already estimated (:func:`survey_noise`).

    Returns
    -------
    EpipolarTexture
    stats : dict
        The noise models (``noise_a_left``, ``noise_b_left``, … : ``σ² = a + b I``, [0, 1] units) and the
        noise σ at half scale (``noise_sigma_dn8_at_half``, in 8-bit DN, left camera).

    Raises
    ------
    StageFailure
        An image with too few unclipped pixels to estimate its noise from.
    """
    nl, nr = noise if noise is not None else survey_noise(left_img, right_img)
    tex = epipolar_texture(L, rect.maps_left, nl, nr)
    half = float(np.sqrt(nl.variance(np.array(0.5))) * 255)
    return tex, {"noise_a_left": nl.a, "noise_b_left": nl.b, "noise_a_right": nr.a, "noise_b_right": nr.b,
                 "noise_sigma_dn8_at_half": half}


def texture_bound(left_img: np.ndarray, right_img: np.ndarray, L: np.ndarray, rect: Rectification,
                  valid: np.ndarray, window_px: float,
                  texture: tuple[EpipolarTexture, dict[str, float]] | None = None,
                  noise: tuple[NoiseModel, NoiseModel] | None = None
                  ) -> tuple[np.ndarray, dict[str, float]]:
    """(H, W) the disparity's σ bound from the texture (:func:`disparity_bound` over the
    ``valid`` pixels of the rectified left image ``L``, window ``window_px``) and the noise
    models' figures (:func:`survey_texture`, computed unless ``texture`` gives them; the noise models
    from ``noise`` when given)."""
    tex, stats = texture if texture is not None else survey_texture(left_img, right_img, L, rect, noise)
    return disparity_bound(tex, valid, window_px), stats


__all__ = ["CHI2_1_MEDIAN", "IMMERKAER", "SAMPLES", "EpipolarTexture", "NoiseModel", "disparity_bound",
           "epipolar_texture", "estimate_noise", "interpolated_noise_factors", "signal_significance", "survey_noise",
           "survey_texture",
           "texture_bound"]
