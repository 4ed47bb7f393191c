"""The survey DEM's settings (:class:`DemParams`: the stage ``build_dem``'s DEM parameters),
apart from :mod:`pipeline.photogrammetry.dem.survey`, which builds the DEM with them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class DemParams:
    """Settings of :func:`~pipeline.photogrammetry.dem.survey.build_survey_dem` (defaults = the shipped values).

    Attributes
    ----------
    cell_mm : float
        Cell size of the default grid (when the manifest gives none), mm.
    min_depth_mm : float
        Nearest scene depth the coarse range search considers, mm.
    coarse_factor : int
        Downsampling of the coarse range search.
    outlier_test : {"plane", "voxel"}
        The outlier test of the points: ``"plane"`` the local-plane consistency test in
        disparity space (:func:`pipeline.photogrammetry.dem.outliers.disparity_plane_outliers`),
        ``"voxel"`` the former open3d statistical outlier removal on the point cloud (it
        rejected whole faces seen at grazing angles, whose points are sparse in 3-D).
    outlier_window_px, outlier_k, outlier_floor_px : int, float, float
        The plane test: a pixel is rejected when its disparity departs from the least-squares
        plane of the other pixels of its ``outlier_window_px``² window by more than
        ``outlier_k`` standard deviations (the neighbours' scatter about their plane and the
        plane's error at the pixel, at least ``outlier_floor_px``).
    step_margin_px, step_px, step_reach_px : int, float, int
        Pixels within ``step_margin_px`` of the near side of a disparity step of more than
        ``step_px`` (across a hole: within ``step_reach_px``) are dropped
        (:func:`pipeline.photogrammetry.dem.outliers.step_edge_pixels`): the matcher carries a
        wall top's disparity a pixel or two across the step, which puts the top's height on
        cells over the wall's foot (on gzu_checker_small and gzu_stem_small cells 50–213 mm off).
    outlier_voxel_px, outlier_neighbors, outlier_std : float, int, float
        The voxel test: open3d statistical outlier removal on voxel means of the point cloud. The voxel
        edge is ``outlier_voxel_px`` pixel footprints (the median over the points near
        the grid of ``B / d``, mm per px), so the filter sees the same cloud density
        whatever the image size, focal length and distance: a fixed edge in mm thins a
        2048² cloud to ~6 points per voxel but leaves a 1024² one at ~1.5, where its
        16-neighbour distance statistics then reject whole sparsely sampled (oblique,
        far) surfaces instead of isolated points (issue #12: 0.94 completeness at 1024²).
        2.5 footprints is the former 2 mm edge on the 2048² bench sessions.
    jump_px : float
        Disparity jump (px) between neighbouring pixels treated as a depth discontinuity.
    bin_fallback_spread_mm : float
        A cell whose centre intersection fails keeps its robust point mean when the
        points spread less than this (mm) and there are at least ``bin_fallback_count``.
    seed_gap_mm : float
        A cell without points of its own keeps its centre intersection only within this
        height (mm) of the nearest cell's point mean that seeded it.
    spike_max_cells, spike_jump_mm : int, float
        Connected groups of at most ``spike_max_cells`` cells (neighbours connected when
        their heights differ by at most ``spike_jump_mm``) are spikes and become NaN.
    wall_jump_mm : float
        Cells whose 3×3 neighbourhood spans more than this (a vertical wall, e.g. the
        LAZMA box) get no height: at a wall the height at the centre flips between
        top and foot within the DEM's own X/Y uncertainty (~1 mm).
    fill_max_cells : int
        Largest hole (cells) filled by interpolation (flag 4); occluded holes stay NaN.
    occlusion_tol_mm : float
        Height margin of the line-of-sight test, mm (three times the typical height σ is
        added, so the surface's own noise does not count as an obstacle).
    shadow_ratio : float
        A pixel is in shadow when its smoothed intensity is below this fraction of the
        median intensity of the imaged surface.
    min_signal_z : float or None
        None (the default): no such test. Otherwise a pixel keeps no disparity when the
        rectified left image around it carries no epipolar signal above the image noise at
        this significance (standard deviations of the noise's share;
        :func:`pipeline.photogrammetry.dem.texture.signal_significance`, the noise estimated
        on the raw survey images), tested over the window of the DEM's σ map
        (:func:`sigma_scale_px`, twice the refinement's), or when the refinement's own window
        holds no signal at all (:func:`texture_support`). On a plain surface SGBM fills the
        disparity by its smoothness penalties, smoothly, so the disparity map's scatter (the σ)
        is small there, and biased: on the LAZMA box's grey top the cells kept were 2.0–4.5 mm
        low on average. Over the refinement's own window the test's sampling noise is as large as
        a weak texture's signal and it refuses a speckle of about half the pixels of a uniform
        weak texture (on ``bench/scenes/lowtex10_small.yaml`` completeness 0.975 → 0.61, though
        those cells had an honest σ); over twice that window 0.973. It is off by default: on a
        dim, flatly lit, weakly textured 16-bit render (``bench/scenes/lowtex10_flat16.yaml``) it
        refuses 74 % of the pixels (completeness 0.697 → 0.133, err/σ RMS 1.29 → 2.63), while
        without it the σ floor and the slopes' uncertainty keep the σ honest on every session
        measured (lowtex10_small err/σ 0.976 at completeness 0.975; BENCHMARKS.md, "Low texture").
    sigma_d_px : float
        A typical disparity precision, px, for the occlusion test's line-of-sight margin only
        (three height σ of it). The DEM's σ map measures the precision itself, pixel by
        pixel, on the disparity map (:mod:`pipeline.photogrammetry.dem.sigma`; its median,
        ``sigma_d_px_median`` in the stats, is 0.18 px on bench_small).
    grid_rows_margin_px : int
        With a DEM grid, only the rectified rows that can see it are matched and processed: the
        bands (``band_rows``) holding the rows of the coarse pass's disparities within
        :data:`~.survey.ROWS_MARGIN_CELLS` of the grid, widened by this many rows each side (more than the
        widest window after the matching: the plane test's 18 rows, the σ map's Gaussian); each
        band is matched as before, with the rows around it, so the disparities of those rows are
        the same; the other rows stay unknown. On the 2048² bench session 1280 of 2155 rows.
        Negative, or one band (``band_rows`` 0): every row.
    grid_cols_margin_px : int
        With a DEM grid, everything after SGBM (the left–right check, refinement, speckles, plane
        test, texture, σ maps, triangulation) runs on the left columns of the coarse pass's
        disparities within :data:`~.survey.ROWS_MARGIN_CELLS` of the grid (:func:`~.survey.grid_cols`), widened by
        this many columns each side; SGBM itself matches every column. On the 2048² bench session
        about 1650 of 2296 columns. Negative: every column.
    band_rows : int
        The full-resolution matching runs in bands of this many rows, each over the disparity
        range the coarse pass found in and near it (inside the DEM grid), not the whole pair's
        range (:func:`pipeline.photogrammetry.dem.dense.band_ranges`): the ground recedes up the
        image, so a band spans a fraction of the range (on the 2048² bench session a third of the
        disparities searched). 0: one band over the pair's range.
    """

    cell_mm: float = 5.0
    min_depth_mm: float = 250.0
    coarse_factor: int = 4
    outlier_test: Literal["plane", "voxel"] = "plane"
    outlier_window_px: int = 9
    outlier_k: float = 5.0
    outlier_floor_px: float = 0.05
    step_margin_px: int = 2
    step_px: float = 4.0
    step_reach_px: int = 8
    outlier_voxel_px: float = 2.5
    outlier_neighbors: int = 16
    outlier_std: float = 3.0
    jump_px: float = 1.5
    bin_fallback_spread_mm: float = 2.0
    bin_fallback_count: int = 3
    bin_fallback_offset: float = 0.2
    seed_gap_mm: float = 25.0
    spike_max_cells: int = 12
    spike_jump_mm: float = 10.0
    wall_jump_mm: float = 30.0
    fill_max_cells: int = 25
    occlusion_tol_mm: float = 1.0
    shadow_ratio: float = 0.4
    min_signal_z: float | None = None
    sigma_d_px: float = 0.15
    band_rows: int = 256
    grid_rows_margin_px: int = 64
    grid_cols_margin_px: int = 64
