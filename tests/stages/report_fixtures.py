"""Spec-shaped stage outputs written by hand (through their schemas, pipeline/artifacts), so the report can be tested without a full run.

:func:`write_outputs` writes every input of ``render_report`` (SESSION_FORMAT.md keys, plus a
few extension keys) for a session made by ``tests.conftest.write_minimal_session``: a
rig looking down on the working area from 1 m, a smooth DEM, two targets, a LAZMA result.
:func:`report_inputs` maps them to the artifact names the engine passes in ``ctx.inputs``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.artifacts import (
    DemCompare,
    DemMeta,
    Detections,
    Evaluation,
    Lazma,
    Orientation,
    Registration,
    RunState,
    StageMetrics,
    Targets,
    write_artifact,
)
from pipeline.common.io import write_float_tif
from pipeline.photogrammetry.geometry import Camera, Transform

ARTIFACTS = {
    "detections": "detections.json", "marks_overlays": "overlays/marks", "orientation": "orientation.json",
    "orient_residuals": "orientation_residuals.csv", "registration": "registration.json",
    "dem": "dem/dem.tif", "dem_meta": "dem/dem.json", "dem_sigma": "dem/dem_sigma.tif",
    "dem_flags": "dem/dem_flags.tif", "ortho": "dem/ortho.png", "manual_dem": "dem/manual_dem.tif",
    "dem_compare": "dem/compare.json", "dem_diff": "dem/diff.tif", "targets": "targets.json", "lazma": "lazma.json",
    "placement_map": "dem/placement_3sigma.tif",
    "metrics": "metrics", "evaluation": "evaluation.json", "run": "state.json",
}
STAGES = ["detect_marks", "orient", "register_arm", "build_dem", "build_manual_dem", "compute_targets",
          "map_placement", "align_lazma", "render_report"]
# which outputs each stage writes (for simulating a failure: later stages' outputs are absent)
STAGE_OUTPUTS = {
    "detect_marks": ["detections", "marks_overlays"], "orient": ["orientation", "orient_residuals"],
    "register_arm": ["registration"], "build_dem": ["dem", "dem_meta", "dem_sigma", "dem_flags", "ortho"],
    "build_manual_dem": ["manual_dem", "dem_compare", "dem_diff"], "compute_targets": ["targets"], "align_lazma": ["lazma"],
    "map_placement": ["placement_map"],
}


def rig(size: int) -> tuple[Camera, Camera, Transform, Transform]:
    """Left/right cameras 1 m above the OSK floor looking straight down, 200 mm baseline."""
    f = 0.7 * size
    cam = Camera(size, size, f, f, (size - 1) / 2, (size - 1) / 2, np.array([-0.05, 0.01, 0, 0, 0.0]))
    R = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    C_left = np.array([-100.0, 800.0, 1000.0])
    C_right = np.array([100.0, 800.0, 1000.0])
    return (cam, cam, Transform(R, -R @ C_left, "osk", "left"), Transform(R, -R @ C_right, "osk", "right"))


def texture(shape: tuple[int, int], seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, shape).astype(np.float32), (0, 0), 3.0)
    img = (img - img.min()) / (np.ptp(img) + 1e-9) * 200 + 30
    return img.astype(np.uint8)


def write_outputs(root: Path, size: int, *, n_overlays: int = 4, upto: str | None = None) -> Path:
    """Write spec-shaped outputs under ``root/out`` (stages after ``upto`` left out); return out/."""
    out = root / "out"
    out.mkdir(parents=True, exist_ok=True)
    sid = "minimal-0001"
    done = STAGES if upto is None else STAGES[: STAGES.index(upto) + 1]
    left, right, osk_to_left, osk_to_right = rig(size)
    rng = np.random.default_rng(7)

    if "detect_marks" in done:
        images = {}
        ov = out / "overlays" / "marks"
        k = 0
        for j, pos in enumerate(["to_left", "to_center", "to_right"]):
            for side in ("left", "right"):
                rel = f"calibration/{pos}/{side}.png"
                images[rel] = {
                    "rel": rel, "kind": "calibration", "position": pos, "side": side, "overlay": rel,
                    "marks_csv": f"{rel}.csv", "n_dots": 181,
                    "boards": {"floor": {"accepted": True, "n_dots": 63 - j}, "back": {"accepted": True, "n_dots": 60},
                               "side": {"accepted": j != 1, "n_dots": 58 if j != 1 else 0,
                                        "reason": None if j != 1 else "fewer than 3 markers"}},
                    "rejected": [{"kind": "dot", "board": "floor", "i": 3, "j": j,
                                  "reason": "ellipse fit residual 0.9 px > 0.5 px"}]}
                if k < n_overlays:
                    img = cv2.cvtColor(texture((size, size), k), cv2.COLOR_GRAY2BGR)
                    for q in range(20):
                        cv2.circle(img, (int(size * (0.1 + 0.04 * q)), int(size * (0.2 + 0.03 * k))),
                                   max(3, size // 80), (0, 255, 0), 2)
                    (ov / rel).parent.mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(ov / rel), img)
                k += 1
        rel = "registration/pose_01/left.png"
        images[rel] = {"rel": rel, "kind": "registration", "pose": "pose_01", "side": "left",
                       "arm_marks": {"M1": {"id": 40, "x": 10.0, "y": 20.0}, "M2": {"id": 41, "x": 30.0, "y": 20.0}},
                       "rejected": []}
        write_artifact(out / "detections.json", Detections.build({"images": images, "n_images": len(images)}, sid))

    if "orient" in done:
        names = [f"{s}.{k}" for s in ("left", "right") for k in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")]
        names += [f"left_to_right.{k}" for k in ("rx", "ry", "rz", "tx", "ty", "tz")]
        names += [f"bsk_to_osk.{k}" for k in ("rx", "ry", "rz", "tx", "ty", "tz")]
        names += [f"to_left_to_osk.{k}" for k in ("rx", "ry", "rz", "tx", "ty", "tz")]
        names += [f"to_right_to_osk.{k}" for k in ("rx", "ry", "rz", "tx", "ty", "tz")]
        A = rng.normal(size=(len(names), len(names)))
        cov = (A @ A.T) / len(names) * 0.01
        params = [{"name": n, "value": float(rng.normal()), "sigma": float(np.sqrt(cov[i, i]))}
                  for i, n in enumerate(names)]
        l2r = osk_to_right @ osk_to_left.inverse()
        ident = Transform.identity("a", "b").to_json()
        write_artifact(out / "orientation.json", Orientation.build({
            "cameras": {"left": left.to_json(), "right": right.to_json()},
            "left_to_right": l2r.to_json(), "bsk_to_osk": osk_to_left.inverse().to_json(),
            "osk_to_left": osk_to_left.to_json(), "osk_to_right": osk_to_right.to_json(),
            "to_left_to_osk": Transform.from_rotvec([0, 0, 0.3], [400, 0, 0], "a", "b").to_json(),
            "to_center_to_osk": ident, "to_right_to_osk": Transform.from_rotvec([0, 0, -0.3], [-400, 0, 0], "a", "b").to_json(),
            "baseline_mm": 200.0, "parameters": params, "rms_px": 0.21, "n_observations": 4200, "n_rejected": 3,
            "covariance": {"names": names, "matrix": cov.tolist()},
            "x_opencv_crosscheck": {"rms_px": 0.25, "baseline_mm": 200.3, "rotation_diff_deg": 0.01,
                                    "translation_diff_mm": 0.4, "fx_diff_px": [0.3, -0.2]},
            "initial": {"stereo_checks": [{"position": "to_left", "baseline_direction_err_deg": 0.5,
                                           "rel_rotation_vs_nominal_deg": 0.3, "baseline_ratio": 1.002,
                                           "baseline_direction_vs_adjusted_deg": 0.7,
                                           "rel_rotation_vs_adjusted_deg": 0.1,
                                           "baseline_ratio_vs_adjusted": 1.003}]},
        }, sid))
        with open(out / "orientation_residuals.csv", "w") as fh:
            fh.write("image,point,x,y,x_fit,y_fit,dx,dy,residual_px,sigma_px,status,reason\n")
            for k in range(400):
                cam = "left" if k % 2 else "right"
                x, y = rng.uniform(0, size, 2)
                dx, dy = rng.normal(0, 0.2, 2)
                st = "inlier" if k % 50 else "rejected"
                fh.write(f"calibration/to_left/{cam}.png,\"floor({k % 9},{k % 7})\",{x:.2f},{y:.2f},{x - dx:.2f},"
                         f"{y - dy:.2f},{dx:.4f},{dy:.4f},{np.hypot(dx, dy):.4f},0.2,{st},\n")

    if "register_arm" in done:
        poses = []
        for k in range(1, 6):
            r = rng.normal(0, 0.5, 3)
            poses.append({"name": f"pose_{k:02d}", "command": {"az_deg": -30.0 + 15 * k, "r_mm": 700.0, "h_mm": -500.0},
                          "used": k != 5, "reason": None if k != 5 else "marks not found",
                          "residual_mm": {"xyz": r, "norm": float(np.linalg.norm(r))}})
        write_artifact(out / "registration.json", Registration.build({
            "osk_to_oskm": Transform.identity("osk", "oskm").to_json(),
            "parameters": [{"name": "osk_to_oskm.rx_deg", "value": 0.1, "sigma": 0.01}],
            "poses": poses, "rms_mm": 0.5, "sigma0": 1.0,
            "kinematic_error": {"r_scale": 1.002, "dr_mm": -1.5, "sigma_r_scale": 0.001, "sigma_dr_mm": 0.8},
            "state_covariance": {"names": ["rx", "ry"], "matrix": [[1e-8, 0], [0, 1e-8]]},
        }, sid))

    grid_rows, grid_cols, cell = 80, 100, 10.0
    origin = [-495.0, 405.0]
    if "build_dem" in done:
        X, Y = np.meshgrid(origin[0] + cell * np.arange(grid_cols), origin[1] + cell * np.arange(grid_rows))
        dem = (-40 + 30 * np.sin(X / 150.0) * np.cos(Y / 200.0) - 0.02 * (Y - 800)).astype(np.float32)
        dem[:5, :7] = np.nan
        write_float_tif(out / "dem" / "dem.tif", dem)
        write_float_tif(out / "dem" / "dem_sigma.tif", (0.5 + 0.001 * np.abs(X)).astype(np.float32))
        write_float_tif(out / "dem" / "dem_flags.tif", (np.isnan(dem) * 1 + (X > 400) * 2).astype(np.float32))
        write_artifact(out / "dem" / "dem.json", DemMeta.build({
            "origin_mm": origin, "cell_mm": cell, "shape": [grid_rows, grid_cols], "frame": "oskm",
            "flags": {"file": "dem_flags.tif", "bits": {"1": "shadow: in a cast shadow", "2": "occluded: hidden",
                                                        "4": "filled: no measurement"}}}, sid))
        cv2.imwrite(str(out / "dem" / "ortho.png"), texture((grid_rows, grid_cols), 11))
        np.save(out / "dem" / ".dem.npy", dem)
    if "build_manual_dem" in done:
        dem = np.load(out / "dem" / ".dem.npy")
        manual = (dem + rng.normal(0, 1.0, dem.shape)).astype(np.float32)
        write_float_tif(out / "dem" / "manual_dem.tif", manual)
        write_float_tif(out / "dem" / "diff.tif", dem - manual)
        write_artifact(out / "dem" / "compare.json", DemCompare.build({
            "n_manual_points": 12,
            "dense_at_points": {"n": 12, "mean": 0.1, "rms": 1.2, "max_abs": 2.5, "points": {
                f"M{k}": {"xyz_oskm": [0.0, 800.0, -40.0], "dense_z_mm": -40.2, "dense_minus_point_mm": -0.2}
                for k in range(4)}},
            "dense_minus_manual": {"n": 7000, "mean": 0.0, "rms": 1.0, "max_abs": 4.0, "cells_compared": 7000},
            "points_rms_mm": 1.2, "cells_rms_mm": 1.0}, sid))

    if "compute_targets" in done:
        tg = {}
        for k, xyz in enumerate([[100.0, 800.0, -50.0], [-250.0, 650.0, -30.0], [1300.0, 1400.0, -10.0]]):
            C = np.diag([4.0, 9.0, 16.0]) + 1.5
            r3 = [12.1, 16.5, 9.0][k]
            tg[f"T{k + 1}"] = {"xyz_bsk": xyz, "xyz_osk": xyz, "xyz_oskm": xyz, "cov_oskm": C.tolist(),
                               "command": {"az_deg": 10.0 * k, "r_mm": 800.0, "h_mm": -500.0},
                               "reachable": k < 2, "source": "picks", "placement_radius_3sigma_mm": r3,
                               "verdict": ("pass" if r3 <= 15 else "fail") if k < 2 else "unreachable",
                               "raw": {"xyz_oskm": [xyz[0] + 1.0, xyz[1], xyz[2] + 0.5]}}
            if k == 2:
                tg[f"T{k + 1}"]["reason"] = "r 1910 mm beyond the limit 1100 mm"
        write_artifact(out / "targets.json", Targets.build({
            "targets": tg, "kinematic_compensation": {"r_scale": 1.002, "dr_mm": -1.5}, "requirement_mm": 15.0}, sid))

    if "map_placement" in done:
        X, Y = np.meshgrid(origin[0] + cell * np.arange(grid_cols), origin[1] + cell * np.arange(grid_rows))
        r3 = (6.0 + 0.02 * np.hypot(X, Y - 300.0) ** 0.9).astype(np.float32)
        r3[np.hypot(X, Y) > 1100] = np.nan
        write_float_tif(out / "dem" / "placement_3sigma.tif", r3)

    if "align_lazma" in done:
        write_artifact(out / "lazma.json", Lazma.build({
            "image_shift_px": [6.5, -3.25], "offset_oskm_mm": [1.8, -0.9],
            "final_command": {"az_deg": 91.8, "r_mm": 401.2, "h_mm": -250.0}, "sigma_mm": 0.6,
            "radius_3sigma_mm": 1.8, "method": "sift+ransac", "n_inliers": 15,
            "matched_points": {"reference_px": [[size * 0.4 + k, size * 0.45 + k % 5] for k in range(15)],
                               "control_px": [[size * 0.4 + k + 6.5, size * 0.45 + k % 5 - 3.25] for k in range(15)]},
        }, sid))

    mdir = out / "metrics"
    mdir.mkdir(exist_ok=True)
    for st in done:
        if st == "render_report":
            continue
        rec = {"stage": st, "seconds": 1.5, "metrics": {"n_items": 3.0}, "details": {}, "warnings": [],
               "verdicts": {}}
        if st == "compute_targets":
            rec["verdicts"] = {"target": "pass"}
            rec["verdicts"] = {"target": "fail"}
            rec["metrics"] = {"max_placement_radius_3sigma_mm": 16.5}
        if st == "align_lazma":
            rec["verdicts"] = {"lazma": "pass"}
            rec["metrics"] = {"radius_3sigma_mm": 1.8}
            rec["warnings"] = ["few matches: 15"]
        write_artifact(mdir / f"{st}.json", StageMetrics.build(rec, sid))
    failed = None if upto is None or upto == "render_report" else STAGES[STAGES.index(upto) + 1]
    stages = {}
    for st in STAGES:
        if st in done:
            stages[st] = {"status": "ran" if st != "detect_marks" else "skipped", "reason": "inputs changed",
                          "seconds": 1.5, "cache_key": "abc123def4567890"}
        elif st == failed:
            stages[st] = {"status": "failed", "reason": "too few usable poses: 2 < 3", "seconds": 0.2,
                          "cache_key": None}
        else:
            stages[st] = {"status": "not_run", "reason": None, "seconds": 0.0, "cache_key": None}
    state = {"session_id": sid, "packages": {"numpy": np.__version__, "opencv": cv2.__version__},
             "stages": stages,
             "failure": None if failed is None else {"stage": failed, "where": "registration/pose_03/left.png",
                                                     "what": "too few usable poses: 2 < 3"},
             "warnings": ["survey/left.png: saturated: 2.5 % of pixels at full scale"]}
    write_artifact(out / "state.json", RunState.build(state))
    if upto is None:
        write_artifact(out / "evaluation.json", Evaluation.build({
            "targets": {"per_target": {"T1": {"err_mm": 3.2, "command_miss_mm": 3.5},
                                       "T2": {"err_mm": 4.1, "command_miss_mm": 4.4}}, "err_mm.max": 4.1},
            "lazma": {"miss_mm": 1.1}, "orientation": {"baseline_err_mm": 0.05},
            "headline": {"target_err_max_mm": {"value": 4.1, "goal": "≤ 5 mm", "verdict": "meets"},
                         "command_miss_max_mm": {"value": 4.4, "goal": "≤ 5 mm", "verdict": "meets"},
                         "lazma_miss_mm": {"value": 1.1, "goal": "≤ 1 mm", "verdict": "misses"}}}, sid))
    return out


def report_inputs(root: Path) -> dict[str, Path]:
    """ctx.inputs as the engine builds it: existing artifacts only, plus the session files."""
    out = root / "out"
    inputs = {k: out / v for k, v in ARTIFACTS.items() if (out / v).exists()}
    inputs["session:survey/left.png"] = root / "survey" / "left.png"
    inputs["session:lazma"] = root / "lazma"
    return inputs
