"""Detection of the test object's dots and of the arm marks (ChArUco-like boards).

The ArUco markers identify each board and its orientation; a board homography
(board ``(u, v)`` mm → undistorted normalized image coordinates) predicts every dot;
each dot centre is refined from sub-pixel edge points and corrected for the
perspective bias:

1. rays are cast in the *board plane* from the predicted dot centre, mapped to the
   image through the local homography and the camera's distortion; along each ray the
   edge is located by the area (first-moment) rule, which is unbiased for any
   symmetric blur once the window holds the whole transition;
2. the edge points are mapped back to the board plane (undistortion, then the inverse
   local homography) where the dot edge is a circle; a conic is fitted there with
   outlier trimming, and its centre is mapped forward to the image.

Step 2 is the pole–polar correction: the centre of the conic in the rectified plane is
the pole of the line at infinity, so the result is the image of the circle's centre,
not the centre of the imaged ellipse (which is off by ≈ D²·sin2θ/(8f)). Lens distortion
enters through the camera model (the nominal one first; the stage refits the cameras
from the first detections and detects again).

Every scale is taken from the board homography (dot radius in px, pitch in px,
marker size in px) and from the local contrast, never from fixed pixel counts.

Arm marks: ArUco corners (sub-pixel refined, then re-located from lines fitted to the
marker's outer border edges when that edge has contrast), undistorted, diagonals
intersected, re-distorted. Their σ is propagated from the four lines' offsets and angles,
with each line's residual variance inflated for the autocorrelation of its residuals
along the side (an edge wiggle from shading or blur does not average out over the points).
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence, TypeVar

import cv2
import numpy as np

from pipeline.photogrammetry.geometry import Camera

F = TypeVar("F", bound=Callable[..., Any])


def _quiet(fn: F) -> F:
    """Silence numpy's RuntimeWarnings (all-NaN medians of fully rejected dots): those dots
    are handled explicitly by their masks and reasons."""
    @functools.wraps(fn)
    def wrapper(*a: Any, **k: Any) -> Any:
        with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            return fn(*a, **k)
    return wrapper  # type: ignore[return-value]


# --------------------------------------------------------------------------- models


def marker_corners_uv(center: Sequence[float], size: float, rotation_deg: float) -> np.ndarray:
    """(4, 2) plane coordinates (mm) of a marker's outer corners in ArUco order (TL, TR, BR, BL).

    Seen from the printed side with u right and v up, the marker's row 0 is at the top:
    TL = (−s/2, +s/2) before the rotation by ``rotation_deg`` (from +u towards +v).
    """
    h = size / 2.0
    local = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
    a = np.radians(rotation_deg)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return local @ R.T + np.asarray(center, float)


@dataclass(frozen=True)
class BoardModel:
    """A board as the detector sees it.

    Attributes
    ----------
    name, dictionary : str
    size_mm : (2,) array
        Extent along u and v.
    pitch_mm, radius_mm : float
    ij : (M, 2) int array
        Dot indices (i along u, j along v).
    uv : (M, 2) array, mm
        Dot centres on the board plane.
    marker_ids : tuple of int
    marker_corners : dict id → (4, 2) array, mm
    marker_size : dict id → float, mm
    """

    name: str
    dictionary: str
    size_mm: np.ndarray
    pitch_mm: float
    radius_mm: float
    ij: np.ndarray
    uv: np.ndarray
    marker_ids: tuple[int, ...]
    marker_corners: dict[int, np.ndarray]
    marker_size: dict[int, float]
    margin_mm: float = 0.0
    placement: np.ndarray | None = None
    """(3, 3) rows origin, u axis, v axis of the board in the test object's frame (mm), or None."""

    @property
    def count(self) -> tuple[int, int]:
        return int(self.ij[:, 0].max()) + 1, int(self.ij[:, 1].max()) + 1

    def object_points(self, idx: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) dot centres in the test object's frame, mm (all dots, or ``idx``)."""
        uv = self.uv if idx is None else self.uv[np.asarray(idx, int)]
        o, u, v = self.placement
        return o + uv[:, :1] * u + uv[:, 1:2] * v


def board_model(board: Any) -> BoardModel:
    """BoardModel of a manifest board (``session.Board``)."""
    grid = board.dot_grid_mm()                      # (cv, cu, 2), index [j, i]
    cv_, cu = grid.shape[:2]
    jj, ii = np.meshgrid(np.arange(cv_), np.arange(cu), indexing="ij")
    ij = np.stack([ii.ravel(), jj.ravel()], 1)
    uv = grid.reshape(-1, 2)
    corners = {m.id: marker_corners_uv(m.center_mm, m.size_mm, m.rotation_deg) for m in board.aruco.markers}
    return BoardModel(board.name, board.aruco.dictionary, np.asarray(board.size_mm, float),
                      float(board.dots.pitch_mm), float(board.dots.diameter_mm) / 2.0, ij, uv,
                      tuple(m.id for m in board.aruco.markers), corners,
                      {m.id: float(m.size_mm) for m in board.aruco.markers},
                      placement=np.array([board.origin_mm, board.u_axis, board.v_axis], float))


@dataclass(frozen=True)
class ArmMarkModel:
    """An arm mark: name (``M1``), ArUco id, dictionary, size (mm)."""

    name: str
    id: int
    dictionary: str
    size_mm: float


def extended_ring(model: BoardModel) -> tuple[BoardModel, np.ndarray]:
    """The board's dot lattice grown by one ring beyond its grid (rays allowed off the board),
    and the indices of the ring positions in it: where the real board has no dots."""
    cu, cv_ = model.count
    jj, ii = np.meshgrid(np.arange(-1, cv_ + 1), np.arange(-1, cu + 1), indexing="ij")
    ij = np.stack([ii.ravel(), jj.ravel()], 1)
    first = model.uv[0] - model.pitch_mm * model.ij[0]
    uv = first + model.pitch_mm * ij
    ring = np.flatnonzero((ij[:, 0] < 0) | (ij[:, 0] >= cu) | (ij[:, 1] < 0) | (ij[:, 1] >= cv_))
    ext = BoardModel(model.name, model.dictionary, model.size_mm, model.pitch_mm, model.radius_mm, ij, uv,
                     model.marker_ids, model.marker_corners, model.marker_size, margin_mm=2 * model.pitch_mm)
    return ext, ring


def arm_mark_models(manipulator: Any) -> list[ArmMarkModel]:
    return [ArmMarkModel(n, m.id, manipulator.dictionary, float(m.size_mm))
            for n, m in manipulator.marks_pskm_mm.items()]


@dataclass(frozen=True)
class DetectorParams:
    """Detector settings (dimensionless or relative to the board's own scales).

    Attributes
    ----------
    rays_per_px : float
        Rays per pixel of predicted dot circumference (clipped to [min_rays, max_rays]).
    edge_window : float
        Half-width of the edge window along a ray, in predicted dot radii.
    edge_window_min_px, edge_window_max_px : float
        Its bounds, px.
    sample_step_px : float
        Sampling step along a ray, px.
    min_ray_fraction : float
        A dot needs this fraction of usable edge rays (else partly occluded).
    max_gap_deg : float
        ... and no missing stretch of its edge longer than this (deg).
    level_tol : float
        A ray whose inner or outer level is off its dot's median by more than this fraction
        of the contrast (an occluder, a shadow edge) is not used.
    ray_contrast_min : float
        A ray's Weber contrast must reach this fraction of the board's median.
    ray_asym_k, ray_asym_floor : float
        A ray's profile asymmetry (see :func:`edge_points`) may reach ``ray_asym_k`` times
        the median of its batch, or ``ray_asym_floor`` (fraction of the contrast).
    radius_tol : float
        Fitted radii (board plane) within 1 ± this of the design radius.
    max_shift_pitch : float
        Refined centre within this many pitches of its prediction.
    loo_tol_pitch : float
        Leave-one-out check: a dot must sit within this many pitches of the position its
        neighbours' homography predicts.
    marker_tol : float
        Marker corners within this fraction of the marker side of the board homography.
    min_dots : int
        A board detection needs this many accepted dots.
    min_found_fraction : float
        ... and this fraction of the dots predicted inside the image.
    sigma_floor_px : float
        Lower bound of a dot's σ, px.
    min_radius_px : float
        Dots smaller than this in the image are not measured.
    """

    rays_per_px: float = 1.0
    min_rays: int = 32
    max_rays: int = 128
    edge_window: float = 0.5
    edge_window_min_px: float = 2.5
    edge_window_max_px: float = 8.0
    sample_step_px: float = 0.25
    min_ray_fraction: float = 0.7
    ray_contrast_min: float = 0.5
    radius_tol: float = 0.1
    max_shift_pitch: float = 0.15
    loo_tol_pitch: float = 0.05
    marker_tol: float = 0.15
    min_dots: int = 6
    min_found_fraction: float = 0.3
    sigma_floor_px: float = 0.005
    min_radius_px: float = 3.0
    mark_sigma_default_px: float = 0.1
    mark_window_cells: float = 0.5
    ray_asym_k: float = 3.0
    ray_asym_floor: float = 0.05
    max_gap_deg: float = 60.0
    level_tol: float = 0.15


# --------------------------------------------------------------------------- records


@dataclass
class DotSet:
    """Measured dots of one board in one image.

    Attributes
    ----------
    ij : (D, 2) int array
    xy : (D, 2) array, px
        Image of the dot centre (perspective bias removed).
    sigma : (D,) array, px
    edges : (D, K, 2) array, px
        Edge points (NaN where a ray was unusable), kept for re-fitting with another camera.
    radius_ratio : (D, 2) array
        Fitted semi-axes / design radius (board plane).
    n_rays : (D,) int array
        Edge points used in the fit.
    contrast : (D,) array
        Median Weber contrast of the edge, ``(I_out − I_in) / I_out``.
    """

    ij: np.ndarray
    xy: np.ndarray
    sigma: np.ndarray
    edges: np.ndarray
    radius_ratio: np.ndarray
    n_rays: np.ndarray
    contrast: np.ndarray


