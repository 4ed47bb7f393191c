"""The direct method end to end: the search region from the design pose, blur equalization, the
patch flow of the GZU between the reference and the control image.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike

from pipeline.common.errors import StageFailure
from pipeline.photogrammetry.kinematics import (
    Command,
    apply_radial_error,
    design_pskm_to_oskm,
)
from pipeline.photogrammetry.rig import Registration, Rig

from .direct import PatchFlow, _bbox, change_mask, coarse_shift, ecc_affine, gzu_volume_mask, patch_flow

# --------------------------------------------------------------------------- GZU region
from .region import expected_gzu_px

# --------------------------------------------------------------------------- the direct method, end to end


@dataclass(frozen=True)
class GzuSearch:
    """Where the GZU is sought in the images (from the design pose of the control command).

    Attributes
    ----------
    centre_px : (2,) array
        The GZU top centre in the control image under the design pose.
    px_per_mm : float
        Image scale on the top face there.
    max_shift_px : float
        Largest image motion searched.
    z_top, z_bottom : float
        OSKM heights of the top face and of the bottom (``gzu_center_pskm_mm``) at the control point.
    region : (H, W) bool array
        Pixels whose rays pass through the volume the GZU can occupy (see ``gzu_volume_mask``).
    """

    centre_px: np.ndarray
    px_per_mm: float
    max_shift_px: float
    z_top: float
    z_bottom: float
    region: np.ndarray


def gzu_search(shape: tuple[int, int], control: Command, reg: Registration, rig: Rig, gzu_center_pskm: ArrayLike,
               gzu_top_pskm: ArrayLike, radius_mm: float, max_offset_mm: float) -> GzuSearch:
    """The search for the GZU in the left images.

    Raises
    ------
    StageFailure
        The GZU's volume projects outside the image (out of frame).
    """
    H, W = shape
    T = design_pskm_to_oskm(apply_radial_error(control, reg.r_scale, reg.dr_mm), np.asarray(gzu_center_pskm, float))
    top = T.apply(np.asarray(gzu_top_pskm, float))
    bottom = T.apply(np.asarray(gzu_center_pskm, float))
    centre, radius_px = expected_gzu_px(control, reg, rig, np.asarray(gzu_center_pskm, float),
                                        np.asarray(gzu_top_pskm, float), radius_mm)
    ppm = radius_px / radius_mm
    max_shift = float(math.ceil(1.25 * max_offset_mm * ppm))
    R = radius_mm + max_offset_mm
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = np.concatenate([np.column_stack([top[0] + R * np.cos(ang), top[1] + R * np.sin(ang), np.full(24, z)])
                           for z in (top[2], bottom[2])])
    uv = rig.left.project(reg.osk_to_oskm.inverse().apply(ring), rig.osk_to_left)
    x0, y0 = np.floor(uv.min(0)).astype(int)
    x1, y1 = np.ceil(uv.max(0)).astype(int)
    depth = (rig.osk_to_left @ reg.osk_to_oskm.inverse()).apply(top[None])[0, 2]
    if depth <= 0 or not (0 <= centre[0] < W and 0 <= centre[1] < H) or x1 < 0 or y1 < 0 or x0 >= W or y0 >= H:
        raise StageFailure("lazma", f"GZU out of frame: the control command puts its top centre at "
                                    f"({centre[0]:.0f}, {centre[1]:.0f}) px, outside the {W}x{H} left image"
                                    + (" (behind the camera)" if depth <= 0 else ""))
    box = (max(0, x0), max(0, y0), min(W - 1, x1), min(H - 1, y1))
    region = gzu_volume_mask(shape, rig, reg, top[:2], R, bottom[2], top[2], box)
    return GzuSearch(centre, ppm, max_shift, float(top[2]), float(bottom[2]), region)


def _ring(region: np.ndarray, grow: float) -> np.ndarray:
    """(H, W) bool: the box around ``region`` grown by ``grow`` × its size, minus ``region``
    (background near the GZU; mostly static)."""
    x0, y0, x1, y1 = _bbox(region)
    H, W = region.shape
    gx, gy = int(grow * (x1 - x0)), int(grow * (y1 - y0))
    out = np.zeros_like(region)
    out[max(0, y0 - gy):min(H, y1 + gy + 1), max(0, x0 - gx):min(W, x1 + gx + 1)] = True
    return out & ~region


BLUR_SAMPLES = 20_000
"""Static pixels (every k-th) :func:`equalize_blur`'s medians are taken over (bench_small's ring
holds 123,117, bench's 2048² one 503,410; session 12: 20,000 of them choose the same σ as 250,000
on the 16 sessions of BENCHMARKS.md, as they are and with either image blurred by 0.5–2 px, and
take 0.035–0.038 s of the equalizer's 0.060–0.067 s at 1024², 0.15 of 0.26 s at 2048²)."""


