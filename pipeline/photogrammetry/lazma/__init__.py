"""LAZMA-LR alignment: the GZU's offset from the window centre from two left images.

The reference image shows the GZU over the window centre (taken on the ground bench), the
control image the GZU at the control command. The window and the spacecraft do not move
between them, the GZU does. Two ways to measure its image motion:

* direct (intensity-based; needs no distinctive corners): in the part of the image where the
  GZU can be (rays through the volume around its design pose), the pixels that changed; a
  masked normalized cross-correlation for the coarse shift, ECC for an affine start, then
  inverse-compositional Lucas–Kanade of small patches, each with its structure tensor as its
  information (an edge measures the motion across itself only; ``direct_flow``);
* SIFT + sequential RANSAC that sets the static background aside, then Lucas–Kanade to
  sub-pixel with a forward–backward check (``match_gzu``; needs a textured GZU).

Either set of matches goes through the same OSKM geometry (``fit_motion``): the GZU moves
horizontally (a rotation about the vertical by the azimuth change plus a translation, the
same height); the points that move as its top face does (at the height of
``gzu_top_pskm_mm`` under the command) are found by RANSAC and fitted, the others (side
faces, the stem, shadows the arm casts, occlusion edges) set aside; optionally every point
gets its own height along its ray, the top-face points anchoring the scale that one camera
leaves free. The motion carries the GZU centre from the control pose back to the reference
pose; the final command moves the GZU by minus that offset.

References
----------
.. [1] Voronkov, Nikitin, Prokhorova, Elyashev (2018), Sovremennye problemy distantsionnogo
   zondirovaniya Zemli iz kosmosa 15(6), 180–187, DOI 10.21046/2070-7401-2018-15-6-180-187
   (IKI RAS: stereo photogrammetry of the Luna-Glob sampling arm's working area).
   Used here: the GZU aligned over the LAZMA-LR inlet from the left image at the control point
   matched to a reference image; the offset at the GZU's height gives the final command.
"""

from .anchored import AnchoredFit, fit_anchored, fit_fixed, halves_systematic, method_systematic
from .checked import LazmaInputs, align_checked, command_confirmed
from .combine import Combined, combine_with_marks, method_check, motion_of, systematic_parts
from .consistency import (
    ArmMarks,
    MarksSeen,
    checks_after,
    checks_before,
    control_position,
    gzu_order,
    same_view_check,
)
from .direct import PatchFlow, change_mask, coarse_shift, ecc_affine, gzu_volume_mask, patch_flow
from .geometry import (
    LazmaGeometry,
    backproject_to_plane,
    control_centre,
    final_command,
    fit_rigid_2d,
    lazma_geometry,
    match_covariance,
)
from .heights import (
    MotionFit,
    consensus_top_plane,
    fit_motion,
    geometry_at_heights,
    point_heights,
    rays_sub,
    top_cluster,
)
from .marks import MarkPoints, MarkSet, lazma_marks, mark_heights, marks_box, marks_search_box
from .region import expected_gzu_px, roi_from_difference
from .search import GzuSearch, direct_flow, equalize_blur, gzu_search
from .sift import GzuMatch, match_gzu
from .silhouette import image_noise
from .solve import (
    AlignOptions,
    LazmaSolution,
    PlacementCov,
    align_gzu,
    gzu_heights,
    lazma_search,
    measured_rms_px,
    method_summary,
    placement_covariance,
    plausibility,
    points_box,
    sift_crosscheck,
)

__all__ = [
    "control_position",
    "LazmaInputs",
    "align_checked",
    "command_confirmed",
    "AnchoredFit",
    "Combined",
    "MarkSet",
    "MarkPoints",
    "combine_with_marks",
    "fit_anchored",
    "fit_fixed",
    "halves_systematic",
    "lazma_marks",
    "mark_heights",
    "marks_box",
    "marks_search_box",
    "method_check",
    "method_systematic",
    "motion_of",
    "systematic_parts",
    "ArmMarks",
    "MarksSeen",
    "checks_after",
    "gzu_order",
    "same_view_check",
    "checks_before",
    "AlignOptions",
    "LazmaSolution",
    "PlacementCov",
    "align_gzu",
    "gzu_heights",
    "lazma_search",
    "measured_rms_px",
    "method_summary",
    "placement_covariance",
    "plausibility",
    "points_box",
    "sift_crosscheck",
    "GzuMatch",
    "GzuSearch",
    "LazmaGeometry",
    "MotionFit",
    "PatchFlow",
    "backproject_to_plane",
    "change_mask",
    "coarse_shift",
    "consensus_top_plane",
    "control_centre",
    "direct_flow",
    "ecc_affine",
    "equalize_blur",
    "image_noise",
    "expected_gzu_px",
    "final_command",
    "fit_motion",
    "fit_rigid_2d",
    "geometry_at_heights",
    "gzu_search",
    "gzu_volume_mask",
    "lazma_geometry",
    "match_covariance",
    "match_gzu",
    "patch_flow",
    "point_heights",
    "rays_sub",
    "roi_from_difference",
    "top_cluster",
]