@dataclass
class BoardDetection:
    """One board in one image: its markers, dots and the board homography."""

    board: str
    marker_ids: list[int]
    marker_corners: dict[int, np.ndarray]
    H: np.ndarray | None                  # board mm → normalized (undistorted) image coords
    dots: DotSet | None
    accepted: bool
    reason: str = ""


@dataclass(frozen=True)
class MarkDetection:
    """An arm mark: centre (px), σ (px), corners (4, 2) px, and how the corners were refined."""

    name: str
    id: int
    xy: np.ndarray
    sigma: float
    corners: np.ndarray
    method: str


@dataclass
class ImageDetection:
    """All detections in one image, with the rejections and their reasons."""

    image: str
    boards: dict[str, BoardDetection] = field(default_factory=dict)
    marks: dict[str, MarkDetection] = field(default_factory=dict)
    markers: list[dict[str, Any]] = field(default_factory=list)
    rejected: list[dict[str, Any]] = field(default_factory=list)

    def reject(self, kind: str, reason: str, **what: Any) -> None:
        self.rejected.append({"kind": kind, **what, "reason": reason})


# --------------------------------------------------------------------------- ArUco


@dataclass(frozen=True)
class MarkerHit:
    dictionary: str
    id: int
    corners: np.ndarray    # (4, 2) px, ArUco order


def detect_aruco(img_u8: np.ndarray, dictionaries: Iterable[str]) -> list[MarkerHit]:
    """ArUco markers of the given dictionaries, corners refined with CORNER_REFINE_SUBPIX."""
    out: list[MarkerHit] = []
    for name in sorted(set(dictionaries)):
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        det = cv2.aruco.ArucoDetector(d, p)
        corners, ids, _ = det.detectMarkers(img_u8)
        if ids is None:
            continue
        for c, i in zip(corners, ids.ravel()):
            out.append(MarkerHit(name, int(i), np.asarray(c, float).reshape(4, 2)))
    return out


def retry_shadowed_marks(img_u8: np.ndarray, hits: list[MarkerHit], arm_marks: Sequence["ArmMarkModel"],
                         gamma: float = 0.4) -> list[MarkerHit]:
    """Arm marks ArUco missed where others of the arm were found, looked for again in a
    brightened copy (``(I/255)^gamma``).

    A shadow edge across a mark (another mark's plate in a low sun) breaks ArUco's
    thresholding of its border; lifting the shadowed part's contrast recovers it. The corners
    are refined on the original image afterwards, with their own σ. Only the missing marks
    are taken, and only when the arm is in view (some mark found).
    """
    found = {(h.dictionary, h.id) for h in hits}
    want = {(m.dictionary, m.id) for m in arm_marks}
    missing = want - found
    if not missing or not (want & found):
        return []
    lut = np.clip(255.0 * (np.arange(256) / 255.0) ** gamma + 0.5, 0, 255).astype(np.uint8)
    return [h for h in detect_aruco(cv2.LUT(img_u8, lut), {d for d, _ in missing}) if (h.dictionary, h.id) in missing]


# --------------------------------------------------------------------------- homographies


