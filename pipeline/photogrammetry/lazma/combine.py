"""The LAZMA alignment's methods put together, and its σ's systematic part measured from its own
internal consistency.

* With at least two arm marks seen in both images (``lazma_marks``), the GZU's points (the
  direct method's patches) are fitted together with the marks (``fit_anchored``): the marks'
  known heights fix the scale, each point is on the top face or at a height of its own. The
  result is a :class:`MotionFit` over the joined points (marks first), so the chain's
  propagation and the report take it as they take the direct method's.
* The systematic part of the offset's σ (per axis, in quadrature): a floor (the stage's
  ``systematic_mm``), and every error the data can show: the same model on two halves of the
  points (``halves_systematic``), the marks alone against the points alone at their heights,
  SIFT against the result; without marks, the points held on the top face taken to be below it
  and a dense cluster of points above them to be the top face (``higher_face_systematic``: one
  camera fixes the motion only up to a scale). Each comparison is also one check record (``method_check``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.artifacts.base import CheckRec
from pipeline.photogrammetry.checks import at_most, skipped
from pipeline.photogrammetry.kinematics import Command
from pipeline.photogrammetry.rig import Registration, Rig

from .anchored import (
    SURFACE_MARK,
    SURFACE_OWN,
    SURFACE_TOP,
    combination_systematic,
    fit_anchored,
    fit_fixed,
    halves_systematic,
    higher_face_systematic,
    method_systematic,
)
from .direct import PatchFlow
from .geometry import _rot2, control_centre
from .heights import MotionFit
from .marks import MarkPoints


@dataclass(frozen=True)
class Combined:
    """The points the result is fitted to, and the fit.

    Attributes
    ----------
    points : PatchFlow
        The points (marks first, then the direct method's patches); ``method`` names the sources.
    fit : MotionFit
        Over ``points``.
    surface : (N,) array of str
        ``mark``, ``top face`` or ``own height`` per point.
    free : (N,) bool array
        Points whose height was fitted (``own height``).
    marks_only : dict or None
        The marks alone: offset_oskm_mm, cov_offset_mm, sigma_match_mm, n_marks, names, rms.
    points_only : dict or None
        The GZU points alone at the heights the combined fit gave them (free ones fitted again).
    points_fit : MotionFit or None
        That fit of the GZU points alone (its ``used``: the top-face points), for checks that
        compare the marks with the motion the GZU's own points show.
    """

    points: PatchFlow
    fit: MotionFit
    surface: np.ndarray
    free: np.ndarray
    marks_only: dict | None
    points_only: dict | None
    points_fit: MotionFit | None = None


def motion_of(fit: MotionFit, control: Command, reg: Registration) -> np.ndarray:
    """(θ, tx, ty) of a fit about the vertical through the control centre (the fits' parameters)."""
    pv = control_centre(control, reg)[:2]
    g = fit.geometry
    return np.array([g.theta_rad, *(g.tau_mm - pv + _rot2(g.theta_rad) @ pv)])


def _summary(off: np.ndarray, cov: np.ndarray, rms: float, **extra) -> dict:
    return {"offset_oskm_mm": off, "cov_offset_mm": cov, "sigma_match_mm": math.sqrt(max(float(np.trace(cov)), 0.0)),
            "residual_scale": rms, **extra}


def combine_with_marks(flow: PatchFlow, marks: MarkPoints, direct: MotionFit, rig: Rig, reg: Registration,
                       control: Command, z_top: float) -> Combined:
    """The direct method's patches and the marks fitted together (see the module's comment);
    with fewer than two marks, the direct fit as it is (every point on the top face)."""
    n_m = len(marks.names)
    m0 = motion_of(direct, control, reg)
    if n_m < 2:
        n = len(flow.uv_ref)
        surface = np.where(direct.top, SURFACE_TOP, SURFACE_OWN)
        free = ~direct.top
        return Combined(flow, direct, surface, free, None, None)
    zero = np.zeros(n_m, bool)
    mo = fit_fixed(marks.uv_ref, marks.uv_ctl, marks.info, marks.heights_mm, zero, rig, reg, control, m0)
    marks_only = _summary(mo[2], mo[3], mo[4], n_marks=n_m, names=list(marks.names))
    uv_r = np.concatenate([marks.uv_ref, flow.uv_ref])
    uv_c = np.concatenate([marks.uv_ctl, flow.uv_ctl])
    info = np.concatenate([marks.info, flow.info])
    zk = np.concatenate([marks.heights_mm, np.full(len(flow.uv_ref), np.nan)])
    af = fit_anchored(uv_r, uv_c, info, zk, rig, reg, control, z_top, mo[0])
    n = len(uv_r)
    free = af.surface == SURFACE_OWN
    top = af.surface != SURFACE_OWN     # held heights: the marks' and the top face's
    fit = MotionFit(af.geometry, af.heights_mm, top, af.used, af.cov_motion, af.cov_offset_mm,
                    max(af.scale_points, 1e-9), af.pred_ctl, af.model)
    pts = PatchFlow(uv_r, uv_c, info, flow.n_candidates, flow.n_static, flow.init,
                    flow.method + f" + {n_m} arm marks ({', '.join(marks.names)})")
    # the points alone (no marks) at their heights: the top-face ones held, the others fitted
    k = af.used & (af.surface != SURFACE_MARK)
    points_only, points_fit = None, None
    if int((k & ~free).sum()) >= 3:
        po = fit_fixed(uv_r[k], uv_c[k], info[k], af.heights_mm[k], free[k], rig, reg, control, af.motion)
        points_only = _summary(po[2], po[3], po[4], n_points=int(k.sum()))
        points_fit = MotionFit(po[6], af.heights_mm, top, af.used & (af.surface == SURFACE_TOP), po[5], po[3],
                               po[4], af.pred_ctl, "the GZU points alone at their heights")
    del n
    return Combined(pts, fit, af.surface, free, marks_only, points_only, points_fit)


def systematic_parts(c: Combined, rig: Rig, reg: Registration, control: Command, floor_mm: float,
                     sift: dict | None) -> tuple[dict, list[dict]]:
    """The offset's systematic σ (mm, per axis) by source, and the halves' records.

    Sources: ``floor``; ``halves`` (the model on two halves of the points); ``marks_vs_points``
    (the marks alone against the GZU points alone: the share of their disagreement that the
    result, their joint fit, carries, ``combination_systematic``); ``sift`` (SIFT against the result);
    ``higher_face`` (without marks: the points held on the top face taken to be below it and a
    dense cluster above them to be the top face, ``higher_face_systematic``); ``total`` their
    quadrature sum."""
    f = c.fit
    used = f.used
    anchor = c.surface == SURFACE_MARK
    m = motion_of(f, control, reg)
    h, recs = halves_systematic(c.points.uv_ref[used], c.points.uv_ctl[used], c.points.info[used],
                                f.heights_mm[used], c.free[used], anchor[used], rig, reg, control, m)
    parts = {"floor": float(floor_mm), "halves": h, "marks_vs_points": 0.0, "sift": 0.0, "higher_face": 0.0}
    if c.marks_only is None:
        # no point of known height: the points held on the top face may be below it
        p = c.points
        z_held = float(np.max(f.heights_mm[f.top])) if f.top.any() else float(np.max(f.heights_mm))
        parts["higher_face"], rec = higher_face_systematic(p.uv_ref, p.uv_ctl, p.info, z_held, m, f.scale,
                                                           f.geometry.offset_mm, f.cov_offset_mm, rig, reg, control)
        if rec is not None:
            recs = [*recs, {"split": "higher face", **rec}]
    if c.marks_only is not None and c.points_only is not None:
        # the result is the fit of both: it carries the share of their disagreement its weights give
        parts["marks_vs_points"] = combination_systematic(c.marks_only["offset_oskm_mm"],
                                                          c.marks_only["cov_offset_mm"],
                                                          c.points_only["offset_oskm_mm"],
                                                          c.points_only["cov_offset_mm"], f.geometry.offset_mm)
    if sift is not None and "offset_oskm_mm" in sift:
        parts["sift"] = method_systematic(f.geometry.offset_mm, f.cov_offset_mm, np.asarray(sift["offset_oskm_mm"]),
                                          np.asarray(sift["cov_offset_mm"]))[1]
    parts["total"] = math.sqrt(sum(v ** 2 for k, v in parts.items()))
    return parts, recs


def method_check(name: str, compares: str, a: dict | None, b: dict | None, max_sigma: float, files: list[str],
                 why_skipped: str, refuse: bool = False, evidence: str = "", floor_mm: float = 0.0) -> CheckRec:
    """One comparison of two methods' offsets: their distance in σ of their difference (each
    method's matching σ and the systematic floor ``floor_mm`` per axis of each) against ``max_sigma``."""
    if a is None or b is None or "offset_oskm_mm" not in a or "offset_oskm_mm" not in b:
        return skipped(name, compares, "σ", why_skipped, files)
    f2 = floor_mm ** 2 * np.eye(2)
    dist, _ = method_systematic(np.asarray(a["offset_oskm_mm"]), np.asarray(a["cov_offset_mm"]) + f2,
                                np.asarray(b["offset_oskm_mm"]), np.asarray(b["cov_offset_mm"]) + f2)
    d = np.subtract(a["offset_oskm_mm"], b["offset_oskm_mm"])
    fig = f"the offsets differ by ({d[0]:.2f}, {d[1]:.2f}) mm, {dist:.1f} σ of their difference"
    return at_most(name, compares, dist, max_sigma, "σ", refuse=refuse, files=files, evidence=evidence or fig,
                   pass_evidence=fig,
                   threshold_basis=f"{max_sigma:g} σ of the difference (each method's matching σ and the "
                                   f"systematic floor {floor_mm:g} mm)")
