"""The test object's and the arm's mark models (from the manifest), the detector's settings, and the
detection records (dots per board, arm marks, one image).
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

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
        if self.placement is None:
            raise ValueError(f"board {self.name}: no placement in the test object's frame")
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
    mark_sigma_default_px : float
        Lower bound of the σ (px) of an arm mark's centre taken from ArUco's corners (when its
        border lines are not usable).
    mark_sigma_aruco_cells : float
        σ of such a centre in cells of the marker (see
        :func:`pipeline.photogrammetry.marks.arm.aruco_center_sigma_px`).
    mark_window_cells : float
        Half-width of the edge window across an arm mark's border, in cells.
    mark_lattice_px : float
        σ (px) of the error at each end of an arm mark's border side that runs along a pixel
        row, column or diagonal, from the pixel sampling of its edge (see
        :func:`pipeline.photogrammetry.marks.arm.lattice_sigma_px`). Measured with
        bench/mark_sigma.py on bench_small, its blurred copy, dim16, wide_lowsun, dict5x5,
        gzu_checker_small and gzu_stem_small: the 90 sides that sweep less than 0.1 px are off
        their true border by 0.098 px RMS (end errors of 0.14 px); the 86 marks with a side
        sweeping less than ``mark_lattice_sweep_px`` miss by 0.103 px per coordinate RMS,
        err/σ RMS 2.05 (max 7.2) with the residuals' σ alone, 1.02 (max 2.95) with this. That
        is our renderer's 2×2 supersampling of edge pixels: rendered 4×4
        (bench/scenes/bench_small_ss4.yaml), such marks miss by 0.026 px and this σ is twice
        too large (err/σ RMS 0.48); lower it for a sensor that samples its edges finer.
    mark_lattice_sweep_px : float
        ... tapering to nothing for a side that sweeps this far across that direction (px):
        the sides sweeping 0.25–0.5 px are off by 0.052 px RMS, 0.5–1 px by 0.027 px, which
        their residuals' σ covers.
    mark_neighbour_k : float
        Scale of the σ of a border side's offset from the blur of the neighbouring edges (the
        bits inside, the margin's outer edge outside) reaching into its window (see
        :func:`pipeline.photogrammetry.marks.arm.neighbour_tail_sigma_px`). The sides sweeping
        1 px or more are off by 0.026–0.059 px RMS on the blurred sessions (PSF 1–1.2 px:
        dim16, gzu_checker_small, gzu_stem_small, blurred bench_small), 0.012–0.016 px on the
        sharp ones; 0.6 brings the blurred sessions' err/σ RMS to 0.99, 0.94, 0.94, 0.83
        (1.92, 1.76, 2.02, 1.62 without; 0.8 and 1 give 0.77–0.91 and 0.72–0.85), and
        gzu_stripes_small's, not used to choose it, to 0.96 (1.55).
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
    mark_sigma_aruco_cells: float = 0.15
    mark_window_cells: float = 0.5
    mark_lattice_px: float = 0.15
    mark_lattice_sweep_px: float = 0.5
    mark_neighbour_k: float = 0.6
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
    median_contrast: float | None = None
    """The board's reference Weber contrast (median of the first ring of dots measured): the
    rays of every later dot are judged against it."""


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


