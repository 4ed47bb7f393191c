"""The LAZMA stage's faster paths give the same numbers as the ones they replaced (issue 22):
the fits' sparse forward-difference Jacobian (``heights._forward_jacobian``) against scipy's own
with ``jac_sparsity``, the top-face-plane view from an image crop against the whole image, the
gain and offset in closed form against ``np.polyfit``, the masks' boxes against ``np.nonzero``, the
half-turn samples against ``map_coordinates``; the blur equalizer on sparse samples finds a known
blur. No render needed."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.ndimage import map_coordinates
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from pipeline.photogrammetry.lazma.direct import _bbox
from pipeline.photogrammetry.lazma.heights import _forward_jacobian
from pipeline.photogrammetry.lazma.search import BLUR_SAMPLES, equalize_blur
from pipeline.photogrammetry.lazma.silhouette import (
    STEP_MM,
    PlaneView,
    _half_turn,
    gain_offset,
    image_crop,
    plane_grid,
    plane_view_on,
    symmetry_score,
)


def _problem(n: int, free: np.ndarray, seed: int = 3):
    """Residuals shaped as the LAZMA fits' (two per point depending on the motion (3) and the
    point's own height when free, then one prior per free height), nonlinear in both."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, 2))
    obs = rng.normal(size=(n, 2))
    idx = np.nonzero(free)[0]
    z0 = rng.normal(size=n)

    def fun(x: np.ndarray) -> np.ndarray:
        z = z0.copy()
        z[idx] = x[3:]
        th, tx, ty = x[:3]
        u = np.cos(th) * a[:, 0] - np.sin(th) * a[:, 1] + tx + 0.3 * z * a[:, 0] + 0.05 * z ** 2
        v = np.sin(th) * a[:, 0] + np.cos(th) * a[:, 1] + ty + 0.2 * np.sin(z)
        r = np.column_stack([u - obs[:, 0], v - obs[:, 1]]).ravel()
        return np.concatenate([r, (x[3:] - 0.1) / 3.0])

    x0 = np.concatenate([[0.1, 0.2, -0.3], z0[idx] + 0.5])
    return fun, x0, idx


def test_forward_jacobian_is_scipys():
    """The same solution and the same Jacobian, bit for bit, as least_squares with jac_sparsity and
    '2-point' (the fits' former call), robust loss included."""
    n = 40
    free = np.zeros(n, bool)
    free[::3] = True
    fun, x0, idx = _problem(n, free)
    k = idx.size
    S = lil_matrix((2 * n + k, 3 + k), dtype=int)
    S[:2 * n, :3] = 1
    for j, i in enumerate(idx):
        S[2 * i, 3 + j] = S[2 * i + 1, 3 + j] = S[2 * n + j, 3 + j] = 1
    for loss in ("linear", "soft_l1"):
        kw = dict(method="trf", loss=loss, f_scale=0.7, x_scale="jac", max_nfev=200)
        ref = least_squares(fun, x0, jac_sparsity=S, **kw)
        new = least_squares(fun, x0, jac=_forward_jacobian(fun, n, idx), **kw)
        assert ref.nfev > 3 and np.array_equal(ref.x, new.x), (loss, ref.x - new.x)
        assert np.array_equal(ref.jac.toarray(), new.jac.toarray()), loss
        # and with the residuals' base from the last evaluation (as _solve gives it)
        new2 = least_squares(fun, x0, jac=_forward_jacobian(fun, n, idx, fun), **kw)
        assert np.array_equal(ref.x, new2.x), loss


