"""Stage register_arm on bench_small, fed with an orientation drawn around the simulator's
values (its covariance) and arm marks from truth/marks plus detection noise, so that the
stage is tested alone; and the end-to-end figures of the real pipeline (``sample_run``)."""

from __future__ import annotations

import csv
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.common.errors import InputFileError, StageFailure
from pipeline.common.io import read_json, write_json
from pipeline.engine.stage import StageContext
from pipeline.photogrammetry.geometry import Camera, Transform
from pipeline.photogrammetry.rig import REG_STATE_NAMES, RIG_STATE_NAMES, Rig, perturb_rig
from pipeline.session.manifest import load_session

ROOT = Path(__file__).resolve().parents[2]
MARK_SIGMA_PX = 0.05
# rig-state σ of the fed orientation (independent per camera, about what orient reaches on
# bench_small for the relative orientation): fx fy cx cy (px), k1 k2 p1 p2 k3, rotation (rad), t (mm)
RIG_SIGMA = np.array([0.08, 0.08, 0.08, 0.08, 2e-4, 3e-4, 4e-5, 4e-5, 0.0, 3e-5, 3e-5, 3e-5, 0.1, 0.1, 0.1] * 2)


def artifact_paths() -> dict[str, str]:
    return yaml.safe_load((ROOT / "configs" / "pipeline.yaml").read_text())["artifacts"]


def run_stage(name: str, session_root: Path, out: Path, inputs: list[str], outputs: list[str], **params):
    """Run ``stages.<name>.run`` directly on ``out`` (inputs are artifact names under out/,
    or ``session:<rel>``); outputs are written straight into ``out``."""
    import importlib

    mod = importlib.import_module(f"stages.{name}")
    arts = artifact_paths()
    session = load_session(session_root, check_images=False)
    ins = {}
    for a in inputs:
        if a.startswith("session:"):
            ins[a] = session_root / a.split(":", 1)[1]
        elif (out / arts[a]).exists():
            ins[a] = out / arts[a]
    outs = {}
    for a in outputs:
        p = out / arts[a]
        (p if arts[a].endswith("/") else p.parent).mkdir(parents=True, exist_ok=True)
        outs[a] = p
    ctx = StageContext(name, session, ins, outs, mod.Params(**params), 12345, logging.getLogger("test"))
    return mod.run(ctx)


def write_fed_orientation(session_root: Path, out: Path, rng: np.random.Generator) -> Rig:
    """orientation.json: the simulator's rig moved by a draw of RIG_SIGMA, with that covariance."""
    t = json.loads((session_root / "truth" / "truth.json").read_text())
    cams = {s: Camera.from_json(t["cameras"][s]) for s in ("left", "right")}
    o2l = Transform.from_json(t["osk_to_left"], "osk", "left")
    o2r = Transform.from_json(t["osk_to_right"], "osk", "right")
    rig = perturb_rig(Rig(cams["left"], cams["right"], o2l, o2r, Transform.from_json(t["bsk_to_osk"], "bsk", "osk")),
                      rng.normal(0.0, 1.0, RIG_SIGMA.size) * RIG_SIGMA)
    d = {"cameras": {s: rig.camera(s).to_json() for s in ("left", "right")},
         "left_to_right": rig.left_to_right.to_json(), "osk_to_left": rig.osk_to_left.to_json(),
         "osk_to_right": rig.osk_to_right.to_json(), "bsk_to_osk": rig.bsk_to_osk.to_json(),
         "baseline_mm": float(np.linalg.norm(rig.left_to_right.t)),
         "parameters": [], "rms_px": 0.0, "n_observations": 0, "n_rejected": 0,      # spec fields (unused here)
         "rig_covariance": {"names": list(RIG_STATE_NAMES), "matrix": np.diag(RIG_SIGMA ** 2)}}
    write_json(out / "orientation.json", d, t["session_id"])
    return rig


