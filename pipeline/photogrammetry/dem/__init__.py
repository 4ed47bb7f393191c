"""The survey DEM: dense stereo matching of the survey pair and the regular OSKM grid built from it.

Modules
-------
``dense``
    Rectification, SGBM matching both ways, left-right check, sub-pixel refinement, speckles.
``texture``
    The image noise and the texture the matching windows carry (what the images can resolve).
``outliers``
    The local-plane and depth-step tests on the disparity map, the voxel test on the points.
``grid``
    :class:`DemGrid` (the grid convention, flags, file round trip) and binning of points.
``cells``
    Heights at the cell centres, hole filling, occlusion and wall cells.
``sigma``
    The per-cell height σ model.
``products``
    Sampling, statistics, mesh, orthoimage.
``survey``
    :func:`build_survey_dem`, which runs all of the above on the survey pair.

The names below are the package's public interface (stages, QA and bench import them from here).
"""

from pipeline.photogrammetry.dem.cells import (
    bilinear_nan,
    fill_holes,
    heights_at_centres,
    occluded_from,
    remove_dem_speckles,
)
from pipeline.photogrammetry.dem.grid import FLAG_FILLED, FLAG_MEANINGS, FLAG_OCCLUDED, FLAG_SHADOW, CellStats, DemGrid
from pipeline.photogrammetry.dem.params import DemParams
from pipeline.photogrammetry.dem.products import finite_stats, grid_mesh, orthoimage, project_cells, sample_dem
from pipeline.photogrammetry.dem.survey import (
    build_survey_dem,
    disparity_precision,
    scene_disparity_range,
    texture_support,
)

__all__ = [
    "FLAG_FILLED",
    "FLAG_MEANINGS",
    "FLAG_OCCLUDED",
    "FLAG_SHADOW",
    "CellStats",
    "DemGrid",
    "DemParams",
    "bilinear_nan",
    "build_survey_dem",
    "disparity_precision",
    "fill_holes",
    "finite_stats",
    "grid_mesh",
    "heights_at_centres",
    "occluded_from",
    "orthoimage",
    "project_cells",
    "remove_dem_speckles",
    "sample_dem",
    "scene_disparity_range",
    "texture_support",
]
