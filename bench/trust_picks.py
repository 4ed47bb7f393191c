"""Refined operator picks against the simulator's truth (issue 20: the refined pick's σ).

``python bench/trust_picks.py SESSION [SESSION ...] [--json FILE]``
``python bench/trust_picks.py --true-rig RENDER [RENDER ...] [--json FILE]``

For each pick target of a session that has run (``out/targets.json``) and has ``truth/``:

* the true match of the left pick: the true left camera's ray through the (noisy) left pick,
  intersected with the true surface (``truth/dem_truth.tif``), projected by the true right camera;
* the refined right pick's error against it, along the epipolar tangent (what the refinement
  measures, px) and across it; the same for the raw right pick;
* that error over the refinement's stated σ along the curve (``refinement.sigma_px``);
* the ZNCC curve along the epipolar curve around the refined pick (the pipeline's patch and
  warp): its peak curvature and the σ a curvature-based estimate would give;
* the aperture of the left patch: the share of its squared gradient along the epipolar tangent.

With ``--true-rig`` (no pipeline run needed: a rendered session is enough) every pick of
``picks.csv`` with a true point (targets and the manual picks) is refined with the pipeline's
``refine_right_pick`` on the true rig, and its error along the curve is divided by the stated σ,
by the σ without its warp-disagreement part (``Refinement.model_sigma_px``: the σ before it was
added) and by the affine-only fit's σ; printed: RMS and max of each per session and in all.

Reads ``truth/`` (an evaluation tool; stages never do).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.common.images import read_gray  # noqa: E402
from pipeline.photogrammetry.geometry import Camera, Transform  # noqa: E402
from pipeline.photogrammetry.rig import Rig, load_registration, load_rig  # noqa: E402
from pipeline.photogrammetry.targets import epipolar_curve, refine_right_pick  # noqa: E402
from pipeline.qa.evaluate import _bilinear, read_truth_dem  # noqa: E402

VARIANTS: dict[str, dict[str, Any]] = {"affine": {"second_order": False}, "r10": {"r": 10},
                                       "r10_affine": {"r": 10, "second_order": False}}
"""Refinements rerun beside the pipeline's (its patch radius and warp changed), to compare."""


def true_rig(truth: dict[str, Any]) -> tuple[Rig, Transform]:
    """The simulator's rig and its osk_to_oskm."""
    T = lambda k, s, d: Transform.from_json(truth[k], s, d)  # noqa: E731
    return (Rig(Camera.from_json(truth["cameras"]["left"]), Camera.from_json(truth["cameras"]["right"]),
                T("osk_to_left", "osk", "left"), T("osk_to_right", "osk", "right"), T("bsk_to_osk", "bsk", "osk")),
            T("osk_to_oskm", "osk", "oskm"))


def surface_point(uv_left: np.ndarray, rig: Rig, osk_to_oskm: Transform, dem: np.ndarray, meta: dict,
                  X_guess_osk: np.ndarray) -> np.ndarray:
    """OSK point where the true left ray through ``uv_left`` meets the true surface (bisection on
    the height above the DEM along the ray, ±60 mm of depth around the guess)."""
    c = rig.osk_to_left.src_origin_from_dst()
    d = rig.left.rays(np.reshape(uv_left, (1, 2)))[0] @ rig.osk_to_left.R
    z0 = float((X_guess_osk - c) @ d)

    def above(z: float) -> float:
        P = osk_to_oskm.apply((c + z * d)[None])[0]
        h = _bilinear(dem, meta, np.array([P[0]]), np.array([P[1]]))[0]
        return float(P[2] - h)

    lo, hi = z0 - 60.0, z0 + 60.0
    flo, fhi = above(lo), above(hi)
    if not (flo * fhi < 0):
        return c + z0 * d
    for _ in range(60):
        m = 0.5 * (lo + hi)
        fm = above(m)
        if fm * flo > 0:
            lo, flo = m, fm
        else:
            hi = m
    return c + 0.5 * (lo + hi) * d