def write_fed_marks(session_root: Path, out: Path, rng: np.random.Generator, sigma: float = MARK_SIGMA_PX) -> None:
    """marks/registration/<pose>/<side>.png.csv from truth/marks plus N(0, σ) noise."""
    src = session_root / "truth" / "marks" / "registration"
    for pose in sorted(src.iterdir()):
        for f in sorted(pose.glob("*.png.csv")):
            rows = list(csv.DictReader(open(f)))
            dst = out / "marks" / "registration" / pose.name / f.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            with open(dst, "w") as fh:
                fh.write("mark,x,y,sigma_px\n")
                for r in rows:
                    x, y = float(r["x"]) + rng.normal(0, sigma), float(r["y"]) + rng.normal(0, sigma)
                    fh.write(f"{r['mark']},{x:.4f},{y:.4f},{sigma}\n")
    write_json(out / "detections.json", {"images": {}}, None)


def feed(session_root: Path, out: Path, seed: int = 7) -> Path:
    """A fed out/ folder: orientation and marks as above, registration run on them."""
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    write_fed_orientation(session_root, out, rng)
    write_fed_marks(session_root, out, rng)
    run_stage("register_arm", session_root, out, ["marks", "detections", "orientation"], ["registration"])
    return out


def working_area_error(out: Path, session_root: Path) -> np.ndarray:
    """|est osk_to_oskm − true| at a grid of working-area points (mm)."""
    t = json.loads((session_root / "truth" / "truth.json").read_text())
    est = Transform.from_json(read_json(out / "registration.json")["osk_to_oskm"], "osk", "oskm")
    tr = Transform.from_json(t["osk_to_oskm"], "osk", "oskm")
    pts = np.stack(np.meshgrid(np.linspace(-600, 300, 7), np.linspace(400, 1150, 7), [-750.0]), -1).reshape(-1, 3)
    return np.linalg.norm(est.apply(tr.inverse().apply(pts)) - pts, axis=1)


@pytest.fixture(scope="module")
def fed(bench_small_session: Path, tmp_path_factory) -> Path:
    return feed(bench_small_session, tmp_path_factory.mktemp("fed_reg") / "out")


def test_registration_accuracy(fed: Path, bench_small_session: Path):
    """Fed marks (0.05 px): OSK → OSKM within 2 mm RMS over the working area; all six poses used."""
    reg = read_json(fed / "registration.json")
    err = working_area_error(fed, bench_small_session)
    assert float(np.sqrt(np.mean(err ** 2))) < 2.0
    assert reg["n_poses_used"] == 6 and all(p["used"] for p in reg["poses"])
    assert 0.3 < reg["sigma0"] < 3.0


def test_radial_error_within_sigma(fed: Path, bench_small_session: Path):
    """The estimated r_scale and dr lie within 4σ of the simulated arm's."""
    k = read_json(fed / "registration.json")["kinematic_error"]
    kt = json.loads((bench_small_session / "truth" / "truth.json").read_text())["kinematic_error"]
    assert k["estimated"]["r_scale"] and k["estimated"]["dr_mm"]
    assert abs(k["r_scale"] - kt["r_scale"]) < 4 * k["sigma_r_scale"]
    assert abs(k["dr_mm"] - kt["dr_mm"]) < 4 * k["sigma_dr_mm"]


def test_registration_json_contract(fed: Path):
    """registration.json carries the state covariance (8×8, PSD), the rig Jacobian and per-pose residuals."""
    reg = read_json(fed / "registration.json")
    C = np.asarray(reg["state_covariance"]["matrix"])
    assert tuple(reg["state_covariance"]["names"]) == REG_STATE_NAMES and C.shape == (8, 8)
    assert np.min(np.linalg.eigvalsh(C)) > -1e-12
    assert np.asarray(reg["rig_jacobian"]["matrix"]).shape == (8, 30)
    for p in reg["poses"]:
        assert len(p["residual_mm"]["xyz"]) == 3 and p["residual_mm"]["norm"] >= 0
    assert {x["name"] for x in reg["parameters"]} >= {"r_scale", "dr_mm"}