def fit_homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Least-squares homography (3, 3) mapping src (N, 2) → dst (N, 2) (normalized DLT +
    OpenCV's LM refinement); None when degenerate."""
    if len(src) < 4:
        return None
    H, _ = cv2.findHomography(np.asarray(src, np.float64), np.asarray(dst, np.float64), 0)
    if H is None or not np.all(np.isfinite(H)):
        return None
    return H / H[2, 2]


def apply_h(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a homography to points (..., 2)."""
    p = np.asarray(p, float)
    q = p @ H[:, :2].T + H[:, 2]
    return q[..., :2] / q[..., 2:3]


def apply_h_batch(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Per-item homographies (D, 3, 3) applied to points (D, ..., 2)."""
    sh = p.shape
    pp = p.reshape(sh[0], -1, 2)
    u, v = pp[..., 0], pp[..., 1]
    h = H[:, :, :, None]
    w = h[:, 2, 0] * u + h[:, 2, 1] * v + h[:, 2, 2]
    x = (h[:, 0, 0] * u + h[:, 0, 1] * v + h[:, 0, 2]) / w
    y = (h[:, 1, 0] * u + h[:, 1, 1] * v + h[:, 1, 2]) / w
    return np.stack([x, y], -1).reshape(sh)


def h_jacobian(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """d apply_h / d p at points (N, 2) → (N, 2, 2)."""
    p = np.asarray(p, float).reshape(-1, 2)
    q = p @ H[:, :2].T + H[:, 2]
    w = q[:, 2]
    J = (H[None, :2, :2] * w[:, None, None] - q[:, :2, None] * H[None, 2:3, :2]) / (w ** 2)[:, None, None]
    return J


def to_pixels(cam: Camera, xn: np.ndarray) -> np.ndarray:
    """Undistorted normalized coordinates (..., 2) → distorted pixels (..., 2)."""
    xd = cam.distort_normalized(np.asarray(xn, float))
    return np.stack([cam.fx * xd[..., 0] + cam.cx, cam.fy * xd[..., 1] + cam.cy], axis=-1)


def to_normalized(cam: Camera, px: np.ndarray, iterations: int = 12) -> np.ndarray:
    """Distorted pixels (..., 2) → undistorted normalized coordinates (..., 2) (NaN passes).

    Newton iteration on the Brown model with its analytic 2×2 Jacobian, vectorized,
    started from the distorted coordinates (converges to < 1e-12 in a few steps for
    any realistic lens)."""
    px = np.asarray(px, float)
    xd = (px[..., 0] - cam.cx) / cam.fx
    yd = (px[..., 1] - cam.cy) / cam.fy
    if not np.any(cam.dist):
        return np.stack([xd, yd], -1)
    k1, k2, p1, p2, k3 = cam.dist
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        fx_ = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        fy_ = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        a = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
        b = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
        e = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
        det = a * e - b * b
        dx = (e * fx_ - b * fy_) / det
        dy = (-b * fx_ + a * fy_) / det
        x = x - dx
        y = y - dy
        if np.nanmax(np.abs(dx) + np.abs(dy), initial=0.0) < 1e-14:
            break
    return np.stack([x, y], -1)


# --------------------------------------------------------------------------- dot refinement


@dataclass(frozen=True)
class RaySamples:
    """Image samples along board-plane rays, for D dots × K rays × M samples."""

    px: np.ndarray          # (D, K, M, 2) sample positions, px
    values: np.ndarray      # (D, K, M)
    rho: np.ndarray         # (D, K, M) board-plane radius of each sample, mm
    valid: np.ndarray       # (D, K) the ray stays on the board, off the markers, inside the image


def ray_count(radius_px: float, p: DetectorParams) -> int:
    return int(np.clip(round(2 * np.pi * radius_px * p.rays_per_px / 4) * 4, p.min_rays, p.max_rays))


def sample_rays(img: np.ndarray, cam: Camera, model: BoardModel, centers_uv: np.ndarray, Hs: np.ndarray,
                n_rays: int, p: DetectorParams) -> RaySamples:
    """Sample the image along K board-plane rays around each dot centre.

    Parameters
    ----------
    img : (H, W) float32 image
    cam : Camera used to distort the board rays into the image
    model : BoardModel
    centers_uv : (D, 2) board-plane centres the rays start from, mm
    Hs : (D, 3, 3) local homographies board mm → normalized coordinates
    n_rays : int
    p : DetectorParams
    """
    D = len(centers_uv)
    theta = 2 * np.pi * (np.arange(n_rays) + 0.5) / n_rays
    dirs = np.stack([np.cos(theta), np.sin(theta)], 1)                       # (K, 2)
    # local scale px per mm along each ray direction, from the homography and the camera
    Jh = np.stack([h_jacobian(Hs[d], centers_uv[d:d + 1])[0] for d in range(D)])     # (D, 2, 2)
    Jpx = Jh * np.array([cam.fx, cam.fy])[None, :, None]
    scale = np.linalg.norm(np.matmul(Jpx[:, None], dirs[None, :, :, None])[..., 0], axis=-1)   # (D, K) px/mm
    r_px = model.radius_mm * np.sqrt(np.abs(np.linalg.det(Jpx)))             # (D,)
    w_px = np.clip(p.edge_window * r_px, p.edge_window_min_px, p.edge_window_max_px)
    M = int(np.ceil(2 * float(w_px.max(initial=p.edge_window_min_px)) / p.sample_step_px)) + 1
    t = np.linspace(-1.0, 1.0, M)
    w_mm = w_px[:, None] / scale                                             # (D, K)
    w_mm = np.minimum(w_mm, 0.8 * model.radius_mm)
    rho = model.radius_mm + w_mm[:, :, None] * t[None, None, :]              # (D, K, M)
    uv = centers_uv[:, None, None, :] + rho[..., None] * dirs[None, :, None, :]
    xn = apply_h_batch(Hs, uv)
    px = to_pixels(cam, xn)
    h, w = img.shape
    inside = np.all((px[..., 0] >= 1) & (px[..., 0] <= w - 2) & (px[..., 1] >= 1) & (px[..., 1] <= h - 2), axis=-1)
    lo, hi = -model.margin_mm, model.size_mm + model.margin_mm
    on_board = np.all((uv[..., 0] >= lo) & (uv[..., 0] <= hi[0]) & (uv[..., 1] >= lo) & (uv[..., 1] <= hi[1]), axis=-1)
    off_marker = np.ones((D, n_rays), bool)
    margin = w_mm.max(axis=1)[:, None, None] if D else 0.0
    for mid, corners in model.marker_corners.items():
        c = corners.mean(0)
        e1 = (corners[1] - corners[0]) / np.linalg.norm(corners[1] - corners[0])
        e2 = np.array([-e1[1], e1[0]])
        d = uv - c
        a = np.abs(d @ e1)
        b = np.abs(d @ e2)
        half = model.marker_size[mid] / 2
        off_marker &= ~np.any((a <= half + margin) & (b <= half + margin), axis=-1)
    mx = px[..., 0].reshape(D * n_rays, M).astype(np.float32)
    my = px[..., 1].reshape(D * n_rays, M).astype(np.float32)
    vals = cv2.remap(np.ascontiguousarray(img, np.float32), mx, my, cv2.INTER_CUBIC,
                     borderMode=cv2.BORDER_REPLICATE).reshape(D, n_rays, M)
    return RaySamples(px, vals.astype(float), rho, inside & on_board & off_marker)


def edge_points(rs: RaySamples, smooth: bool = True, level_tol: float = 0.15
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel edge along each ray by the area rule (dark dot inside, bright outside).

    For levels ``I_in`` (window start) and ``I_out`` (window end), the edge radius is
    ``ρ_a + ∫ (I_out − I(ρ)) / (I_out − I_in) dρ``: exact for a blurred step whose blur is
    symmetric, with no threshold and no derivative.

    With ``smooth`` (rays around a dot), the levels are smoothed over the dot's rays and rays
    whose level is off the dot's median by more than ``level_tol`` of the contrast are not
    usable (see :func:`_smooth_levels`).

    Returns
    -------
    xy : (D, K, 2) edge points, px (NaN where not usable)
    rho : (D, K) their board-plane radius, mm
    contrast : (D, K) Weber contrast ``(I_out − I_in) / I_out``
    asymmetry : (D, K) RMS of ``q(ρe + d) + q(ρe − d) − 1`` over the window (q the profile
        normalized to 1 inside, 0 outside): 0 for a blurred step with symmetric blur, large
        when a shadow edge, an occluder or a neighbour's edge falls into the window
    """
    D, K, M = rs.values.shape
    n_end = max(2, M // 8)
    I_in = rs.values[..., :n_end].mean(-1)
    I_out = rs.values[..., -n_end:].mean(-1)
    off = np.zeros(I_in.shape, bool)
    if smooth:      # rays around a dot: levels vary smoothly with the ray angle
        tol = level_tol * np.abs(np.nanmedian(np.where(rs.valid, I_out - I_in, np.nan), axis=1, keepdims=True))
        tol = np.nan_to_num(tol, nan=np.inf)
        I_in, off_in = _smooth_levels(I_in, rs.valid, tol)
        I_out, off_out = _smooth_levels(I_out, rs.valid, tol)
        off = off_in | off_out
    contrast = I_out - I_in
    safe = np.where(np.abs(contrast) > 1e-9, contrast, np.nan)
    q = (I_out[..., None] - rs.values) / safe[..., None]        # 1 inside → 0 outside
    drho = np.diff(rs.rho, axis=-1)
    area = np.sum(0.5 * (q[..., 1:] + q[..., :-1]) * drho, axis=-1)
    rho_e = rs.rho[..., 0] + area
    # fractional sample index of the edge, then its pixel position along the (curved) ray
    m = (rho_e - rs.rho[..., 0]) / (rs.rho[..., -1] - rs.rho[..., 0]) * (M - 1)
    ok = rs.valid & ~off & np.isfinite(m) & (m >= n_end) & (m <= M - 1 - n_end)
    m = np.clip(np.nan_to_num(m, nan=0.0), 0, M - 1.000001)
    m0 = np.floor(m).astype(int)
    f = (m - m0)[..., None]
    take = lambda a, idx: np.take_along_axis(a, idx[..., None, None].repeat(2, -1), axis=2)[:, :, 0]
    p0 = take(rs.px, m0)
    p1 = take(rs.px, m0 + 1)
    xy = p0 * (1 - f) + p1 * f
    xy[~ok] = np.nan
    # Weber contrast (relative to the local background level): invariant to shading, so a
    # board half in shadow is measured like its sunlit half
    rel = contrast / np.maximum(np.abs(I_out), 1e-6)
    asym = _asymmetry(np.nan_to_num(q), m, M)
    return xy, np.where(ok, rho_e, np.nan), np.where(ok, rel, np.nan), np.where(ok, asym, np.nan)


def _smooth_levels(level: np.ndarray, valid: np.ndarray, tol: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Per dot, the ray levels (D, K) replaced by their fit ``a + b cos θ + c sin θ``
    (θ the ray angle): illumination varies smoothly across a dot, while a level taken from
    one ray's window end carries that pixel's noise into the edge position.

    Rays whose own level is off the dot's median level by more than ``tol`` (an occluder or
    a shadow edge in front of the edge) are flagged and left out of the fit. Returns the
    levels and the flags (D, K). Dots with fewer than 8 usable rays keep their levels.
    """
    D, K = level.shape
    th = 2 * np.pi * (np.arange(K) + 0.5) / K
    B = np.stack([np.ones(K), np.cos(th), np.sin(th)], 1)               # (K, 3)
    good = valid & np.isfinite(level)
    med = np.nanmedian(np.where(good, level, np.nan), axis=1, keepdims=True)
    off = good & (np.abs(level - np.nan_to_num(med)) > tol)
    w = (good & ~off).astype(float)
    y = np.nan_to_num(level)
    Bw = B[None] * w[..., None]                                          # (D, K, 3)
    N = np.matmul(Bw.transpose(0, 2, 1), B[None]) + 1e-9 * np.eye(3)
    c = np.linalg.solve(N, np.matmul(Bw.transpose(0, 2, 1), y[..., None]))[..., 0]
    fit = c @ B.T                                                        # (D, K)
    enough = (w.sum(1) >= 8)[:, None]
    return np.where(enough, fit, level), off


def _asymmetry(q: np.ndarray, m: np.ndarray, M: int) -> np.ndarray:
    """(D, K) point-symmetry defect of normalized profiles (D, K, M) about the fractional
    sample index m (D, K), over whole-sample offsets that stay inside the window."""
    J = np.arange(1, M // 2)
    up = m[..., None] + J
    dn = m[..., None] - J
    use = (up <= M - 1) & (dn >= 0)

    def interp(idx: np.ndarray) -> np.ndarray:
        i = np.clip(idx, 0, M - 1.000001)
        i0 = np.floor(i).astype(int)
        f = i - i0
        a = np.take_along_axis(q, i0, axis=-1)
        b = np.take_along_axis(q, np.minimum(i0 + 1, M - 1), axis=-1)
        return a * (1 - f) + b * f

    d = np.where(use, interp(up) + interp(dn) - 1.0, 0.0)
    n = np.maximum(use.sum(-1), 1)
    return np.sqrt(np.sum(d * d, -1) / n)


@dataclass(frozen=True)
class ConicFit:
    """Batched conic fits in the board plane (one per dot)."""

    center_uv: np.ndarray    # (D, 2) mm
    axes: np.ndarray         # (D, 2) semi-axes, mm (NaN when not an ellipse)
    used: np.ndarray         # (D, K) bool
    residual: np.ndarray     # (D, K) geometric residual, mm


def fit_conics(uv: np.ndarray, valid: np.ndarray, center0: np.ndarray, radius: float,
               rounds: int = 3, trim_k: float = 3.5) -> ConicFit:
    """Fit ``A x² + B xy + C y² + D x + E y + F = 0`` (A + C = 2) to edge points per dot,
    then a circle to the points the conic keeps.

    Coordinates are centred at ``center0`` and scaled by ``radius`` (a unit circle
    ideally). Points beyond ``trim_k`` robust σ of the conic's geometric residual are
    trimmed and the fit repeated. The conic gives the shape (``axes``, for the check against
    the board model), the circle the centre and the residuals.

    Parameters
    ----------
    uv : (D, K, 2) edge points on the board plane, mm (NaN allowed)
    valid : (D, K) bool
    center0 : (D, 2) mm
    radius : float, mm
    """
    x = (uv[..., 0] - center0[:, None, 0]) / radius
    y = (uv[..., 1] - center0[:, None, 1]) / radius
    used = valid & np.isfinite(x) & np.isfinite(y)
    x = np.where(used, x, 0.0)
    y = np.where(used, y, 0.0)
    A_ = np.stack([x * x - y * y, x * y, x, y, np.ones_like(x)], -1)     # (D, K, 5)
    b_ = -2.0 * y * y
    coef = np.zeros(x.shape[:1] + (5,))
    res = np.zeros_like(x)
    for rnd in range(rounds + 1):
        w = used.astype(float)
        Aw = A_ * w[..., None]
        N = np.matmul(Aw.transpose(0, 2, 1), A_) + 1e-12 * np.eye(5)
        rhs = np.matmul(Aw.transpose(0, 2, 1), b_[..., None])[..., 0]
        coef = np.linalg.solve(N, rhs[..., None])[..., 0]
        A, B, Dd, E, F = coef.T
        C = 2.0 - A
        Q = A[:, None] * x * x + B[:, None] * x * y + C[:, None] * y * y + Dd[:, None] * x + E[:, None] * y + F[:, None]
        gx = 2 * A[:, None] * x + B[:, None] * y + Dd[:, None]
        gy = B[:, None] * x + 2 * C[:, None] * y + E[:, None]
        res = Q / np.maximum(np.hypot(gx, gy), 1e-9)
        if rnd == rounds:
            break
        r_in = np.where(used, np.abs(res), np.nan)
        s = 1.4826 * np.nanmedian(np.where(used, r_in, np.nan), axis=1)
        s = np.maximum(np.nan_to_num(s, nan=1.0), 1e-4)
        used = used & (np.abs(res) <= trim_k * s[:, None])
    A, B, Dd, E, F = coef.T
    C = 2.0 - A
    M2 = np.stack([np.stack([2 * A, B], -1), np.stack([B, 2 * C], -1)], -2)    # (D, 2, 2)
    det = np.linalg.det(M2)
    ok = det > 1e-9
    ctr = np.full((len(A), 2), np.nan)
    ctr[ok] = np.linalg.solve(M2[ok], -np.stack([Dd, E], -1)[ok][..., None])[..., 0]
    # semi-axes: at the centre the conic is [x y] S [x y]ᵀ = −F' with S = [[A, B/2], [B/2, C]]
    Fc = np.full(len(A), np.nan)
    Fc[ok] = (A * ctr[:, 0] ** 2 + B * ctr[:, 0] * ctr[:, 1] + C * ctr[:, 1] ** 2 + Dd * ctr[:, 0] + E * ctr[:, 1] + F)[ok]
    S = np.stack([np.stack([A, B / 2], -1), np.stack([B / 2, C], -1)], -2)
    ev = np.linalg.eigvalsh(S)
    with np.errstate(invalid="ignore", divide="ignore"):
        axes = np.sqrt(-Fc[:, None] / ev) * radius
    # the centre from a circle fitted to the kept points (Kåsa, linear): in the rectified
    # plane the edge is a circle, and three parameters are far better conditioned than five
    # when part of the edge is missing
    w = used.astype(float)
    Ac = np.stack([x, y, np.ones_like(x)], -1)
    bc = -(x * x + y * y)
    Aw = Ac * w[..., None]
    Nc = np.matmul(Aw.transpose(0, 2, 1), Ac) + 1e-12 * np.eye(3)
    cc = np.linalg.solve(Nc, np.matmul(Aw.transpose(0, 2, 1), bc[..., None]))[..., 0]
    ctr_c = -0.5 * cc[:, :2]
    r_c = np.sqrt(np.maximum(np.sum(ctr_c ** 2, 1) - cc[:, 2], 0.0))
    res_c = np.hypot(x - ctr_c[:, :1], y - ctr_c[:, 1:2]) - r_c[:, None]
    ctr = np.where(np.isfinite(ctr).all(1, keepdims=True), ctr_c, np.nan)
    center = center0 + ctr * radius
    return ConicFit(center, np.sort(axes, axis=1), used, np.where(used, res_c, res) * radius)


def local_homographies(model: BoardModel, idx: np.ndarray, found_ij: np.ndarray, found_uv: np.ndarray,
                       found_xn: np.ndarray, fallback: np.ndarray, reach: int = 2,
                       exclude_self: bool = False) -> np.ndarray:
    """Homography (board mm → normalized) per requested dot from its found grid neighbours.

    Parameters
    ----------
    idx : (D,) indices into ``model.ij`` of the dots that need one
    found_ij, found_uv, found_xn : (F, 2) the measured dots: indices, board mm, normalized coords
    fallback : (3, 3) homography used when fewer than 6 neighbours are found
    reach : int
        Grid (Chebyshev) radius of the neighbourhood; doubled once when too few are found.
    exclude_self : bool
        Leave the dot itself out (for the leave-one-out check).
    """
    out = np.repeat(fallback[None], len(idx), axis=0)
    for n, k in enumerate(idx):
        d = np.max(np.abs(found_ij - model.ij[k]), axis=1)
        for r in (reach, 2 * reach):
            sel = d <= r
            if exclude_self:
                sel &= d > 0
            if sel.sum() >= 6:
                ij = found_ij[sel]
                if np.ptp(ij[:, 0]) > 0 and np.ptp(ij[:, 1]) > 0:
                    H = fit_homography(found_uv[sel], found_xn[sel])
                    if H is not None:
                        out[n] = H
                        break
    return out


def measure_dots(img: np.ndarray, cam: Camera, model: BoardModel, idx: np.ndarray, Hs: np.ndarray,
                 centers_uv: np.ndarray, n_rays: int, p: DetectorParams, median_contrast: float | None
                 ) -> tuple[DotSet, np.ndarray, list[str]]:
    """Refine the dots ``idx`` (indices into model.ij) from rays around ``centers_uv``.

    Returns the measured set, an accept mask (D,) and a reason per rejected dot ("" when kept).
    """
    rs = sample_rays(img, cam, model, centers_uv, Hs, n_rays, p)
    xy_e, _, contrast, asym = edge_points(rs, level_tol=p.level_tol)
    med = np.nanmedian(contrast) if median_contrast is None else median_contrast
    if not np.isfinite(med) or med <= 0:
        med = np.inf
    good_ray = np.isfinite(contrast) & (contrast >= p.ray_contrast_min * med) & _symmetric(asym, p)
    xy_e = np.where(good_ray[..., None], xy_e, np.nan)
    return _fit_from_edges(cam, model, idx, Hs, xy_e, p, np.where(good_ray, contrast, np.nan), rs.valid)


def _symmetric(asym: np.ndarray, p: DetectorParams) -> np.ndarray:
    """Rays whose profile is a clean symmetric step: asymmetry within ``ray_asym_k`` times
    the lower quartile of the dot's rays (its noise level: noise raises all of a dot's rays
    alike, a shadow edge or an occluder only some), or below ``ray_asym_floor`` (a fraction
    of the contrast)."""
    ref = np.nan_to_num(np.nanpercentile(asym, 25, axis=-1, keepdims=True), nan=0.0)
    return np.isfinite(asym) & (asym <= np.maximum(p.ray_asym_k * ref, p.ray_asym_floor))


def _largest_gap_deg(used: np.ndarray) -> np.ndarray:
    """(D,) the longest circular run of unused rays (D, K), in degrees of the ray fan."""
    D, K = used.shape
    if K == 0:
        return np.zeros(D)
    u = np.concatenate([used, used], axis=1)
    run = np.zeros(D)
    best = np.zeros(D)
    for k in range(2 * K):
        run = np.where(u[:, k], 0, run + 1)
        best = np.maximum(best, run)
    return np.minimum(best, K) * 360.0 / K


def _fit_from_edges(cam: Camera, model: BoardModel, idx: np.ndarray, Hs: np.ndarray, xy_e: np.ndarray,
                    p: DetectorParams, contrast: np.ndarray, expected: np.ndarray
                    ) -> tuple[DotSet, np.ndarray, list[str]]:
    """Edge points (D, K, 2) px → centre per dot (the board-plane conic, mapped forward).

    ``expected`` (D, K) marks the rays the board's layout allows (off the markers, on the
    board, inside the image): completeness is judged on those only."""
    D, K = xy_e.shape[:2]
    xn = to_normalized(cam, xy_e)
    Hinv = np.linalg.inv(Hs)
    uv = apply_h_batch(Hinv, np.nan_to_num(xn, nan=0.0))
    valid = np.all(np.isfinite(xn), axis=-1)
    uv[~valid] = np.nan
    c0 = model.uv[idx]
    fit = fit_conics(uv, valid, c0, model.radius_mm)
    ctr_xn = apply_h_batch(Hs, np.nan_to_num(fit.center_uv, nan=0.0)[:, None, :])[:, 0]
    xy = to_pixels(cam, ctr_xn)
    # σ of the centre from the edge residuals in px (local scale along each ray)
    Jh = np.stack([h_jacobian(Hs[d], fit.center_uv[d:d + 1] if np.all(np.isfinite(fit.center_uv[d])) else c0[d:d + 1])[0]
                   for d in range(D)])
    Jpx = Jh * np.array([cam.fx, cam.fy])[None, :, None]
    px_per_mm = np.sqrt(np.abs(np.linalg.det(Jpx)))
    n_used = fit.used.sum(1)
    rr = np.where(fit.used, fit.residual, np.nan) * px_per_mm[:, None]
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.nanmean(rr ** 2, axis=1))
        sigma = np.maximum(rms * np.sqrt(2.0 / np.maximum(n_used, 1)), p.sigma_floor_px)
    ratio = fit.axes / model.radius_mm
    r_px = model.radius_mm * px_per_mm
    gap = _largest_gap_deg(fit.used | ~expected)
    n_expected = expected.sum(1)
    reasons = []
    ok = np.ones(D, bool)
    for d in range(D):
        why = ""
        if r_px[d] < p.min_radius_px:
            why = f"dot too small in the image ({r_px[d]:.1f} px radius)"
        elif n_expected[d] < 0.5 * K:
            why = f"edge too close to a marker, the board's edge or the image border ({n_expected[d]}/{K} rays)"
        elif n_used[d] < p.min_ray_fraction * n_expected[d]:
            why = (f"edge incomplete (partly occluded or low contrast): {n_used[d]} of {n_expected[d]} "
                   f"edge points")
        elif gap[d] > p.max_gap_deg:
            why = f"edge incomplete (partly occluded): a {gap[d]:.0f} deg stretch of its edge is missing"
        elif not np.all(np.isfinite(xy[d])) or not np.all(np.isfinite(ratio[d])):
            why = "no ellipse fits the edge points"
        elif np.any(np.abs(ratio[d] - 1) > p.radius_tol):
            why = (f"ellipse disagrees with the board model: radii {ratio[d][0]:.3f}, {ratio[d][1]:.3f} "
                   f"of the design radius")
        reasons.append(why)
        ok[d] = not why
    ds = DotSet(model.ij[idx].copy(), xy, sigma, xy_e, ratio, n_used, np.nanmedian(contrast, axis=1)
                if D else np.zeros(0))
    return ds, ok, reasons


# --------------------------------------------------------------------------- one board


@dataclass
class _Grow:
    """State of the region growing over one board's dots."""

    xy: dict[int, np.ndarray] = field(default_factory=dict)       # dot index → px
    sigma: dict[int, float] = field(default_factory=dict)
    edges: dict[int, np.ndarray] = field(default_factory=dict)
    ratio: dict[int, np.ndarray] = field(default_factory=dict)
    n: dict[int, int] = field(default_factory=dict)
    contrast: dict[int, float] = field(default_factory=dict)
    tried: set[int] = field(default_factory=set)
    reasons: dict[int, str] = field(default_factory=dict)

    def keep(self, ds: DotSet, idx: np.ndarray, ok: np.ndarray, reasons: list[str]) -> list[int]:
        new = []
        for n, k in enumerate(idx):
            k = int(k)
            if ok[n]:
                self.xy[k] = ds.xy[n]
                self.sigma[k] = float(ds.sigma[n])
                self.edges[k] = ds.edges[n]
                self.ratio[k] = ds.radius_ratio[n]
                self.n[k] = int(ds.n_rays[n])
                self.contrast[k] = float(ds.contrast[n])
                self.reasons.pop(k, None)
                new.append(k)
            else:
                self.reasons[k] = reasons[n]
                for d in (self.xy, self.sigma, self.edges, self.ratio, self.n, self.contrast):
                    d.pop(k, None)
        return new


def board_homography_from_markers(model: BoardModel, hits: list[MarkerHit], cam: Camera, p: DetectorParams
                                  ) -> tuple[np.ndarray | None, list[MarkerHit], list[tuple[MarkerHit, str]]]:
    """Homography board mm → normalized from the markers' corners; markers that disagree
    with one homography are dropped (worst first) with the reason.

    Returns (H or None, kept hits, [(rejected hit, reason)]).
    """
    kept = list(hits)
    rejected: list[tuple[MarkerHit, str]] = []
    while kept:
        src = np.concatenate([model.marker_corners[h.id] for h in kept])
        dst = to_normalized(cam, np.concatenate([h.corners for h in kept]))
        H = fit_homography(src, dst)
        if H is None:
            return None, [], rejected + [(h, "degenerate marker corners") for h in kept]
        if len(kept) == 1:
            return H, kept, rejected
        errs = []
        for h in kept:
            pred = to_pixels(cam, apply_h(H, model.marker_corners[h.id]))
            side_px = np.mean(np.linalg.norm(np.roll(h.corners, -1, 0) - h.corners, axis=1))
            errs.append(np.max(np.linalg.norm(pred - h.corners, axis=1)) / max(side_px, 1e-9))
        worst = int(np.argmax(errs))
        if errs[worst] <= p.marker_tol * max(2.0, np.sqrt(len(kept))):
            return H, kept, rejected
        h = kept.pop(worst)
        rejected.append((h, f"marker {h.id} disagrees with board {model.name}'s other markers "
                            f"(corner error {errs[worst]:.2f} of its side)"))
    return None, [], rejected


def dark_blob_centres(img: np.ndarray, centers_px: np.ndarray, window_px: np.ndarray, radius_px: float,
                      min_contrast: float = 0.25) -> np.ndarray:
    """Coarse centres of the dark dots near predicted positions (a locator, ~0.1 px; not the measurement).

    Around each prediction the smoothed image's darkest point within ``window_px`` is taken,
    and the centroid of the darkness below half-way between it and the local white inside
    a disk of 1.5 dot radii around it is returned.

    Parameters
    ----------
    img : (H, W) float image in [0, 1]
    centers_px : (N, 2) predicted dot centres, px
    window_px : (N,) search half-width around each prediction, px
    radius_px : expected dot radius, px
    min_contrast : a blob counts when white − dark exceeds this fraction of the white

    Returns
    -------
    (N, 2) centres, px; NaN where no dark blob stands out (or the window leaves the image).
    """
    h, w = img.shape
    out = np.full((len(centers_px), 2), np.nan)
    sig = max(0.8, 0.5 * radius_px)
    for n, ((x, y), win) in enumerate(zip(np.asarray(centers_px, float), np.asarray(window_px, float))):
        inner = int(np.ceil(win))
        half = inner + int(np.ceil(2 * radius_px)) + 1
        cx, cy = int(round(x)), int(round(y))
        x0, y0 = cx - half, cy - half
        if x0 < 0 or y0 < 0 or cx + half + 1 > w or cy + half + 1 > h:
            continue
        patch = np.ascontiguousarray(img[y0:cy + half + 1, x0:cx + half + 1], np.float32)
        sm = cv2.GaussianBlur(patch, (0, 0), sig)
        sub = sm[half - inner:half + inner + 1, half - inner:half + inner + 1]
        iy, ix = np.unravel_index(int(np.argmin(sub)), sub.shape)
        iy, ix = iy + half - inner, ix + half - inner
        dark, white = float(sm[iy, ix]), float(np.percentile(patch, 90))
        if white - dark < min_contrast * white:
            continue
        yy, xx = np.mgrid[0:patch.shape[0], 0:patch.shape[1]]
        disk = (xx - ix) ** 2 + (yy - iy) ** 2 <= (1.5 * radius_px + 1.5) ** 2
        wgt = np.where(disk, np.clip(0.5 * (dark + white) - patch, 0, None), 0.0)
        tot = float(wgt.sum())
        if tot > 0:
            out[n] = [x0 + float((wgt * xx).sum()) / tot, y0 + float((wgt * yy).sum()) / tot]
    return out


def snap_homography(img: np.ndarray, cam: Camera, model: BoardModel, H: np.ndarray, idx: np.ndarray,
                    radius_px: float, window_pitch: float = 0.45, tol_pitch: float = 0.08) -> np.ndarray:
    """The marker homography refit to the dots found near its predictions (the seeds).

    A homography from one small marker (blurred, or a few px a cell) can predict the dots
    around it many px off, too far for the edge-based measurement. The dark blobs within
    ``window_pitch`` of the predictions, fitted by RANSAC (a blob can be a neighbouring dot),
    then searched again from the refit within a quarter of that, pin it down to ~0.1 px.
    Falls back to ``H`` unless at least 6 seeds agree with one homography to ``tol_pitch``.

    Parameters
    ----------
    img : (H, W) float image in [0, 1]
    cam : the camera (pixels ↔ normalized coordinates)
    model : the board
    H : (3, 3) board (u, v mm) → normalized image homography from the markers
    idx : (N,) indices of the seed dots
    radius_px : expected dot radius, px

    Returns
    -------
    (3, 3) homography, board mm → normalized image coordinates.
    """
    idx = np.asarray(idx, int)
    if len(idx) < 6:
        return H
    pitch = _pitch_px(np.repeat(H[None], len(idx), axis=0), model, idx, cam)
    tol_n = tol_pitch * float(np.median(pitch)) / cam.fx
    Hn = H
    for window in (window_pitch, 0.25 * window_pitch):
        xy = dark_blob_centres(img, to_pixels(cam, apply_h(Hn, model.uv[idx])), window * pitch, radius_px)
        ok = np.isfinite(xy[:, 0])
        if ok.sum() < 6:
            return H
        src, dst = model.uv[idx[ok]], to_normalized(cam, xy[ok])
        Hr, inl = cv2.findHomography(src, dst, cv2.RANSAC, tol_n, maxIters=500, confidence=0.999)
        if Hr is None or inl is None or int(inl.sum()) < 6 or not np.all(np.isfinite(Hr)):
            return H
        Hl = fit_homography(src[inl.ravel() > 0], dst[inl.ravel() > 0])
        if Hl is None:
            return H
        Hn = Hl
    return Hn


def detect_board(img: np.ndarray, cam: Camera, model: BoardModel, hits: list[MarkerHit], p: DetectorParams,
                 image: str, det: ImageDetection, quick: bool = False) -> BoardDetection:
    """Find and refine every dot of one board, starting from its markers (region growing).

    ``quick`` skips the re-sampling passes and the beyond-the-grid identity check (for a
    first pass whose dots only serve to refit the camera)."""
    H, kept, rej = board_homography_from_markers(model, hits, cam, p)
    for h, why in rej:
        det.reject("marker", why, id=h.id, board=model.name)
    bd = BoardDetection(model.name, [h.id for h in kept], {h.id: h.corners for h in kept}, H, None, False)
    if H is None:
        bd.reason = "no consistent marker"
        return bd
    mk_uv = np.array([model.marker_corners[h.id].mean(0) for h in kept])
    # seeds: the dots around each marker (within 1.6 pitch of a marker centre)
    dist_mk = np.min(np.linalg.norm(model.uv[:, None, :] - mk_uv[None], axis=-1), axis=1)
    frontier = [int(k) for k in np.flatnonzero(dist_mk <= 1.6 * model.pitch_mm)]
    return grow_board(img, cam, model, H, kept, mk_uv, frontier, p, det, bd, quick)


def grow_board(img: np.ndarray, cam: Camera, model: BoardModel, H: np.ndarray, kept: list[MarkerHit],
               at_uv: np.ndarray, frontier: list[int], p: DetectorParams, det: ImageDetection,
               bd: BoardDetection, quick: bool = False) -> BoardDetection:
    """Measure a board's dots by region growing from seed dots predicted by ``H``, and check them.

    Parameters
    ----------
    img, cam, model, p, det, quick : as :func:`detect_board`
    H : (3, 3) board mm → normalized image homography predicting the seeds
    kept : the board's markers behind ``H`` (empty when ``H`` comes through the test object);
        each must agree with the dots found
    at_uv : (n, 2) board points (mm) where the dot size in px is taken (markers or seeds)
    frontier : indices of the seed dots
    bd : the board's detection record, filled in and returned
    """
    # predicted dot radius in px there gives the ray count for this board
    Jm = h_jacobian(H, at_uv) * np.array([cam.fx, cam.fy])[None, :, None]
    r_px0 = model.radius_mm * float(np.sqrt(np.abs(np.linalg.det(Jm))).mean())
    if r_px0 < p.min_radius_px:
        bd.reason = f"dots too small in the image ({r_px0:.1f} px radius)"
        return bd
    K = ray_count(r_px0, p)
    M = len(model.uv)
    g = _Grow()
    H = snap_homography(img, cam, model, H, np.array(frontier, int), r_px0)
    pred_all = to_pixels(cam, apply_h(H, model.uv))
    med_contrast: float | None = None
    Hg = H
    while frontier:
        idx = np.array(sorted(set(frontier) - g.tried), int)
        if len(idx) == 0:
            break
        g.tried |= set(idx.tolist())
        if g.xy:
            f_idx = np.array(sorted(g.xy), int)
            f_xn = to_normalized(cam, np.array([g.xy[k] for k in f_idx]))
            if len(f_idx) >= 4:
                Hf = fit_homography(model.uv[f_idx], f_xn)
                Hg = Hf if Hf is not None else Hg
            Hs = local_homographies(model, idx, model.ij[f_idx], model.uv[f_idx], f_xn, Hg)
        else:
            Hs = np.repeat(H[None], len(idx), axis=0)
        pred_px = to_pixels(cam, apply_h_batch(Hs, model.uv[idx][:, None, :])[:, 0])
        ds, ok, reasons = measure_dots(img, cam, model, idx, Hs, model.uv[idx], K, p, med_contrast)
        shift = np.linalg.norm(ds.xy - pred_px, axis=1)
        pitch_px = _pitch_px(Hs, model, idx, cam)
        for n in range(len(idx)):
            if ok[n] and not shift[n] <= p.max_shift_pitch * pitch_px[n]:
                ok[n] = False
                reasons[n] = (f"refined centre {shift[n]:.2f} px from its prediction "
                              f"(> {p.max_shift_pitch:g} pitch = {p.max_shift_pitch * pitch_px[n]:.1f} px)")
        new = g.keep(ds, idx, ok, reasons)
        if med_contrast is None and new:
            med_contrast = float(np.median([g.contrast[k] for k in new]))
        # next ring: grid neighbours of the newly accepted dots
        frontier = []
        for k in new:
            d = np.max(np.abs(model.ij - model.ij[k]), axis=1)
            frontier += [int(q) for q in np.flatnonzero(d == 1) if int(q) not in g.tried]
    # visible-but-untried dots (not reached by the growing) count as not found
    h_img, w_img = img.shape
    inside = ((pred_all[:, 0] >= 0) & (pred_all[:, 0] < w_img) & (pred_all[:, 1] >= 0) & (pred_all[:, 1] < h_img))
    for k in np.flatnonzero(inside):
        if int(k) not in g.tried:
            g.reasons[int(k)] = "not reached from the board's markers (its neighbours were not found)"
    if len(g.xy) >= 4:
        _polish(img, cam, model, g, K, p, med_contrast, passes=1 if quick else 2)
    n_ok = len(g.xy)
    n_pred = max(int(inside.sum()), 1)
    for k, why in sorted(g.reasons.items()):
        if why:
            det.reject("dot", why, board=model.name, i=int(model.ij[k, 0]), j=int(model.ij[k, 1]))
    bd.dots = _dotset(model, g)
    phantom = _dots_beyond_grid(img, cam, model, g, K, p, med_contrast) if n_ok >= 6 and not quick else []
    if len(phantom) >= 3:
        bd.reason = (f"dots found where board {model.name} has none (e.g. at i={phantom[0][0]}, j={phantom[0][1]} "
                     f"beyond its {model.count[0]}x{model.count[1]} grid): the identity is shifted "
                     f"(wrong test object or manifest)")
        return bd
    if n_ok < p.min_dots or n_ok < p.min_found_fraction * n_pred:
        via = f"markers {', '.join(str(h.id) for h in kept)}" if kept else "predicted through the test object"
        bd.reason = f"only {n_ok} of {n_pred} predicted dots agree with the board model ({via})"
        return bd
    # the markers must agree with the board homography the dots define
    f_idx = np.array(sorted(g.xy), int)
    Hd = fit_homography(model.uv[f_idx], to_normalized(cam, np.array([g.xy[k] for k in f_idx])))
    bd.H = Hd if Hd is not None else H
    for h in kept:
        Hl = local_homographies(model, np.array([int(np.argmin(np.linalg.norm(model.uv - model.marker_corners[h.id].mean(0), axis=1)))]),
                                model.ij[f_idx], model.uv[f_idx], to_normalized(cam, np.array([g.xy[k] for k in f_idx])),
                                bd.H, reach=2)[0]
        pred = to_pixels(cam, apply_h(Hl, model.marker_corners[h.id]))
        side_px = np.mean(np.linalg.norm(np.roll(h.corners, -1, 0) - h.corners, axis=1))
        err = float(np.max(np.linalg.norm(pred - h.corners, axis=1)))
        if err > p.marker_tol * side_px:
            bd.reason = (f"marker {h.id} disagrees with the dots of board {model.name} by {err:.1f} px "
                         f"(wrong identity or wrong test object)")
            return bd
    bd.accepted = True
    return bd


def _dots_beyond_grid(img: np.ndarray, cam: Camera, model: BoardModel, g: "_Grow", K: int, p: DetectorParams,
                      med_contrast: float | None) -> list[tuple[int, int]]:
    """Lattice positions just outside the board's grid where a dot of the board's size is
    nevertheless found (a sign that the markers' identity or the manifest is off by a pitch)."""
    ext, ring = extended_ring(model)
    f_idx = np.array(sorted(g.xy), int)
    f_xn = to_normalized(cam, np.array([g.xy[k] for k in f_idx]))
    Hg = fit_homography(model.uv[f_idx], f_xn)
    if Hg is None:
        return []
    Hs = local_homographies(ext, ring, model.ij[f_idx], model.uv[f_idx], f_xn, Hg)
    pred = to_pixels(cam, apply_h_batch(Hs, ext.uv[ring][:, None, :])[:, 0])
    h, w = img.shape
    inside = (pred[:, 0] > 0) & (pred[:, 0] < w - 1) & (pred[:, 1] > 0) & (pred[:, 1] < h - 1)
    ring, Hs, pred = ring[inside], Hs[inside], pred[inside]
    if len(ring) == 0:
        return []
    ds, ok, _ = measure_dots(img, cam, ext, ring, Hs, ext.uv[ring], K, p, med_contrast)
    shift = np.linalg.norm(ds.xy - pred, axis=1)
    ok &= shift <= p.max_shift_pitch * _pitch_px(Hs, ext, ring, cam)
    return [(int(ext.ij[k, 0]), int(ext.ij[k, 1])) for k in ring[ok]]


def _pitch_px(Hs: np.ndarray, model: BoardModel, idx: np.ndarray, cam: Camera) -> np.ndarray:
    J = np.stack([h_jacobian(Hs[n], model.uv[k:k + 1])[0] for n, k in enumerate(idx)]) if len(idx) else np.zeros((0, 2, 2))
    J = J * np.array([cam.fx, cam.fy])[None, :, None]
    return model.pitch_mm * np.sqrt(np.abs(np.linalg.det(J)))


def _dotset(model: BoardModel, g: _Grow) -> DotSet:
    ks = sorted(g.xy)
    if not ks:
        return DotSet(np.zeros((0, 2), int), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 0, 2)), np.zeros((0, 2)),
                      np.zeros(0, int), np.zeros(0))
    K = next(iter(g.edges.values())).shape[0]
    return DotSet(model.ij[ks].reshape(-1, 2), np.array([g.xy[k] for k in ks]).reshape(-1, 2),
                  np.array([g.sigma[k] for k in ks]), np.array([g.edges[k] for k in ks]).reshape(-1, K, 2),
                  np.array([g.ratio[k] for k in ks]).reshape(-1, 2), np.array([g.n[k] for k in ks], int),
                  np.array([g.contrast[k] for k in ks]))


def _polish(img: np.ndarray, cam: Camera, model: BoardModel, g: _Grow, K: int, p: DetectorParams,
            med_contrast: float | None, passes: int = 2) -> None:
    """Re-sample every accepted dot around its refined centre with homographies fitted to
    all refined neighbours, then drop dots that disagree with their neighbours
    (leave-one-out prediction)."""
    for _ in range(passes):
        idx = np.array(sorted(g.xy), int)
        xn = to_normalized(cam, np.array([g.xy[k] for k in idx]))
        Hg = fit_homography(model.uv[idx], xn)
        if Hg is None:
            return
        Hs = local_homographies(model, idx, model.ij[idx], model.uv[idx], xn, Hg)
        # start the rays at the current centre (board plane, through the local homography)
        c_uv = apply_h_batch(np.linalg.inv(Hs), xn[:, None, :])[:, 0]
        ds, ok, reasons = _measure_at(img, cam, model, idx, Hs, c_uv, K, p, med_contrast)
        g.keep(ds, idx, ok, reasons)
        if len(g.xy) < 4:
            return
    idx = np.array(sorted(g.xy), int)
    xy = np.array([g.xy[k] for k in idx])
    xn = to_normalized(cam, xy)
    Hg = fit_homography(model.uv[idx], xn)
    if Hg is None:
        return
    Hl = local_homographies(model, idx, model.ij[idx], model.uv[idx], xn, Hg, exclude_self=True)
    pred = to_pixels(cam, apply_h_batch(Hl, model.uv[idx][:, None, :])[:, 0])
    err = np.linalg.norm(pred - xy, axis=1)
    tol = p.loo_tol_pitch * _pitch_px(Hl, model, idx, cam)
    for n, k in enumerate(idx):
        if err[n] > tol[n]:
            g.keep(_dotset_one(g, int(k)), np.array([k]), np.array([False]),
                   [f"{err[n]:.2f} px off the position its neighbours predict "
                    f"(> {p.loo_tol_pitch:g} pitch = {tol[n]:.2f} px): wrong dot or a blob"])


def _dotset_one(g: _Grow, k: int) -> DotSet:
    return DotSet(np.zeros((1, 2), int), g.xy[k][None], np.array([g.sigma[k]]), g.edges[k][None],
                  g.ratio[k][None], np.array([g.n[k]]), np.array([g.contrast[k]]))


def _measure_at(img: np.ndarray, cam: Camera, model: BoardModel, idx: np.ndarray, Hs: np.ndarray,
                c_uv: np.ndarray, K: int, p: DetectorParams, med_contrast: float | None
                ) -> tuple[DotSet, np.ndarray, list[str]]:
    """Like :func:`measure_dots` with rays from ``c_uv``; the conic is centred on the design dot."""
    rs = sample_rays(img, cam, model, c_uv, Hs, K, p)
    xy_e, _, contrast, asym = edge_points(rs, level_tol=p.level_tol)
    med = np.nanmedian(contrast) if med_contrast is None else med_contrast
    good = np.isfinite(contrast) & (contrast >= p.ray_contrast_min * med) & _symmetric(asym, p)
    xy_e = np.where(good[..., None], xy_e, np.nan)
    return _fit_from_edges(cam, model, idx, Hs, xy_e, p, np.where(good, contrast, np.nan), rs.valid)


# --------------------------------------------------------------------------- arm marks


def _intersect_lines(l1: np.ndarray, l2: np.ndarray) -> np.ndarray:
    p = np.cross(l1, l2)
    return p[:2] / p[2]


def diagonal_center(corners_xn: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals (0–2, 1–3) of a quadrilateral (4, 2): the image of the
    centre of the square (a projective invariant)."""
    h = np.concatenate([corners_xn, np.ones((4, 1))], 1)
    return _intersect_lines(np.cross(h[0], h[2]), np.cross(h[1], h[3]))


def refine_marker_corners(img: np.ndarray, cam: Camera, corners_px: np.ndarray, n_cells: int,
                          p: DetectorParams, iterations: int = 4) -> tuple[np.ndarray, float, str]:
    """Re-locate a marker's outer corners as intersections of lines fitted to its outer
    border edges (edge points by the area rule, in undistorted coordinates), iterated from
    the ArUco corners (which can be pixels off on small markers).

    Returns (corners (4, 2) px, σ of the centre (px, per coordinate), method). The σ is
    propagated from the offset and angle of the four border lines to the diagonal
    intersection (:func:`center_covariance`), each line's residual variance inflated for
    the correlation of neighbouring edge points. Falls back to the ArUco corners (σ
    ``mark_sigma_default_px``) when the outside of the border has too little contrast.
    """
    corners = np.asarray(corners_px, float)
    sigma = p.mark_sigma_default_px
    side_px = float(np.mean(np.linalg.norm(np.roll(corners, -1, 0) - corners, axis=1)))
    cell_px = side_px / n_cells
    for _ in range(iterations):
        res = _border_lines(img, cam, corners, cell_px, p)
        if res is None:
            return np.asarray(corners_px, float), p.mark_sigma_default_px, "aruco"
        new, sigma = res
        if np.max(np.linalg.norm(new - np.asarray(corners_px, float), axis=1)) > 0.6 * cell_px:
            return np.asarray(corners_px, float), p.mark_sigma_default_px, "aruco"
        moved = float(np.max(np.linalg.norm(new - corners, axis=1)))
        corners = new
        if moved < 0.005:
            break
    return corners, sigma, "border lines"


def _border_lines(img: np.ndarray, cam: Camera, corners_px: np.ndarray, cell_px: float, p: DetectorParams
                  ) -> tuple[np.ndarray, float] | None:
    """One pass of :func:`refine_marker_corners`: (corners, σ of the centre) or None."""
    xn_c = to_normalized(cam, corners_px)
    Hm = fit_homography(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float), xn_c)
    side_px = float(np.mean(np.linalg.norm(np.roll(corners_px, -1, 0) - corners_px, axis=1)))
    # the window stays inside the black border cell (inwards) and is symmetric about the edge
    w_px = float(min(p.mark_window_cells * cell_px, p.edge_window_max_px))
    if Hm is None or w_px < 1.0:
        return None
    w = w_px / side_px                          # window half-width in marker units
    n_along = int(np.clip(round(side_px * 0.7), 8, 200))
    s = np.linspace(0.15, 0.85, n_along)
    M = int(np.ceil(2 * w_px / p.sample_step_px)) + 1
    t = np.linspace(-w, w, M)
    # sides: (start, end, outward normal) in the unit square (x right, y down as the ArUco order)
    sides = [((0, 0), (1, 0), (0, -1)), ((1, 0), (1, 1), (1, 0)), ((1, 1), (0, 1), (0, 1)), ((0, 1), (0, 0), (-1, 0))]
    fits: list[_LineFit] = []
    h, wd = img.shape
    for a, b, nrm in sides:
        a, b, nrm = np.array(a, float), np.array(b, float), np.array(nrm, float)
        base = a[None] + s[:, None] * (b - a)[None]                     # (L, 2)
        pts = base[:, None, :] + t[None, :, None] * nrm[None, None, :]  # (L, M, 2): inside → outside
        px = to_pixels(cam, apply_h(Hm, pts))
        if not np.all((px[..., 0] >= 1) & (px[..., 0] <= wd - 2) & (px[..., 1] >= 1) & (px[..., 1] <= h - 2)):
            return None
        vals = cv2.remap(np.ascontiguousarray(img, np.float32), px[..., 0].astype(np.float32),
                         px[..., 1].astype(np.float32), cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE).astype(float)
        rho = np.broadcast_to(t * side_px, vals.shape)
        rs = RaySamples(px[None], vals[None], rho[None], np.ones((1, len(s)), bool))
        xy_e, _, contrast, _ = edge_points(rs, smooth=False)
        xy_e, contrast = xy_e[0], contrast[0]
        with np.errstate(invalid="ignore"):
            med = np.nanmedian(contrast) if np.any(np.isfinite(contrast)) else np.nan
        if not np.isfinite(med) or med <= 0:
            return None
        good = np.isfinite(contrast) & (contrast >= p.ray_contrast_min * med)
        if good.sum() < 0.5 * len(s):
            return None
        q = to_normalized(cam, xy_e[good])
        # total least squares line, trimmed
        for _ in range(3):
            c = q.mean(0)
            _, _, Vt = np.linalg.svd(q - c)
            nvec = Vt[1]
            r = (q - c) @ nvec
            sr = 1.4826 * np.median(np.abs(r)) + 1e-12
            keep = np.abs(r) <= 3.5 * sr
            if keep.all() or keep.sum() < 4:
                break
            q = q[keep]
        # the points kept (in their order along the side) against the line
        fits.append(_LineFit(c, nvec, (q - c) @ np.array([-nvec[1], nvec[0]]), (q - c) @ nvec))
    lines = np.array([f.line for f in fits])
    C = np.array([_intersect_lines(lines[k - 1], lines[k]) for k in range(4)])   # corner k between side k−1 and k
    cov = center_covariance(fits)
    sigma = max(float(np.sqrt(0.5 * (cam.fx ** 2 * cov[0, 0] + cam.fy ** 2 * cov[1, 1]))), p.sigma_floor_px)
    return to_pixels(cam, C), sigma


@dataclass(frozen=True)
class _LineFit:
    """A total-least-squares line through a marker side's edge points (normalized coordinates).

    Attributes
    ----------
    c : (2,) centroid of the points kept
    n : (2,) unit normal
    along : (L,) position of each point along the line, from ``c``
    r : (L,) residual of each point (signed distance), in the order of the points along the side
    """

    c: np.ndarray
    n: np.ndarray
    along: np.ndarray
    r: np.ndarray

    @property
    def line(self) -> np.ndarray:
        return np.array([self.n[0], self.n[1], -self.n @ self.c])

    def variances(self) -> tuple[float, float]:
        """(var offset, var angle) of the line, normalized units and rad².

        The residual variance ``s² = Σr² / (L − 2)`` is inflated by ``(1 + ρ)/(1 − ρ)``, ρ the
        lag-1 autocorrelation of the residuals along the side (clipped to [0, 0.95]): neighbouring
        edge points share pixels, blur and shading, so they are not independent, and a
        systematic wiggle of the edge (ρ → 1) shifts the line as a whole."""
        L = len(self.r)
        s2 = float(np.sum(self.r ** 2)) / max(L - 2, 1)
        rc = self.r - self.r.mean()
        den = float(np.sum(rc ** 2))
        rho = float(np.sum(rc[1:] * rc[:-1]) / den) if den > 0 and L > 2 else 0.0
        rho = min(max(rho, 0.0), 0.95)
        s2 *= (1 + rho) / (1 - rho)
        return s2 / max(L, 1), s2 / max(float(np.sum(self.along ** 2)), 1e-30)

    def moved(self, d: float, phi: float) -> np.ndarray:
        """The line shifted by ``d`` along its normal and turned by ``phi`` (rad) about ``c``."""
        cs, sn = np.cos(phi), np.sin(phi)
        n = np.array([cs * self.n[0] - sn * self.n[1], sn * self.n[0] + cs * self.n[1]])
        c = self.c + d * self.n
        return np.array([n[0], n[1], -n @ c])


def _center_of_lines(lines: np.ndarray) -> np.ndarray:
    """Diagonal intersection of the quadrilateral bounded by four lines (4, 3), side k between
    corners k and k+1."""
    C = np.array([_intersect_lines(lines[k - 1], lines[k]) for k in range(4)])
    return diagonal_center(C)


def center_covariance(fits: Sequence[_LineFit], step: float = 1e-6) -> np.ndarray:
    """(2, 2) covariance of the marker centre (normalized coordinates) propagated from the
    offset and angle of each side's line (independent between sides; offset and angle of
    one line are uncorrelated about its centroid), by central differences."""
    base = np.array([f.line for f in fits])
    cov = np.zeros((2, 2))
    for k, f in enumerate(fits):
        var_d, var_phi = f.variances()
        for (d, phi), var in (((step, 0.0), var_d), ((0.0, step), var_phi)):
            lp, lm = base.copy(), base.copy()
            lp[k], lm[k] = f.moved(d, phi), f.moved(-d, -phi)
            g = (_center_of_lines(lp) - _center_of_lines(lm)) / (2 * step)
            cov += var * np.outer(g, g)
    return cov


def detect_arm_mark(img: np.ndarray, cam: Camera, mark: ArmMarkModel, hit: MarkerHit, p: DetectorParams) -> MarkDetection:
    """Centre of an arm mark: diagonal intersection of its refined corners (undistorted)."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, mark.dictionary))
    corners, sigma, method = refine_marker_corners(img, cam, hit.corners, d.markerSize + 2, p)
    c = to_pixels(cam, diagonal_center(to_normalized(cam, corners)))
    return MarkDetection(mark.name, mark.id, c, sigma, corners, method)


# --------------------------------------------------------------------------- one image


@_quiet
def detect_image(img: np.ndarray, image: str, cam: Camera, boards: Sequence[BoardModel],
                 arm_marks: Sequence[ArmMarkModel], p: DetectorParams, quick: bool = False) -> ImageDetection:
    """Detect the boards' dots and the arm marks in one image.

    Parameters
    ----------
    img : (H, W) float32 image in [0, 1]
    image : str
        Its path relative to the session (for the reasons).
    cam : Camera
        Camera model used for the distortion (nominal, or a prefit).
    quick : bool
        A first pass (see :func:`detect_board`).
    """
    det = ImageDetection(image)
    u8 = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    dicts = {b.dictionary for b in boards} | {m.dictionary for m in arm_marks}
    hits = detect_aruco(u8, dicts)
    hits += retry_shadowed_marks(u8, hits, arm_marks)
    owner: dict[tuple[str, int], tuple[str, str]] = {}
    for b in boards:
        for i in b.marker_ids:
            owner[(b.dictionary, i)] = ("board", b.name)
    for m in arm_marks:
        owner[(m.dictionary, m.id)] = ("mark", m.name)
    seen: dict[tuple[str, int], int] = {}
    for h in hits:
        seen[(h.dictionary, h.id)] = seen.get((h.dictionary, h.id), 0) + 1
    by_board: dict[str, list[MarkerHit]] = {}
    by_mark: dict[str, MarkerHit] = {}
    for h in hits:
        key = (h.dictionary, h.id)
        kind, name = owner.get(key, ("", ""))
        det.markers.append({"id": h.id, "dictionary": h.dictionary, "owner": f"{kind} {name}".strip() or None,
                            "corners": h.corners.tolist()})
        if not kind:
            det.reject("marker", f"ArUco id {h.id} ({h.dictionary}) is not in the manifest", id=h.id)
        elif seen[key] > 1:
            det.reject("marker", f"ArUco id {h.id} seen {seen[key]} times in one image (ambiguous identity)", id=h.id)
        elif kind == "board":
            # ArUco's corners (pixels off on small markers) only start the board homography:
            # snap_homography pins it to the dots around the marker, so they are not refined
            # here (refining them cost a quarter of the detection and changed no dot by more
            # than 0.02 px on bench)
            by_board.setdefault(name, []).append(h)
        else:
            by_mark[name] = h
    for b in boards:
        if b.name not in by_board:
            continue
        bd = detect_board(img, cam, b, by_board[b.name], p, image, det, quick)
        det.boards[b.name] = bd
        if not bd.accepted:
            det.reject("board", bd.reason, board=b.name)
    lost = [b for b in boards if b.name not in by_board and b.placement is not None]
    pose = object_pose(cam, boards, det) if lost else None
    for b in lost if pose is not None else []:
        pred = predict_board(cam, b, pose, img.shape)
        if pred is None:
            continue
        H, seeds = pred
        bd = grow_board(img, cam, b, H, [], b.uv[seeds], seeds.tolist(), p, det,
                        BoardDetection(b.name, [], {}, H, None, False), quick)
        strays = [h.id for h in hits if (h.dictionary, h.id) not in owner
                  and _on_board(cam, b, bd, h.corners.mean(0))] if bd.accepted else []
        if strays:
            bd.accepted = False
            bd.reason = (f"its dots are where the other boards put them, but the markers on it carry ids "
                         f"{', '.join(map(str, sorted(strays)))}, not the manifest's: wrong marker ids in the manifest")
        det.boards[b.name] = bd
        if not bd.accepted:
            det.reject("board", f"no marker found; {bd.reason}", board=b.name)
    for m in arm_marks:
        if m.name in by_mark:
            det.marks[m.name] = detect_arm_mark(img, cam, m, by_mark[m.name], p)
    return det


def _on_board(cam: Camera, model: BoardModel, bd: BoardDetection, xy: np.ndarray) -> bool:
    """The image point ``xy`` (px) lies on the board's face (through its homography)."""
    if bd.H is None:
        return False
    uv = apply_h(np.linalg.inv(bd.H), to_normalized(cam, np.asarray(xy, float)[None]))[0]
    return bool(np.all(uv >= 0) and np.all(uv <= model.size_mm))


def object_pose(cam: Camera, boards: Sequence[BoardModel], det: ImageDetection, min_points: int = 8,
                max_rms_px: float = 2.0) -> tuple[np.ndarray, np.ndarray] | None:
    """The test object's pose in the camera from the boards already accepted in this image.

    The boards are one rigid object (their placements in the manifest), so the dots of the
    boards identified by their markers place the others. PnP (SQPnP, then Levenberg–Marquardt)
    with the camera as given.

    Returns
    -------
    (rvec (3,), tvec (3,)) object → camera (OpenCV), or None with fewer than ``min_points``
    dots or a reprojection RMS above ``max_rms_px``.
    """
    X, x = [], []
    for b in boards:
        bd = det.boards.get(b.name)
        if bd is None or not bd.accepted or bd.dots is None or b.placement is None:
            continue
        index = {(int(i), int(j)): k for k, (i, j) in enumerate(b.ij)}
        idx = np.array([index[(int(i), int(j))] for i, j in bd.dots.ij], int)
        X.append(b.object_points(idx))
        x.append(bd.dots.xy)
    if not X or sum(len(a) for a in X) < min_points:
        return None
    X, x = np.concatenate(X), np.concatenate(x)
    K, dist = cam.K, np.asarray(cam.dist, float)
    ok, rvec, tvec = cv2.solvePnP(X, x, K, dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(X, x, K, dist, rvec, tvec)
    proj = cv2.projectPoints(X, rvec, tvec, K, dist)[0].reshape(-1, 2)
    if float(np.sqrt(np.mean(np.sum((proj - x) ** 2, axis=1)))) > max_rms_px:
        return None
    return rvec.ravel(), tvec.ravel()


def predict_board(cam: Camera, model: BoardModel, pose: tuple[np.ndarray, np.ndarray], shape: tuple[int, int],
                  min_dots: int = 6, min_cos: float = 0.15) -> tuple[np.ndarray, np.ndarray] | None:
    """A board's homography and its dots inside the image, predicted through the object pose.

    Parameters
    ----------
    cam : the camera
    model : the board (with its placement)
    pose : (rvec, tvec) object → camera (:func:`object_pose`)
    shape : (H, W) of the image
    min_dots : fewest dots inside the image worth growing from
    min_cos : the board is skipped when seen more obliquely than this (cosine of the angle
        between its normal and the line of sight)

    Returns
    -------
    (H (3, 3) board mm → normalized image coordinates, indices (n,) of the dots predicted
    inside the image), or None.
    """
    R = cv2.Rodrigues(np.asarray(pose[0], float))[0]
    Xc = model.object_points() @ R.T + np.asarray(pose[1], float)
    o, u, v = model.placement
    n_c = R @ np.cross(u, v)
    centre = Xc.mean(axis=0)
    if np.any(Xc[:, 2] <= 0) or abs(float(n_c @ centre)) < min_cos * float(np.linalg.norm(centre)):
        return None
    xn = Xc[:, :2] / Xc[:, 2:3]
    px = to_pixels(cam, xn)
    h, w = shape
    inside = np.flatnonzero((px[:, 0] >= 2) & (px[:, 0] < w - 3) & (px[:, 1] >= 2) & (px[:, 1] < h - 3))
    if len(inside) < min_dots:
        return None
    Hb = fit_homography(model.uv, xn)
    return (Hb, inside) if Hb is not None else None


# --------------------------------------------------------------------------- overlay


def overlay(img: np.ndarray, det: ImageDetection, max_side: int = 1024) -> np.ndarray:
    """Downscaled BGR uint8 overlay: accepted dots (green), the boards' markers (blue),
    rejected boards' dots (orange), arm marks (magenta)."""
    h, w = img.shape
    s = min(1.0, max_side / max(h, w))
    small = cv2.resize(np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8), (max(1, round(w * s)), max(1, round(h * s))),
                       interpolation=cv2.INTER_AREA)
    out = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
    sh = 4
    def P(xy: np.ndarray) -> tuple[int, int]:
        return int(round((xy[0] + 0.5) * s * (1 << sh) - 0.5 * (1 << sh))), int(round((xy[1] + 0.5) * s * (1 << sh) - 0.5 * (1 << sh)))
    for m in det.markers:
        pts = np.array([[P(c) for c in m["corners"]]], np.int32)
        cv2.polylines(out, pts, True, (255, 128, 0) if m["owner"] else (0, 0, 255), 1, cv2.LINE_AA, sh)
    for bd in det.boards.values():
        if bd.dots is None:
            continue
        col = (0, 200, 0) if bd.accepted else (0, 140, 255)
        for xy in bd.dots.xy:
            cv2.circle(out, P(xy), int(3 * (1 << sh)), col, 1, cv2.LINE_AA, sh)
    for mk in det.marks.values():
        c = P(mk.xy)
        cv2.drawMarker(out, (c[0] >> sh, c[1] >> sh), (255, 0, 255), cv2.MARKER_CROSS, 12, 1)
        cv2.putText(out, mk.name, ((c[0] >> sh) + 6, (c[1] >> sh) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 0, 255), 1)
    return out
