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
along the side (an edge wiggle from shading or blur does not average out over the points)."""

from .arm import center_covariance, detect_arm_mark, diagonal_center, refine_marker_corners
from .aruco import MarkerHit, detect_aruco, retry_blurred_markers, retry_shadowed_marks
from .boards import board_homography_from_markers, dark_blob_centres, detect_board, grow_board, snap_homography
from .dots import (
    ConicFit,
    RaySamples,
    edge_points,
    fit_conics,
    local_homographies,
    measure_dots,
    ray_count,
    sample_rays,
)
from .homography import apply_h, apply_h_batch, fit_homography, h_jacobian
from .image import detect_image, find_markers, object_pose, predict_board
from .models import (
    ArmMarkModel,
    BoardDetection,
    BoardModel,
    DetectorParams,
    DotSet,
    ImageDetection,
    MarkDetection,
    arm_mark_models,
    board_model,
    extended_ring,
    marker_corners_uv,
)
from .overlay import overlay

__all__ = [
    "ArmMarkModel",
    "BoardDetection",
    "BoardModel",
    "ConicFit",
    "DetectorParams",
    "DotSet",
    "ImageDetection",
    "MarkDetection",
    "MarkerHit",
    "RaySamples",
    "apply_h",
    "apply_h_batch",
    "arm_mark_models",
    "board_homography_from_markers",
    "board_model",
    "center_covariance",
    "dark_blob_centres",
    "detect_arm_mark",
    "detect_aruco",
    "detect_board",
    "detect_image",
    "diagonal_center",
    "edge_points",
    "extended_ring",
    "fit_conics",
    "find_markers",
    "fit_homography",
    "grow_board",
    "h_jacobian",
    "local_homographies",
    "marker_corners_uv",
    "measure_dots",
    "object_pose",
    "overlay",
    "predict_board",
    "ray_count",
    "refine_marker_corners",
    "retry_blurred_markers",
    "retry_shadowed_marks",
    "sample_rays",
    "snap_homography",
]