def test_missing_mark_drops_pose(fed: Path, bench_small_session: Path, tmp_path: Path):
    """A pose whose mark is missing in one image is dropped with that reason; the rest register."""
    out = tmp_path / "out"
    shutil.copytree(fed, out)
    f = out / "marks" / "registration" / "pose_02" / "left.png.csv"
    lines = [ln for ln in f.read_text().splitlines() if not ln.startswith("M2,")]
    f.write_text("\n".join(lines) + "\n")
    res = run_stage("register_arm", bench_small_session, out, ["marks", "detections", "orientation"], ["registration"])
    reg = read_json(out / "registration.json")
    p2 = next(p for p in reg["poses"] if p["name"] == "pose_02")
    assert not p2["used"] and "M2" in p2["reason"] and "left" in p2["reason"]
    assert res.metrics["n_poses_used"] == 5


def test_too_few_poses_is_stage_failure(fed: Path, bench_small_session: Path, tmp_path: Path):
    """With only two poses' marks left the stage fails (exit 2) naming registration.poses."""
    out = tmp_path / "out"
    shutil.copytree(fed, out)
    for pose in ("pose_01", "pose_02", "pose_03", "pose_04"):
        shutil.rmtree(out / "marks" / "registration" / pose)
    with pytest.raises(StageFailure) as ei:
        run_stage("register_arm", bench_small_session, out, ["marks", "detections", "orientation"], ["registration"])
    assert ei.value.where == "registration.poses" and "only 2 usable" in ei.value.what


def test_config_fixes_radial_terms(fed: Path, bench_small_session: Path, tmp_path: Path):
    """estimate_r_scale/estimate_dr false: both fixed (1, 0) with the configs reason."""
    out = tmp_path / "out"
    shutil.copytree(fed, out)
    run_stage("register_arm", bench_small_session, out, ["marks", "detections", "orientation"], ["registration"],
              estimate_r_scale=False, estimate_dr=False)
    k = read_json(out / "registration.json")["kinematic_error"]
    assert k["r_scale"] == 1.0 and k["dr_mm"] == 0.0
    assert not k["estimated"]["r_scale"] and "configs" in k["reason"]["dr_mm"]


def test_real_pipeline_registration(sample_run: Path):
    """End to end on bench_small: at least 3 poses used, OSK → OSKM within 5 mm RMS over the working area."""
    ev = read_json(sample_run / "evaluation.json")
    reg = read_json(sample_run / "registration.json")
    assert reg["n_poses_used"] >= 3
    assert ev["registration"]["rms_mm"] < 5.0


# --------------------------------------------------------------------------- one misdetected mark

PULLED_M2_PX = (-1.18, -0.25)
"""hist_x15 (bench/history_series.py: hist_e at seed 15, 0.3° of yaw), pose_04 left M2: the
centre from ArUco's corners minus the true one (one corner pulled 2.7 px along a side), which
the detector used to report with σ 0.1 px."""


def registration_state_error(out: Path, session_root: Path) -> tuple[np.ndarray, np.ndarray]:
    """(estimated − true registration state (8,), its state covariance (8, 8)) (rad, mm, 1, mm)."""
    from pipeline.photogrammetry.geometry import matrix_to_rotvec
    reg = read_json(out / "registration.json")
    t = json.loads((session_root / "truth" / "truth.json").read_text())
    est = Transform.from_json(reg["osk_to_oskm"], "osk", "oskm")
    tr = Transform.from_json(t["osk_to_oskm"], "osk", "oskm")
    k, kt = reg["kinematic_error"], t["kinematic_error"]
    d = np.r_[matrix_to_rotvec(est.R @ tr.R.T), est.t - tr.t, k["r_scale"] - kt["r_scale"], k["dr_mm"] - kt["dr_mm"]]
    return d, np.asarray(reg["state_covariance"]["matrix"])


