"""Arm marks: the ArUco corners re-located from lines fitted to the marker's outer border, the
diagonals intersected in undistorted coordinates, and the centre's covariance from the four lines.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.photogrammetry.geometry import Camera

from .aruco import MarkerHit
from .dots import RaySamples, edge_points
from .homography import apply_h, fit_homography
from .models import ArmMarkModel, DetectorParams, MarkDetection

# --------------------------------------------------------------------------- arm marks

_erf = np.frompyfunc(math.erf, 1, 1)
_erfc = np.frompyfunc(math.erfc, 1, 1)


def ndtr(a: np.ndarray | float) -> np.ndarray:
    """The standard normal CDF Φ (``scipy.special.ndtr``'s formula: ``½ + ½ erf(x/√2)`` near 0,
    ``½ erfc(|x|/√2)`` in the tails), from :mod:`math` so that detection imports no scipy (the
    worker processes start faster)."""
    x = np.asarray(a, float) * math.sqrt(0.5)
    z = np.abs(x)
    tail = 0.5 * np.asarray(_erfc(z), float)
    return np.where(z < math.sqrt(0.5), 0.5 + 0.5 * np.asarray(_erf(x), float), np.where(x > 0, 1.0 - tail, tail))


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of two 3-vectors, written out (the same products; ~10× faster on one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _intersect_lines(l1: np.ndarray, l2: np.ndarray) -> np.ndarray:
    p = _cross3(l1, l2)
    return p[:2] / p[2]


def diagonal_center(corners_xn: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals (0–2, 1–3) of a quadrilateral (4, 2): the image of the
    centre of the square (a projective invariant)."""
    h = np.concatenate([np.asarray(corners_xn, float), np.ones((4, 1))], 1)
    return _intersect_lines(_cross3(h[0], h[2]), _cross3(h[1], h[3]))


def refine_marker_corners(img: np.ndarray, cam: Camera, corners_px: np.ndarray, n_cells: int,
                          p: DetectorParams, iterations: int = 4) -> tuple[np.ndarray, float, str]:
    """Re-locate a marker's outer corners as intersections of lines fitted to its outer
    border edges (edge points by the area rule, in undistorted coordinates), iterated from
    the ArUco corners (which can be pixels off on small markers).

    Returns (corners (4, 2) px, σ of the centre (px, per coordinate), method). The σ is
    propagated from the offset and angle of the four border lines to the diagonal
    intersection (:func:`center_covariance`), each line's residual variance inflated for
    the correlation of neighbouring edge points, plus two errors of a whole side that its
    residuals cannot show (:class:`SideSystematics`): the pixel-lattice error of a side that
    runs along a pixel row, column or diagonal (:func:`lattice_sigma_px`) and the pull of the
    neighbouring edges' blur (:func:`neighbour_tail_sigma_px`). The refined border must be the one ArUco
    found (:func:`_same_border`: each side within ``0.6`` cell of ArUco's at its middle, a
    single ArUco corner may be off by more). Falls back to the ArUco corners when the outside
    of the border has too little contrast or the lines lock onto another edge; their centre
    then gets the σ ArUco's corners support, ``max(mark_sigma_default_px,
    mark_sigma_aruco_cells · cell)`` (:func:`aruco_center_sigma_px`).
    """
    aruco = np.asarray(corners_px, float)
    corners = aruco
    side_px = float(np.mean(np.linalg.norm(np.roll(aruco, -1, 0) - aruco, axis=1)))
    cell_px = side_px / n_cells
    fallback = (aruco, aruco_center_sigma_px(cell_px, p), "aruco")
    last = None
    for _ in range(iterations):
        res = _border_lines(img, cam, corners, cell_px, p)
        if res is None:
            return fallback
        new, last = res
        if not _same_border(new, aruco, cell_px):
            return fallback
        moved = float(np.max(np.linalg.norm(new - corners, axis=1)))
        corners = new
        if moved < 0.005:
            break
    assert last is not None
    return corners, _border_sigma(cam, cell_px, p, *last), "border lines"


def aruco_center_sigma_px(cell_px: float, p: DetectorParams) -> float:
    """σ (px, per coordinate) of a mark centre from ArUco's own corners, for a marker whose
    cells measure ``cell_px``.

    ArUco's sub-pixel corners are pulled by the nearby edges of the white margin on small or
    turned markers: on the registration marks of 24 rendered sessions (1042 marks, cells
    3.2–12 px) the centre from ArUco's corners missed the true one by 0.079 cells RMS, up to
    0.37 cells, and by 0.05–0.37 cells (0.2–1.24 px) in the seven marks whose border lines
    had not been accepted; a fixed 0.1 px claimed 10 σ for a 1.2 px miss.
    """
    return max(p.mark_sigma_default_px, p.mark_sigma_aruco_cells * cell_px)


