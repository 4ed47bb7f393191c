"""Decompose each pick target's OSKM error into its sources and compare each with its own
propagated σ (issue 5: "predicted σ consistent with the errors").

For a target with estimated pixels ``m = [xl, yl, xr, yr]`` (the refined pick, or the raw
one when not refined), estimated rig/registration (``out/``) and true ones (``truth/``):

* ``pick``: ``R_true (X(m; rig_true) − X_true_osk)``, the error the pixels alone make
  (triangulated with the true cameras), split further into ``click`` (the surface point the
  true left ray through the left pick hits, minus the true target) and ``matching`` (the
  triangulated point minus that surface point, i.e. the right pick's error along the
  epipolar line); predicted: the ``picks`` / ``matching`` parts of ``cov_parts_oskm``;
* ``orientation``: ``R_true (X(m; rig_est) − X(m; rig_true))``; predicted: the rig
  covariance propagated with the registration held fixed;
* ``registration``: ``T_est(X_est_osk) − T_true(X_est_osk)``; predicted: the whole
  registration state covariance (arm marks, rig through ``rig_jacobian``, fixed radial terms);
* ``chain`` = orientation + registration (they are correlated: the registration absorbs a
  common camera-pose error); predicted: the ``rig`` + ``registration`` parts.

The three parts add up to the total error. For each part: the error (mm), the predicted RMS
radius (mm), ``normalized = sqrt(eᵀ C⁺ e / rank)`` and ``directional = |e| / σ along e``.
Also per pick: the left click error and the right pick's matching error (px) against the
true correspondence, and the registration state error against its covariance.

Usage: ``python bench/target_sigma.py DIR [DIR ...]`` (session folders with ``out/`` and
``truth/``); prints JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.artifacts import read_checked  # noqa: E402
from pipeline.common.io import read_json  # noqa: E402
from pipeline.photogrammetry.geometry import Camera, Transform, matrix_to_rotvec, triangulate_pixels  # noqa: E402
from pipeline.photogrammetry.propagation import chain_state, numerical_jacobian, sigma_steps  # noqa: E402
from pipeline.photogrammetry.rig import (  # noqa: E402
    REG_STATE_NAMES,
    RIG_STATE_NAMES,
    Registration,
    Rig,
    load_registration,
    load_rig,
    perturb_rig,
    registration_state_covariance,
)
from pipeline.qa.evaluate import read_truth_dem  # noqa: E402


def _T(d: dict, src: str, dst: str) -> Transform:
    return Transform(np.asarray(d["R"], float), np.asarray(d["t"], float), src, dst)


def true_rig(truth: dict) -> Rig:
    cams = {s: Camera.from_json(truth["cameras"][s]) for s in ("left", "right")}
    return Rig(cams["left"], cams["right"], _T(truth["osk_to_left"], "osk", "left"),
               _T(truth["osk_to_right"], "osk", "right"), _T(truth["bsk_to_osk"], "bsk", "osk"))


def triangulate(m: np.ndarray, rig: Rig) -> np.ndarray:
    X, _ = triangulate_pixels(m[None, :2], m[None, 2:4], rig.left, rig.right, rig.osk_to_left, rig.osk_to_right)
    return X[0]


def bilinear(grid: np.ndarray, meta: dict, x: float, y: float) -> float:
    c = (x - meta["origin_mm"][0]) / meta["cell_mm"]
    r = (y - meta["origin_mm"][1]) / meta["cell_mm"]
    h, w = grid.shape
    if not (0 <= c <= w - 1 and 0 <= r <= h - 1):
        return math.nan
    c0, r0 = min(int(c), w - 2), min(int(r), h - 2)
    fc, fr = c - c0, r - r0
    g = grid[r0:r0 + 2, c0:c0 + 2].astype(float)
    return float(g[0, 0] * (1 - fc) * (1 - fr) + g[0, 1] * fc * (1 - fr) + g[1, 0] * (1 - fc) * fr
                 + g[1, 1] * fc * fr)


def ray_surface(uv_left: np.ndarray, rig: Rig, osk_to_oskm: Transform, grid: np.ndarray, meta: dict,
                lam0: float) -> np.ndarray | None:
    """OSKM point where the left ray through ``uv_left`` meets the true height field (the
    crossing nearest ``lam0``, mm along the ray)."""
    l2m = osk_to_oskm @ rig.osk_to_left.inverse()
    d = l2m.R @ rig.left.rays(np.reshape(uv_left, (1, 2)))[0]
    c = l2m.t
    f = lambda lam: (c + lam * d)[2] - bilinear(grid, meta, *(c + lam * d)[:2])  # noqa: E731
    lams = lam0 + np.arange(-40.0, 40.01, 0.25)
    v = np.array([f(x) for x in lams])
    idx = [k for k in range(len(lams) - 1) if np.isfinite(v[k]) and np.isfinite(v[k + 1]) and v[k] * v[k + 1] <= 0]
    if not idx:
        return None
    k = min(idx, key=lambda k: abs(lams[k] - lam0))
    a, b = lams[k], lams[k + 1]
    for _ in range(60):
        mid = 0.5 * (a + b)
        if f(a) * f(mid) <= 0:
            b = mid
        else:
            a = mid
    return c + 0.5 * (a + b) * d


def stats(e: np.ndarray, C: np.ndarray) -> dict:
    """Error vector against its covariance."""
    e, C = np.asarray(e, float), np.asarray(C, float)
    w, V = np.linalg.eigh(C)
    keep = w > 1e-12 * max(w.max(), 1e-300)
    rank = int(keep.sum())
    z2 = float(np.sum((V[:, keep].T @ e) ** 2 / w[keep])) if rank else math.nan
    n = float(np.linalg.norm(e))
    u = e / n if n > 0 else np.array([1.0, 0, 0])
    s_dir = math.sqrt(max(float(u @ C @ u), 0.0))
    return {"err_mm": n, "sigma_mm": math.sqrt(max(float(np.trace(C)), 0.0)),
            "normalized": math.sqrt(z2 / rank) if rank else math.nan,
            "directional": n / s_dir if s_dir > 0 else math.inf, "rank": rank}


def rig_only_cov(rig: Rig, m: np.ndarray, R: np.ndarray, rig_cov: np.ndarray) -> np.ndarray:
    """Covariance of ``R X(m; rig)`` from the rig covariance, registration fixed."""
    f = lambda d: R @ triangulate(m, perturb_rig(rig, d))  # noqa: E731
    _, J = numerical_jacobian(f, np.zeros(len(RIG_STATE_NAMES)), sigma_steps(rig_cov))
    return J @ rig_cov @ J.T


def reg_cov_at(X_osk: np.ndarray, reg: Registration, C_state: np.ndarray) -> np.ndarray:
    """Covariance of ``T(X)`` from the registration state covariance (rotation about the
    rotated point: ``δ(R X + t) = −[R X]× δr + δt``)."""
    from pipeline.photogrammetry.rig import perturb_registration
    f = lambda d: perturb_registration(reg, d).osk_to_oskm.apply(X_osk)  # noqa: E731
    _, J = numerical_jacobian(f, np.zeros(len(REG_STATE_NAMES)), sigma_steps(C_state))
    return J @ C_state @ J.T


def registration_error(reg: Registration, truth: dict) -> dict:
    """Registration state error (REG_STATE_NAMES) against ``state_covariance``."""
    Tt = _T(truth["osk_to_oskm"], "osk", "oskm")
    d = np.zeros(8)
    d[:3] = matrix_to_rotvec(reg.osk_to_oskm.R @ Tt.R.T)
    d[3:6] = reg.osk_to_oskm.t - Tt.t
    kin = truth.get("kinematic_error", {})
    d[6] = reg.r_scale - kin.get("r_scale", 1.0)
    d[7] = reg.dr_mm - kin.get("dr_mm", 0.0)
    C = registration_state_covariance(reg)
    sig = np.sqrt(np.clip(np.diag(C), 0, None))
    rot = stats(d[:3], C[:3, :3])
    return {"rotation_err_deg": math.degrees(float(np.linalg.norm(d[:3]))),
            "rotation_sigma_deg": math.degrees(rot["sigma_mm"]),
            "rotation_normalized": rot["normalized"], "rotation_directional": rot["directional"],
            "z": {n: float(d[k] / sig[k]) if sig[k] > 0 else None for k, n in enumerate(REG_STATE_NAMES)},
            "state_normalized": stats(d, C)["normalized"],
            "sigma0": reg.raw.get("sigma0"), "variance_factor": reg.raw.get("variance_factor")}


def _state_error(T: Transform, s: float, dr: float, Tt: Transform, kin: dict) -> np.ndarray:
    d = np.zeros(8)
    d[:3] = matrix_to_rotvec(T.R @ Tt.R.T)
    d[3:6] = T.t - Tt.t
    d[6] = s - kin.get("r_scale", 1.0)
    d[7] = dr - kin.get("dr_mm", 0.0)
    return d


def registration_refits(root: Path, reg: Registration, rig: Rig, trig: Rig, truth: dict) -> dict:
    """The registration refitted with the true rig and/or the true mark positions (same
    poses, weights and radial choice as the run), to split its error into the arm-mark part
    (detected marks, true rig) and the rig part (true marks, estimated rig), each against
    its own covariance (``state_covariance_marks`` and ``G C_rig Gᵀ``)."""
    from pipeline.common.io import read_table_csv
    from pipeline.photogrammetry.kinematics import Command
    from pipeline.photogrammetry.registration import (
        MarkObs,
        PoseMarks,
        RadialChoice,
        design_from_manifest,
        fit_osk_to_oskm,
        measure_pose,
        read_marks_csv,
    )
    from pipeline.session.manifest import load_session
    sess = load_session(root, check_images=False)
    design = design_from_manifest(sess.manifest.manipulator)
    used = {p["name"] for p in reg.raw["poses"] if p.get("used")}
    kin_est = reg.raw["kinematic_error"]["estimated"]
    choice = RadialChoice(bool(kin_est["r_scale"]), bool(kin_est["dr_mm"]))
    Tt = _T(truth["osk_to_oskm"], "osk", "oskm")
    kin = truth.get("kinematic_error", {})
    det, tru = [], []
    for p in sess.manifest.registration.poses:
        if p.name not in used:
            continue
        sides_d, sides_t = {}, {}
        for side in ("left", "right"):
            rel = f"registration/{p.name}/{side}.png.csv"
            od = read_marks_csv(root / "out" / "marks" / rel, rel)
            ot = {r["mark"]: MarkObs(float(r["x"]), float(r["y"]), od[r["mark"]].sigma_px)
                  for r in read_table_csv(root / "truth" / "marks" / rel) if r["mark"] in od}
            sides_d[side], sides_t[side] = od, ot
        cmd = Command(p.az_deg, p.r_mm, p.h_mm)
        det.append(PoseMarks(p.name, cmd, sides_d["left"], sides_d["right"]))
        tru.append(PoseMarks(p.name, cmd, sides_t["left"], sides_t["right"]))
    cmds = [pm.command for pm in det]
    vf = float(reg.raw.get("variance_factor", 1.0))

    def fit(poses, r):
        m = [measure_pose(pm, design, r) for pm in poses]
        f = fit_osk_to_oskm(np.array([x.gzu_osk for x in m]), np.array([x.cov for x in m]), cmds, choice)
        return _state_error(f.osk_to_oskm, f.r_scale, f.dr_mm, Tt, kin), f

    out: dict = {}
    C_marks = np.asarray(reg.raw["state_covariance_marks"]["matrix"], float)
    G = np.asarray(reg.raw["rig_jacobian"]["matrix"], float) if "rig_jacobian" in reg.raw else None
    rig_cov = chain_state(rig, reg).rig_cov
    C_rig = G @ rig_cov @ G.T if G is not None and rig_cov is not None else np.zeros((8, 8))
    for label, poses, r, C in (("true_marks_true_rig", tru, trig, None),
                               ("detected_marks_true_rig", det, trig, C_marks),
                               ("true_marks_estimated_rig", tru, rig, C_rig),
                               ("detected_marks_estimated_rig", det, rig, C_marks + C_rig)):
        d, f = fit(poses, r)
        row = {"rotation_err_deg": math.degrees(float(np.linalg.norm(d[:3]))),
               "translation_err_mm": float(np.linalg.norm(d[3:6])), "r_scale_err": float(d[6]),
               "dr_err_mm": float(d[7]), "sigma0": f.sigma0, "dof": f.dof}
        if C is not None:
            row["normalized"] = stats(d, C)["normalized"]
            sig = np.sqrt(np.clip(np.diag(C), 0, None))
            row["z"] = {n: float(d[k] / sig[k]) if sig[k] > 0 else None for k, n in enumerate(REG_STATE_NAMES)}
        out[label] = row
    # the detected marks' errors against their σ (the arm-mark σ model, pipeline/photogrammetry/marks.py)
    zz = []
    for pd, pt in zip(det, tru):
        for side in ("left", "right"):
            for mk, o in getattr(pd, side).items():
                t = getattr(pt, side)[mk]
                zz += [(o.x - t.x) / o.sigma_px, (o.y - t.y) / o.sigma_px]
    out["marks_normalized_rms"] = float(np.sqrt(np.mean(np.square(zz))))
    out["marks_normalized_rms_after_variance_factor"] = float(np.sqrt(np.mean(np.square(zz)) / vf))
    return out


def session_report(root: Path) -> dict:
    out, tdir = root / "out", root / "truth"
    truth = read_json(tdir / "truth.json")
    grid, meta = read_truth_dem(tdir)
    rig = load_rig(out / "orientation.json")
    reg = load_registration(out / "registration.json")
    state = chain_state(rig, reg)
    trig = true_rig(truth)
    Tt = _T(truth["osk_to_oskm"], "osk", "oskm")
    C_reg_state = registration_state_covariance(reg)
    tg = read_checked(out / "targets.json")["targets"]
    rows: dict = {}
    for tid, e in sorted(tg.items()):
        if e.get("source") != "picks" or e.get("xyz_oskm") is None or tid not in truth["targets"]:
            continue
        x_true = np.asarray(truth["targets"][tid]["xyz_oskm"], float)
        X_true_osk = Tt.inverse().apply(x_true)
        row: dict = {}
        for label, ent in (("refined", e), ("raw", e["raw"])):
            m = np.concatenate([np.asarray(ent["pick_left"], float), np.asarray(ent["pick_right"], float)])
            X_tp = triangulate(m, trig)
            X_est = triangulate(m, rig)
            parts_e = {"pick": Tt.R @ (X_tp - X_true_osk), "orientation": Tt.R @ (X_est - X_tp),
                       "registration": reg.osk_to_oskm.apply(X_est) - Tt.apply(X_est)}
            parts_e["chain"] = parts_e["orientation"] + parts_e["registration"]
            total = np.asarray(ent["xyz_oskm"], float) - x_true
            cp = ent["cov_parts_oskm"]
            meas = sum(np.asarray(v, float) for k, v in cp.items() if k in ("picks", "matching"))
            C = {"pick": meas,
                 "orientation": rig_only_cov(rig, m, Tt.R, state.rig_cov) if state.rig_cov is not None
                 else np.zeros((3, 3)),
                 "registration": reg_cov_at(X_est, reg, C_reg_state),
                 "chain": np.asarray(cp["rig"], float) + np.asarray(cp["registration"], float)
                 + np.asarray(cp.get("fixed_radial_terms", np.zeros((3, 3))), float)}
            r = {k: stats(parts_e[k], C[k]) for k in parts_e}
            r["total"] = stats(total, np.asarray(ent["cov_oskm"], float))
            r["sum_check_mm"] = float(np.linalg.norm(parts_e["pick"] + parts_e["chain"] - total))
            # the pick part split: the surface point seen through the left pick (click) and
            # the depth error along that ray (matching / right pick)
            lam0 = float(np.linalg.norm(trig.osk_to_left.apply(X_tp)))
            S = ray_surface(m[:2], trig, Tt, grid, meta, lam0)
            uv_true_l = trig.left.project(X_true_osk[None], trig.osk_to_left)[0]
            uv_true_r = trig.right.project(X_true_osk[None], trig.osk_to_right)[0]
            r["left_click_err_px"] = (m[:2] - uv_true_l).tolist()
            r["right_err_px_vs_true_target"] = (m[2:] - uv_true_r).tolist()
            if S is not None:
                x_tp = Tt.apply(X_tp)
                click_e, match_e = S - x_true, x_tp - S
                cl = {k: np.asarray(v, float) for k, v in cp.items() if k == "picks"}
                mt = {k: np.asarray(v, float) for k, v in cp.items() if k == "matching"}
                r["click"] = stats(click_e, cl["picks"]) if cl else None
                if mt:
                    r["matching"] = stats(match_e, mt["matching"])
                uv_r_corr = trig.right.project(Tt.inverse().apply(S)[None], trig.osk_to_right)[0]
                r["right_err_px_vs_correspondence"] = (m[2:] - uv_r_corr).tolist()
                if label == "refined" and e.get("refinement"):
                    r["matching_sigma_px"] = e["refinement"].get("sigma_px")
            row[label] = r
        row["refinement"] = e.get("refinement")
        rows[tid] = row
    z = [r["refined"]["total"]["normalized"] for r in rows.values()]
    summ = {"normalized_rms": float(np.sqrt(np.mean(np.square(z)))) if z else None,
            "normalized_max": float(np.max(z)) if z else None}
    for part in ("pick", "orientation", "registration", "chain", "click", "matching"):
        v = [r["refined"][part]["normalized"] for r in rows.values() if r["refined"].get(part)]
        if v:
            summ[f"{part}_normalized_rms"] = float(np.sqrt(np.mean(np.square(v))))
    regd = registration_error(reg, truth)
    if (tdir / "marks").is_dir() and "state_covariance_marks" in (reg.raw or {}):
        regd["refits"] = registration_refits(root, reg, rig, trig, truth)
    return {"session": str(root), "registration": regd, "targets": rows, "summary": summ}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="+", type=Path)
    a = ap.parse_args(argv)
    res = {s.name: session_report(s) for s in a.sessions}
    z = [r["refined"]["total"]["normalized"] for s in res.values() for r in s["targets"].values()]
    res["overall"] = {"normalized_rms": float(np.sqrt(np.mean(np.square(z)))) if z else None,
                      "normalized_max": float(np.max(z)) if z else None, "n": len(z)}
    print(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
