"""Input hardening (#13): every field a later stage depends on is checked up front. Each
case: exit 2, one line ``error: <file or field>: ...``, no traceback, out/ untouched."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.session.manifest import load_session, parse_taken_at
from tests.conftest import minimal_manifest, run_cli, write_minimal_session
from tests.pipeline.test_session import _run_expect_refusal, _set

# --------------------------------------------------------------------------- hand-made PNGs


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def make_png(width: int, height: int, depth: int = 8, colour: int = 0, idat: bytes | None = None) -> bytes:
    """A PNG whose chunks are whole (right CRCs) with any header; ``idat`` defaults to a
    zero image of the declared size when that is small, else a few bytes."""
    if idat is None:
        row = 1 + (width * depth * {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}.get(colour, 1) + 7) // 8
        idat = zlib.compress(b"\0" * (row * height)) if row * height < 10_000_000 else zlib.compress(b"\0" * 64)
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


def _encoded(ext: str, img: np.ndarray | None = None) -> bytes:
    img = np.full((64, 64), 120, np.uint8) if img is None else img
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


IMG = "calibration/to_center/right.png"

IMAGE_CASES = {
    # name: (bytes written to IMG, expected start of the message after "error: IMG: ")
    "giant header": (make_png(100_000, 100_000), "image header declares 100000x100000 pixels"),
    "giant header 16-bit RGB": (make_png(60_000, 70_000, 16, 2), "image header declares 60000x70000 pixels"),
    "large header not the manifest's size": (make_png(8000, 8000),
                                             "image is 8000x8000, the manifest's cameras say 64x64"),
    "zero width": (make_png(0, 64), "image header declares zero size"),
    "zero height": (make_png(64, 0), "image header declares zero size"),
    "empty file": (b"", "empty file"),
    "1-bit": (make_png(64, 64, 1), "unsupported PNG bit depth 1"),
    "4-bit gray": (make_png(64, 64, 4), "unsupported PNG bit depth 4"),
    "2-bit palette": (make_png(64, 64, 2, 3), "unsupported PNG bit depth 2"),
    "bad colour type": (make_png(64, 64, 8, 5), "corrupt PNG header (colour type 5)"),
    "truncated in the header": (make_png(64, 64)[:20], "truncated or corrupt PNG"),
    "truncated data": (None, "truncated or corrupt PNG"),
    "garbage IDAT with right CRC": (make_png(64, 64, idat=b"\x78\x9c" + b"\x13" * 200), "cannot decode image"),
    "IDAT too short for the size": (make_png(64, 64, idat=zlib.compress(b"\0" * 100)), "cannot decode image"),
    "JPEG under .png": (_encoded(".jpg"), "not a PNG file (JPEG data under a .png name)"),
    "TIFF under .png": (_encoded(".tiff"), "not a PNG file (TIFF data under a .png name)"),
    "BMP under .png": (_encoded(".bmp"), "not a PNG file (BMP data under a .png name)"),
    "GIF under .png": (b"GIF89a" + b"\0" * 100, "not a PNG file (GIF data under a .png name)"),
    "text under .png": (b"hello, world\n", "not a PNG file (not an image format the pipeline knows"),
}


@pytest.mark.parametrize("case", sorted(IMAGE_CASES))
def test_image_refusal(case, tmp_path, capsys):
    data, msg = IMAGE_CASES[case]
    root = write_minimal_session(tmp_path / "s")
    if data is None:
        full = (root / IMG).read_bytes()
        data = full[: len(full) - 30]
    (root / IMG).write_bytes(data)
    line = _run_expect_refusal(root, capsys, IMG)
    assert line.startswith(f"error: {IMG}: {msg}"), line


def test_giant_header_from_the_command_line(tmp_path):
    """The crash of the issue (cv2.error traceback, exit 1) is now a refusal, in a real process."""
    root = write_minimal_session(tmp_path / "s")
    (root / "survey/left.png").write_bytes(make_png(100_000, 100_000))
    r = run_cli("validate", str(root))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error: survey/left.png: image header declares")


@pytest.mark.parametrize("depth,colour", [(8, 2), (16, 0), (8, 4), (16, 6), (8, 3)])
def test_other_supported_layouts_are_read(tmp_path, depth, colour):
    """8/16-bit gray, gray+alpha, RGB(A) and 8-bit palette PNGs are accepted (as gray)."""
    root = write_minimal_session(tmp_path / "s")
    ch = {0: 1, 2: 3, 4: 2, 6: 4, 3: 1}[colour]
    dt = np.uint8 if depth == 8 else np.uint16
    img = np.random.default_rng(1).integers(0, np.iinfo(dt).max, (64, 64, ch)).astype(dt)
    if colour == 3:
        data = make_png(64, 64, 8, 3)[:33] + _chunk(b"PLTE", bytes(range(256)) * 3)
        rows = b"".join(b"\0" + img[y, :, 0].tobytes() for y in range(64))
        data += _chunk(b"IDAT", zlib.compress(rows)) + _chunk(b"IEND", b"")
    else:
        data = _encoded(".png", img if ch != 1 else img[:, :, 0]) if colour != 4 else None
        if colour == 4:
            rows = b"".join(b"\0" + img[y].astype(">u1").tobytes() for y in range(64))
            data = make_png(64, 64, 8, 4, zlib.compress(rows))
    (root / IMG).write_bytes(data)
    assert load_session(root).id == "minimal-0001"


# --------------------------------------------------------------------------- YAML


def _write_text(root: Path, text: str) -> None:
    (root / "session.yaml").write_text(text)


def test_duplicate_top_key_refused(tmp_path, capsys):
    root = write_minimal_session(tmp_path / "s")
    text = yaml.safe_dump(minimal_manifest(), sort_keys=False) + "id: second-id\n"
    _write_text(root, text)
    line = _run_expect_refusal(root, capsys, "session.yaml: id")
    assert "duplicate key (lines 2 and" in line


def test_duplicate_nested_key_refused(tmp_path, capsys):
    root = write_minimal_session(tmp_path / "s")
    text = yaml.safe_dump(minimal_manifest(), sort_keys=False)
    text = text.replace("    fx: 44.8\n", "    fx: 44.8\n    fx: 50.0\n", 1)
    assert text.count("fx: 50.0") == 1
    _write_text(root, text)
    _run_expect_refusal(root, capsys, "session.yaml: cameras.left.fx: duplicate key")


def test_anchors_and_aliases_still_work(tmp_path):
    """A manifest may share the camera block with an anchor; that is not a duplicate."""
    root = write_minimal_session(tmp_path / "s")
    m = minimal_manifest()
    text = yaml.safe_dump(m, sort_keys=False)
    cam = yaml.safe_dump({"cameras": m["cameras"]}, sort_keys=False)
    assert cam in text
    text = text.replace(cam, "cameras:\n  left: &cam {" + ", ".join(
        f"{k}: {v}" for k, v in m["cameras"]["left"].items()) + "}\n  right: *cam\n")
    _write_text(root, text)
    assert load_session(root).manifest.cameras.right.fx == m["cameras"]["left"]["fx"]


def test_alias_bomb_refused(tmp_path, capsys):
    root = write_minimal_session(tmp_path / "s")
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, 9)]
    _write_text(root, "\n".join(lines) + "\n")
    _run_expect_refusal(root, capsys, "session.yaml: a")


def test_deep_nesting_refused(tmp_path, capsys):
    root = write_minimal_session(tmp_path / "s")
    _write_text(root, "x_deep: " + "[" * 5000 + "]" * 5000 + "\n")
    _run_expect_refusal(root, capsys, "session.yaml")


# --------------------------------------------------------------------------- commands and ranges


def _same_commands(m, n):
    """The first ``n`` poses all get pose 0's command (names kept)."""
    for p in m["registration"]["poses"][1:n]:
        p.update({k: m["registration"]["poses"][0][k] for k in ("az_deg", "r_mm", "h_mm")})
    return m