def test_misdetected_mark_drops_its_pose(oriented: Path, tmp_path: Path):
    """Real marks and orientation of bench_small (detect_marks, orient), one mark moved by the
    error the ArUco fallback made (pose_04 left M2, σ 0.1 px): the pose's marks fail the χ²
    test against the design geometry, the pose is dropped with a warning naming it and M2,
    and the registration matches the truth within its σ (Mahalanobis², 8 dof, below the 99.9 %
    point); without the test the same marks corrupt it (σ0 inflated: refused by fit_sigma0)."""
    from scipy.stats import chi2
    out = tmp_path / "out"
    out.mkdir()
    for name in ("marks", "detections.json", "orientation.json"):
        src = oriented / "out" / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, out / name)
    clean = run_stage("register_arm", oriented, out, ["marks", "detections", "orientation"], ["registration"])
    reg = read_json(out / "registration.json")
    assert reg["n_poses_used"] == 6 and not any("dropped" in w for w in clean.warnings)
    f = out / "marks" / "registration" / "pose_04" / "left.png.csv"
    rows = list(csv.DictReader(open(f)))
    with open(f, "w") as fh:
        fh.write("mark,x,y,sigma_px\n")
        for r in rows:
            x, y, s = float(r["x"]), float(r["y"]), float(r["sigma_px"])
            if r["mark"] == "M2":
                x, y, s = x + PULLED_M2_PX[0], y + PULLED_M2_PX[1], 0.1
            fh.write(f"{r['mark']},{x:.4f},{y:.4f},{s}\n")
    res = run_stage("register_arm", oriented, out, ["marks", "detections", "orientation"], ["registration"])
    reg = read_json(out / "registration.json")
    p4 = next(p for p in reg["poses"] if p["name"] == "pose_04")
    assert not p4["used"] and "M2" in p4["reason"] and "χ²" in p4["reason"]
    assert p4["marks_suspect"] == "M2" and p4["marks_chi2"] > 30
    assert any("pose_04" in w and "M2" in w for w in res.warnings)
    assert reg["n_poses_used"] == 5 and reg["variance_factor"] == 1.0
    d, C = registration_state_error(out, oriented)
    m2 = float(d @ np.linalg.pinv(C) @ d)
    assert m2 < chi2.ppf(0.999, 8)
    # without the test the same marks corrupt the fit (σ0 inflated): refused by register_arm.fit_sigma0
    with pytest.raises(InputFileError) as ei:
        run_stage("register_arm", oriented, out, ["marks", "detections", "orientation"], ["registration"],
                  marks_chi2_level=1.0)
    assert "register_arm.fit_sigma0" in ei.value.what
    assert float(ei.value.what.split("register_arm.fit_sigma0: ")[1].split()[0]) > 2 * reg["sigma0"]


def test_swapped_pose_images_refused(fed: Path, bench_small_session: Path, tmp_path: Path):
    """The marks of pose_01 and pose_02 swapped (their images in each other's folders): the GZU
    residuals of the fit are hundreds of mm, far beyond what the arm misses by, so the stage
    refuses (exit 2) instead of writing a registration with only a sigma0 warning."""
    out = tmp_path / "out"
    shutil.copytree(fed, out)
    assert max(p["residual_mm"]["norm"] for p in read_json(out / "registration.json")["poses"]) < 5.0
    reg_marks = out / "marks" / "registration"
    (reg_marks / "pose_01").rename(reg_marks / "tmp")
    (reg_marks / "pose_02").rename(reg_marks / "pose_01")
    (reg_marks / "tmp").rename(reg_marks / "pose_02")
    with pytest.raises(InputFileError) as ei:
        run_stage("register_arm", bench_small_session, out, ["marks", "detections", "orientation"], ["registration"])
    assert ei.value.where == "registration.poses, registration/"
    assert "do not agree" in ei.value.what and "more than 20 mm" in ei.value.what
    assert "register_arm.gzu_residual" in ei.value.what


