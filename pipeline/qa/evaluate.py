"""Scoring ``out/`` against ``truth/`` (simulated sessions only).

This is the only code that reads ``truth/`` (SESSION_FORMAT.md). It writes
``out/evaluation.json``, then renders the report again so it shows the evaluated errors.
Outputs that are missing are reported as missing, never guessed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import (
    Evaluation,
    as_grid,
    read_dem_compare,
    read_dem_meta,
    read_dem_raster,
    read_lazma,
    read_orientation,
    read_registration,
    read_targets,
    write_artifact,
)
from pipeline.artifacts.base import dump
from pipeline.common.errors import InputFileError, SessionError
from pipeline.common.io import read_json, read_table_csv
from pipeline.photogrammetry.geometry import Camera, Transform, rotation_angle_deg
from pipeline.photogrammetry.kinematics import Command, command_to_oskm

TRUTH = "truth"


def is_simulated(session_root: Path) -> bool:
    """Whether a session folder carries the simulator's reference values (``truth/truth.json``),
    so that :func:`evaluate` can score it."""
    return (session_root / TRUTH / "truth.json").is_file()


WALL_MM = 20.0        # true height range inside one DEM cell above which the cell is a wall


def _T(d: dict, src: str, dst: str) -> Transform:
    return Transform(np.asarray(d["R"], float), np.asarray(d["t"], float), src, dst)


def _stats(v: np.ndarray, prefix: str) -> dict[str, float]:
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {f"{prefix}n": 0}
    return {f"{prefix}n": int(v.size), f"{prefix}median": float(np.median(v)), f"{prefix}mean": float(v.mean()),
            f"{prefix}rms": float(np.sqrt(np.mean(v ** 2))), f"{prefix}p99": float(np.percentile(v, 99)),
            f"{prefix}max": float(v.max())}


def _guard(section: str, missing: list[str], fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """Run one scoring section; a missing output becomes an entry in ``missing``."""
    try:
        return fn()
    except (FileNotFoundError, InputFileError, KeyError) as exc:
        missing.append(f"{section}: {exc.where if isinstance(exc, SessionError) else exc}")
        return {}


# --------------------------------------------------------------------------- sections


def score_cameras(est: dict, truth: dict, key: str = "") -> dict[str, float]:
    """Interior orientation, baseline, relative rotation and pose errors of one solution."""
    out: dict[str, float] = {}
    for side in ("left", "right"):
        c, t = est["cameras"][side], truth["cameras"][side]
        out[f"{key}{side}.focal_err_px"] = max(abs(c["fx"] - t["fx"]), abs(c["fy"] - t["fy"]))
        out[f"{key}{side}.pp_err_px"] = float(math.hypot(c["cx"] - t["cx"], c["cy"] - t["cy"]))
    l2r_e, l2r_t = _T(est["left_to_right"], "left", "right"), _T(truth["left_to_right"], "left", "right")
    out[f"{key}baseline_err_mm"] = abs(float(np.linalg.norm(l2r_e.t)) - float(np.linalg.norm(l2r_t.t)))
    out[f"{key}rel_rotation_err_deg"] = rotation_angle_deg(l2r_e.R @ l2r_t.R.T)
    if all(f"osk_to_{side}" in est for side in ("left", "right")):
        # camera poses in OSK: centre distance (mm) and rotation (deg)
        for side in ("left", "right"):
            e, t = _T(est[f"osk_to_{side}"], "osk", side), _T(truth[f"osk_to_{side}"], "osk", side)
            out[f"{key}{side}.pose_err_mm"] = float(np.linalg.norm(e.src_origin_from_dst() - t.src_origin_from_dst()))
            out[f"{key}{side}.pose_rot_err_deg"] = rotation_angle_deg(e.R @ t.R.T)
        out[f"{key}pose_err_mm"] = max(out[f"{key}left.pose_err_mm"], out[f"{key}right.pose_err_mm"])
    return out


def score_orientation(out_dir: Path, truth: dict) -> dict[str, Any]:
    o = read_orientation(out_dir / "orientation.json")
    est = dump(o)          # the schema's keys (score_cameras also scores truth and the OpenCV cross-check)
    res: dict[str, Any] = score_cameras(est, truth)
    for pos, tr in o.position_to_osk().items():
        k = f"{pos}_to_osk"
        if k in truth:
            e, t = _T(dump(tr), pos, "osk"), _T(truth[k], pos, "osk")
            res[f"{pos}.position_err_mm"] = float(np.linalg.norm(e.t - t.t))
    res.update(_normalized_orientation_errors(est, truth))
    cross = o.x_opencv_crosscheck
    if cross:
        res.update({f"opencv.{k}": v for k, v in score_cameras(cross, truth).items()})
    return res


def _normalized_orientation_errors(est: dict, truth: dict) -> dict[str, Any]:
    """error / σ for the interior orientation and the baseline (σ from ``rig_covariance``
    and ``parameters``, already scaled by the a-posteriori variance factor)."""
    z: dict[str, float] = {}
    rc = est.get("rig_covariance")
    if rc:
        names = list(rc["names"])
        sig = np.sqrt(np.maximum(np.diag(np.asarray(rc["matrix"], float)), 0))
        for side in ("left", "right"):
            for p in ("fx", "fy", "cx", "cy"):
                s = sig[names.index(f"{side}.{p}")]
                if s > 0:
                    z[f"{side}.{p}"] = (est["cameras"][side][p] - truth["cameras"][side][p]) / s
    for p in est.get("parameters", []):
        if p.get("name") in ("baseline_mm", "baseline") and p.get("sigma"):
            z["baseline"] = (est["baseline_mm"] - float(np.linalg.norm(truth["left_to_right"]["t"]))) / p["sigma"]
    if not z:
        return {}
    v = np.array(list(z.values()))
    return {"normalized_errors": z, "normalized_rms": float(np.sqrt(np.mean(v ** 2))),
            "normalized_max": float(np.abs(v).max())}


def score_marks(out_dir: Path, truth_dir: Path) -> dict[str, Any]:
    """Detected dot and arm-mark centres against the true projections of the 3D centres."""
    tm = truth_dir / "marks"
    dots: list[float] = []
    marks: list[float] = []
    missing, extra = 0, 0
    per_image: dict[str, dict[str, float]] = {}
    for tf in sorted(tm.rglob("*.csv")):
        rel = tf.relative_to(tm).as_posix()
        ef = out_dir / "marks" / rel
        if not ef.exists():
            raise InputFileError(f"marks/{rel}", "file is missing")
        truth_rows = read_table_csv(tf)
        est_rows = read_table_csv(ef)

        def key(r: dict) -> tuple:
            return (r["board"], int(r["i"]), int(r["j"])) if "board" in r else (r["mark"],)
        tmap = {key(r): (float(r["x"]), float(r["y"])) for r in truth_rows}
        errs = []
        for r in est_rows:
            k = key(r)
            if k not in tmap:
                extra += 1
                continue
            e = math.hypot(float(r["x"]) - tmap[k][0], float(r["y"]) - tmap[k][1])
            errs.append(e)
            (dots if len(k) == 3 else marks).append(e)
        missing += len(tmap) - len(errs)
        per_image[rel] = {"n": len(errs), "median_px": float(np.median(errs)) if errs else float("nan")}
    res: dict[str, Any] = {**_stats(np.array(dots), "dot_err_px."), **_stats(np.array(marks), "mark_err_px.")}
    res.update({"not_detected": missing, "unmatched_detections": extra, "per_image": per_image})
    return res


def score_registration(out_dir: Path, truth: dict, dem_truth: tuple[np.ndarray, dict] | None) -> dict[str, Any]:
    reg = read_registration(out_dir / "registration.json")
    e, t = _T(dump(reg.osk_to_oskm), "osk", "oskm"), _T(truth["osk_to_oskm"], "osk", "oskm")
    pts = _working_area_points(dem_truth)
    pts_osk = t.inverse().apply(pts)
    err = np.linalg.norm(e.apply(pts_osk) - pts, axis=1)
    res = {"rms_mm": float(np.sqrt(np.mean(err ** 2))), "max_mm": float(err.max()),
           "rotation_err_deg": rotation_angle_deg(e.R @ t.R.T)}
    k_est, k_true = reg.kinematic_error, truth.get("kinematic_error", {})
    for k in ("r_scale", "dr_mm"):
        if k in k_est.model_fields_set and k in k_true:
            res[f"{k}_err"] = float(getattr(k_est, k) - k_true[k])
    return res


def _working_area_points(dem_truth: tuple[np.ndarray, dict] | None) -> np.ndarray:
    """(N, 3) OSKM points spread over the working area (the true DEM surface), mm."""
    if dem_truth is None:
        g = np.stack(np.meshgrid(np.linspace(-500, 500, 11), np.linspace(450, 1250, 9), [-700.0]), -1)
        return g.reshape(-1, 3)
    z, meta = dem_truth
    rows, cols = z.shape
    rr, cc = np.meshgrid(np.linspace(0, rows - 1, 15).astype(int), np.linspace(0, cols - 1, 15).astype(int))
    x = meta["origin_mm"][0] + cc * meta["cell_mm"]
    y = meta["origin_mm"][1] + rr * meta["cell_mm"]
    p = np.stack([x, y, z[rr, cc]], -1).reshape(-1, 3)
    return p[np.isfinite(p).all(1)]


def _realized(cmd: dict, kin: dict) -> np.ndarray:
    """Where the true arm puts the GZU centre for a command (OSKM, mm)."""
    r = cmd["r_mm"] * kin.get("r_scale", 1.0) + kin.get("dr_mm", 0.0)
    az = cmd["az_deg"] + kin.get("daz_deg", 0.0)
    return command_to_oskm(Command(az, r, cmd["h_mm"] + kin.get("dh_mm", 0.0)))


def score_targets(out_dir: Path, truth: dict) -> dict[str, Any]:
    est = read_targets(out_dir / "targets.json").targets
    kin = truth.get("kinematic_error", {})
    per: dict[str, Any] = {}
    errs, misses, raw_errs, z = [], [], [], []
    by_source: dict[str, list[float]] = {}
    for tid, t in truth.get("targets", {}).items():
        if tid not in est:
            per[tid] = {"missing": True}
            continue
        e = est[tid]
        xt = np.asarray(t["xyz_oskm"], float)
        if e.xyz_oskm is None:
            per[tid] = {"missing": True, "source": e.source, "reason": e.reason}
            continue
        d = np.asarray(e.xyz_oskm, float) - xt
        row: dict[str, Any] = {"err_mm": float(np.linalg.norm(d)), "source": e.source}
        errs.append(row["err_mm"])
        if e.raw is not None and e.raw.xyz_oskm is not None:
            row["raw_err_mm"] = float(np.linalg.norm(np.asarray(e.raw.xyz_oskm) - xt))
            raw_errs.append(row["raw_err_mm"])
        if e.cov_oskm is not None:
            row["normalized"] = _normalized_error(d, np.asarray(e.cov_oskm, float))
            z.append(row["normalized"])
            by_source.setdefault(str(e.source), []).append(row["normalized"])
        if e.command is not None:
            row["command_miss_mm"] = float(np.linalg.norm(_realized(dump(e.command), kin) - xt))
            misses.append(row["command_miss_mm"])
        per[tid] = row
    res: dict[str, Any] = {"per_target": per, **_stats(np.array(errs), "err_mm."),
                           **_stats(np.array(misses), "command_miss_mm."), **_stats(np.array(raw_errs), "raw_err_mm.")}
    if z:
        res["normalized_rms"] = float(np.sqrt(np.mean(np.square(z))))
        res["normalized_max"] = float(np.max(z))
        for src, v in sorted(by_source.items()):
            res[f"normalized_rms.{src}"] = float(np.sqrt(np.mean(np.square(v))))
            res[f"normalized_max.{src}"] = float(np.max(v))
    return res


def _normalized_error(d: np.ndarray, C: np.ndarray, tol_mm: float = 1e-3) -> float:
    """``sqrt(dᵀ C⁺ d / rank C)``: the error in units of its σ, per degree of freedom, over the
    directions the covariance spans (a DEM pick's x, y are exact by definition: its covariance
    has rank 1, along z). An error of more than ``tol_mm`` outside that span is infinitely
    improbable (inf); a zero covariance gives inf too."""
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    keep = w > 1e-12 * max(float(w.max()), 1e-300)
    if not np.any(keep):
        return math.inf
    c = V.T @ d
    if float(np.linalg.norm(c[~keep])) > tol_mm:
        return math.inf
    return math.sqrt(float(np.sum(c[keep] ** 2 / w[keep])) / int(keep.sum()))


def score_lazma(out_dir: Path, truth: dict) -> dict[str, Any]:
    est = read_lazma(out_dir / "lazma.json")
    win = np.asarray(truth["lazma_window_center_oskm_mm"], float)
    p = _realized(dump(est.final_command), truth.get("kinematic_error", {}))
    miss = float(np.linalg.norm(p[:2] - win[:2]))
    res = {"miss_mm": miss}
    if est.sigma_mm:
        res["normalized"] = miss / float(est.sigma_mm)
    # each alignment method's own final command (align_lazma: direct, and SIFT when it ran)
    for name, m in (est.methods or {}).items():
        if isinstance(m, dict) and isinstance(m.get("final_command"), dict):
            q = _realized(m["final_command"], truth.get("kinematic_error", {}))
            res[f"miss_mm_{name}"] = float(np.linalg.norm(q[:2] - win[:2]))
    return res


def _line_of_sight(zt_grid: np.ndarray, tmeta: dict, P: np.ndarray, dirs: np.ndarray,
                   step_mm: float, top_z: float) -> np.ndarray:
    """True where the ray from each surface point P (N, 3) along ``dirs`` (N, 3, unit,
    rising) clears the true height field until it is above ``top_z``."""
    clear = np.ones(len(P), bool)
    rise = np.maximum(dirs[:, 2], 1e-3)
    t_end = (top_z - P[:, 2]) / rise
    t = np.full(len(P), 2.0 * step_mm)      # start clear of the point's own cell
    active = t < t_end
    while active.any():
        idx = np.nonzero(active)[0]
        Q = P[idx] + t[idx, None] * dirs[idx]
        h = _bilinear(zt_grid, tmeta, Q[:, 0], Q[:, 1])
        blocked = np.isfinite(h) & (h > Q[:, 2] + 0.5)
        clear[idx[blocked]] = False
        t[idx] += step_mm
        active[idx] = ~blocked & (t[idx] < t_end[idx])
    return clear


def _seen_and_lit(zt_grid: np.ndarray, tmeta: dict, XX: np.ndarray, YY: np.ndarray, zt: np.ndarray,
                  truth: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Cells whose true surface point both cameras see (inside both images, not hidden by
    the surface) and the sun lights (facing it, not in a cast shadow); None when the
    truth lacks the camera poses or the sun."""
    if not all(k in truth for k in ("left_to_oskm", "right_to_oskm", "sun_dir_oskm")):
        return None, None
    ok = np.isfinite(zt)
    P = np.stack([XX[ok], YY[ok], zt[ok]], -1)
    top = float(np.nanmax(zt_grid)) + 1.0
    step = float(tmeta["cell_mm"])
    seen = np.ones(len(P), bool)
    for side in ("left", "right"):
        c2o = _T(truth[f"{side}_to_oskm"], side, "oskm")
        cam = Camera.from_json(truth["cameras"][side])
        uv = cam.project(P, c2o.inverse())
        Xc = c2o.inverse().apply(P)
        seen &= (Xc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= cam.width - 1) & \
            (uv[:, 1] <= cam.height - 1)
        d = c2o.t - P
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        seen &= _line_of_sight(zt_grid, tmeta, P, d, step, top)
    sun = np.asarray(truth["sun_dir_oskm"], float)
    sun /= np.linalg.norm(sun)
    gy, gx = np.gradient(zt_grid.astype(float), float(tmeta["cell_mm"]))
    nx = _bilinear(-gx, tmeta, P[:, 0], P[:, 1])
    ny = _bilinear(-gy, tmeta, P[:, 0], P[:, 1])
    facing = (nx * sun[0] + ny * sun[1] + sun[2]) > 0
    lit = facing & _line_of_sight(zt_grid, tmeta, P, np.broadcast_to(sun, P.shape), step, top)
    out_seen = np.zeros(zt.shape, bool)
    out_lit = np.zeros(zt.shape, bool)
    out_seen[ok], out_lit[ok] = seen, lit
    return out_seen, out_lit