def _lim(m, key, value):
    return _set(m, f"manipulator.limits.{key}", value)


RANGE_CASES = {
    "pose az beyond limits": (lambda m: _set(m, "registration.poses.2.az_deg", 150.0),
                              "session.yaml: registration.poses.2.az_deg: 150 is outside manipulator.limits.az_deg"),
    "pose r below limits": (lambda m: _set(m, "registration.poses.0.r_mm", 100.0),
                            "session.yaml: registration.poses.0.r_mm: 100 is outside"),
    "pose h above limits": (lambda m: _set(m, "registration.poses.4.h_mm", 0.0),
                            "session.yaml: registration.poses.4.h_mm"),
    "control az beyond limits": (lambda m: _set(m, "lazma.control_command.az_deg", 130.0),
                                 "session.yaml: lazma.control_command.az_deg: 130 is outside"),
    "control r beyond limits": (lambda m: _set(m, "lazma.control_command.r_mm", 2000.0),
                                "session.yaml: lazma.control_command.r_mm"),
    "poses repeat one command": (lambda m: _same_commands(m, 4), "session.yaml: registration.poses: only 2 distinct"),
    "limits narrowed": (lambda m: _lim(m, "h_mm", [-400.0, -100.0]), "session.yaml: registration.poses.0.h_mm"),
    "negative radius limit": (lambda m: _lim(m, "r_mm", [-10.0, 1100.0]), "session.yaml: manipulator.limits.r_mm"),
    "azimuth limit beyond a turn": (lambda m: _lim(m, "az_deg", [-400.0, 120.0]),
                                    "session.yaml: manipulator.limits.az_deg"),
    "camera too large": (lambda m: _set(_set(m, "cameras.left.width", 100_000), "cameras.right.width", 100_000),
                         "session.yaml: cameras.left.width"),
    "focal length absurd": (lambda m: _set(m, "cameras.right.fy", 1e-3), "session.yaml: cameras.right.fy"),
    "zero baseline": (lambda m: _set(m, "rig_nominal.left_to_right.t", [0.0, 0.0, 0.0]),
                      "session.yaml: rig_nominal.left_to_right.t"),
    "marker id not in dictionary": (lambda m: _set(m, "test_object.boards.0.aruco.markers.1.id", 50),
                                    "session.yaml: test_object.boards.floor.aruco.markers.1.id: "
                                    "id 50 is not in DICT_4X4_50"),
    "mark id not in dictionary": (lambda m: _set(m, "manipulator.marks_pskm_mm.M2.id", 77),
                                  "session.yaml: manipulator.marks_pskm_mm.M2.id"),
    "dots touch": (lambda m: _set(m, "test_object.boards.1.dots.diameter_mm", 50.0),
                   "session.yaml: test_object.boards.back.dots.diameter_mm"),
    "dot grid off the board": (lambda m: _set(m, "test_object.boards.2.dots.count", [12, 7]),
                               "session.yaml: test_object.boards.side.dots"),
    "marker off the board": (lambda m: _set(m, "test_object.boards.0.aruco.markers.0.center_mm", [10.0, 50.0]),
                             "session.yaml: test_object.boards.floor.aruco.markers.0.center_mm"),
    "mark normal zero": (lambda m: _set(m, "manipulator.marks_pskm_mm.M1.normal", [0.0, 0.0, 0.0]),
                         "session.yaml: manipulator.marks_pskm_mm.M1.normal"),
    "mark up along normal": (lambda m: _set(m, "manipulator.marks_pskm_mm.M3.up", [0.0, -2.0, 0.0]),
                             "session.yaml: manipulator.marks_pskm_mm.M3.up"),
    "collinear marks": (lambda m: _set(m, "manipulator.marks_pskm_mm.M3.center", [60.0, 0.0, 100.0]),
                        "session.yaml: manipulator.marks_pskm_mm: the mark centres are (nearly) collinear"),
    "DEM grid of a billion cells": (lambda m: _set(m, "survey.dem", {"x_mm": [-600.0, 600.0], "y_mm": [0.0, 1000.0],
                                                                     "cell_mm": 0.01}), "session.yaml: survey.dem"),
    "taken_at without zone": (lambda m: _set(m, "taken_at", "2026-12-17T09:30:00"), "session.yaml: taken_at"),
    "taken_at date only": (lambda m: _set(m, "taken_at", "2026-12-17"), "session.yaml: taken_at"),
    "taken_at not a date": (lambda m: _set(m, "taken_at", "yesterday"), "session.yaml: taken_at"),
    "taken_at impossible": (lambda m: _set(m, "taken_at", "2026-02-30T09:30:00Z"), "session.yaml: taken_at"),
    "taken_at a number": (lambda m: _set(m, "taken_at", 20261217), "session.yaml: taken_at"),
}


