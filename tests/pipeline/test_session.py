"""Refusals of invalid sessions: exit 2, one line `error: <where>: <what>`, out/ untouched."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.cli import main
from pipeline.session.manifest import load_session
from tests.conftest import minimal_manifest, run_cli, write_minimal_session


def _set(m: dict, path: str, value) -> dict:
    keys = path.split(".")
    d = m
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d[k]
    last = keys[-1]
    if isinstance(d, list):
        d[int(last)] = value
    else:
        d[last] = value
    return m


def _del(m: dict, path: str) -> dict:
    keys = path.split(".")
    d = m
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d[k]
    del d[keys[-1]]
    return m


MANIFEST_CASES = {
    "wrong format": (lambda m: _set(m, "format", "stereo-session/2"), "session.yaml: format"),
    "unknown key": (lambda m: _set(m, "cameras.left.focal", 3.0), "session.yaml: cameras.left.focal"),
    "unknown top key": (lambda m: _set(m, "colour", "red"), "session.yaml: colour"),
    "wrong type": (lambda m: _set(m, "cameras.left.fx", "1450"), "session.yaml: cameras.left.fx"),
    "wrong type list": (lambda m: _set(m, "rig_nominal.left_to_right.t", [1, 2]), "session.yaml: rig_nominal.left_to_right.t"),
    "NaN": (lambda m: _set(m, "cameras.right.cx", float("nan")), "session.yaml: cameras.right.cx"),
    "infinite": (lambda m: _set(m, "registration.poses.0.r_mm", float("inf")), "session.yaml: registration.poses.0.r_mm"),
    "bad id": (lambda m: _set(m, "id", "bad id/with slash"), "session.yaml: id"),
    "missing field": (lambda m: _del(m, "lazma"), "session.yaml: lazma"),
    "fewer than 3 poses": (lambda m: _set(m, "registration.poses", m["registration"]["poses"][:2]), "session.yaml: registration.poses"),
    "duplicate pose": (lambda m: _set(m, "registration.poses.1.name", "pose_01"), "session.yaml: registration.poses"),
    "duplicate board": (lambda m: _set(m, "test_object.boards.1.name", "floor"), "session.yaml: test_object.boards"),
    "duplicate aruco id": (lambda m: _set(m, "test_object.boards.1.aruco.markers.0.id", 0), "session.yaml: test_object.boards.back.aruco"),
    "mark id reused": (lambda m: _set(m, "manipulator.marks_pskm_mm.M1.id", 3), "session.yaml: manipulator.marks_pskm_mm.M1"),
    "axes not orthonormal": (lambda m: _set(m, "test_object.boards.0.v_axis", [0.01, 1, 0]), "session.yaml: test_object.boards.0"),
    "axis not unit": (lambda m: _set(m, "test_object.boards.2.u_axis", [0, 1.001, 0]), "session.yaml: test_object.boards.2"),
    "R not rotation": (lambda m: _set(m, "rig_nominal.left_to_right.R", [[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "session.yaml: rig_nominal.left_to_right"),
    "left/right size mismatch": (lambda m: _set(m, "cameras.right.width", 80), "session.yaml: cameras"),
    "absolute path": (lambda m: _set(m, "survey.picks", "/etc/passwd"), "session.yaml: survey.picks"),
    "path leaves folder": (lambda m: _set(m, "survey.picks", "../picks.csv"), "session.yaml: survey.picks"),
    "reference not a position": (lambda m: _set(m, "calibration.reference_position", "to_top"), "session.yaml: calibration"),
}


def _run_expect_refusal(root: Path, capsys, where: str) -> str:
    out = root / "out"
    out.mkdir(exist_ok=True)
    (out / "sentinel.txt").write_text("earlier output")
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    code = main(["run", str(root)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err and err[-1].startswith(f"error: {where}"), err[-1:]
    assert "Traceback" not in "\n".join(err)
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert (out / "sentinel.txt").read_text() == "earlier output"
    return err[-1]


@pytest.mark.parametrize("case", sorted(MANIFEST_CASES))
def test_manifest_refusal(case, tmp_path, capsys):
    """Each manifest defect is refused with exit 2, the field named, out/ untouched."""
    mutate, where = MANIFEST_CASES[case]
    root = write_minimal_session(tmp_path / "s")
    m = mutate(minimal_manifest())
    (root / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False, allow_unicode=True))
    _run_expect_refusal(root, capsys, where)


def _truncate(p: Path) -> None:
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def _corrupt(p: Path) -> None:
    data = bytearray(p.read_bytes())
    data[60:80] = b"\x00" * 20
    p.write_bytes(bytes(data))


FILE_CASES = {
    "missing manifest": (lambda r: (r / "session.yaml").unlink(), "session.yaml"),
    "unreadable manifest": (lambda r: (r / "session.yaml").write_text("format: [unclosed"), "session.yaml"),
    "manifest not a mapping": (lambda r: (r / "session.yaml").write_text("- just a list"), "session.yaml"),
    "missing image": (lambda r: (r / "survey/right.png").unlink(), "survey/right.png"),
    "truncated png": (lambda r: _truncate(r / "calibration/to_left/left.png"), "calibration/to_left/left.png"),
    "corrupt png": (lambda r: _corrupt(r / "registration/pose_02/right.png"), "registration/pose_02/right.png"),
    "not an image": (lambda r: (r / "lazma/control_left.png").write_text("hello"), "lazma/control_left.png"),
    "image size differs": (lambda r: cv2.imwrite(str(r / "survey/left.png"), np.zeros((48, 64), np.uint8) + 100), "survey/left.png"),
    "symlink out": (lambda r: (r / "survey/picks.csv").unlink() or os.symlink("/etc/hostname", r / "survey/picks.csv"), "session.yaml: survey.picks"),
    "picks bad header": (lambda r: (r / "survey/picks.csv").write_text("id,kind,xl,yl,xr,yr\nT1,target,1,2,3,4\n"), "survey/picks.csv"),
    "picks non-numeric": (lambda r: (r / "survey/picks.csv").write_text("id,kind,x_left,y_left,x_right,y_right\nT1,target,1,abc,3,4\n"), "survey/picks.csv: line 2: y_left"),
    "picks out of image": (lambda r: (r / "survey/picks.csv").write_text("id,kind,x_left,y_left,x_right,y_right\nT1,target,1,2,300,4\n"), "survey/picks.csv: line 2"),
    "picks duplicate id": (lambda r: (r / "survey/picks.csv").write_text("id,kind,x_left,y_left,x_right,y_right\nT1,target,1,2,3,4\nT1,manual,1,2,3,4\n"), "survey/picks.csv: line 3"),
    "picks bad kind": (lambda r: (r / "survey/picks.csv").write_text("id,kind,x_left,y_left,x_right,y_right\nT1,soil,1,2,3,4\n"), "survey/picks.csv: line 2"),
}


@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_file_refusal(case, tmp_path, capsys):
    """Each folder defect is refused with exit 2, the file named, out/ untouched."""
    breaker, where = FILE_CASES[case]
    root = write_minimal_session(tmp_path / "s")
    breaker(root)
    _run_expect_refusal(root, capsys, where)


def test_tiff_16bit_and_rgb_accepted(tmp_path):
    """16-bit TIFF and RGB PNG images are read (converted to gray)."""
    import tifffile

    from pipeline.common.images import read_gray
    root = write_minimal_session(tmp_path / "s")
    img16 = (np.random.default_rng(0).uniform(0, 60000, (64, 64))).astype(np.uint16)
    tifffile.imwrite(tmp_path / "a.tif", img16)
    g = read_gray(tmp_path / "a.tif")
    assert g.dtype == np.float32 and g.shape == (64, 64) and abs(g.max() - img16.max() / 65535) < 1e-6
    rgb = np.dstack([np.full((64, 64), v, np.uint8) for v in (10, 100, 200)])
    cv2.imwrite(str(tmp_path / "c.png"), rgb)
    assert read_gray(tmp_path / "c.png").shape == (64, 64)
    load_session(root)


def test_twelve_bits_in_a_16_bit_png_read_on_their_white_level(tmp_path):
    """A 12-bit camera's 16-bit PNG (0 … 4095) reads as [0, 1] on 4095, not as 1/16 of full scale:
    neither blank nor dark to the checks, its clipped pixels saturated (the whole bench_small
    session so written: no usable registration pose before, bench_small's figures after,
    BENCHMARKS "Sessions unlike any tried before"). 10 and 14 bits likewise; a 16-bit image
    brighter than 1/4 of its range as before."""
    from pipeline.common.images import full_scale, quality_warnings, read_gray
    rng = np.random.default_rng(1)
    g8 = cv2.GaussianBlur(rng.uniform(0, 1, (64, 64)), (0, 0), 1.5)
    g8 = (g8 - g8.min()) / (g8.max() - g8.min())
    for bits in (10, 12, 14):
        top = 2 ** bits - 1
        img = np.rint(g8 * top).astype(np.uint16)
        cv2.imwrite(str(tmp_path / f"b{bits}.png"), img)
        assert full_scale(img) == top
        np.testing.assert_allclose(read_gray(tmp_path / f"b{bits}.png"), g8, atol=1.0 / top)
        assert quality_warnings(img, "x.png") == []
        sat = img.copy()
        sat[:40] = top
        assert "saturated" in " ".join(quality_warnings(sat, "x.png"))
    assert full_scale(np.full((4, 4), 20000, np.uint16)) == 65535.0


def test_quality_warnings_not_refusals(tmp_path, capsys):
    """Blank and saturated images are warned about with the figure, not refused."""
    root = write_minimal_session(tmp_path / "s")
    cv2.imwrite(str(root / "survey/left.png"), np.full((64, 64), 128, np.uint8))
    cv2.imwrite(str(root / "survey/right.png"), np.full((64, 64), 255, np.uint8))
    s = load_session(root)
    joined = "\n".join(s.warnings)
    assert "survey/left.png: blank" in joined
    assert "survey/right.png: saturated: 100.0 %" in joined
    assert main(["validate", str(root)]) == 0


def test_x_extension_keys_allowed(tmp_path):
    """Keys starting with x_ are free-form extensions."""
    m = minimal_manifest()
    m["x_operator"] = "anna"
    m["cameras"]["left"]["x_serial"] = "L-001"
    root = write_minimal_session(tmp_path / "s", m)
    assert load_session(root).id == "minimal-0001"


def test_cli_refusal_has_no_traceback(tmp_path):
    """Through the real CLI process, a refusal is one line on stderr and exit 2."""
    root = write_minimal_session(tmp_path / "s")
    (root / "survey/left.png").unlink()
    r = run_cli("validate", str(root))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1] == "error: survey/left.png: image is missing"
    assert "Traceback" not in r.stderr