def score_dem(out_dir: Path, truth_dir: Path, truth: dict | None = None) -> dict[str, Any]:
    """DEM RMSE against the true surface at the DEM cell centres, completeness, and the honesty of
    the per-cell σ (:func:`normalized_errors`, when ``dem_sigma.tif`` exists)."""
    dem_meta = read_dem_meta(out_dir / "dem" / "dem.json")
    meta = dump(dem_meta.grid().memory())
    z = read_dem_raster(out_dir / "dem" / "dem.tif", dem_meta, "dem/dem.tif")
    zt_grid, tmeta = read_truth_dem(truth_dir)
    rows, cols = z.shape
    X = meta["origin_mm"][0] + np.arange(cols) * meta["cell_mm"]
    Y = meta["origin_mm"][1] + np.arange(rows) * meta["cell_mm"]
    XX, YY = np.meshgrid(X, Y)
    zt = _bilinear(zt_grid, tmeta, XX, YY)
    # a cell that straddles a vertical wall (the true height spans > WALL_MM inside it)
    # has no single true height at its centre: it is left out of the score, and counted
    h = meta["cell_mm"] / 2
    subs = np.stack([_bilinear(zt_grid, tmeta, XX + dx, YY + dy)
                     for dx in (-h, 0, h) for dy in (-h, 0, h)])
    with np.errstate(invalid="ignore"):
        wall = (np.nanmax(subs, 0) - np.nanmin(subs, 0)) > WALL_MM
    mask = np.isfinite(zt) & ~wall
    seen, lit = _seen_and_lit(zt_grid, tmeta, XX, YY, zt, truth or {})
    for extra in ("dem_truth_valid.tif", "dem_truth_lit.tif"):
        if (truth_dir / extra).exists():
            v = _bilinear(read_dem_raster(truth_dir / extra, tmeta["file_grid"], f"{TRUTH}/{extra}"), tmeta, XX, YY)
            mask &= np.nan_to_num(v) > 0.5
    scored = mask.copy()
    if seen is not None:
        mask &= seen & lit
    have = np.isfinite(z) & mask
    err = (z - zt)[np.isfinite(z) & scored]
    sigma_file = out_dir / "dem" / "dem_sigma.tif"
    sigma = (read_dem_raster(sigma_file, dem_meta, "dem/dem_sigma.tif")[np.isfinite(z) & scored]
             if sigma_file.exists() else None)
    res: dict[str, Any] = {
        **_stats(np.abs(err), "abs_err_mm."),
        "rmse_mm": float(np.sqrt(np.mean(err ** 2))) if err.size else None,
        "bias_mm": float(err.mean()) if err.size else None,
        "completeness": float(have.sum() / max(mask.sum(), 1)), "cells_scored": int(mask.sum()),
        "cells_at_walls_not_scored": int(wall.sum()),
        "completeness_all_cells": float((np.isfinite(z) & scored).sum() / max(scored.sum(), 1)),
        "completeness_definition": ("cells with a height among those both cameras see and the sun lights "
                                    "(line of sight over the true surface, true cameras and sun)"
                                    if seen is not None else "cells with a height among all true cells")}
    if sigma is not None:
        res.update(normalized_errors(err, sigma))
    if seen is not None and lit is not None:
        shadow = scored & seen & ~lit
        res["completeness_in_shadow"] = float((np.isfinite(z) & shadow).sum() / max(shadow.sum(), 1))
    cmp = out_dir / "dem" / "compare.json"
    if cmp.exists():
        res["compare"] = {k: v for k, v in dump(read_dem_compare(cmp)).items()
                          if isinstance(v, (int, float)) and not isinstance(v, bool)}
    return res