def equalize_blur(ref: np.ndarray, ctl: np.ndarray, static: np.ndarray,
                  sigmas: tuple[float, ...] = (0.4, 0.7, 1.0, 1.4, 2.0),
                  min_gain: float = 0.6) -> tuple[np.ndarray, np.ndarray, float]:
    """Blur the sharper image so that both are equally sharp (the reference may come from
    another day's focus): the Gaussian σ (px) that, applied to one image, best reproduces the
    other on the ``static`` pixels (background that did not change), when it brings their
    difference below ``min_gain`` × the unblurred one. Returns the two images
    and the signed σ (> 0: the reference was blurred, < 0: the control, 0: neither)."""
    if static.sum() < 500:
        return ref, ctl, 0.0
    x0, y0, x1, y1 = _bbox(static)
    sub = (slice(y0, y1 + 1), slice(x0, x1 + 1))
    r, c, m = np.ascontiguousarray(ref[sub], np.float32), np.ascontiguousarray(ctl[sub], np.float32), static[sub]
    step = max(1, int(m.sum()) // BLUR_SAMPLES)
    at = np.flatnonzero(m)[::step]     # the samples: every step-th static pixel, in row order

    def band(img: np.ndarray, low: np.ndarray) -> tuple[np.ndarray, np.floating]:
        """The band-passed image at the samples (the image minus ``low``, its σ-6 low pass there)
        and its robust scale (MAD σ)."""
        v = img.ravel()[at] - low
        return v, 1.4826 * np.median(np.abs(v)) + 1e-9

    def d2(a: tuple[np.ndarray, np.floating], b: tuple[np.ndarray, np.floating]) -> float:
        """Mean squared difference of the band-passed, normalized images on the static pixels
        (insensitive to a change of gain, offset or gamma)."""
        return float(np.median((a[0] / a[1] - b[0] / b[1]) ** 2))   # median: moving parts of the arm do not count

    # the band: σ 0.01 (OpenCV's 1-tap kernel of 1: the image itself) minus σ 6. A blur of σ ≤ 2 px
    # changes the σ-6 low pass by ~5 % of its width (√(36 + σ²)): the unblurred image's low pass
    # stands for the blurred one's (2 σ-6 blurs, not 12; the same σ chosen on the sessions of
    # BENCHMARKS.md, session 12)
    lr, lc = (cv2.GaussianBlur(img, (0, 0), 6.0).ravel()[at] for img in (r, c))
    br, bc = band(r, lr), band(c, lc)     # the unblurred images' bands, compared with every blurred one
    d0 = d2(br, bc)
    best, best_s = d0, 0.0
    for sg in sigmas:
        er = d2(band(cv2.GaussianBlur(r, (0, 0), sg), lr), bc)
        ec = d2(band(cv2.GaussianBlur(c, (0, 0), sg), lc), br)
        if er < best:
            best, best_s = er, sg
        if ec < best:
            best, best_s = ec, -sg
    if best > min_gain * d0:     # noise alone makes a little blur look better: only a clear gain counts
        return ref, ctl, 0.0
    if best_s > 0:
        return cv2.GaussianBlur(np.asarray(ref, np.float32), (0, 0), best_s), ctl, best_s
    if best_s < 0:
        return ref, cv2.GaussianBlur(np.asarray(ctl, np.float32), (0, 0), -best_s), best_s
    return ref, ctl, 0.0


def blur_equalizer(ref: np.ndarray, ctl: np.ndarray,
                   blur_region: np.ndarray) -> Callable[[], tuple[np.ndarray, np.ndarray, float]]:
    """:func:`equalize_blur` of the two images on the background ring around ``blur_region``
    (as :func:`direct_flow` makes it), made at the first call and kept: the direct method in the
    core region and in the larger one compare the blur on the same ring."""
    return functools.cache(lambda: equalize_blur(ref, ctl, _ring(blur_region, 0.4)))


def direct_flow(ref: np.ndarray, ctl: np.ndarray, search: GzuSearch, patch_mm: float = 10.0,
                min_patches: int = 12, saturated_share: float = 0.5,
                blur_region: np.ndarray | None = None,
                equalized: Callable[[], tuple[np.ndarray, np.ndarray, float]] | None = None) -> PatchFlow:
    """The direct method's patch motion: change mask inside the search region, masked NCC
    shift, ECC affine start, patch IC Lucas–Kanade (``patch_flow``).

    ``equalized``: :func:`equalize_blur` of the two images on the ring around ``blur_region``, made
    once for several calls (:func:`blur_equalizer`), in place of making it here.

    Raises
    ------
    StageFailure
        Nothing changed near the GZU (hidden, or it did not move), the GZU region is
        saturated, or fewer than ``min_patches`` patches could be aligned.
    """
    patch = max(9, int(round(patch_mm * search.px_per_mm)) | 1)
    mask, noise = change_mask(ref, ctl, search.region, patch // 2)
    if mask.sum() < 4 * patch * patch:
        # the window's difference is no measure of its static part when the GZU fills the region or the
        # reference was taken at another exposure: measure it on the background around the region
        mask, noise = change_mask(ref, ctl, search.region, patch // 2, background=True)
    if mask.sum() < 4 * patch * patch:
        raise StageFailure("lazma", "GZU not visible enough to align: the control image does not differ from the "
                                    f"reference near where the GZU should be ({search.centre_px[0]:.0f}, "
                                    f"{search.centre_px[1]:.0f}) px (hidden, out of frame, or it did not move)")
    for img, name in ((ref, "reference"), (ctl, "control")):
        sat = float(np.mean((img[mask] >= 0.995) | (img[mask] <= 0.002)))
        if sat > saturated_share:
            raise StageFailure("lazma", f"GZU not visible enough to align: {100 * sat:.0f} % of the GZU region of the "
                                        f"{name} image is saturated")
    # the blur is compared on the background around ``blur_region`` (default: the search
    # region; a smaller core region keeps this fast when the search region is large)
    ref, ctl, blur = (equalize_blur(ref, ctl, _ring(search.region if blur_region is None else blur_region, 0.4))
                      if equalized is None else equalized())
    shift, _ = coarse_shift(ref, ctl, mask, search.max_shift_px)
    A = ecc_affine(ref, ctl, mask, shift, search.max_shift_px)
    method = "direct: masked NCC, ECC affine, patch IC Lucas-Kanade"
    if blur:
        method += f" ({'reference' if blur > 0 else 'control'} blurred by {abs(blur):g} px to match the other)"
    if A is None or np.linalg.norm(A[:, 2] + (A[:, :2] - np.eye(2)) @ search.centre_px - shift) > 0.5 * patch:
        A = np.column_stack([np.eye(2), shift])
        method = method.replace("ECC affine", "ECC did not converge")
    flow = patch_flow(ref, ctl, mask, A, patch, noise, max_dev_px=max(3.0, 0.05 * search.max_shift_px + 0.25 * patch))
    if len(flow.uv_ref) < min_patches:
        raise StageFailure("lazma", f"GZU not visible enough to align: {len(flow.uv_ref)} patches of the GZU could be "
                                    f"aligned (< {min_patches}) of {flow.n_candidates} with structure")
    return PatchFlow(flow.uv_ref, flow.uv_ctl, flow.info, flow.n_candidates, flow.n_static, flow.init, method)
