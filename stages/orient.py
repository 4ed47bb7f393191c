"""Stage ``orient``: the joint adjustment of the stereo rig on the test object (the paper's
orientation, ``pipeline.photogrammetry.adjustment``).

Reads the dot centres of the calibration images (``marks/``, ``detections.json``),
starts from the nominal cameras alone (PnP per image, then combined), checks that the
images are what the manifest says (every board seen; the slot checks of
``pipeline.photogrammetry.slot_checks``: each image's dots fit one pose, each position's own
stereo pose is near the nominal rig, so left and right are not swapped), adjusts the 23
orientation parameters + baseline + self-calibration with a robust loss, rejects outliers with
reasons, checks that the rig explains every image together (``orient.dot_fit``: no image of
another position or session), and writes ``orientation.json`` (with the parameter covariance,
the rig-state covariance and the checks),
``orientation_residuals.csv``, ``colmap/`` and ``stereo_opencv.yaml``. A
cv2.stereoCalibrate solution on the same detections is written beside it
(``x_opencv_crosscheck``).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pipeline.artifacts import Orientation, write_artifact
from pipeline.artifacts.base import CheckRec
from pipeline.common.errors import InputFileError, StageFailure
from pipeline.common.io import atomic_write_text, read_json, read_table_csv
from pipeline.common.seeding import seed_opencv
from pipeline.common.workers import blas_threads
from pipeline.engine.stage import StageContext, StageParams, StageResult, settings
from pipeline.photogrammetry.adjustment import (
    CAMERA_PARAMS,
    SIDES,
    Adjustment,
    Observations,
    parameter_table,
    reporting_covariance,
    rig_covariance,
)
from pipeline.photogrammetry.adjustment_start import PnpPose
from pipeline.photogrammetry.checks import warnings_of
from pipeline.photogrammetry.colmap_export import residuals_csv, write_adjustment_colmap, write_stereo_yaml
from pipeline.photogrammetry.geometry import Camera
from pipeline.photogrammetry.opencv_crosscheck import opencv_stereo_calibrate
from pipeline.photogrammetry.orientation import OrientOptions, orient_rig, stereo_rows
from pipeline.photogrammetry.rig import RIG_STATE_NAMES
from pipeline.session.manifest import Session


class Params(StageParams):
    """Parameters of ``orient``: adjustment switches and checks."""

    intrinsics: list[str] = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"]
    """Per-camera interior parameters adjusted (self-calibration), from
    ``fx, fy, cx, cy, k1, k2, p1, p2, k3``."""
    fit_baseline: bool = True
    """Adjust the baseline length (the scale comes from the known dot pitch)."""
    loss: str = "soft_l1"
    """Robust loss of the first passes (a ``scipy.optimize.least_squares`` loss name)."""
    loss_scale: float = 3.0
    """Scale of the robust loss, in robust σ units."""
    reject_k: float = 5.0
    """Observations with a residual above ``reject_k`` σ are rejected."""
    swap_angle_deg: float = 30.0
    """A position whose PnP baseline direction is this far from the nominal one fails (left/right
    swap), degrees."""
    rel_rotation_deg: float = 15.0
    """A position whose relative rotation is this far from the nominal one fails, degrees."""
    max_pnp_rms_px: float = 25.0
    """A calibration image whose dots do not fit one camera pose within this RMS (with the nominal
    camera) fails (wrong object or identity), px."""
    dot_fit_k: float = 10.0
    """The calibration is refused when the joint adjustment's residual RMS (all dots, rejected ones
    too) exceeds this many times the expected residual length from the detector's σ (an image of
    another position or session the rig cannot explain together with the others; the position
    whose images fit worst is named: ``pipeline.photogrammetry.slot_checks.dot_fit``).
    bench_small fits at 1.8; one image's dots moved by 3-8 px or turned by 0.5-2 deg: 49-85."""
    dot_fit_warn_k: float = 4.0
    """... and warns above this many times."""
    image_fit_warn_k: float = 3.0
    """A calibration image whose residual RMS is this many times the other positions' median warns."""
    min_dots_per_image: int = 8
    """Fewest dots an image must give to take part."""
    opencv_crosscheck: bool = True
    """Also calibrate with ``cv2.stereoCalibrate`` on the same dots and report the difference."""
    sigma_model: Literal["additive", "scaled"] = "scaled"
    """Variance model of the dot observations (``pipeline.photogrammetry.adjustment.adjust``):
    ``additive`` (σ_i² + τ²) or ``scaled`` (a·σ_i² + τ², both by maximum likelihood)."""


