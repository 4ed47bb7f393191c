"""``lazma.json`` (stage ``align_lazma``): the GZU's offset from the LAZMA-LR window centre at
the control point and the final command. Known fields are today's; the alignment rewrite
adds its own as optional fields."""

from __future__ import annotations

from typing import Any, Optional

from pipeline.artifacts.base import ArtifactModel, CommandRec, Mat, Num, Record, Vec2, Vec3


class MatchedPoints(Record):
    """Matched features, px: ``reference_px[i]`` ↔ ``control_px[i]``."""

    reference_px: list[Vec2]
    control_px: list[Vec2]
    height_oskm_mm: Optional[list[float]] = None
    """OSKM height of each point in the geometry (the top-face height for top-face points)."""
    surface: Optional[list[str]] = None
    """Where each point is taken to be: ``mark`` (an arm mark, its height known), ``top face``
    (held at the top-face height) or ``own height`` (its height fitted)."""


class Lazma(ArtifactModel):
    """``lazma.json``."""

    path = "lazma.json"
    image_shift_px: Vec2
    offset_oskm_mm: Vec2
    final_command: CommandRec
    sigma_mm: Num
    radius_3sigma_mm: Num = None
    cov_offset_mm: Optional[Mat] = None
    cov_placement_mm: Optional[Mat] = None
    cov_parts_mm: Optional[dict[str, Mat]] = None
    cov_offset_parts_mm: Optional[dict[str, Mat]] = None
    control_command: Optional[CommandRec] = None
    control_command_confirmed_mm: Num = None
    """How far (mm at the GZU) ``control_command`` could be from the command the control image was
    taken at and still pass: the refusal level of the absolute position check that decided
    (``control_command_check``: ``align_lazma.control_marks`` with the arm marks seen, else
    ``align_lazma.control_position``); null when neither could be made. The final command's σ
    holds only when the control image was taken at ``control_command``: an error of the command
    below this level is not seen, and the final command carries it whole."""
    control_command_check: Optional[str] = None
    control_point_oskm_mm: Optional[Vec3] = None
    window_centre_oskm_mm: Optional[Vec3] = None
    gzu_top_z_oskm_mm: Num = None
    rotation_deg: Num = None
    roi_px: Optional[list[float]] = None
    """GZU box in the reference image, inclusive px ``[x0, y0, x1, y1]``."""
    roi_source: Optional[str] = None
    method: Optional[str] = None
    n_candidates: Optional[int] = None
    n_inliers: Optional[int] = None
    fit_rms_mm: Num = None
    matched_points: Optional[MatchedPoints] = None
    details: Optional[dict[str, Any]] = None
    # the alignment of issue 12 (stage align_lazma)
    gzu_bottom_z_oskm_mm: Num = None
    geometry_model: Optional[str] = None
    """``top-face plane`` or ``per-point heights, top face held at gzu_top``."""
    methods: Optional[dict[str, Any]] = None
    """Per method (``direct``, ``sift``): offset_oskm_mm, sigma_match_mm, rotation_deg, n_points,
    n_used, residual_scale, geometry_model, final_command (+ n_candidates, n_static for direct),
    or ``{error}`` when the method found too little."""
    agreement: Optional[dict[str, Any]] = None
    """difference_mm, distance_sigma, max_sigma, agree (null without a SIFT result)."""
    search_centre_px: Optional[Vec2] = None
    residual_scale: Num = None
    # issue 21: the points' surfaces, the marks as a method, the σ's systematic part
    surfaces: Optional[dict[str, int]] = None
    """Points used, by surface (``mark``, ``top face``, ``own height``)."""
    systematic_mm: Optional[dict[str, float]] = None
    """Systematic σ (mm, per axis) of the offset by source: ``floor``, ``halves`` (the model on
    two halves of the points), ``marks_vs_points``, ``sift``, ``higher_face`` (without marks: a
    dense cluster of points above the held top face taken as the top face), and ``total``
    (quadrature)."""
    consistency: Optional[list[dict[str, Any]]] = None
    """The splits of the points (the halves; without marks also ``split: "higher face"``): split,
    difference_mm, sigma_difference_mm, systematic_mm and the split's own figures."""
