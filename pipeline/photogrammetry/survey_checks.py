"""Consistency checks of the survey pair and of the DEM against the operator's picks (issue 20).

Two groups, each check a pure function returning :class:`pipeline.artifacts.CheckRec` records
through :mod:`pipeline.photogrammetry.checks`:

* **The survey pair** (before the dense matching, cheaply): sparse SIFT matches on a pair
  downscaled to at most ``max_side`` px, their positions mapped into the rig's rectified frame.
  The rig predicts that a true match lies on the same rectified row (vertical residual within
  the features' σ) and at a positive disparity within the range of depths the DEM may have
  (``DemParams.min_depth_mm`` to ``PairParams.max_depth_mm``). A copy of the left image in the
  right slot, a swapped pair, an image of another session or pure noise contradict this: few
  matches are consistent with the rig, their rows disagree, or the pair is as consistent (a copy)
  or more (a swapped pair) when tried the other way round.
* **The DEM against the picks**: the ``manual`` and ``target`` picks of ``survey/picks.csv``
  triangulated with the rig; a DEM whose height at a pick's X, Y departs from the pick's height
  by more than ``k`` times their combined σ (the pick's, propagated from its pixel σ through the
  triangulation and the DEM's slope, and the DEM's ``dem_sigma``) disagrees with the operator.

Frames: pixels in the OpenCV convention (original, distorted images); the rectified frame of
:mod:`pipeline.photogrammetry.dem.dense`; points in OSK and OSKM, mm.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.artifacts.base import CheckRec
from pipeline.photogrammetry.checks import at_least, at_most, skipped
from pipeline.photogrammetry.dem.grid import DemGrid
from pipeline.photogrammetry.dem.products import sample_dem
from pipeline.photogrammetry.dem.rectify import Rectification, rectify_points
from pipeline.photogrammetry.geometry import Transform, triangulate_pixels
from pipeline.photogrammetry.rig import Rig

__all__ = ["PairParams", "SparseMatches", "PairGeometry", "sparse_matches", "pair_geometry", "survey_pair_checks",
           "TurnFit", "fit_turn", "rig_turn_sigma_deg", "turn_check", "check_survey_pair", "check_picks",
           "PickComparison", "compare_picks", "picks_checks"]

PAIR_FILES = ("survey/left.png", "survey/right.png")


# --------------------------------------------------------------------------- the survey pair


@dataclass(frozen=True)
class PairParams:
    """Settings of the survey-pair checks.

    Attributes
    ----------
    max_side : int
        The pair is downscaled (area average, integer factor) to at most this many px a side (SIFT
        doubles its input first: at 512 px it works on a 1024² pyramid base; 1024 px cost 3 times
        as much CPU on the 2048² bench pair, with the same verdicts: BENCHMARKS.md, session 9). 384 px
        halves its CPU (0.1–0.17 s) and refuses every bad pair of the mislabeled sweep too, but another
        session's pair then by the rows and yaw checks alone (its match fraction and the reversed
        test pass at 384 px), noise without the match fraction (session 13): kept at 512 for the margin.
    n_features : int
        SIFT features per image (the mutual test's distance matrix is ``n_features``²).
    ratio : float
        Lowe's ratio test on the two nearest descriptors; matches are also mutual.
    feature_sigma_px : float
        σ of a SIFT position at the downscaled level, px (a feature's row in each image: the
        vertical residual's σ is ``√2 · feature_sigma_px · scale`` at full resolution).
    rig_sigma_px : float
        σ of the rectified rows from the rig's orientation, px at full resolution.
    k_sigma : float
        A match is on its row when its vertical residual is within ``k_sigma`` σ.
    max_depth_mm : float
        Farthest depth a surface point of the survey may have, mm (with ``DemParams.min_depth_mm``
        the disparity range a match must have).
    min_consistent_fraction : float
        Fewest of the mutual matches consistent with the rig (the pair is refused below).
    min_consistent : int
        Fewest consistent matches.
    max_reversed_ratio : float
        The pair tried the other way round (left image as the right camera's): at most this
        many consistent matches per consistent match of the pair as given.
    yaw_window_px : float
        The turn check (:func:`fit_turn`) fits the matches within this many px of their row
        (a 2° yaw moves a 1024² image's corner rows by about 9 px).
    yaw_k_sigma : float
        The right camera's turn about the rectified vertical is refused beyond this many σ.
    yaw_floor_deg : float
        σ floor of the turn estimate, deg: what the row model leaves unmodelled (the residual
        distortion, the terrain), measured on the good bench pairs (BENCHMARKS.md).
    yaw_rig_sigma_deg : float
        σ of the rig's relative rotation about that axis when ``orientation.json`` carries no
        ``rig_covariance``, deg.
    """

    max_side: int = 512
    n_features: int = 2000
    ratio: float = 0.8
    feature_sigma_px: float = 0.3
    rig_sigma_px: float = 0.3
    k_sigma: float = 4.0
    max_depth_mm: float = 10_000.0
    min_consistent_fraction: float = 0.3
    min_consistent: int = 20
    max_reversed_ratio: float = 0.5
    yaw_window_px: float = 40.0
    yaw_k_sigma: float = 5.0
    yaw_floor_deg: float = 0.02
    yaw_rig_sigma_deg: float = 0.02


@dataclass(frozen=True)
class SparseMatches:
    """Mutual SIFT matches of a pair, at full resolution.

    Attributes
    ----------
    uv_left, uv_right : (N, 2) float arrays
        Matched positions in the original left and right images, px.
    n_left, n_right : int
        Features found in each image.
    scale : int
        The downscaling factor the features were found at.
    """

    uv_left: np.ndarray
    uv_right: np.ndarray
    n_left: int
    n_right: int
    scale: int


def _to_u8(img: np.ndarray) -> np.ndarray:
    """A float image stretched to uint8 between its 0.5 and 99.5 percentiles."""
    a = np.asarray(img, np.float32)
    lo, hi = np.percentile(a, [0.5, 99.5])
    if not hi > lo:
        return np.zeros(a.shape, np.uint8)
    return np.clip((a - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)


def _features(img: np.ndarray, scale: int, n_features: int) -> tuple[np.ndarray, np.ndarray | None]:
    h, w = img.shape
    # cut to whole blocks: INTER_AREA is then the mean of each scale × scale block (when scale does
    # not divide the side it weighs fractional pixels, and the features' positions below are off by
    # up to scale px at the far side; a blank image comes out uneven by rounding, and _to_u8
    # stretches that unevenness into texture)
    hc, wc = h // scale, w // scale
    small = img if scale == 1 else cv2.resize(np.ascontiguousarray(img[:hc * scale, :wc * scale]), (wc, hc),
                                              interpolation=cv2.INTER_AREA)
    sift = cv2.SIFT_create(nfeatures=n_features, contrastThreshold=0.01)  # type: ignore[attr-defined]
    kp, desc = sift.detectAndCompute(_to_u8(small), None)
    uv = np.array([k.pt for k in kp], float).reshape(-1, 2)
    return (uv + 0.5) * scale - 0.5, desc


def sparse_matches(left: np.ndarray, right: np.ndarray, p: PairParams = PairParams()) -> SparseMatches:
    """Mutual, ratio-tested SIFT matches of two images (H, W) (any float or integer scale)."""
    scale = max(1, int(np.ceil(max(left.shape + right.shape) / p.max_side)))
    uv_l, d_l = _features(left, scale, p.n_features)
    uv_r, d_r = _features(right, scale, p.n_features)
    empty = np.zeros((0, 2))
    if d_l is None or d_r is None or len(uv_l) < 2 or len(uv_r) < 2:
        return SparseMatches(empty, empty, len(uv_l), len(uv_r), scale)
    i, j = _mutual_ratio_matches(d_l, d_r, p.ratio)
    if not i.size:
        return SparseMatches(empty, empty, len(uv_l), len(uv_r), scale)
    return SparseMatches(uv_l[i], uv_r[j], len(uv_l), len(uv_r), scale)


def _mutual_ratio_matches(d_l: np.ndarray, d_r: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i, j) of the descriptor pairs (rows of ``d_l`` (N, D), ``d_r`` (M, D), M ≥ 2) whose
    L2 distance passes the ratio test against ``d_l[i]``'s second-nearest and where ``d_l[i]`` is
    also ``d_r[j]``'s nearest: what ``cv2.BFMatcher(NORM_L2)``'s ``knnMatch(k=2)`` and reverse
    ``match`` give, from one matrix of squared distances (a matrix product) instead of two
    brute-force searches (the same pairs on the 2048² bench pair, at half the CPU time)."""
    a, b = np.asarray(d_l, np.float32), np.asarray(d_r, np.float32)
    d2 = a @ b.T                          # one (N, M) float32 matrix, updated in place
    d2 *= -2.0
    d2 += (a * a).sum(1)[:, None]
    d2 += (b * b).sum(1)[None, :]
    np.maximum(d2, 0.0, out=d2)
    rows = np.arange(len(a))
    nearest = np.argmin(d2, axis=1)
    t0 = d2[rows, nearest]
    # d2[i, nearest[i]] is the nearest left descriptor of right one nearest[i] when it is its
    # column's minimum, reached first in row i (what argmin along the columns gives; a column
    # minimum over contiguous rows is a fraction of the time of that strided argmin)
    col_min = d2.min(axis=0)
    ties = (d2 == col_min[None, :]).sum(axis=0)
    back_ok = t0 == col_min[nearest]
    for j in np.unique(nearest[back_ok & (ties[nearest] > 1)]):   # several rows at a column's minimum
        first = int(np.argmin(d2[:, j]))
        back_ok[(nearest == j) & (rows != first)] = False
    d2[rows, nearest] = np.inf
    t1 = d2.min(axis=1)                   # the second-nearest
    ok = (np.sqrt(t0) < ratio * np.sqrt(t1)) & back_ok
    return rows[ok], nearest[ok]


@dataclass(frozen=True)
class PairGeometry:
    """What the rig makes of a set of matches.

    Attributes
    ----------
    dy : (N,) float
        Vertical residual after rectification (left row − right row), px at full resolution.
    disparity : (N,) float
        Rectified disparity (left column − right column), px.
    in_area : (N,) bool
        A disparity in the range the DEM's depths allow (positive: the point in front).
    on_row : (N,) bool
        ``|dy|`` within the tolerance.
    tol_px : float
        That tolerance, px.
    """

    dy: np.ndarray
    disparity: np.ndarray
    in_area: np.ndarray
    on_row: np.ndarray
    tol_px: float

    @property
    def consistent(self) -> np.ndarray:
        return self.on_row & self.in_area


def _tolerance_px(p: PairParams, scale: int) -> float:
    return p.k_sigma * float(np.hypot(np.sqrt(2.0) * p.feature_sigma_px * scale, p.rig_sigma_px))


def pair_geometry(uv_left: np.ndarray, uv_right: np.ndarray, rig: Rig, rect: Rectification, scale: int,
                  depth_mm: tuple[float, float], p: PairParams = PairParams()) -> PairGeometry:
    """Rectified rows and disparities of matches (N, 2) + (N, 2) and whether their points lie at a
    depth the DEM can have.

    Parameters
    ----------
    uv_left, uv_right : (N, 2) arrays
        Original pixels in the image given as left and as right.
    rig, rect : the rig and its rectification
    scale : the features' downscaling factor (sets the row tolerance)
    depth_mm : (nearest, farthest) depth along the rectified axis that a surface point may have, mm
    """
    tol = _tolerance_px(p, scale)
    if len(uv_left) == 0:
        z = np.zeros(0)
        return PairGeometry(z, z, z.astype(bool), z.astype(bool), tol)
    rl = rectify_points(rect, rig.left, "left", uv_left)
    rr = rectify_points(rect, rig.right, "right", uv_right)
    dy = rl[:, 1] - rr[:, 1]
    d = rl[:, 0] - rr[:, 0]
    lo, hi = depth_mm
    in_range = (d >= rect.fb / hi) & (d <= rect.fb / lo)
    return PairGeometry(dy, d, in_range, np.abs(dy) <= tol, tol)


def _median(a: np.ndarray) -> float:
    return float(np.median(a)) if a.size else float("nan")


def survey_pair_checks(m: SparseMatches, fwd: PairGeometry, rev: PairGeometry,
                       p: PairParams = PairParams(), files: Sequence[str] = PAIR_FILES) -> list[CheckRec]:
    """The survey pair's checks from its matches tried as given (``fwd``) and the other way round
    (``rev``: the right image's positions as the left camera's and vice versa).

    Returns
    -------
    list of CheckRec
        ``build_dem.survey_matches`` (the fraction of mutual matches the rig accepts),
        ``build_dem.survey_rows`` (median vertical residual of the matches in the depth range),
        ``build_dem.survey_reversed`` (consistent matches reversed per consistent match as given).
    """
    n = len(m.uv_left)
    if min(m.n_left, m.n_right) < p.min_consistent:
        why = (f"{m.n_left} and {m.n_right} features in the two images: nothing to match (the dense matching "
               "judges a blank pair)")
        return [skipped(k, "the survey pair against the rig", "", why, files)
                for k in ("build_dem.survey_matches", "build_dem.survey_rows", "build_dem.survey_reversed")]
    n_fwd, n_rev = int(fwd.consistent.sum()), int(rev.consistent.sum())
    frac = n_fwd / n if n else 0.0
    same = n > 0 and float(np.median(np.linalg.norm(m.uv_left - m.uv_right, axis=1))) < 0.5 * m.scale
    if same:
        why = (f"the two images coincide: the median displacement of {n} matches is under {0.5 * m.scale:g} px "
               "where the rig predicts parallax: is survey/right.png a copy of survey/left.png?")
    elif n_rev > n_fwd and n_rev >= p.min_consistent_fraction * n:
        why = (f"the pair matches better the other way round ({n_rev} of {n} matches consistent reversed, median "
               f"row residual {_median(np.abs(rev.dy[rev.in_area])):.2g} px; {n_fwd} as given, median disparity "
               f"{_median(fwd.disparity):+.0f} px, reversed {_median(rev.disparity):+.0f} px): are survey/left.png "
               "and survey/right.png swapped?")
    else:
        why = (f"{n_fwd} of {n} mutual SIFT matches ({m.n_left}, {m.n_right} features) fit the rig's rows and "
               f"the DEM's depth range ({n_rev} reversed): an image of another session or pose, or no image of "
               "the scene?")
    c1 = at_least("build_dem.survey_matches",
                  "mutual SIFT matches of the survey pair that the rig accepts (on their rectified row within "
                  f"{fwd.tol_px:.2g} px, at a disparity in the DEM's depth range), against "
                  "all mutual matches", frac, p.min_consistent_fraction, "fraction", refuse=True,
                  threshold_basis=f"row tolerance {p.k_sigma:g} σ of the feature positions and the rig; "
                                  "good pairs measured 0.87–0.998 on the small bench scenes (BENCHMARKS.md)",
                  evidence=why, files=files)
    if n_fwd < p.min_consistent and c1.result == "pass":
        c1 = at_least("build_dem.survey_matches", "mutual SIFT matches of the survey pair that the rig accepts",
                      float(n_fwd), float(p.min_consistent), "matches", threshold_basis="fewest to judge the pair",
                      evidence=why, files=files)
    area = fwd.in_area
    rows = _median(np.abs(fwd.dy[area]))
    sig = fwd.tol_px / p.k_sigma
    c2 = at_most("build_dem.survey_rows",
                 "median vertical residual after rectification of the matches at a disparity in the DEM's depth range, "
                 "against the σ of the feature positions and the rig", rows, 2.0 * sig, "px",
                 threshold_basis=f"2 σ ({sig:.2g} px: √2 × {p.feature_sigma_px:g} px × scale {m.scale} ⊕ "
                                 f"{p.rig_sigma_px:g} px of the rig); the median of |N(0, σ)| is 0.67 σ",
                 evidence=why, files=files)
    ratio = n_rev / max(n_fwd, 1)
    c3 = at_most("build_dem.survey_reversed",
                 "consistent matches of the pair tried the other way round (left image as the right camera's) "
                 "per consistent match as given", ratio, p.max_reversed_ratio, "ratio",
                 threshold_basis="a pair the right way round has few reversed (0.03-0.13 on the small bench "
                                 "scenes: off their rows, or out of the depth range); a copy has as many, a "
                                 "swapped pair more",
                 evidence=why, files=files)
    return [c1, c2, c3]


# --------------------------------------------------------------------------- a turned right camera


@dataclass(frozen=True)
class TurnFit:
    """The right camera's turn about the rectified vertical, estimated from the rows of matches.

    A right camera turned by a small angle θ about the rectified y axis (a yaw: another pointing,
    same centre) moves a rectified point at normalized (x, y) by ``(θ(1 + x²), θ x y)``: the
    disparities change by nearly a constant (what a different terrain height would do too), the
    rows by ``θ x y``. With the rig right, the vertical residual ``dy`` (left row − right row) has
    no ``x y`` term; the fit ``dy = c0 + c1 x + c2 y + c3 x y + c4 y²`` (the other terms take a
    pitch, a roll, a focal or principal-point difference) gives ``θ = −c3 / f``.

    Attributes
    ----------
    yaw_deg : float
        θ, deg (NaN when too few matches).
    sigma_fit_deg : float
        Its σ from the fit's residuals (least squares), deg.
    n_used : int
        Matches in the fit after the robust trimming.
    residual_px : float
        Robust σ of the fit's residuals (1.4826 × MAD), px.
    """

    yaw_deg: float
    sigma_fit_deg: float
    n_used: int
    residual_px: float


def fit_turn(dy: np.ndarray, uv_right_rect: np.ndarray, in_area: np.ndarray, rect: Rectification,
             p: PairParams = PairParams(), iterations: int = 5) -> TurnFit:
    """Fit the row model of :class:`TurnFit` to matches: ``dy`` (N,) px, their rectified right
    positions (N, 2) px, ``in_area`` (N,) the matches at a disparity in the DEM's depth range;
    matches within ``p.yaw_window_px`` of their row, trimmed at 4 robust σ of the fit (at least
    0.3 px) ``iterations`` times."""
    f = rect.f_px
    x = (uv_right_rect[:, 0] - rect.cx) / f
    y = (uv_right_rect[:, 1] - rect.cy) / f
    A = np.stack([np.ones_like(x), x, y, x * y, y * y], 1)
    cand = in_area & (np.abs(dy) <= p.yaw_window_px)
    use = cand.copy()
    nan = TurnFit(float("nan"), float("nan"), int(cand.sum()), float("nan"))
    s = float("nan")
    c = np.zeros(5)
    for _ in range(iterations):
        if use.sum() < max(p.min_consistent, 3 * A.shape[1]):
            return nan
        c, *_ = np.linalg.lstsq(A[use], dy[use], rcond=None)
        r = dy - A @ c
        s = float(1.4826 * np.median(np.abs(r[use])))
        use = cand & (np.abs(r) <= max(4.0 * s, 0.3))
    if use.sum() < max(p.min_consistent, 3 * A.shape[1]):
        return nan
    c, *_ = np.linalg.lstsq(A[use], dy[use], rcond=None)
    N = A[use].T @ A[use]
    try:
        var = float(np.linalg.inv(N)[3, 3])
    except np.linalg.LinAlgError:
        return nan
    return TurnFit(float(np.degrees(-c[3] / f)), float(np.degrees(np.sqrt(max(s, 1e-6) ** 2 * var) / f)),
                   int(use.sum()), s)


def rig_turn_sigma_deg(rig: Rig, rect: Rectification) -> float | None:
    """σ of the rig's relative rotation about the rectified vertical (deg), from the rig-state
    covariance (``orientation.json: rig_covariance``); None without one.

    A rotation δ_r of ``osk_to_right`` and δ_l of ``osk_to_left`` (rad, left-multiplied) turn the
    right camera against the left by ``δ_r − R_lr δ_l`` (right camera frame); its component
    along the rectified y axis ``a = R_right_rectᵀ e_y``."""
    from pipeline.photogrammetry.rig import RIG_STATE_NAMES, rig_state_covariance
    C = rig_state_covariance(rig)
    if C is None:
        return None
    a = rect.R_right.T @ np.array([0.0, 1.0, 0.0])
    J = np.zeros(len(RIG_STATE_NAMES))
    i_l, i_r = RIG_STATE_NAMES.index("left.rx"), RIG_STATE_NAMES.index("right.rx")
    J[i_r:i_r + 3] = a
    J[i_l:i_l + 3] = -(a @ rig.left_to_right.R)
    v = float(J @ C @ J)
    return float(np.degrees(np.sqrt(v))) if np.isfinite(v) and v >= 0 else None


def turn_check(t: TurnFit, rig_sigma_deg: float | None, p: PairParams = PairParams(),
               files: Sequence[str] = PAIR_FILES) -> CheckRec:
    """``build_dem.survey_yaw``: the right camera's turn about the rectified vertical that the
    survey pair's rows show (:func:`fit_turn`), against the rig's orientation; refused beyond
    ``p.yaw_k_sigma`` × (the fit's σ ⊕ the rig's ⊕ ``p.yaw_floor_deg``)."""
    name = "build_dem.survey_yaw"
    what = ("the right survey camera's turn about the vertical against the calibrated rig, from the rectified "
            "rows of the survey pair's matches (the x·y term a yaw leaves in them)")
    if not np.isfinite(t.yaw_deg):
        return skipped(name, what, "deg", f"too few matches near their rows to fit ({t.n_used})", files)
    rs = p.yaw_rig_sigma_deg if rig_sigma_deg is None else rig_sigma_deg
    sig = float(np.sqrt(t.sigma_fit_deg ** 2 + rs ** 2 + p.yaw_floor_deg ** 2))
    src = "orientation.json rig_covariance" if rig_sigma_deg is not None else "default, no rig_covariance"
    why = (f"the survey pair's rows show the right camera turned {t.yaw_deg:+.2f}° about the vertical from where "
           f"the calibration puts it ({t.n_used} matches, σ {sig:.3f}°): was the right camera moved since the "
           "calibration, or is survey/right.png of another pointing?")
    return at_most(name, what, abs(t.yaw_deg), p.yaw_k_sigma * sig, "deg",
                   threshold_basis=f"{p.yaw_k_sigma:g} σ; σ {sig:.3f}° = fit {t.sigma_fit_deg:.4f}° ⊕ rig "
                                   f"{rs:.4f}° ({src}) ⊕ model floor {p.yaw_floor_deg:g}°",
                   evidence=why, files=files)


# --------------------------------------------------------------------------- the DEM against the picks


@dataclass(frozen=True)
class PickComparison:
    """The DEM at each pick against the pick's height.

    Attributes
    ----------
    ids : list of str
    xyz_oskm : (N, 3) float
        Triangulated picks, OSKM mm.
    dz_mm : (N,) float
        DEM height at the pick's X, Y minus its Z (NaN outside the grid or on unknown cells).
    sigma_mm : (N,) float
        Their combined σ: the pick's height along the DEM's slope ⊕ the DEM's σ.
    ray_gap_mm : (N,) float
        Distance between the pick's two rays (a bad pick when large).
    """

    ids: list[str]
    xyz_oskm: np.ndarray
    dz_mm: np.ndarray
    sigma_mm: np.ndarray
    ray_gap_mm: np.ndarray


def _pick_covariance(uv_l: np.ndarray, uv_r: np.ndarray, rig: Rig, sigma_px: float) -> np.ndarray:
    """(N, 3, 3) OSK covariance of triangulated picks from independent pixel σ (finite differences)."""
    def tri(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return triangulate_pixels(a, b, rig.left, rig.right, rig.osk_to_left, rig.osk_to_right)[0]
    h = 0.05
    J = []
    for side in (0, 1):
        for k in (0, 1):
            a, b = uv_l.copy(), uv_r.copy()
            (a if side == 0 else b)[:, k] += h
            a2, b2 = uv_l.copy(), uv_r.copy()
            (a2 if side == 0 else b2)[:, k] -= h
            J.append((tri(a, b) - tri(a2, b2)) / (2 * h))
    Jm = np.stack(J, 2)                                   # (N, 3, 4)
    return sigma_px ** 2 * Jm @ np.transpose(Jm, (0, 2, 1))


def compare_picks(ids: Sequence[str], uv_left: np.ndarray, uv_right: np.ndarray, rig: Rig, osk_to_oskm: Transform,
                  grid: DemGrid, z: np.ndarray, sigma: np.ndarray, pick_sigma_px: float) -> PickComparison:
    """Triangulate picks (N, 2) + (N, 2) px and compare the DEM (rows, cols; OSKM Z mm, σ mm) with them."""
    uv_l, uv_r = np.asarray(uv_left, float).reshape(-1, 2), np.asarray(uv_right, float).reshape(-1, 2)
    if len(uv_l) == 0:
        e = np.zeros(0)
        return PickComparison([], np.zeros((0, 3)), e, e, e)
    X_osk, gap = triangulate_pixels(uv_l, uv_r, rig.left, rig.right, rig.osk_to_left, rig.osk_to_right)
    X = osk_to_oskm.apply(X_osk)
    R = osk_to_oskm.R
    C = R @ _pick_covariance(uv_l, uv_r, rig, pick_sigma_px) @ R.T
    x, y = X[:, 0], X[:, 1]
    zd = sample_dem(grid, z, x, y)
    sd = sample_dem(grid, sigma, x, y)
    c = grid.cell_mm
    gx = (sample_dem(grid, z, x + c, y) - sample_dem(grid, z, x - c, y)) / (2 * c)
    gy = (sample_dem(grid, z, x, y + c) - sample_dem(grid, z, x, y - c)) / (2 * c)
    g = np.stack([-np.nan_to_num(gx), -np.nan_to_num(gy), np.ones(len(x))], 1)   # d(dz)/d(pick) = -(∇z, -1)
    var_pick = np.einsum("ni,nij,nj->n", g, C, g)
    s = np.sqrt(var_pick + np.nan_to_num(sd) ** 2)
    return PickComparison(list(ids), X, zd - X[:, 2], s, gap)


def _rays_check(cmp: PickComparison, max_ray_gap_mm: float, min_points: int, refuse_fraction: float,
                warn_fraction: float, files: Sequence[str]) -> CheckRec:
    """``build_dem.picks_rays``: the fraction of picks whose two rays miss each other by more than
    ``max_ray_gap_mm`` (a pick pair that does not fit the rig: picks of another session, or a typo)."""
    name = "build_dem.picks_rays"
    what = (f"the manual and target picks of survey/picks.csv whose left and right rays pass farther apart than "
            f"{max_ray_gap_mm:g} mm (the rig's epipolar geometry)")
    n = len(cmp.ids)
    if n == 0:
        return skipped(name, what, "fraction", "no manual or target pick", files)
    far = ~(cmp.ray_gap_mm <= max_ray_gap_mm)
    nf = int(far.sum())
    order = np.argsort(-np.nan_to_num(cmp.ray_gap_mm, nan=np.inf))[:3]
    worst = ", ".join(f"{cmp.ids[j]} {cmp.ray_gap_mm[j]:.1f} mm" for j in order if far[j])
    gap = float(np.nanmedian(cmp.ray_gap_mm))
    why = f"{nf} of {n} picks have rays {max_ray_gap_mm:g} mm or more apart (median {gap:.1f} mm; worst {worst})"
    if nf / n > refuse_fraction:
        why += ": are the picks of this session and this survey pair?"
    return at_most(name, what, nf / n, refuse_fraction, "fraction", warn_at=warn_fraction,
                   refuse=n >= min_points,
                   threshold_basis=f"{max_ray_gap_mm:g} mm, about 8 σ of the gap of a 0.3 px pick at 1 m; a "
                                   f"warning above {warn_fraction:g} of the picks, a refusal when most are",
                   evidence=why, files=files)


def picks_checks(cmp: PickComparison, k_sigma: float = 3.0, max_ray_gap_mm: float = 5.0, min_points: int = 5,
                 refuse_fraction: float = 0.5, warn_fraction: float = 0.1, worst_k_sigma: float = 5.0,
                 files: Sequence[str] = ("survey/picks.csv",)) -> list[CheckRec]:
    """The DEM against the picks.

    ``build_dem.picks_agree``: the fraction of the picks inside the grid (on known cells, rays
    within ``max_ray_gap_mm``) whose DEM height departs by more than ``k_sigma`` combined σ; a
    warning above ``warn_fraction``, a refusal above ``refuse_fraction`` (with at least
    ``min_points`` compared; fewer: a warning). ``build_dem.picks_worst``: the largest departure
    in σ, a warning above ``worst_k_sigma``. ``build_dem.picks_rays`` (:func:`_rays_check`) first."""
    name = "build_dem.picks_agree"
    what = (f"the DEM's height at each manual and target pick of survey/picks.csv against the pick's triangulated "
            f"height: the fraction departing by more than {k_sigma:g} σ (the pick's σ along the DEM's slope ⊕ "
            "the DEM's σ)")
    rays = _rays_check(cmp, max_ray_gap_mm, min_points, refuse_fraction, warn_fraction, files)
    use = np.isfinite(cmp.dz_mm) & (cmp.ray_gap_mm <= max_ray_gap_mm) & np.isfinite(cmp.sigma_mm)
    n = int(use.sum())
    if n == 0:
        return [rays, skipped(name, what, "fraction", f"no pick with meeting rays inside the grid on a known cell "
                                                       f"({len(cmp.ids)} picks)", files)]
    r = np.abs(cmp.dz_mm[use]) / np.maximum(cmp.sigma_mm[use], 1e-6)
    bad = r > k_sigma
    nb = int(bad.sum())
    ids = [i for i, u in zip(cmp.ids, use) if u]
    worst = [f"{ids[j]} {cmp.dz_mm[use][j]:+.1f} mm (σ {cmp.sigma_mm[use][j]:.1f})"
             for j in np.argsort(-r)[:3] if bad[j]]
    med = float(np.median(np.abs(cmp.dz_mm[use])))
    why = (f"the DEM departs from {nb} of {n} picks by more than {k_sigma:g} σ (median |DEM − pick| {med:.1f} mm; "
           f"worst {', '.join(worst)})")
    if nb / n > refuse_fraction:
        why += ": is the survey pair of this session, and are the picks?"
    refuse = n >= min_points
    worst_z = float(r.max())
    return [rays, at_most(name, what, nb / n, refuse_fraction, "fraction", warn_at=warn_fraction, refuse=refuse,
                          threshold_basis=f"{k_sigma:g} σ per pick (σ from pick_sigma_px through the triangulation "
                                          f"and dem_sigma.tif); a warning above {warn_fraction:g} of the picks "
                                          "beyond it, a refusal when most are",
                          evidence=why, files=files),
            at_most("build_dem.picks_worst", "the largest |DEM − pick| of the picks in units of their combined "
                    "σ (pick ⊕ DEM)", worst_z, worst_k_sigma, "σ", refuse=False,
                    threshold_basis=f"{worst_k_sigma:g} σ: a gross disagreement at one pick (a warning only)",
                    evidence=why, files=files)]


# --------------------------------------------------------------------------- the stage's entry points


def check_survey_pair(left: np.ndarray, right: np.ndarray, rig: Rig, min_depth_mm: float,
                      p: PairParams = PairParams(), rect: Rectification | None = None) -> list[CheckRec]:
    """The survey pair's checks (:func:`survey_pair_checks`) from the two images (H, W) and the
    rig; ``min_depth_mm`` the DEM's nearest depth (``DemParams.min_depth_mm``); ``rect`` the rig's
    rectification (:func:`pipeline.photogrammetry.dem.rectify.stereo_rectify`, computed when None;
    only its rotations and intrinsics are used)."""
    from pipeline.photogrammetry.dem.rectify import stereo_rectify
    rect = rect if rect is not None else stereo_rectify(rig.left, rig.right, rig.left_to_right)
    m = sparse_matches(left, right, p)
    depth = (min_depth_mm, p.max_depth_mm)
    fwd = pair_geometry(m.uv_left, m.uv_right, rig, rect, m.scale, depth, p)
    rev = pair_geometry(m.uv_right, m.uv_left, rig, rect, m.scale, depth, p)
    checks = survey_pair_checks(m, fwd, rev, p)
    if all(c.result == "skipped" for c in checks):
        return checks + [skipped("build_dem.survey_yaw", "the right survey camera's turn about the vertical "
                                 "against the calibrated rig", "deg", checks[0].evidence, PAIR_FILES)]
    uv_r = rectify_points(rect, rig.right, "right", m.uv_right) if len(m.uv_right) else np.zeros((0, 2))
    turn = fit_turn(fwd.dy, uv_r, fwd.in_area, rect, p)
    return checks + [turn_check(turn, rig_turn_sigma_deg(rig, rect), p)]


def check_picks(ids: Sequence[str], uv_left: np.ndarray, uv_right: np.ndarray, rig: Rig, osk_to_oskm: Transform,
                grid: DemGrid, z: np.ndarray, sigma: np.ndarray, pick_sigma_px: float, k_sigma: float = 3.0,
                refuse_fraction: float = 0.5) -> list[CheckRec]:
    """The DEM (rows, cols; OSKM Z and σ, mm) against the picks (:func:`compare_picks`,
    :func:`picks_checks`)."""
    cmp = compare_picks(ids, uv_left, uv_right, rig, osk_to_oskm, grid, z, sigma, pick_sigma_px)
    return picks_checks(cmp, k_sigma, refuse_fraction=refuse_fraction)