# --------------------------------------------------------------------------- inputs


def read_observations(s: Session, detections: Path, marks: Path, min_dots: int
                      ) -> tuple[Observations, dict[str, Any], list[str]]:
    """Observations of every calibration image from ``detections.json`` and the ``marks/``
    folder; StageFailure naming the image when one is unusable or a board is never seen.

    Returns (observations, the detections.json content, the calibration positions)."""
    m = s.manifest
    det = read_json(detections, "detections.json")
    try:
        per_image = det["images"]
    except KeyError:
        raise InputFileError("detections.json", "no 'images' key") from None
    boards = {b.name: b for b in m.test_object.boards}
    positions = list(m.calibration.positions)
    images = tuple(f"calibration/{p}/{side}.png" for p in positions for side in SIDES)
    cal = s.calibration_images()
    xy, sig, UV, B, P, S, L = [], [], [], [], [], [], []
    seen_boards: set[str] = set()
    for pi, p in enumerate(positions):
        for si, side in enumerate(SIDES):
            rel = cal[p][side]
            info = per_image.get(rel)
            if info is None:
                raise InputFileError("detections.json", f"no entry for {rel}")
            path = Path(marks) / info["marks_csv"]
            if not path.is_file():
                raise InputFileError(f"marks/{info['marks_csv']}", "file is missing")
            rows = read_table_csv(path)
            if len(rows) < min_dots:
                raise StageFailure(rel, _why_no_dots(info, len(rows)))
            for r in rows:
                b = boards.get(r["board"])
                if b is None:
                    raise InputFileError(f"marks/{info['marks_csv']}", f"unknown board {r['board']!r}")
                i, j = int(r["i"]), int(r["j"])
                UV.append((i, j))
                B.append(r["board"])
                xy.append((float(r["x"]), float(r["y"])))
                sig.append(float(r["sigma_px"]))
                P.append(pi)
                S.append(si)
                L.append(f"{r['board']}({i},{j})")
                seen_boards.add(r["board"])
    never = [n for n in boards if n not in seen_boards]
    if never:
        raise StageFailure("calibration/", f"board {never[0]!r} is not found in any calibration image "
                                           f"({', '.join(images)}): wrong test object or manifest")
    # the dots' object points, a board at a time (the same arithmetic as one dot at a time)
    X = np.zeros((len(B), 3))
    names = np.asarray(B, dtype=object)
    ij = np.asarray(UV, float).reshape(-1, 2)
    for n, b in boards.items():
        sel = np.flatnonzero(names == n)
        if sel.size:
            X[sel] = b.board_to_object(np.asarray(b.dots.first_mm) + b.dots.pitch_mm * ij[sel])
    obs = Observations(np.asarray(xy, float), np.asarray(sig, float), X, np.asarray(P, int),
                       np.asarray(S, int), tuple(L), images)
    return obs, det, positions


def _why_no_dots(info: dict[str, Any], n: int) -> str:
    if not info.get("aruco_ids"):
        return (f"no ArUco marker found ({n} dots): no test object in view, or its markers too small "
                "or blurred to read at this image size")
    owned = [mk for mk in info.get("markers", []) if mk.get("owner", "") and str(mk["owner"]).startswith("board")]
    if not owned:
        return (f"no marker of the test object found (ArUco ids {info['aruco_ids']} are not on its boards): "
                f"wrong test object")
    reasons = [f"{k}: {v['reason']}" for k, v in info.get("boards", {}).items() if v.get("reason")]
    return f"only {n} dots agree with the board models" + (f" ({'; '.join(reasons)})" if reasons else "")


# --------------------------------------------------------------------------- outputs


