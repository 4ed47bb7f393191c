"""Sensor effects: Gaussian PSF, vignetting, shot and read noise, quantisation."""
from __future__ import annotations

import cv2
import numpy as np

from .config import EffectsCfg

__all__ = ["expose"]


def vignetting(shape: tuple[int, int], strength: float) -> np.ndarray:
    """(H, W) gain, 1 at the centre falling as ``1 - strength·(r/r_corner)²``."""
    H, W = shape
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    r2 = ((x - (W - 1) / 2) ** 2 + (y - (H - 1) / 2) ** 2) / (((W - 1) / 2) ** 2 + ((H - 1) / 2) ** 2)
    return 1.0 - strength * r2


def expose(radiance: np.ndarray, fx: EffectsCfg, rng: np.random.Generator, bit_depth: int = 8) -> np.ndarray:
    """Turn linear radiance (H, W) (≈1 = white in full sun) into a quantised image.

    PSF (Gaussian, ``psf_sigma_px``) → vignetting → photo-electrons (Poisson,
    full well at radiance 1/exposure) → read noise (Gaussian, e⁻) → DN,
    rounded and clipped. Returns uint8 or uint16 (H, W).
    """
    img = radiance.astype(np.float64)
    if fx.psf_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), fx.psf_sigma_px, borderType=cv2.BORDER_REFLECT)
    img = img * vignetting(img.shape, fx.vignetting) * fx.exposure
    electrons = rng.poisson(np.clip(img, 0, None) * fx.full_well_e).astype(np.float64)
    electrons += rng.normal(0.0, fx.read_noise_e, img.shape)
    dn_max = 255 if bit_depth == 8 else 65535
    dn = np.rint(electrons / fx.full_well_e * dn_max)
    return np.clip(dn, 0, dn_max).astype(np.uint8 if bit_depth == 8 else np.uint16)
