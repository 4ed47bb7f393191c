"""Stage detect_marks on the rendered bench_small session: dot and arm-mark accuracy against
the simulator's true projections, the spec's files, identities and their rejections."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from pipeline.common.io import read_json, read_table_csv


def _errors(work: Path, kind: str) -> tuple[np.ndarray, np.ndarray, int]:
    """(errors px, σ px, number of true points) of the dots (kind='board') or marks ('mark')."""
    errs, sig, n_true = [], [], 0
    tdir = work / "truth" / "marks"
    for tf in sorted(tdir.rglob("*.csv")):
        rel = tf.relative_to(tdir).as_posix()
        truth = read_table_csv(tf)
        if not truth or kind not in truth[0]:
            continue
        key = (lambda r: (r["board"], r["i"], r["j"])) if kind == "board" else (lambda r: r["mark"])
        t = {key(r): (float(r["x"]), float(r["y"])) for r in truth}
        n_true += len(t)
        for r in read_table_csv(work / "out" / "marks" / rel):
            if key(r) in t:
                errs.append(np.hypot(float(r["x"]) - t[key(r)][0], float(r["y"]) - t[key(r)][1]))
                sig.append(float(r["sigma_px"]))
    return np.array(errs), np.array(sig), n_true


def test_dot_centres_accurate(oriented):
    """Dot centres vs the projected 3D centres at 1024²: median ≤ 0.05 px, p99 ≤ 0.15 px, max ≤ 0.3 px."""
    e, _, n_true = _errors(oriented, "board")
    assert len(e) >= 0.95 * n_true
    assert np.median(e) <= 0.05, np.median(e)
    assert np.percentile(e, 99) <= 0.15, np.percentile(e, 99)
    assert e.max() <= 0.3


def test_no_wrong_identity(oriented):
    """Every reported dot is within 1 px of the true position of the dot it claims to be."""
    e, _, _ = _errors(oriented, "board")
    assert e.max() < 1.0


def test_arm_marks_accurate(oriented):
    """Arm-mark centres (diagonal intersection of the refined corners) within 0.6 px, median ≤ 0.2 px."""
    e, _, n_true = _errors(oriented, "mark")
    assert len(e) >= 0.8 * n_true
    assert np.median(e) <= 0.2 and e.max() <= 0.6, e


def test_spec_files(oriented):
    """One marks CSV per calibration and registration image with the spec's columns, one
    overlay PNG per image, and detections.json with counts, ids and rejections."""
    out = oriented / "out"
    det = json.loads((out / "detections.json").read_text())
    assert det["format"] == "stereo-session/1"
    imgs = det["images"]
    cal = [r for r, v in imgs.items() if v["kind"] == "calibration"]
    reg = [r for r, v in imgs.items() if v["kind"] == "registration"]
    assert len(cal) == 6 and len(reg) >= 6
    for rel in cal:
        rows = read_table_csv(out / "marks" / f"{rel}.csv")
        assert list(rows[0]) == ["board", "i", "j", "x", "y", "sigma_px"]
        assert imgs[rel]["n_dots"] == len(rows)
        assert imgs[rel]["aruco_ids"]
        assert all("reason" in r for r in imgs[rel]["rejected"])
    for rel in reg:
        head = (out / "marks" / f"{rel}.csv").read_text().splitlines()[0]
        assert head == "mark,x,y,sigma_px"
    for rel, v in imgs.items():
        ov = cv2.imread(str(out / "overlays" / "marks" / v["overlay"]))
        assert ov is not None and max(ov.shape[:2]) <= 1024


def test_sigma_positive_and_plausible(oriented):
    """Every dot σ is positive, and the median σ is within a factor 2.5 of the actual error scale
    (measured: 0.55 × the per-coordinate RMS error on bench_small, 0.54 blurred)."""
    e, s, _ = _errors(oriented, "board")
    assert np.all(s > 0)
    rms = np.sqrt(np.mean(e ** 2) / 2)
    assert rms / 2.5 < np.median(s) < 2.5 * rms


def test_dot_sigma_honest_through_the_variance_model(oriented):
    """The σ that orient weights each dot by, √(a·σ² + τ²) (``x_variance_model``, fitted on the
    residuals, never on truth), matches the true errors: RMS of error / (√2 σ) in [0.8, 1.25]
    (measured 1.00 on bench_small and on its blurred copy), none beyond 4.5 (measured 3.1)."""
    e, s, _ = _errors(oriented, "board")
    vm = read_json(oriented / "out" / "orientation.json")["x_variance_model"]
    z = e / (np.sqrt(2) * np.sqrt(vm["a"] * s ** 2 + vm["tau_px"] ** 2))
    assert 0.8 <= np.sqrt(np.mean(z ** 2)) <= 1.25
    assert z.max() <= 4.5


def _mark_z(marks_dir: Path, truth_dir: Path) -> np.ndarray:
    """(2N,) err/σ per coordinate of the registration-image arm marks (marks CSVs against the truth's)."""
    z = []
    for tf in sorted((truth_dir / "marks" / "registration").rglob("*.csv")):
        t = {r["mark"]: (float(r["x"]), float(r["y"])) for r in read_table_csv(tf)}
        for r in read_table_csv(marks_dir / tf.relative_to(truth_dir / "marks")):
            if r["mark"] in t:
                z += [(float(r["x"]) - t[r["mark"]][0]) / float(r["sigma_px"]),
                      (float(r["y"]) - t[r["mark"]][1]) / float(r["sigma_px"])]
    return np.array(z)


def test_arm_mark_sigma_honest(oriented):
    """Arm-mark σ (``sigma_px``, per coordinate) against the true errors of the 36 registration
    marks: RMS of err/σ in [0.7, 1.4] (measured 0.90; 1.20 before the side systematics of
    :func:`pipeline.photogrammetry.marks.arm.center_covariance`), at most 2 of the 72
    coordinates beyond 3σ and none beyond 4σ (measured 1 and 3.17; before: 4 and 4.69, the
    marks with a side along a pixel row, column or diagonal)."""
    z = np.abs(_mark_z(oriented / "out" / "marks", oriented / "truth"))
    assert len(z) >= 0.8 * 72
    assert 0.7 <= np.sqrt(np.mean(z ** 2)) <= 1.4, z
    assert np.sum(z > 3) <= 2 and z.max() <= 4.0, np.sort(z)[-5:]


def test_arm_mark_sigma_honest_blurred(oriented, tmp_path: Path):
    """The same on bench_small's registration images blurred by a further σ 0.9 px (as
    bench/robustness.py), detected with the stage's cameras: RMS of err/σ in [0.7, 1.4]
    (measured 0.83; 1.62 before), at most 2 of 72 coordinates beyond 3σ, none beyond 4σ
    (measured 0 and 2.65; before: 6 and 4.51): the neighbouring edges' blur in the window
    (:func:`pipeline.photogrammetry.marks.arm.neighbour_tail_sigma_px`)."""
    from pipeline.common.images import read_gray
    from pipeline.common.io import write_marks_csv
    from pipeline.photogrammetry.geometry import Camera
    from pipeline.photogrammetry.marks import arm_mark_models, detect_image
    from pipeline.session.manifest import load_session
    from stages.detect_marks import Params
    s = load_session(oriented)
    cams = {k: Camera.from_json(v) for k, v in read_json(oriented / "out" / "detections.json")["cameras_used"].items()}
    arms = arm_mark_models(s.manifest.manipulator)
    for sides in s.registration_images().values():
        for side, rel in sides.items():
            im = cv2.imread(str(s.path(rel)), cv2.IMREAD_UNCHANGED).astype(np.float64)
            blurred = np.clip(np.rint(cv2.GaussianBlur(im, (0, 0), 0.9)), 0, 255).astype(np.uint8)
            f = tmp_path / "images" / rel
            f.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(f), blurred)
            det = detect_image(read_gray(f, rel), rel, cams[side], [], arms, Params().detector())
            write_marks_csv(tmp_path / "marks" / f"{rel}.csv",
                            [(k, float(m.xy[0]), float(m.xy[1]), float(m.sigma)) for k, m in sorted(det.marks.items())])
    z = np.abs(_mark_z(tmp_path / "marks", oriented / "truth"))
    assert len(z) >= 0.8 * 72
    assert 0.7 <= np.sqrt(np.mean(z ** 2)) <= 1.4, z
    assert np.sum(z > 3) <= 2 and z.max() <= 4.0, np.sort(z)[-5:]