def _orientation_json(adj: Adjustment, obs: Observations, positions: list[str], reference: str,
                      size: tuple[int, int], pnp: dict, stereo_checks: list, cross: dict | None) -> dict[str, Any]:
    sol = adj.solution
    r = adj.residuals_px
    per_image = []
    for k, img in enumerate(obs.images):
        sel = obs.image_index == k
        inl = sel & adj.inliers
        rr = r[inl]
        per_image.append({"image": img, "n": int(sel.sum()), "n_rejected": int((sel & ~adj.inliers).sum()),
                          "rms_px": float(np.sqrt(np.mean(np.sum(rr ** 2, 1)))) if len(rr) else None})
    names = list(adj.layout.names)
    cov = reporting_covariance(adj)
    s = np.sqrt(np.clip(np.diag(cov), 0, None))
    corr = cov / np.outer(np.where(s > 0, s, 1), np.where(s > 0, s, 1))
    rin = r[adj.inliers]
    d: dict[str, Any] = {
        "cameras": {side: sol.camera(side).to_json() for side in SIDES},
        "image_size": [int(size[0]), int(size[1])],
        "left_to_right": sol.left_to_right.to_json(),
        "left_to_bsk": sol.left_to_bsk.to_json(),
        "bsk_to_osk": sol.bsk_to_osk.to_json(),
        "osk_to_left": sol.osk_to_left.to_json(),
        "osk_to_right": sol.osk_to_right.to_json(),
        **{f"{p}_to_osk": sol.positions_to_osk[p].to_json() for p in positions},
        "reference_position": reference,
        "baseline_mm": sol.baseline_mm,
        "parameters": parameter_table(adj),
        "covariance": {"names": names, "matrix": cov.tolist(),
                       "units": "deg for angles (rotation increments), mm, px, 1"},
        "correlations": {"names": names, "matrix": corr.tolist()},
        "rig_covariance": {"names": list(RIG_STATE_NAMES), "matrix": rig_covariance(adj).tolist()},
        "sigma0": adj.sigma0,
        "x_variance_model": {"model": "a·sigma_px² + tau²", "a": adj.sigma_scale, "tau_px": adj.tau_px},
        "rms_px": float(np.sqrt(np.mean(np.sum(rin ** 2, 1)))),
        "n_observations": int(adj.inliers.sum()),
        "n_rejected": int((~adj.inliers).sum()),
        "per_image": per_image,
        "rejected": [{"image": q.image, "dot": q.label, "residual_px": q.residual_px, "reason": q.reason}
                     for q in adj.rejections],
        "initial": {"pnp": [{"image": v.image, "rms_px": v.rms_px, "n": v.n} for v in pnp.values()],
                    "stereo_checks": stereo_checks},
    }
    if cross is not None:
        d["x_opencv_crosscheck"] = cross
    return d


def opencv_crosscheck(obs: Observations, positions: list[str], reference: str, nominal: dict[str, Camera],
                fit_k3: bool, log) -> tuple[dict[str, Any] | None, dict[str, float]]:
    try:
        cv = opencv_stereo_calibrate(obs, positions, reference, nominal["left"], nominal["right"], fit_k3)
    except Exception as exc:  # a failing cross-check must not fail the stage
        log.warning("orient: cv2.stereoCalibrate cross-check failed: %s", exc)
        return None, {}
    d: dict[str, Any] = {"cameras": {"left": cv.left.to_json(), "right": cv.right.to_json()},
                         "left_to_right": cv.left_to_right.to_json(),
                         "baseline_mm": float(np.linalg.norm(cv.left_to_right.t)),
                         "rms_px": cv.rms_px, "n_points_per_camera": cv.n_points}
    if cv.osk_to_left is not None:
        d["osk_to_left"] = cv.osk_to_left.to_json()
        d["osk_to_right"] = (cv.left_to_right @ cv.osk_to_left).to_json()
    m = {"opencv.rms_px": cv.rms_px, "opencv.baseline_mm": d["baseline_mm"]}
    for side, c in (("left", cv.left), ("right", cv.right)):
        for n in ("fx", "fy", "cx", "cy"):
            m[f"opencv.{n}_{side}"] = float(getattr(c, n))
    return d, m


def orient_options(p: Params) -> OrientOptions:
    """The library's settings from the stage's parameters (same names)."""
    return settings(OrientOptions, p)


def solve(s: Session, obs: Observations, positions: list[str], p: Params,
          log: Callable[[str], None] | None = None
          ) -> tuple[Adjustment, dict[tuple[str, str], PnpPose], list[CheckRec]]:
    """:func:`pipeline.photogrammetry.orientation.orient_rig` on this session's nominal rig."""
    return orient_rig(obs, positions, s.manifest.calibration.reference_position,
                      {side: s.camera(side) for side in SIDES}, s.nominal_left_to_right(), orient_options(p), log)


