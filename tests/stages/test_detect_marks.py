"""Stage detect_marks on the rendered bench_small session: dot and arm-mark accuracy against
the simulator's true projections, the spec's files, identities and their rejections."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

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


def test_arm_mark_sigma_honest(oriented):
    """Arm-mark σ against the true errors: the RMS of error / (√2 σ) (σ per coordinate) lies in
    [0.5, 2] (measured 1.29 here; 0.95, 1.04, 0.90 on bench-s1, bench-s2, hard), none
    beyond 6 (measured 4.07)."""
    e, s, _ = _errors(oriented, "mark")
    z = e / (np.sqrt(2) * s)
    assert 0.5 <= np.sqrt(np.mean(z ** 2)) <= 2.0, z
    assert z.max() <= 6.0, z