def _view_whole(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The view as it was made before: the whole image resampled, its median as the border."""
    a = np.asarray(img, np.float32)
    v = cv2.remap(a, uv[..., 0], uv[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                  borderValue=float(np.median(a)))
    v = cv2.GaussianBlur(v, (0, 0), 1.0)
    return np.hypot(cv2.Sobel(v, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(v, cv2.CV_32F, 0, 1, ksize=3))


def test_plane_view_from_a_crop_is_the_whole_images():
    """A view inside the image from its crop equals the view from the whole image, exactly; a view
    that reaches past the image is made from all of it (the median border), also exactly."""
    rng = np.random.default_rng(5)
    img = cv2.GaussianBlur(rng.random((400, 500)).astype(np.float32), (0, 0), 1.5)

    def uv_of(xy: np.ndarray) -> np.ndarray:       # a slanted plane: 2.3 px per mm, sheared, shifted
        return np.column_stack([217.37 + 2.3 * xy[:, 0] + 0.41 * xy[:, 1], 173.91 - 0.27 * xy[:, 0] + 1.9 * xy[:, 1]])

    away = np.array([0.0, 1.0])
    for centre, half, cropped in ((np.array([3.1, -2.7]), 30.0, True), (np.array([100.0, 40.0]), 40.0, False)):
        grid = plane_grid(uv_of, centre, half, img.shape)
        assert (grid.box is not None) == cropped
        view = plane_view_on(image_crop(img, grid), grid, away)
        assert view.edges.shape[0] == int(round(2 * half / STEP_MM)) + 1
        assert np.array_equal(view.edges, _view_whole(img, grid.uv)), centre


def test_gain_offset_is_polyfits():
    rng = np.random.default_rng(2)
    a = rng.random((300, 301)).astype(np.float32)
    b = (0.8 * a + 0.07 + rng.normal(0, 0.01, a.shape)).astype(np.float32)
    g, o = gain_offset(a, b)
    pg, po = np.polyfit(a.ravel()[::7].astype(float), b.ravel()[::7].astype(float), 1)
    assert abs(g - pg) < 1e-12 and abs(o - po) < 1e-12
    assert gain_offset(np.full((10, 10), 0.5, np.float32), b[:10, :10]) == (1.0, 0.0)


def test_bbox_is_nonzeros():
    m = np.zeros((50, 60), bool)
    m[7:19, 33] = True
    m[12, 4:9] = True
    ys, xs = np.nonzero(m)
    assert _bbox(m) == (xs.min(), ys.min(), xs.max(), ys.max())
    try:
        _bbox(np.zeros((4, 4), bool))
    except ValueError:
        pass
    else:
        raise AssertionError("an empty mask has no box")


def test_half_turn_is_map_coordinates():
    """``silhouette._half_turn`` (four gathers, one pair of bilinear weights) gives the same float32
    values as ``scipy.ndimage.map_coordinates(order=1, cval=0)`` for every sample, inside and at the
    border (where it makes scipy's call), and so the same half-turn scores."""
    rng = np.random.default_rng(5)
    n_samples = 0
    for k in range(60):
        n = int(rng.integers(120, 260))
        e = (rng.random((n, n)) ** 3 * rng.uniform(0.01, 3.0)).astype(np.float32)
        ci2, cj2 = rng.uniform(0.3 * n, 1.7 * n, 2)
        if k % 10 == 0:
            ci2 = float(np.floor(ci2))     # a whole-pixel centre: weights 1 and 0
        ki = rng.integers(0, n, 4000)
        kj = rng.integers(0, n, 4000)
        if k % 2:      # every sample's neighbours inside: the gathers' path
            ok = (np.floor(ci2) - ki >= 0) & (np.floor(ci2) - ki + 1 <= n - 1) & (np.floor(cj2) - kj >= 0) \
                & (np.floor(cj2) - kj + 1 <= n - 1)
            ki, kj = ki[ok], kj[ok]
        got = _half_turn(e, ci2, cj2, ki, kj)
        want = map_coordinates(e, [ci2 - ki, cj2 - kj], order=1, cval=0.0)
        assert got.dtype == want.dtype == np.float32 and np.array_equal(got, want)
        n_samples += ki.size
    assert n_samples > 100_000
    view = PlaneView(e, np.array([-20.0, 35.0]), np.array([0.6, 0.8]))
    axis = view.origin_xy + STEP_MM * 0.5 * np.array(e.shape[::-1], float) + 0.37
    fast = symmetry_score(view, axis, 25.0)
    import pipeline.photogrammetry.lazma.silhouette as sil
    keep, sil._half_turn = sil._half_turn, lambda e, a, b, c, d: map_coordinates(e, [a - c, b - d], order=1, cval=0.0)
    try:
        assert symmetry_score(view, axis, 25.0) == fast
    finally:
        sil._half_turn = keep


def test_equalize_blur_finds_the_blur_on_sparse_samples():
    """``search.equalize_blur`` on ``BLUR_SAMPLES`` of the static pixels: a textured image and the
    same one blurred by a known σ, either way round: the level of the 11 nearest it and the other image
    left alone; two images equally sharp: neither blurred."""
    rng = np.random.default_rng(9)
    base = cv2.GaussianBlur(rng.random((700, 700)).astype(np.float32), (0, 0), 0.7)
    base = base + 0.01 * rng.standard_normal(base.shape).astype(np.float32)
    static = np.zeros(base.shape, bool)
    static[40:660, 40:660] = True
    static[250:450, 250:450] = False      # the GZU's region: not static
    assert int(static.sum()) // BLUR_SAMPLES >= 5     # sampled sparsely
    for s in (0.7, 1.4):
        blurred = cv2.GaussianBlur(base, (0, 0), s)
        r, c, sg = equalize_blur(blurred, base, static)
        assert sg == -s and r is blurred and np.array_equal(c, cv2.GaussianBlur(base, (0, 0), s))
        r, c, sg = equalize_blur(base, blurred, static)
        assert sg == s and c is blurred
    noisy = base + 0.01 * rng.standard_normal(base.shape).astype(np.float32)
    assert equalize_blur(base, noisy, static)[2] == 0.0