def run(ctx: StageContext) -> StageResult:
    """The joint adjustment: interior, relative and exterior orientation from the test object."""
    with blas_threads(1):       # small dense solves: a BLAS thread pool only spins (workers.blas_threads)
        return _run(ctx)


def _run(ctx: StageContext) -> StageResult:
    """The joint adjustment: interior, relative and exterior orientation from the test object."""
    seed_opencv(ctx.seed)
    s = ctx.session
    m = s.manifest
    p: Params = ctx.params
    bad = [c for c in p.intrinsics if c not in CAMERA_PARAMS]
    if bad:
        raise StageFailure("configs: orient.intrinsics", f"unknown camera parameter {bad[0]!r}")
    obs, det, positions = read_observations(s, ctx.inputs["detections"], ctx.inputs["marks"], p.min_dots_per_image)
    reference = m.calibration.reference_position
    nominal = {side: s.camera(side) for side in SIDES}
    # the OpenCV cross-check (its own solution on the same dots) runs beside the adjustment: OpenCV
    # releases the GIL, and it is a fifth of the stage's time at 1024² (issue 22)
    with ThreadPoolExecutor(1) as pool:
        cv_job = (pool.submit(opencv_crosscheck, obs, positions, reference, nominal, "k3" in p.intrinsics, ctx.log)
                  if p.opencv_crosscheck else None)
        adj, poses, checks = solve(s, obs, positions, p, ctx.log.info)
        rows = stereo_rows(adj, poses, positions, s.nominal_left_to_right())
        cross: dict[str, Any] | None = None
        cross_m: dict[str, float] = {}
        if cv_job is not None:
            cross, cross_m = cv_job.result()
    size = nominal["left"].size
    d = _orientation_json(adj, obs, positions, reference, size, poses, rows, cross)
    d["checks"] = checks
    write_artifact(ctx.outputs["orientation"], Orientation.build(d, s.id))
    atomic_write_text(ctx.outputs["orient_residuals"], residuals_csv(adj, obs))
    write_adjustment_colmap(ctx.outputs["colmap"], adj, obs, positions)
    write_stereo_yaml(ctx.outputs["stereo_opencv"], adj.solution.left, adj.solution.right, adj.solution.left_to_right)
    # figures
    sol = adj.solution
    pt = {q["name"]: q for q in d["parameters"]}
    metrics: dict[str, float] = {"sigma0": adj.sigma0, "rms_px": d["rms_px"],
                                 "n_observations": float(d["n_observations"]),
                                 "n_rejected": float(d["n_rejected"]), "baseline_mm": sol.baseline_mm,
                                 "n_parameters": float(len(adj.layout.names)), "nfev": float(adj.iterations),
                                 "variance_a": adj.sigma_scale, "variance_tau_px": adj.tau_px}
    if "baseline_mm" in pt:
        metrics["baseline_sigma_mm"] = float(pt["baseline_mm"]["sigma"])
    for side in SIDES:
        c = sol.camera(side)
        for n in ("fx", "fy", "cx", "cy"):
            metrics[f"{n}_{side}"] = float(getattr(c, n))
            if f"{side}.{n}" in pt:
                metrics[f"{n}_{side}_sigma"] = float(pt[f"{side}.{n}"]["sigma"])
    metrics.update(cross_m)
    corr = np.asarray(d["correlations"]["matrix"])
    iu = np.triu_indices(len(corr), 1)
    order = np.argsort(-np.abs(corr[iu]))[:10]
    details = {"per_image": d["per_image"], "rejected": d["rejected"][:200], "parameters": d["parameters"],
               "strongest_correlations": [{"a": d["correlations"]["names"][iu[0][k]],
                                           "b": d["correlations"]["names"][iu[1][k]],
                                           "r": float(corr[iu][k])} for k in order],
               "stereo_checks": rows, "opencv": cross}
    warnings = warnings_of(checks)
    frac = d["n_rejected"] / max(len(obs), 1)
    if frac > 0.05:
        warnings.append(f"orient: {d['n_rejected']} of {len(obs)} dots rejected as outliers ({100 * frac:.1f} %)")
    return StageResult(metrics=metrics, details=details, warnings=warnings)


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("orient")
