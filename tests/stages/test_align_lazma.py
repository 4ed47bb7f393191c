"""Stage align_lazma on bench_small and on the GZU variants (fed orientation and registration,
see test_register_arm), scored against the simulator's window centre; and its refusals."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.common.errors import StageFailure
from pipeline.common.images import read_gray
from pipeline.common.io import read_json
from pipeline.photogrammetry.geometry import Camera, Transform
from pipeline.photogrammetry.lazma import roi_from_difference
from tests.conftest import rendered
from tests.stages.test_compute_targets import realized
from tests.stages.test_register_arm import feed, run_stage

ROOT = Path(__file__).resolve().parents[2]
INPUTS = ["session:lazma", "orientation", "registration"]
VARIANTS = ("gzu_checker_768", "gzu_stripes_768", "gzu_stem_768")
"""bench/scenes/gzu_*_small.yaml at 768² (tests/scenes/: focal length and principal point scaled,
0.75× the render time): a coarse side checker and a plain top; plain faces with three stripes;
the top half hidden by a thick stem (with blur, noise, 16-bit)."""


def miss_mm(lz: dict, session: Path) -> float:
    """Horizontal distance from where the final command puts the simulated GZU to the window centre."""
    t = json.loads((session / "truth" / "truth.json").read_text())
    p = realized(lz["final_command"], t["kinematic_error"])
    return float(np.linalg.norm(p[:2] - np.asarray(t["lazma_window_center_oskm_mm"])[:2]))


@pytest.fixture(scope="module")
def fed_lazma(bench_small_session: Path, tmp_path_factory):
    out = feed(bench_small_session, tmp_path_factory.mktemp("fed_lz") / "out")
    res = run_stage("align_lazma", bench_small_session, out, INPUTS, ["lazma"])
    return out, res


def session_copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("out", "calibration", "registration", "survey"))
    (dst / "survey").mkdir()
    shutil.copy(src / "survey" / "picks.csv", dst / "survey" / "picks.csv")
    return dst


def swap_lazma_images(s: Path) -> None:
    """Exchange ``lazma/reference_left.png`` and ``lazma/control_left.png`` of session ``s`` in place."""
    a, b, tmp = s / "lazma" / "reference_left.png", s / "lazma" / "control_left.png", s / "lazma" / "t.png"
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)


def rerun(src_out: Path, sess: Path, tmp: Path, **params):
    """align_lazma on ``sess`` with the fed orientation and registration of ``src_out``."""
    out = tmp / "out"
    shutil.copytree(src_out, out)
    (out / "lazma.json").unlink()
    return out, run_stage("align_lazma", sess, out, INPUTS, ["lazma"], **params)


def test_lazma_miss(fed_lazma, bench_small_session: Path):
    """The final command puts the simulated arm's GZU within 0.5 mm of the window centre,
    within 3σ; h unchanged; both methods ran and agree; the direct method's points were fitted
    with the arm marks (issue 21), its own top-face fit kept beside."""
    out, res = fed_lazma
    lz = read_json(out / "lazma.json")
    miss = miss_mm(lz, bench_small_session)
    assert miss <= 0.5 and miss <= 3 * lz["sigma_mm"]
    assert lz["final_command"]["h_mm"] == yaml.safe_load((bench_small_session / "session.yaml").read_text())[
        "lazma"]["control_command"]["h_mm"]
    assert res.verdicts["lazma"] == "pass"
    assert lz["method"] == "combined" and lz["agreement"]["agree"] and "offset_oskm_mm" in lz["methods"]["sift"]
    assert lz["geometry_model"].startswith("arm marks at their known heights")
    assert lz["methods"]["direct"]["geometry_model"].startswith("top-face plane")


def test_lazma_offset(fed_lazma, bench_small_session: Path):
    """The measured offset agrees with the simulated one within 0.3 mm; σ is positive and below 1 mm."""
    out, _ = fed_lazma
    lz = read_json(out / "lazma.json")
    t = json.loads((bench_small_session / "truth" / "truth.json").read_text())
    assert np.linalg.norm(np.subtract(lz["offset_oskm_mm"], t["lazma"]["offset_oskm_mm"])) <= 0.3
    assert 0 < lz["sigma_mm"] < 1.0 and lz["n_inliers"] >= 12


def test_cov_parts(fed_lazma):
    """The chain part of the σ splits into rig + registration."""
    lz = read_json(fed_lazma[0] / "lazma.json")
    for key in ("cov_parts_mm", "cov_offset_parts_mm"):
        p = lz[key]
        assert np.allclose(np.add(p["rig"], p["registration"]), p["chain"], atol=1e-15)


def test_roi_from_difference_covers_gzu(bench_small_session: Path):
    """The changed region near the GZU, found from the image difference, covers the GZU's box
    and stays close to it (the rest of the arm, which moved too, is left out)."""
    m = yaml.safe_load((bench_small_session / "session.yaml").read_text())
    x0, y0, x1, y1 = m["lazma"]["gzu_roi_px"]
    ref = read_gray(bench_small_session / "lazma" / "reference_left.png")
    ctl = read_gray(bench_small_session / "lazma" / "control_left.png")
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    roi = roi_from_difference(ref, ctl, c, 0.75 * max(x1 - x0, y1 - y0))
    assert roi is not None
    assert roi[0] <= c[0] <= roi[2] and roi[1] <= c[1] <= roi[3]
    assert roi[2] - roi[0] <= 2 * (x1 - x0) and roi[3] - roi[1] <= 2 * (y1 - y0)
    whole = roi_from_difference(ref, ctl)
    assert whole[2] - whole[0] > roi[2] - roi[0]


def test_real_pipeline_lazma(sample_run: Path):
    """End to end on bench_small: LAZMA miss through the simulated kinematics ≤ 1 mm."""
    ev = read_json(sample_run / "evaluation.json")["lazma"]
    assert ev["miss_mm"] <= 1.0


# --------------------------------------------------------------------------- GZU variants


@pytest.fixture(scope="module", params=VARIANTS)
def variant(request, tmp_path_factory):
    sess = rendered(str(ROOT / "tests" / "scenes" / f"{request.param}.yaml"), truth_only=True)
    out = feed(sess, tmp_path_factory.mktemp(f"fed_{request.param}") / "out")
    res = run_stage("align_lazma", sess, out, INPUTS, ["lazma"])
    return request.param, sess, out, res


def test_variant_miss(variant):
    """GZUs unlike the default one (no fine texture: a side checker, stripes; the top half
    hidden by the stem), 768 px, noise, blur, 16-bit: miss ≤ 0.6 mm (goal at 1024²: 1 mm),
    within 3.5σ, σ below 0.5 mm. Measured at 768² (checker, stripes, stem): miss 0.116, 0.118,
    0.069 mm, σ 0.160, 0.184, 0.168 mm, 31, 19, 24 points used; at 1024² 0.221, 0.086, 0.064 mm,
    σ 0.154, 0.160, 0.156 mm, 30, 23, 23."""
    name, sess, out, res = variant
    lz = read_json(out / "lazma.json")
    miss = miss_mm(lz, sess)
    assert miss <= 0.6, (name, miss)
    assert miss <= 3.5 * lz["sigma_mm"] and lz["sigma_mm"] < 0.5, (name, miss, lz["sigma_mm"])
    assert res.verdicts["lazma"] == "pass"
    assert lz["methods"]["direct"]["n_used"] >= 12


# --------------------------------------------------------------------------- refusals


def _paint_disc(path: Path, centre, radius: float, value: float) -> None:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    top = np.iinfo(img.dtype).max
    cv2.circle(img, (int(centre[0]), int(centre[1])), int(radius), int(value * top), -1)
    cv2.imwrite(str(path), img)


def test_hidden_gzu_refused(fed_lazma, bench_small_session: Path, tmp_path: Path):
    """The GZU hidden in both images (a flat disc over where it is sought): exit 2 naming it, no lazma.json."""
    out0, _ = fed_lazma
    c = read_json(out0 / "lazma.json")["search_centre_px"]
    sess = session_copy(bench_small_session, tmp_path / "s")
    for f in ("reference_left.png", "control_left.png"):
        _paint_disc(sess / "lazma" / f, c, 170, 0.35)
    with pytest.raises(StageFailure) as ei:
        rerun(out0, sess, tmp_path)
    assert ei.value.where == "lazma" and "GZU not visible enough" in ei.value.what
    assert not (tmp_path / "out" / "lazma.json").exists()


def test_out_of_frame_refused(fed_lazma, bench_small_session: Path, tmp_path: Path):
    """A control command that puts the GZU outside the left image: exit 2, 'out of frame'."""
    out0, _ = fed_lazma
    sess = session_copy(bench_small_session, tmp_path / "s")
    m = yaml.safe_load((sess / "session.yaml").read_text())
    m["lazma"]["control_command"]["az_deg"] += 120.0
    (sess / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    with pytest.raises(StageFailure) as ei:
        rerun(out0, sess, tmp_path)
    assert "GZU out of frame" in ei.value.what


def test_saturated_refused(fed_lazma, bench_small_session: Path, tmp_path: Path):
    """Both LAZMA images overexposed (×6, clipped): exit 2, 'saturated'."""
    out0, _ = fed_lazma
    sess = session_copy(bench_small_session, tmp_path / "s")
    for f in ("reference_left.png", "control_left.png"):
        img = cv2.imread(str(sess / "lazma" / f), cv2.IMREAD_UNCHANGED)
        top = np.iinfo(img.dtype).max
        cv2.imwrite(str(sess / "lazma" / f), np.clip(img.astype(np.float64) * 6, 0, top).astype(img.dtype))
    with pytest.raises(StageFailure) as ei:
        rerun(out0, sess, tmp_path)
    assert "saturated" in ei.value.what


def test_methods_disagree_refused(fed_lazma, bench_small_session: Path, tmp_path: Path):
    """SIFT pointed (lazma.gzu_roi_px) at the arm's mark plates, which move with the GZU but
    some 280 mm above its top face: its offset, through the top-face geometry (the marks not
    used, ``marks=False``), is wrong by far more than the σ, and the stage refuses rather than
    pick one. (With the marks, those points get their own heights and agree.)"""
    out0, _ = fed_lazma
    t = json.loads((bench_small_session / "truth" / "truth.json").read_text())
    m = yaml.safe_load((bench_small_session / "session.yaml").read_text())
    p2o = Transform.from_json(t["lazma"]["reference"]["pskm_to_oskm"], "pskm", "oskm")
    cam = Camera.from_json(t["cameras"]["left"])
    l2o = Transform.from_json(t["left_to_oskm"], "left", "oskm")
    pts = np.array([mk["center"] for mk in m["manipulator"]["marks_pskm_mm"].values()], float)
    uv = cam.project(p2o.apply(pts), l2o.inverse())
    lo, hi = uv.min(axis=0) - 30, uv.max(axis=0) + 30
    sess = session_copy(bench_small_session, tmp_path / "s")
    m["lazma"]["gzu_roi_px"] = [int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])]
    (sess / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    with pytest.raises(StageFailure) as ei:
        rerun(out0, sess, tmp_path, marks=False)
    assert "methods disagree" in ei.value.what
    assert not (tmp_path / "out" / "lazma.json").exists()


def test_control_blurred_still_aligns(fed_lazma, bench_small_session: Path, tmp_path: Path):
    """A control image 1.5 px blurrier than the reference (another day's focus): the sharper
    one is blurred to match (named in the method) and the miss stays ≤ 0.5 mm."""
    out0, _ = fed_lazma
    sess = session_copy(bench_small_session, tmp_path / "s")
    p = sess / "lazma" / "control_left.png"
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(p), np.rint(cv2.GaussianBlur(img.astype(np.float64), (0, 0), 1.5)).astype(img.dtype))
    out, _ = rerun(out0, sess, tmp_path)
    lz = read_json(out / "lazma.json")
    assert "reference blurred" in lz["methods"]["direct"]["method"]
    assert miss_mm(lz, bench_small_session) <= 0.5