def _same_border(new: np.ndarray, aruco: np.ndarray, cell_px: float, tol_cells: float = 0.6,
                 max_corner_cells: float = 1.5) -> bool:
    """The refined corners (4, 2) outline the border ArUco found (px, both).

    A line that locked onto another edge (the white margin's outer edge, a cell edge inside)
    sits a whole cell off ArUco's side along all of it; one of ArUco's corners pulled off by
    a nearby edge (a turned marker's pointed corner) moves the middle of its two sides by
    only half as much. So: the middle of each of ArUco's sides lies within ``tol_cells`` of
    the refined side's line, and no corner moved by more than ``max_corner_cells``.
    """
    if np.max(np.linalg.norm(new - aruco, axis=1)) > max_corner_cells * cell_px:
        return False
    for k in range(4):
        a, b = new[k], new[(k + 1) % 4]
        d = b - a
        n = np.array([-d[1], d[0]]) / (np.linalg.norm(d) + 1e-12)
        mid = 0.5 * (aruco[k] + aruco[(k + 1) % 4])
        if abs(float((mid - a) @ n)) > tol_cells * cell_px:
            return False
    return True


def _border_lines(img: np.ndarray, cam: Camera, corners_px: np.ndarray, cell_px: float, p: DetectorParams
                  ) -> tuple[np.ndarray, tuple[list[_LineFit], list[_SideSamples]]] | None:
    """One pass of :func:`refine_marker_corners`: the corners (4, 2) px where the four border
    lines meet, with the lines and what their σ needs (:func:`_border_sigma`), or None.

    The four sides are sampled at once (one remap, one :func:`~.dots.edge_points` call over
    their 4 × L profiles); each side's line is fitted on its own."""
    xn_c = cam.undistort_normalized(corners_px)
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
    a = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], float)
    b = np.array([(1, 0), (1, 1), (0, 1), (0, 0)], float)
    nrm = np.array([(0, -1), (1, 0), (0, 1), (-1, 0)], float)
    base = a[:, None] + s[None, :, None] * (b - a)[:, None]                     # (4, L, 2)
    pts = base[:, :, None, :] + t[None, None, :, None] * nrm[:, None, None, :]  # (4, L, M, 2): inside → outside
    px = cam.normalized_to_pixels(apply_h(Hm, pts))
    h, wd = img.shape
    if not np.all((px[..., 0] >= 1) & (px[..., 0] <= wd - 2) & (px[..., 1] >= 1) & (px[..., 1] <= h - 2)):
        return None
    n_side = len(s)
    vals = _remap_cubic(img, px[..., 0].reshape(4 * n_side, M), px[..., 1].reshape(4 * n_side, M)
                        ).astype(float).reshape(4, n_side, M)
    rho = np.broadcast_to(t * side_px, vals.shape)
    rs = RaySamples(px, vals, rho, np.ones((4, n_side), bool))
    xy_all, _, contrast_all, _ = edge_points(rs, smooth=False)
    fits: list[_LineFit] = []
    samples: list[_SideSamples] = []
    for k in range(4):
        xy_e, contrast = xy_all[k], contrast_all[k]
        with np.errstate(invalid="ignore"):
            med = np.nanmedian(contrast) if np.any(np.isfinite(contrast)) else np.nan
        if not np.isfinite(med) or med <= 0:
            return None
        good = np.isfinite(contrast) & (contrast >= p.ray_contrast_min * med)
        if good.sum() < 0.5 * len(s):
            return None
        q = cam.undistort_normalized(xy_e[good])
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
        mid = px[k, :, M // 2]                                          # the side's points on the edge, (L, 2) px
        samples.append(_SideSamples(vals[k][good], rho[k][good], t * side_px, mid[-1] - mid[0], w_px))
    lines = np.array([f.line for f in fits])
    C = np.array([_intersect_lines(lines[k - 1], lines[k]) for k in range(4)])   # corner k between side k−1 and k
    return cam.normalized_to_pixels(C), (fits, samples)


def _remap_cubic(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``cv2.remap(img as float32, x, y, INTER_CUBIC, BORDER_REPLICATE)`` at the points ``x, y`` (px, any
    shape, as float32 maps), from the image's crop around them: the same values bit for bit (the
    crop keeps every pixel the cubic kernel reads, and remap quantizes a float32 coordinate the same
    whether an integer is subtracted from it or not) without converting the whole image to
    float32 at each call (1.9 ms at 2048²; a registration image's three marks take up to twelve)."""
    xf, yf = x.astype(np.float32), y.astype(np.float32)
    h, w = img.shape[:2]
    x0 = max(int(np.floor(xf.min())) - 2, 0)
    y0 = max(int(np.floor(yf.min())) - 2, 0)
    x1 = min(int(np.floor(xf.max())) + 4, w)
    y1 = min(int(np.floor(yf.max())) + 4, h)
    crop = np.ascontiguousarray(img[y0:y1, x0:x1], np.float32)
    return cv2.remap(crop, xf - np.float32(x0), yf - np.float32(y0), cv2.INTER_CUBIC,
                     borderMode=cv2.BORDER_REPLICATE)


@dataclass(frozen=True)
class _SideSamples:
    """What a border side's systematic errors (:class:`SideSystematics`) are taken from: its
    usable profiles ``vals`` (N, M) at positions ``rho`` (N, M) px, the window's positions
    ``window`` (M,) px, the side's extent ``d_px`` (2,) px and the window's half-width, px."""

    vals: np.ndarray
    rho: np.ndarray
    window: np.ndarray
    d_px: np.ndarray
    w_px: float


def _border_sigma(cam: Camera, cell_px: float, p: DetectorParams, fits: list[_LineFit],
                  samples: list[_SideSamples]) -> float:
    """σ (px, per coordinate) of the centre of the refined border (:func:`center_covariance`),
    from the last pass's four lines and their sides' systematic errors."""
    systematics = []
    for sd in samples:
        blur = blur_sigma_px(float(np.median(edge_width_px(sd.vals, sd.rho))), sd.window)
        systematics.append(SideSystematics(lattice_sigma_px(lattice_sweep_px(sd.d_px), p),
                                           neighbour_tail_sigma_px(cell_px, sd.w_px, blur, p)))
    cov = center_covariance(fits, systematics, float(np.sqrt(cam.fx * cam.fy)))
    return max(float(np.sqrt(0.5 * (cam.fx ** 2 * cov[0, 0] + cam.fy ** 2 * cov[1, 1]))), p.sigma_floor_px)


def edge_width_px(vals: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Width of dark → bright edges as measured in their window: ``√π ∫ q (1 − q) dρ``, ``q``
    each profile normalized to 1 at its window start and 0 at its end (the levels as
    :func:`~.dots.edge_points` takes them).

    For a step blurred by a Gaussian of σ this is σ when the window holds the blur, less in a
    narrower window (the levels at its ends are not yet the step's): 0.71 σ in ±1.5 σ; see
    :func:`blur_sigma_px`.

    Parameters
    ----------
    vals : (N, M) grey values along N profiles, inside → outside
    rho : (N, M) position along each profile, px

    Returns
    -------
    (N,) width, px (NaN for a profile without contrast)
    """
    n_end = max(2, vals.shape[1] // 8)
    i_in = vals[:, :n_end].mean(1)
    i_out = vals[:, -n_end:].mean(1)
    contrast = i_out - i_in
    with np.errstate(invalid="ignore", divide="ignore"):
        q = np.clip((i_out[:, None] - vals) / np.where(np.abs(contrast) > 1e-9, contrast, np.nan)[:, None], 0.0, 1.0)
    g = q * (1 - q)
    return np.sqrt(np.pi) * np.sum(0.5 * (g[:, 1:] + g[:, :-1]) * np.diff(rho, axis=1), axis=1)


def blur_sigma_px(width_px: float, rho: np.ndarray, iterations: int = 30) -> float:
    """σ (px) of the Gaussian blur of a step centred in the window ``rho`` (M,) px whose
    :func:`edge_width_px` is ``width_px``: the window's truncation undone, by fixed-point
    iteration on the model step sampled like the data (at most twice the window's half-width)."""
    if not (width_px > 0 and np.isfinite(width_px)):
        return float("nan")
    cap = float(np.max(np.abs(rho)))
    sigma = width_px
    for _ in range(iterations):
        model = float(edge_width_px(ndtr(rho[None] / sigma), rho[None])[0])
        new = min(sigma * width_px / max(model, 1e-12), 2.0 * cap)
        if abs(new - sigma) < 1e-4 * sigma:
            return new
        sigma = new
    return sigma


def lattice_sweep_px(d_px: np.ndarray) -> float:
    """How far (px) a side spanning ``d_px`` (2,) sweeps across the nearest direction of the
    pixel lattice along which every point meets the lattice at the same phase: a row or a
    column (its extent across it, ``min(|dx|, |dy|)``) or a diagonal (``||dx| − |dy||``,
    in units of the diagonal lattice's spacing)."""
    a, b = sorted((abs(float(d_px[0])), abs(float(d_px[1]))))
    return min(a, b - a)


def lattice_sigma_px(sweep_px: float, p: DetectorParams) -> float:
    """σ (px) of the error at each end of a side from the pixel sampling of its edge, for a side
    that sweeps ``sweep_px`` across the nearest lattice direction (:func:`lattice_sweep_px`).

    The area rule's edge carries an error that depends on the edge's phase against the pixel
    lattice. Along a side that sweeps a pixel or more, the phases vary: the error averages
    out and what is left shows in the residuals. Along a side aligned with a row, a column or a
    diagonal, every point has the same phase: the whole side is off, and its residuals are the
    smallest of all. ``mark_lattice_px`` (at no sweep), tapering linearly to nothing at a sweep
    of ``mark_lattice_sweep_px``.
    """
    if p.mark_lattice_sweep_px <= 0:
        return 0.0
    return p.mark_lattice_px * max(0.0, 1.0 - sweep_px / p.mark_lattice_sweep_px)


def neighbour_tail_sigma_px(cell_px: float, w_px: float, blur_px: float, p: DetectorParams) -> float:
    """σ (px) of an offset of a side's edge from the blur of the neighbouring edges reaching into
    its window: the marker's bits one cell inside the border, the white margin's outer edge one
    cell outside.

    A step of contrast ``ΔI`` at ``D = cell_px`` from the edge, blurred by a Gaussian of ``σ_e =
    blur_px`` (:func:`blur_sigma_px`), adds a fraction ``Φ(−(D − w)/σ_e)`` of ``ΔI`` at the end of
    the window of half-width ``w = w_px``, which moves the area-rule edge by up to ``w`` times that
    fraction of the edge's contrast. The neighbour's contrast (bits, plate, background) is not
    known and of the order of the edge's, so: ``mark_neighbour_k · w · Φ(−(D − w)/σ_e)``. The
    error is common to the stretch of the side the neighbour runs along: the residuals do not
    show it.
    """
    if not (blur_px > 0 and np.isfinite(blur_px)):
        return 0.0
    return p.mark_neighbour_k * w_px * float(ndtr(-(cell_px - w_px) / blur_px))


@dataclass(frozen=True)
class SideSystematics:
    """Errors of one border side that its edge points' residuals cannot show.

    Attributes
    ----------
    end_px : float
        σ (px) of the error at each end of the fitted stretch, independent between the ends
        (:func:`lattice_sigma_px`): it moves the line's offset and turns it.
    offset_px : float
        σ (px) of an offset common to the whole side (:func:`neighbour_tail_sigma_px`).
    """

    end_px: float = 0.0
    offset_px: float = 0.0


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


def center_covariance(fits: Sequence[_LineFit], systematics: Sequence[SideSystematics] | None = None,
                      px_per_unit: float = 1.0, step: float = 1e-6) -> np.ndarray:
    """(2, 2) covariance of the marker centre (normalized coordinates) propagated from the
    offset and angle of each side's line (independent between sides; offset and angle of
    one line are uncorrelated about its centroid), by central differences.

    Parameters
    ----------
    fits : the four sides' line fits, normalized coordinates
    systematics : per side, errors its residuals cannot show (px), or None: an error
        ``end_px`` at each end of the fitted stretch (length ``ℓ``) adds ``end_px²/2`` to the
        offset variance and ``2 end_px²/ℓ²`` to the angle variance; ``offset_px`` adds
        ``offset_px²`` to the offset variance
    px_per_unit : focal length (px) converting those σ to normalized units
    """
    base = np.array([f.line for f in fits])
    cov = np.zeros((2, 2))
    for k, f in enumerate(fits):
        var_d, var_phi = f.variances()
        if systematics is not None:
            e, o = systematics[k].end_px / px_per_unit, systematics[k].offset_px / px_per_unit
            ell = float(np.ptp(f.along)) if len(f.along) else 0.0
            var_d += 0.5 * e * e + o * o
            var_phi += 2.0 * e * e / max(ell * ell, 1e-30) if e > 0 else 0.0
        for (d, phi), var in (((step, 0.0), var_d), ((0.0, step), var_phi)):
            lp, lm = base.copy(), base.copy()
            lp[k], lm[k] = f.moved(d, phi), f.moved(-d, -phi)
            g = (_center_of_lines(lp) - _center_of_lines(lm)) / (2 * step)
            cov += var * np.outer(g, g)
    return cov


def detect_arm_mark(img: np.ndarray, cam: Camera, mark: ArmMarkModel, hit: MarkerHit,
                    p: DetectorParams) -> MarkDetection:
    """Centre of an arm mark: diagonal intersection of its refined corners (undistorted)."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, mark.dictionary))
    corners, sigma, method = refine_marker_corners(img, cam, hit.corners, d.markerSize + 2, p)
    c = cam.normalized_to_pixels(diagonal_center(cam.undistort_normalized(corners)))
    return MarkDetection(mark.name, mark.id, c, sigma, corners, method)