def test_two_marks_ids_swapped_refused(fed: Path, bench_small_session: Path, tmp_path: Path):
    """Marks M1 and M2 exchanged in every registration image (as two ids swapped in
    ``manipulator.marks_pskm_mm`` make them): on bench_small's symmetric layout every pose still
    fits one rigid pose (a half turn away), the GZU residuals stay small and the radial terms take
    up the rest (dr 105 mm, every command 106 mm off, exit 0 before). The radial miss refuses it,
    naming the marks' coordinates; the fed registration's own radial miss is a few mm."""
    from pipeline.photogrammetry.slot_checks import radial_miss

    reg0 = read_json(fed / "registration.json")
    k = reg0["kinematic_error"]
    own = radial_miss([p["command"]["r_mm"] for p in reg0["poses"] if p["used"]], k["r_scale"], k["dr_mm"],
                      [p["name"] for p in reg0["poses"] if p["used"]], 30.0)
    assert own.result == "pass" and own.measured < 10.0
    assert any(c["name"] == "register_arm.radial_miss" and c["result"] == "pass" for c in reg0["checks"])
    out = tmp_path / "out"
    shutil.copytree(fed, out)
    for f in (out / "marks" / "registration").rglob("*.csv"):
        swap = {"M1": "M2", "M2": "M1"}
        rows = [(swap.get(ln.split(",", 1)[0], ln.split(",", 1)[0]) + "," + ln.split(",", 1)[1]) if "," in ln else ln
                for ln in f.read_text().splitlines()]
        f.write_text("\n".join(rows) + "\n")
    with pytest.raises(InputFileError) as ei:
        run_stage("register_arm", bench_small_session, out, ["marks", "detections", "orientation"], ["registration"])
    assert ei.value.where == "session.yaml: manipulator.marks_pskm_mm, registration.poses"
    assert "register_arm.radial_miss" in ei.value.what and "two marks' ids swapped" in ei.value.what
    miss = float(ei.value.what.split("radially by ")[1].split(" mm")[0])
    assert miss > 60.0


@pytest.mark.parametrize("shift_mm, result", [(20.0, "fail"), (10.0, "warn")])
def test_gzu_centre_mistyped_across_the_arm(fed: Path, bench_small_session: Path, tmp_path: Path, shift_mm, result):
    """``gzu_center_pskm_mm`` (and the top face) mistyped by 20 mm across the arm (PSKM X): the GZU
    centres no longer follow the commands as an arm does (sigma0 3.5, residuals 18 mm: under the
    20 mm residual bound) and every command is 26 mm off with a stated 3σ of 10 mm (exit 0 before):
    refused naming gzu_center_pskm_mm; at 10 mm (sigma0 2.0) a warning. The fed registration's
    own sigma0 passes (the pure check: a 3-pose fit's one degree of freedom allows more)."""
    from pipeline.photogrammetry.slot_checks import fit_sigma0

    reg0 = read_json(fed / "registration.json")
    own = next(c for c in reg0["checks"] if c["name"] == "register_arm.fit_sigma0")
    assert own["result"] == "pass" and own["measured"] < 1.5
    assert fit_sigma0(3.5, 1).result == "warn" and fit_sigma0(3.5, 10).result == "fail"
    sess = tmp_path / "s"
    shutil.copytree(bench_small_session, sess, ignore=shutil.ignore_patterns("out", "truth"))
    m = yaml.safe_load((sess / "session.yaml").read_text())
    for key in ("gzu_center_pskm_mm", "gzu_top_pskm_mm"):
        m["manipulator"][key][0] += shift_mm
    (sess / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    out = tmp_path / "out"
    shutil.copytree(fed, out)
    if result == "fail":
        with pytest.raises(InputFileError) as ei:
            run_stage("register_arm", sess, out, ["marks", "detections", "orientation"], ["registration"])
        assert ei.value.where == "session.yaml: manipulator.gzu_center_pskm_mm, registration.poses"
        assert "register_arm.fit_sigma0" in ei.value.what
        return
    res = run_stage("register_arm", sess, out, ["marks", "detections", "orientation"], ["registration"])
    assert any("register_arm.fit_sigma0" in w and "gzu_center_pskm_mm" in w for w in res.warnings)
    assert not any("covariance scaled by sigma0" in w for w in res.warnings)     # said once