def zncc_curve(L_img: np.ndarray, R_img: np.ndarray, uvl: np.ndarray, uvr: np.ndarray, rig: Rig, r: int,
               affine: np.ndarray, half: float = 3.0, step: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """ZNCC of the left patch with the right patch (warped by ``affine``) along the estimated
    epipolar curve around ``uvr``: arc length (px), score."""
    from pipeline.photogrammetry.targets import _Spline, _zncc
    g = np.arange(-r, r + 1, dtype=float)
    off = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    curve = epipolar_curve(uvl, uvr, rig, half + 2)
    sl, sr = _Spline(L_img, uvl, int(2 * r + half + 8)), _Spline(R_img, uvr, int(2 * r + half + 8))
    L = sl(uvl + off)
    ss = np.arange(-half, half + 1e-9, step)
    Rk = sr(curve.at(ss)[:, None, :] + (off @ affine.T)[None])
    return ss, _zncc(L, Rk)


def aperture(L_img: np.ndarray, uvl: np.ndarray, r: int, t: np.ndarray) -> dict[str, float]:
    """Share of the left patch's squared gradient along the epipolar tangent ``t``, and the
    patch's gradient structure tensor's smaller / larger eigenvalue."""
    from pipeline.photogrammetry.targets import _Spline
    g = np.arange(-r, r + 1, dtype=float)
    off = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    s = _Spline(L_img, uvl, 2 * r + 8)
    p = uvl + off
    gx = s(p + [0.5, 0]) - s(p - [0.5, 0])
    gy = s(p + [0, 0.5]) - s(p - [0, 0.5])
    gt = gx * t[0] + gy * t[1]
    gn = -gx * t[1] + gy * t[0]
    S = np.array([[gx @ gx, gx @ gy], [gx @ gy, gy @ gy]])
    w = np.linalg.eigvalsh(S)
    return {"along_share": float(gt @ gt / max(np.trace(S), 1e-30)), "eig_ratio": float(w[0] / max(w[1], 1e-30)),
            "grad_rms_along": float(math.sqrt(gt @ gt / len(gt))),
            "slide": float(gt @ gn / max(gt @ gt, 1e-30))}


def analyse(session: Path) -> list[dict[str, Any]]:
    truth = json.loads((session / "truth" / "truth.json").read_text())
    trig, o2m = true_rig(truth)
    dem, meta = read_truth_dem(session / "truth")
    rig = load_rig(session / "out" / "orientation.json")
    tg = json.loads((session / "out" / "targets.json").read_text())["targets"]
    ev = json.loads((session / "out" / "evaluation.json").read_text())["targets"]["per_target"]
    L_img = read_gray(session / "survey" / "left.png")
    R_img = read_gray(session / "survey" / "right.png")
    r = max(3, int(round(7.0 * rig.left.width / 1024)))
    reg = load_registration(session / "out" / "registration.json")
    up_osk = reg.osk_to_oskm.R.T @ np.array([0.0, 0.0, 1.0])
    rows = []
    with open(session / "survey" / "picks.csv") as fh:
        picks = [p for p in csv.DictReader(fh) if p["kind"] == "target"]
    for p in picks:
        tid = p["id"]
        e = tg.get(tid) or {}
        ref = e.get("refinement") or {}
        uvl = np.array([float(p["x_left"]), float(p["y_left"])])
        uvr_raw = np.array([float(p["x_right"]), float(p["y_right"])])
        Xt = o2m.inverse().apply(np.asarray(truth["targets"][tid]["xyz_oskm"], float)[None])[0]
        Xs = surface_point(uvl, trig, o2m, dem, meta, Xt)
        uvr_true = trig.right.project(Xs[None], trig.osk_to_right)[0]
        uvl_true = trig.left.project(Xt[None], trig.osk_to_left)[0]
        curve = epipolar_curve(uvl, uvr_raw, rig, 8.0)
        uvr_ref = np.asarray(e.get("pick_right", uvr_raw), float)
        t = curve.tangent(0.0)
        n = np.array([-t[1], t[0]])
        row: dict[str, Any] = {"session": session.name, "id": tid, "ok": ref.get("ok"), "ncc": ref.get("ncc"),
                               "sigma_px": ref.get("sigma_px"), "shift_px": ref.get("shift_px"),
                               "left_click_err_px": float(np.linalg.norm(uvl - uvl_true)),
                               "raw_along_px": float((uvr_raw - uvr_true) @ t),
                               "refined_along_px": float((uvr_ref - uvr_true) @ t),
                               "refined_across_px": float((uvr_ref - uvr_true) @ n),
                               "err_mm": (ev.get(tid) or {}).get("err_mm"),
                               "normalized": (ev.get(tid) or {}).get("normalized")}
        if ref.get("ok") and ref.get("sigma_px"):
            row["refined_z"] = row["refined_along_px"] / ref["sigma_px"]
            ss, sc = zncc_curve(L_img, R_img, uvl, uvr_ref, rig, r, np.eye(2))
            k = int(np.argmax(sc))
            if 0 < k < len(ss) - 1:
                h = ss[1] - ss[0]
                row["zncc_peak"] = float(sc[k])
                row["zncc_curv_per_px2"] = float((sc[k - 1] - 2 * sc[k] + sc[k + 1]) / h ** 2)
                row["zncc_peak_s"] = float(ss[k])
            row.update(aperture(L_img, uvl, r, t))
            for name, kw in VARIANTS.items():
                rf = refine_right_pick(L_img, R_img, uvl, uvr_raw, rig, kw.get("r", r), 5.0, 0.6, 0.03, up_osk,
                                       second_order=kw.get("second_order", True))
                if rf.ok:
                    row[f"{name}.along_px"] = float((rf.uv_right - uvr_true) @ rf.tangent)
                    row[f"{name}.sigma_px"] = rf.sigma_px
            # a match held on a curve that misses the true match by b across it slides along it by
            # b * slide (least squares on the patch's gradients)
            row["pred_slide_px"] = -row["refined_across_px"] * row["slide"]
        rows.append(row)
    return rows


def true_rig_errors(session: Path, radius_1024: float = 7.0) -> list[dict[str, Any]]:
    """Every pick with a true point, refined on the true rig (the pipeline's defaults: patch radius
    7 px at 1024² scaled with the width, search ±5 px, NCC ≥ 0.6, floor 0.03 px, OSKM +Z plane):
    error along the curve (px) and the σ's it is compared with."""
    truth = json.loads((session / "truth" / "truth.json").read_text())
    trig, o2m = true_rig(truth)
    dem, meta = read_truth_dem(session / "truth")
    L_img, R_img = read_gray(session / "survey" / "left.png"), read_gray(session / "survey" / "right.png")
    up = o2m.R.T @ np.array([0.0, 0.0, 1.0])
    r = max(3, int(round(radius_1024 * trig.left.width / 1024)))
    rows = []
    with open(session / "survey" / "picks.csv") as fh:
        picks = list(csv.DictReader(fh))
    for p in picks:
        src = truth["targets"].get(p["id"]) or truth.get("manual", {}).get(p["id"])
        if src is None:
            continue
        uvl = np.array([float(p["x_left"]), float(p["y_left"])])
        uvr = np.array([float(p["x_right"]), float(p["y_right"])])
        Xt = o2m.inverse().apply(np.asarray(src["xyz_oskm"], float)[None])[0]
        rt = trig.right.project(surface_point(uvl, trig, o2m, dem, meta, Xt)[None], trig.osk_to_right)[0]
        row: dict[str, Any] = {"session": session.name, "id": p["id"]}
        for name, so in (("pipeline", True), ("affine", False)):
            rf = refine_right_pick(L_img, R_img, uvl, uvr, trig, r, 5.0, 0.6, 0.03, up, second_order=so)
            if rf.ok:
                row[name] = {"along_px": float((rf.uv_right - rt) @ rf.tangent), "sigma_px": rf.sigma_px,
                             "fit_sigma_px": math.sqrt(max(rf.sigma_px ** 2 - rf.model_sigma_px ** 2, 0.0)),
                             "ncc": rf.ncc}
        rows.append(row)
    return rows


def _z_stats(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {"picks": len(rows)}
    for label, name, key in (("stated σ", "pipeline", "sigma_px"), ("fit σ only (before)", "pipeline", "fit_sigma_px"),
                             ("affine fit", "affine", "sigma_px")):
        z = np.array([abs(r[name]["along_px"]) / r[name][key] for r in rows if name in r])
        sig = np.array([r[name][key] for r in rows if name in r])
        out[label] = {"n": int(z.size), "rms": float(np.sqrt(np.mean(z ** 2))) if z.size else None,
                      "max": float(z.max()) if z.size else None, "over_3": int((z > 3).sum()),
                      "median_sigma_px": float(np.median(sig)) if sig.size else None}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sessions", nargs="+", type=Path)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--true-rig", action="store_true", help="every pick of rendered sessions, on the true rig")
    a = ap.parse_args(argv)
    if a.true_rig:
        per = {s.name: true_rig_errors(s) for s in a.sessions}
        stats = {**{k: _z_stats(v) for k, v in per.items()}, "all": _z_stats([r for v in per.values() for r in v])}
        print(json.dumps(stats, indent=1))
        if a.json:
            a.json.write_text(json.dumps({"rows": per, "stats": stats}, indent=1))
        return 0
    rows = [row for s in a.sessions for row in analyse(s)]
    keys = ["session", "id", "ncc", "sigma_px", "shift_px", "left_click_err_px", "raw_along_px", "refined_along_px",
            "refined_across_px", "refined_z", "slide", "pred_slide_px", "zncc_curv_per_px2", "along_share",
            "eig_ratio", "err_mm", "normalized"]
    print("\t".join(keys))
    for row in rows:
        print("\t".join(f"{row.get(k):.3f}" if isinstance(row.get(k), float) else str(row.get(k)) for k in keys))
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