@pytest.mark.parametrize("case", sorted(RANGE_CASES))
def test_range_refusal(case, tmp_path, capsys):
    mutate, where = RANGE_CASES[case]
    root = write_minimal_session(tmp_path / "s")
    (root / "session.yaml").write_text(yaml.safe_dump(mutate(minimal_manifest()), sort_keys=False))
    _run_expect_refusal(root, capsys, where)


def test_commands_at_the_limits_are_accepted(tmp_path):
    m = minimal_manifest()
    _set(m, "lazma.control_command", {"az_deg": 120.0, "r_mm": 1100.0, "h_mm": -900.0})
    _set(m, "registration.poses.0.az_deg", -120.0)
    root = write_minimal_session(tmp_path / "s", m)
    assert load_session(root).manifest.lazma.control_command.az_deg == 120.0


@pytest.mark.parametrize("text", ["2026-12-17T09:30:00Z", "2026-12-17T12:30:00+03:00", "2026-12-17 09:30Z",
                                  "2026-12-17T09:30:00.123456789-05:00"])
def test_taken_at_accepted(tmp_path, text):
    """Unquoted in YAML (a timestamp to YAML) or quoted, with a zone: accepted, kept as text."""
    root = write_minimal_session(tmp_path / "s")
    body = yaml.safe_dump(minimal_manifest(), sort_keys=False)
    (root / "session.yaml").write_text(body.replace("description:", f"taken_at: {text}\ndescription:", 1))
    s = load_session(root)
    assert s.manifest.taken_at == text
    assert parse_taken_at(text).utcoffset() is not None


def test_picks_with_a_spreadsheet_bom(tmp_path):
    root = write_minimal_session(tmp_path / "s")
    p = root / "survey/picks.csv"
    p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    assert len(load_session(root).picks()) == 2


def test_dem_picks_far_away_refused(tmp_path, capsys):
    root = write_minimal_session(tmp_path / "s")
    (root / "survey/dem_picks.csv").write_text("id,kind,x_oskm,y_oskm\nD1,target,1e9,0\n")
    _run_expect_refusal(root, capsys, "survey/dem_picks.csv: line 2")