def normalized_errors(err: np.ndarray, sigma: np.ndarray) -> dict[str, Any]:
    """How honest the DEM's σ (``dem_sigma.tif``) is: RMS and median |·| of err/σ over the scored
    cells with a finite positive σ (1 and 0.67 for Gaussian errors with that σ), and the fraction
    of them with |err| > 3σ (0.27 % for Gaussian errors).

    Parameters
    ----------
    err, sigma : (N,) float
        Height error against the truth and the DEM's 1σ of the same cells, mm.
    """
    ok = np.isfinite(err) & np.isfinite(sigma) & (sigma > 0)
    if not np.any(ok):
        return {"normalized_rms": None, "normalized_median_abs": None, "frac_over_3sigma": None}
    r = err[ok] / sigma[ok]
    return {"normalized_rms": float(np.sqrt(np.mean(r * r))), "normalized_median_abs": float(np.median(np.abs(r))),
            "frac_over_3sigma": float(np.mean(np.abs(r) > 3.0)), "normalized_n": int(r.size)}


def read_truth_dem(truth_dir: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """The simulator's true surface (``dem_truth.tif``) in memory order and its grid (memory order:
    ``origin_mm`` the smallest-Y cell), read with ``dem_truth.json``'s row order like every DEM
    raster (the simulator writes the version-1 order, rows along +Y, without ``row_axis``). The grid
    keeps the file's keys under ``file_grid``, to read the truth's other rasters with."""
    tj = read_json(truth_dir / "dem_truth.json", f"{TRUTH}/dem_truth.json")
    z = read_dem_raster(truth_dir / "dem_truth.tif", tj, f"{TRUTH}/dem_truth.tif")
    return z, {**tj, **dump(as_grid(tj).memory()), "file_grid": tj}


def _bilinear(grid: np.ndarray, meta: dict, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Sample a DEM-like grid in memory order (``meta``'s origin = centre of the smallest-Y cell
    [0, 0], rows along +Y) at OSKM X, Y; NaN outside."""
    c = (X - meta["origin_mm"][0]) / meta["cell_mm"]
    r = (Y - meta["origin_mm"][1]) / meta["cell_mm"]
    h, w = grid.shape
    inside = (c >= 0) & (r >= 0) & (c <= w - 1) & (r <= h - 1)
    c0 = np.clip(np.floor(c).astype(int), 0, w - 2)
    r0 = np.clip(np.floor(r).astype(int), 0, h - 2)
    fc, fr = c - c0, r - r0
    g = grid.astype(float)
    v = (g[r0, c0] * (1 - fc) * (1 - fr) + g[r0, c0 + 1] * fc * (1 - fr)
         + g[r0 + 1, c0] * (1 - fc) * fr + g[r0 + 1, c0 + 1] * fc * fr)
    return np.where(inside, v, np.nan)


# --------------------------------------------------------------------------- entry point


def evaluate(session_root: Path, out_dir: Path | None = None) -> dict[str, Any]:
    """Score every output that exists; list those that are missing."""
    out_dir = out_dir or session_root / "out"
    truth_dir = session_root / TRUTH
    if not (truth_dir / "truth.json").exists():
        raise InputFileError(f"{TRUTH}/truth.json", "no truth: evaluate works on simulated sessions only")
    truth = read_json(truth_dir / "truth.json", f"{TRUTH}/truth.json")
    dem_truth = None
    if (truth_dir / "dem_truth.tif").exists():
        dem_truth = read_truth_dem(truth_dir)
    missing: list[str] = []
    ev: dict[str, Any] = {
        "marks": _guard("marks", missing, lambda: score_marks(out_dir, truth_dir)),
        "orientation": _guard("orientation", missing, lambda: score_orientation(out_dir, truth)),
        "registration": _guard("registration", missing, lambda: score_registration(out_dir, truth, dem_truth)),
        "targets": _guard("targets", missing, lambda: score_targets(out_dir, truth)),
        "lazma": _guard("lazma", missing, lambda: score_lazma(out_dir, truth)),
        "dem": _guard("dem", missing, lambda: score_dem(out_dir, truth_dir, truth)),
    }
    ev["missing"] = missing
    ev["headline"] = headline(ev)
    return ev


HEADLINE: dict[str, tuple[str, str, str, float | tuple[float, float] | None]] = {
    # key: (section, figure, goal, bound)  — goals from the issues; the paper's are 15 mm / 4 mm;
    # a bound (lo, hi) is a range
    "dot_err_median_px": ("marks", "dot_err_px.median", "≤ 0.03 px", 0.03),
    "dot_err_p99_px": ("marks", "dot_err_px.p99", "≤ 0.10 px", 0.10),
    "focal_err_left_px": ("orientation", "left.focal_err_px", "≤ 0.2 px", 0.2),
    "focal_err_right_px": ("orientation", "right.focal_err_px", "≤ 0.2 px", 0.2),
    "pp_err_left_px": ("orientation", "left.pp_err_px", "≤ 0.3 px", 0.3),
    "pp_err_right_px": ("orientation", "right.pp_err_px", "≤ 0.3 px", 0.3),
    "baseline_err_mm": ("orientation", "baseline_err_mm", "≤ 0.03 mm", 0.03),
    "rel_rotation_err_deg": ("orientation", "rel_rotation_err_deg", "≤ 0.005°", 0.005),
    "camera_pose_err_mm": ("orientation", "pose_err_mm", "≤ 0.2 mm", 0.2),
    "registration_rms_mm": ("registration", "rms_mm", "", None),
    "target_err_rms_mm": ("targets", "err_mm.rms", "≤ 3 mm (paper 15)", 3.0),
    "target_err_max_mm": ("targets", "err_mm.max", "≤ 5 mm (paper 15)", 5.0),
    "command_miss_max_mm": ("targets", "command_miss_mm.max", "≤ 5 mm (paper 15)", 5.0),
    "lazma_miss_mm": ("lazma", "miss_mm", "≤ 1 mm (paper 4)", 1.0),
    "lazma_normalized": ("lazma", "normalized", "RMS in [0.5, 2], ≤ 4.5", 4.5),
    "lazma_miss_sift_mm": ("lazma", "miss_mm_sift", "baseline (SIFT on the same images)", None),
    "dem_rmse_mm": ("dem", "rmse_mm", "≤ 2 mm", 2.0),
    "dem_completeness": ("dem", "completeness", "≥ 0.95", -0.95),
    "dem_sigma_normalized_rms": ("dem", "normalized_rms", "in [0.5, 2]", (0.5, 2.0)),
    "dem_frac_over_3sigma": ("dem", "frac_over_3sigma", "≤ 0.02", 0.02),
}


def headline(ev: dict[str, Any]) -> dict[str, Any]:
    """The evaluated figures a QA reader looks at first, each with its goal and a verdict
    (``meets``/``misses``; a negative bound means "at least", a pair a range)."""
    out: dict[str, Any] = {}
    for key, (section, fig, goal, bound) in HEADLINE.items():
        v = ev.get(section, {}).get(fig)
        if v is None:
            continue
        row: dict[str, Any] = {"value": v, "goal": goal}
        if isinstance(bound, tuple):
            row["verdict"] = "meets" if bound[0] <= v <= bound[1] else "misses"
        elif bound is not None:
            row["verdict"] = "meets" if (v <= bound if bound >= 0 else v >= -bound) else "misses"
        out[key] = row
    return out


def evaluate_session(session_root: Path, out_dir: Path | None = None) -> Path:
    """Write ``out/evaluation.json`` (the CLI then renders the report again)."""
    out_dir = out_dir or session_root / "out"
    truth = read_json(session_root / TRUTH / "truth.json", f"{TRUTH}/truth.json") if is_simulated(session_root) else {}
    ev = evaluate(session_root, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "evaluation.json"
    write_artifact(path, Evaluation.build(ev, truth.get("session_id")))
    return path
