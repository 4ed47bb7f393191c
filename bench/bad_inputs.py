"""Adversarial sweep: broken copies of a rendered session, the way another renderer or a
careless operator would make them, through ``python -m pipeline validate`` and ``run``.

``python bench/bad_inputs.py [--cases REGEX] [--table FILE] [--json FILE]``

Takes ``bench_small`` (``simulator.ensure_session``; set ``STEREO_CACHE`` for the shared render
cache), runs the pipeline on one copy of it once (``.cache/bad_inputs/_good``), then for every
case makes a fresh copy (without ``truth/``) with that good ``out/`` in it, breaks one thing and
runs ``validate`` and ``run`` on it in subprocesses. Per case it records:

* the exit codes and the last stderr line of both commands, and whether a traceback appeared;
* whether the last line is ``error: <where>: <what>`` naming the expected file or field;
* whether ``out/`` kept the earlier outputs: every file of the good run is still there and
  unchanged, except the outputs of the stages that ran successfully in this run (and
  ``run.json``, ``metrics.json``, ``report.html``, which every run rewrites);
* whether a partial file was left: staging or temporary files, an unapplied commit journal,
  empty files, JSON that does not parse, PNGs that do not end whole;
* whether anything outside ``out/`` was written.

The contract (SESSION_FORMAT.md, "Command line and exit codes"): exit 2 with one line
``error: <file or field>: <what is wrong>`` and no traceback for an invalid session or a
stage that cannot succeed; exit 1 only for a bug. Each case says what it expects (``ok``:
valid but unusual input that must succeed; ``refuse``: exit 2; ``either``: exit 0 or 2, e.g.
an image the detector may or may not cope with) and whether ``validate`` should already
refuse it (``upfront``). A case's verdict lists every way it missed; an empty list is a pass.

Prints a markdown table (case → expected → validate and run exit codes → message → problems)
and writes the JSON of every case (``--json``, default ``.cache/bad_inputs/results.json``).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.common.images import _png_is_complete  # noqa: E402  (the reader's own check of a whole PNG)

WORK = ROOT / ".cache" / "bad_inputs"
PY = sys.executable
ALWAYS_REWRITTEN = {"run.json", "metrics.json", "report.html", "metrics/render_report.json", ".lock"}
"""Files every run rewrites (the report is written after a failure too, by the contract)."""
ERROR_LINE = re.compile(r"^error: (?P<where>.+?): (?P<what>.+)$")


@dataclass
class Case:
    """One broken copy.

    Attributes
    ----------
    name : str
        Short description, unique.
    group : str
        manifest, image, picks, folder or stage.
    breaker : callable
        ``breaker(session_folder)`` breaks the copy in place.
    expect : str
        ``ok``, ``refuse`` (exit 2) or ``either``.
    where : str
        For refusals: the start of the ``<file or field>`` part the error line must have.
    upfront : bool
        ``validate`` must already refuse it (checks up front); False for what only a stage can tell.
    args : tuple of str
        Extra arguments of ``run``.
    out : str
        The output folder to check, relative to the session (``--out`` cases).
    """

    name: str
    group: str
    breaker: Callable[[Path], None]
    expect: str
    where: str = ""
    upfront: bool = True
    args: tuple[str, ...] = ()
    out: str = "out"


# --------------------------------------------------------------------------- helpers


def _yaml(root: Path) -> dict:
    return yaml.safe_load((root / "session.yaml").read_text())


def _write_yaml(root: Path, m: Any) -> None:
    (root / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False, allow_unicode=True))


def _get(m: Any, path: str) -> Any:
    for k in path.split("."):
        m = m[int(k)] if isinstance(m, list) else m[k]
    return m


def man(path: str, value: Any) -> Callable[[Path], None]:
    """Set one manifest field (dotted path, list indices as numbers)."""
    def f(root: Path) -> None:
        m = _yaml(root)
        parent, last = (path.rsplit(".", 1) + [""])[:2] if "." in path else ("", path)
        d = _get(m, parent) if parent else m
        if isinstance(d, list):
            d[int(last)] = value
        else:
            d[last] = value
        _write_yaml(root, m)
    return f


def man_del(path: str) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        m = _yaml(root)
        parent, last = path.rsplit(".", 1) if "." in path else ("", path)
        d = _get(m, parent) if parent else m
        del d[int(last) if isinstance(d, list) else last]
        _write_yaml(root, m)
    return f


def man_fn(fn: Callable[[dict], None]) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        m = _yaml(root)
        fn(m)
        _write_yaml(root, m)
    return f


def text(rel: str, fn: Callable[[str], str]) -> Callable[[Path], None]:
    """Rewrite a text file (new inode: the copy never shares a file with the render cache)."""
    def f(root: Path) -> None:
        p = root / rel
        t = fn(p.read_text())
        p.unlink()
        p.write_text(t)
    return f


def raw(rel: str, data: bytes | Callable[[bytes], bytes]) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        p = root / rel
        old = p.read_bytes() if p.is_file() else b""
        new = data(old) if callable(data) else data
        if p.is_file() or p.is_symlink():
            p.unlink()
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(new)
    return f


def img(rel: str, fn: Callable[[np.ndarray], np.ndarray]) -> Callable[[Path], None]:
    """Replace an image by ``fn(image)`` (read unchanged, written as PNG)."""
    def f(root: Path) -> None:
        p = root / rel
        a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        p.unlink()
        assert cv2.imwrite(str(p), fn(a)), rel
    return f


def each_image(root: Path, fn: Callable[[np.ndarray], np.ndarray], top: str = "") -> None:
    for p in sorted(root.rglob("*.png")):
        rel = p.relative_to(root).as_posix()
        if rel.startswith(("out/", "truth/")) or not rel.startswith(top):
            continue
        img(rel, fn)(root)


def all_images(fn: Callable[[np.ndarray], np.ndarray], top: str = "") -> Callable[[Path], None]:
    return lambda root: each_image(root, fn, top)


def swap(a: str, b: str) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        tmp = root / (a + ".swap")
        os.replace(root / a, tmp)
        os.replace(root / b, root / a)
        os.replace(tmp, root / b)
    return f


def copy_over(src: str, dst: str) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        (root / dst).unlink()
        shutil.copyfile(root / src, root / dst)
    return f


def both(*fs: Callable[[Path], None]) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        for g in fs:
            g(root)
    return f


def rm(rel: str) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        p = root / rel
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    return f


def symlink(rel: str, target: Callable[[Path], str | Path]) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        p = root / rel
        t = target(root)
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
        os.symlink(t, p)
    return f


def black(a: np.ndarray) -> np.ndarray:
    return np.zeros_like(a)


def white(a: np.ndarray) -> np.ndarray:
    return np.full_like(a, np.iinfo(a.dtype).max)


def noise(a: np.ndarray) -> np.ndarray:
    return np.random.default_rng(7).integers(0, np.iinfo(a.dtype).max, a.shape, endpoint=True).astype(a.dtype)


def to16(a: np.ndarray) -> np.ndarray:
    return a.astype(np.uint16) * 257 if a.dtype == np.uint8 else a


def rgb(a: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(a, cv2.COLOR_GRAY2BGR)


def rgba(a: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(a, cv2.COLOR_GRAY2BGRA)


def resize(w: int, h: int) -> Callable[[np.ndarray], np.ndarray]:
    return lambda a: cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def palette_png(rel: str) -> Callable[[Path], None]:
    """The image as an 8-bit palette PNG with a gray palette (written by hand: cv2 writes none)."""
    def f(root: Path) -> None:
        a = cv2.imread(str(root / rel), cv2.IMREAD_GRAYSCALE)
        h, w = a.shape
        ihdr = struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0)
        rows = b"".join(b"\0" + a[y].tobytes() for y in range(h))
        data = (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"PLTE", bytes(v for i in range(256)
                                                                                    for v in (i, i, i)))
                + _chunk(b"IDAT", zlib.compress(rows)) + _chunk(b"IEND", b""))
        raw(rel, data)(root)
    return f


def encoded(ext: str, rel: str) -> Callable[[Path], None]:
    """The image's pixels in another format (JPEG, TIFF, BMP) under its .png name."""
    def f(root: Path) -> None:
        a = cv2.imread(str(root / rel), cv2.IMREAD_UNCHANGED)
        ok, buf = cv2.imencode(ext, a)
        assert ok
        raw(rel, buf.tobytes())(root)
    return f


def session_is_file(root: Path) -> None:
    shutil.rmtree(root)
    root.write_text("not a folder\n")


def poses_fn(fn: Callable[[list], None]) -> Callable[[Path], None]:
    return man_fn(lambda m: fn(m["registration"]["poses"]))


def _dup_pose(poses: list) -> None:
    poses[1] = dict(poses[0])


def _same_commands(poses: list) -> None:
    for p in poses[1:]:
        p.update({k: poses[0][k] for k in ("az_deg", "r_mm", "h_mm")})


def _rename_pose_folder(root: Path) -> None:
    os.replace(root / "registration/pose_03", root / "registration/pose_3")


def _out_is_file(root: Path) -> None:
    shutil.rmtree(root / "out")
    (root / "out").write_text("a file where out/ should be\n")


def _lock_is_dir(root: Path) -> None:
    (root / "out/.lock").unlink(missing_ok=True)
    (root / "out/.lock").mkdir()


def _staging_leftover(root: Path) -> None:
    """A killed earlier run: a half-written staging folder and a temporary file."""
    (root / "out/.staging/orient").mkdir(parents=True, exist_ok=True)
    (root / "out/.staging/orient/orientation.json").write_text('{"format": "stereo-se')
    (root / "out/.orientation.json.tmp999").write_text('{"form')


def _journal_leftover(root: Path) -> None:
    """A commit interrupted after its journal was written: a staged lazma.json waits to move."""
    staged = root / "out/.staging/align_lazma/lazma.json"
    staged.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(root / "out/lazma.json", staged)
    (root / "out/.journal.json").write_text(json.dumps({"moves": [[".staging/align_lazma/lazma.json", "lazma.json"]]}))


def _junk_files(root: Path) -> None:
    for rel in ("calibration/.DS_Store", "calibration/Thumbs.db", "registration/pose_01/notes.txt",
                "calibration/to_top/left.png", "survey/picks.csv.bak", "README.txt"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(b"junk")


def _symlink_inside(root: Path) -> None:
    """An image that is a symlink to a file inside the session (allowed)."""
    (root / "x_store").mkdir()
    os.replace(root / "survey/left.png", root / "x_store/survey_left.png")
    os.symlink("../x_store/survey_left.png", root / "survey/left.png")


def _base(root: Path) -> Path:
    return Path(os.environ["BAD_INPUTS_BASE"])


PICKS = "survey/picks.csv"
DEM_PICKS = "survey/dem_picks.csv"
HEADER = "id,kind,x_left,y_left,x_right,y_right"
CAL = "calibration/to_center/left.png"


def _picks_rows(t: str) -> list[str]:
    return t.strip().splitlines()[1:]


def cases() -> list[Case]:
    """Every case of the sweep."""
    C: list[Case] = []

    def add(name: str, group: str, breaker: Callable[[Path], None], expect: str, where: str = "",
            upfront: bool = True, **kw: Any) -> None:
        C.append(Case(name, group, breaker, expect, where, upfront, **kw))

    Y = "session.yaml"
    # ---- manifest: types, NaN/inf, ranges
    add("fx a string", "manifest", man("cameras.left.fx", "725"), "refuse", f"{Y}: cameras.left.fx")
    add("fx NaN", "manifest", man("cameras.left.fx", float("nan")), "refuse", f"{Y}: cameras.left.fx")
    add("fx inf", "manifest", man("cameras.left.fx", float("inf")), "refuse", f"{Y}: cameras.left.fx")
    add("fx zero", "manifest", man("cameras.left.fx", 0.0), "refuse", f"{Y}: cameras.left.fx")
    add("fx negative", "manifest", man("cameras.right.fx", -725.0), "refuse", f"{Y}: cameras.right.fx")
    add("fx 1e12", "manifest", man("cameras.left.fx", 1e12), "refuse", f"{Y}: cameras.left.fx")
    add("fx an int", "manifest", man("cameras.left.fx", 725), "ok")
    add("width a float 1024.0", "manifest", man("cameras.left.width", 1024.0), "either", f"{Y}: cameras.left.width")
    add("width a string", "manifest", man("cameras.left.width", "1024"), "refuse", f"{Y}: cameras.left.width")
    add("width 2048 (images 1024)", "manifest",
        both(man("cameras.left.width", 2048), man("cameras.right.width", 2048)), "refuse")
    add("width negative", "manifest", man("cameras.left.width", -1024), "refuse", f"{Y}: cameras.left.width")
    add("cx outside the image", "manifest", man("cameras.left.cx", 5000.0), "refuse", f"{Y}: cameras.left")
    add("cy NaN", "manifest", man("cameras.right.cy", float("nan")), "refuse", f"{Y}: cameras.right.cy")
    add("dist 3 terms", "manifest", man("cameras.left.dist", [0.0, 0.0, 0.0]), "refuse", f"{Y}: cameras.left.dist")
    add("dist a string", "manifest", man("cameras.left.dist", "0 0 0 0 0"), "refuse", f"{Y}: cameras.left.dist")
    add("dist huge k1", "manifest", man("cameras.left.dist", [5000.0, 0.0, 0.0, 0.0, 0.0]), "either",
        f"{Y}: cameras.left.dist", upfront=False)
    add("cameras.right missing", "manifest", man_del("cameras.right"), "refuse", f"{Y}: cameras.right")
    add("cameras a list", "manifest", man("cameras", [1, 2]), "refuse", f"{Y}: cameras")
    add("R not a rotation (2·I)", "manifest", man("rig_nominal.left_to_right.R", [[2, 0, 0], [0, 2, 0], [0, 0, 2]]),
        "refuse", f"{Y}: rig_nominal.left_to_right")
    add("R a reflection", "manifest", man("rig_nominal.left_to_right.R", [[1, 0, 0], [0, 1, 0], [0, 0, -1]]),
        "refuse", f"{Y}: rig_nominal.left_to_right")
    add("R 3x2", "manifest", man("rig_nominal.left_to_right.R", [[1, 0], [0, 1], [0, 0]]), "refuse",
        f"{Y}: rig_nominal.left_to_right.R")
    add("R with NaN", "manifest", man("rig_nominal.left_to_right.R", [[float("nan"), 0, 0], [0, 1, 0], [0, 0, 1]]),
        "refuse", f"{Y}: rig_nominal.left_to_right.R")
    add("R flat list of 9", "manifest", man("rig_nominal.left_to_right.R", [1, 0, 0, 0, 1, 0, 0, 0, 1]), "refuse",
        f"{Y}: rig_nominal.left_to_right.R")
    add("t zero (no baseline)", "manifest", man("rig_nominal.left_to_right.t", [0.0, 0.0, 0.0]), "refuse",
        f"{Y}: rig_nominal.left_to_right.t")
    add("t in metres (0.2)", "manifest", man("rig_nominal.left_to_right.t", [-0.2, 0.0, 0.0]), "refuse",
        f"{Y}: rig_nominal.left_to_right.t")
    add("t 1e9", "manifest", man("rig_nominal.left_to_right.t", [1e9, 0.0, 0.0]), "refuse",
        f"{Y}: rig_nominal.left_to_right.t")
    add("u_axis not unit", "manifest", man("test_object.boards.0.u_axis", [2.0, 0.0, 0.0]), "refuse",
        f"{Y}: test_object.boards.0")
    add("u, v not orthogonal", "manifest", man("test_object.boards.1.v_axis", [-0.6, 0.0, 0.8]), "refuse",
        f"{Y}: test_object.boards.1")
    add("u_axis zero", "manifest", man("test_object.boards.2.u_axis", [0.0, 0.0, 0.0]), "refuse",
        f"{Y}: test_object.boards.2")
    add("board size zero", "manifest", man("test_object.boards.0.size_mm", [0.0, 500.0]), "refuse",
        f"{Y}: test_object.boards.floor")
    add("board size negative", "manifest", man("test_object.boards.0.size_mm", [-500.0, 500.0]), "refuse",
        f"{Y}: test_object.boards.floor")
    add("board size 1e9", "manifest", man("test_object.boards.0.size_mm", [1e9, 1e9]), "either",
        f"{Y}: test_object.boards.floor", upfront=False)
    add("pitch zero", "manifest", man("test_object.boards.0.dots.pitch_mm", 0.0), "refuse",
        f"{Y}: test_object.boards.0.dots.pitch_mm")
    add("pitch negative", "manifest", man("test_object.boards.0.dots.pitch_mm", -50.0), "refuse",
        f"{Y}: test_object.boards.0.dots.pitch_mm")
    add("pitch 1e6", "manifest", man("test_object.boards.0.dots.pitch_mm", 1e6), "refuse",
        f"{Y}: test_object.boards.floor.dots")
    add("pitch wrong (40 not 50)", "manifest", man_fn(lambda m: m["test_object"]["boards"][0]["dots"].update(
        pitch_mm=40.0)), "either", upfront=False)
    add("dot count zero", "manifest", man("test_object.boards.0.dots.count", [0, 10]), "refuse",
        f"{Y}: test_object.boards.0.dots.count")
    add("dot count float", "manifest", man("test_object.boards.0.dots.count", [10.5, 10]), "refuse",
        f"{Y}: test_object.boards.0.dots.count")
    add("dot count 1e6x1e6", "manifest", man("test_object.boards.0.dots.count", [1000000, 1000000]), "refuse",
        f"{Y}: test_object.boards.floor.dots.count")
    add("dot diameter zero", "manifest", man("test_object.boards.0.dots.diameter_mm", 0.0), "refuse",
        f"{Y}: test_object.boards.0.dots.diameter_mm")
    add("marker id 50 (DICT_4X4_50)", "manifest", man("test_object.boards.0.aruco.markers.0.id", 50), "refuse",
        f"{Y}: test_object.boards.floor.aruco.markers.0.id")
    add("marker id negative", "manifest", man("test_object.boards.0.aruco.markers.0.id", -1), "refuse",
        f"{Y}: test_object.boards.0.aruco.markers.0.id")
    add("marker id wrong (valid, not printed)", "manifest", man("test_object.boards.0.aruco.markers.0.id", 20),
        "either", upfront=False)
    add("marker size zero", "manifest", man("test_object.boards.0.aruco.markers.0.size_mm", 0.0), "refuse",
        f"{Y}: test_object.boards.0.aruco.markers.0.size_mm")
    add("marker rotation NaN", "manifest", man("test_object.boards.0.aruco.markers.0.rotation_deg", float("nan")),
        "refuse", f"{Y}: test_object.boards.0.aruco.markers.0.rotation_deg")
    add("unknown dictionary", "manifest", man("test_object.boards.0.aruco.dictionary", "DICT_4X4_51"), "refuse",
        f"{Y}: test_object.boards.floor.aruco.dictionary")
    add("dictionary not a DICT_ name", "manifest", man("manipulator.dictionary", "getPredefinedDictionary"),
        "refuse", f"{Y}: manipulator.dictionary")
    add("dictionary lower case", "manifest", man("manipulator.dictionary", "dict_4x4_50"), "refuse",
        f"{Y}: manipulator.dictionary")
    add("another valid dictionary (5x5)", "manifest", man("test_object.boards.1.aruco.dictionary", "DICT_5X5_50"),
        "either", upfront=False)
    add("duplicate board names", "manifest", man("test_object.boards.1.name", "floor"), "refuse",
        f"{Y}: test_object.boards")
    add("duplicate marker ids", "manifest", man("test_object.boards.1.aruco.markers.0.id", 0), "refuse",
        f"{Y}: test_object.boards.back.aruco")
    add("mark id equals a board marker", "manifest", man("manipulator.marks_pskm_mm.M1.id", 3), "refuse",
        f"{Y}: manipulator.marks_pskm_mm.M1")
    add("only 2 arm marks", "manifest", man_del("manipulator.marks_pskm_mm.M3"), "refuse",
        f"{Y}: manipulator.marks_pskm_mm")
    add("mark normal not unit", "manifest", man("manipulator.marks_pskm_mm.M1.normal", [0.0, -1.0, 1.7320508]),
        "either", upfront=False)
    add("mark up not perpendicular", "manifest", man("manipulator.marks_pskm_mm.M1.up", [0.0, 0.9, 0.1]),
        "either", f"{Y}: manipulator.marks_pskm_mm.M1.up", upfront=False)
    add("mark center a string", "manifest", man("manipulator.marks_pskm_mm.M2.center", "0,0,0"), "refuse",
        f"{Y}: manipulator.marks_pskm_mm.M2.center")
    add("marks a list", "manifest", man_fn(lambda m: m["manipulator"].update(
        marks_pskm_mm=list(m["manipulator"]["marks_pskm_mm"].values()))), "refuse",
        f"{Y}: manipulator.marks_pskm_mm")
    add("gzu_top equals gzu_center", "manifest", man("manipulator.gzu_top_pskm_mm", [0.0, 0.0, -220.0]), "either",
        f"{Y}: manipulator", upfront=False)
    add("gzu_center inf", "manifest", man("manipulator.gzu_center_pskm_mm", [0.0, 0.0, float("inf")]), "refuse",
        f"{Y}: manipulator.gzu_center_pskm_mm")
    add("gzu_center 1e12", "manifest", man("manipulator.gzu_center_pskm_mm", [0.0, 0.0, 1e12]), "refuse",
        f"{Y}: manipulator.gzu_center_pskm_mm")
    add("limits inverted (az)", "manifest", man("manipulator.limits.az_deg", [120.0, -120.0]), "refuse",
        f"{Y}: manipulator.limits.az_deg")
    add("limits inverted (r)", "manifest", man("manipulator.limits.r_mm", [1100.0, 250.0]), "refuse",
        f"{Y}: manipulator.limits.r_mm")
    add("limits one number", "manifest", man("manipulator.limits.h_mm", -100.0), "refuse",
        f"{Y}: manipulator.limits.h_mm")
    add("limits in radians", "manifest", man("manipulator.limits.az_deg", [-2.09, 2.09]), "refuse",
        f"{Y}: registration.poses")
    add("no positions", "manifest", man("calibration.positions", []), "refuse", f"{Y}: calibration.positions")
    add("one position", "manifest", man("calibration.positions", ["to_center"]), "either", upfront=False)
    add("reference not in positions", "manifest", man("calibration.reference_position", "to_top"), "refuse",
        f"{Y}: calibration")
    add("duplicate positions", "manifest", man("calibration.positions", ["to_left", "to_center", "to_left"]),
        "refuse", f"{Y}: calibration")
    add("position without a folder", "manifest", man("calibration.positions", ["to_left", "to_center", "to_top"]),
        "refuse", "calibration/to_top/left.png")
    add("position name with ..", "manifest", man("calibration.positions", ["to_left", "to_center", ".."]), "refuse",
        f"{Y}: ")
    add("position name with slash", "manifest", man("calibration.positions", ["to_left", "to_center", "a/b"]),
        "refuse", f"{Y}: ")
    add("2 poses", "manifest", poses_fn(lambda p: p.__delitem__(slice(2, None))), "refuse", f"{Y}: registration.poses")
    add("duplicate pose (same name and command)", "manifest", poses_fn(_dup_pose), "refuse",
        f"{Y}: registration.poses")
    add("all poses one command", "manifest", poses_fn(_same_commands), "refuse", f"{Y}: registration.poses")
    add("pose name without a folder", "manifest", man("registration.poses.2.name", "pose_3"), "refuse",
        "registration/pose_3/left.png")
    add("pose folder renamed", "folder", _rename_pose_folder, "refuse", "registration/pose_03/left.png")
    add("pose az a string", "manifest", man("registration.poses.0.az_deg", "-30"), "refuse",
        f"{Y}: registration.poses.0.az_deg")
    add("pose outside the limits", "manifest", man("registration.poses.0.r_mm", 2000.0), "refuse",
        f"{Y}: registration.poses.0.r_mm")
    add("poses a mapping", "manifest", man_fn(lambda m: m["registration"].update(
        poses={p["name"]: p for p in m["registration"]["poses"]})), "refuse", f"{Y}: registration.poses")
    add("picks path with ..", "manifest", man("survey.picks", "../picks.csv"), "refuse", f"{Y}: survey.picks")
    add("picks path inside with ..", "manifest", man("survey.picks", "survey/../survey/picks.csv"), "refuse",
        f"{Y}: survey.picks")
    add("picks path absolute", "manifest", man("survey.picks", "/etc/passwd"), "refuse", f"{Y}: survey.picks")
    add("picks path a folder", "manifest", man("survey.picks", "survey"), "refuse", "survey")
    add("picks path missing file", "manifest", man("survey.picks", "survey/nope.csv"), "refuse", "survey/nope.csv")
    add("picks path empty", "manifest", man("survey.picks", ""), "refuse", f"{Y}: survey.picks")
    add("picks path a number", "manifest", man("survey.picks", 5), "refuse", f"{Y}: survey.picks")
    add("picks path Windows style", "manifest", man("survey.picks", "survey\\picks.csv"), "refuse",
        f"{Y}: survey.picks")
    add("dem_picks path missing", "manifest", man("survey.dem_picks", "survey/none.csv"), "refuse", "survey/none.csv")
    add("dem x0 > x1", "manifest", man("survey.dem.x_mm", [400.0, -700.0]), "refuse", f"{Y}: survey.dem")
    add("dem x0 == x1", "manifest", man("survey.dem.x_mm", [400.0, 400.0]), "refuse", f"{Y}: survey.dem")
    add("dem cell zero", "manifest", man("survey.dem.cell_mm", 0.0), "refuse", f"{Y}: survey.dem.cell_mm")
    add("dem cell negative", "manifest", man("survey.dem.cell_mm", -5.0), "refuse", f"{Y}: survey.dem.cell_mm")
    add("dem cell NaN", "manifest", man("survey.dem.cell_mm", float("nan")), "refuse", f"{Y}: survey.dem.cell_mm")
    add("dem 1e12 cells", "manifest", man("survey.dem.cell_mm", 0.001), "refuse", f"{Y}: survey.dem")
    add("dem 25 M cells", "manifest", man("survey.dem.cell_mm", 0.2), "refuse", f"{Y}: survey.dem")
    add("dem cell larger than the grid", "manifest", man("survey.dem.cell_mm", 5000.0), "either",
        f"{Y}: survey.dem", upfront=False)
    add("dem far from the cameras", "manifest", both(man("survey.dem.x_mm", [50000.0, 51000.0]),
                                                     man("survey.dem.y_mm", [50000.0, 51000.0])),
        "refuse", f"{Y}: survey.dem", upfront=False)
    add("dem grid 2x2 cells", "manifest", both(man("survey.dem.x_mm", [-200.0, -190.0]),
                                               man("survey.dem.y_mm", [800.0, 810.0])), "refuse", f"{Y}: survey.dem",
        upfront=False)
    add("dem grid 4x4 cells", "manifest", both(man("survey.dem.x_mm", [-200.0, -180.0]),
                                               man("survey.dem.y_mm", [800.0, 820.0])), "ok")
    add("dem x_mm 3 numbers", "manifest", man("survey.dem.x_mm", [-700.0, 0.0, 400.0]), "refuse",
        f"{Y}: survey.dem.x_mm")
    add("roi outside the image", "manifest", man("lazma.gzu_roi_px", [2000, 2000, 2100, 2100]), "refuse",
        f"{Y}: lazma.gzu_roi_px")
    add("roi inverted", "manifest", man("lazma.gzu_roi_px", [358, 738, 211, 610]), "refuse", f"{Y}: lazma.gzu_roi_px")
    add("roi negative", "manifest", man("lazma.gzu_roi_px", [-10, 610, 358, 738]), "refuse", f"{Y}: lazma.gzu_roi_px")
    add("roi floats", "manifest", man("lazma.gzu_roi_px", [211.5, 610.0, 358.0, 738.0]), "either",
        f"{Y}: lazma.gzu_roi_px")
    add("roi 3 numbers", "manifest", man("lazma.gzu_roi_px", [211, 610, 358]), "refuse", f"{Y}: lazma.gzu_roi_px")
    add("roi one pixel", "manifest", man("lazma.gzu_roi_px", [300, 700, 300, 700]), "either",
        f"{Y}: lazma.gzu_roi_px", upfront=False)
    add("roi off the GZU", "manifest", man("lazma.gzu_roi_px", [900, 10, 1000, 100]), "either", upfront=False)
    add("control command missing", "manifest", man_del("lazma.control_command"), "refuse",
        f"{Y}: lazma.control_command")
    add("control r NaN", "manifest", man("lazma.control_command.r_mm", float("nan")), "refuse",
        f"{Y}: lazma.control_command.r_mm")
    add("taken_at malformed", "manifest", man("taken_at", "2026-13-45T99:00:00Z"), "refuse", f"{Y}: taken_at")
    add("taken_at no zone", "manifest", man("taken_at", "2026-12-17T09:30:00"), "refuse", f"{Y}: taken_at")
    add("taken_at a list", "manifest", man("taken_at", [2026, 12, 17]), "refuse", f"{Y}: taken_at")
    add("taken_at ok", "manifest", text(Y, lambda t: t.replace("description:", "taken_at: 2026-12-17T09:30:00Z\n"
                                                               "description:", 1)), "ok")
    add("id with a space", "manifest", man("id", "bench small"), "refuse", f"{Y}: id")
    add("id 65 characters", "manifest", man("id", "a" * 65), "refuse", f"{Y}: id")
    add("id a number", "manifest", man("id", 42), "refuse", f"{Y}: id")
    add("description a number", "manifest", man("description", 42), "refuse", f"{Y}: description")
    add("description with HTML", "manifest", man("description", "<script>alert(1)</script> & é ∑"), "ok")
    add("format missing", "manifest", man_del("format"), "refuse", f"{Y}: format")
    add("format version 2", "manifest", man("format", "stereo-session/2"), "refuse", f"{Y}: format")
    add("unknown top-level key", "manifest", man("operator", "anna"), "refuse", f"{Y}: operator")
    add("unknown nested key", "manifest", man("cameras.left.skew", 0.0), "refuse", f"{Y}: cameras.left.skew")
    add("x_ extension keys", "manifest", both(man("x_operator", "anna"), man("cameras.left.x_serial", "L-1"),
                                              man("x_renderer", {"name": "other", "version": [1, 2]})), "ok")
    add("requirements missing (defaults)", "manifest", man_del("requirements"), "ok")
    add("survey.dem missing (default grid)", "manifest", man_del("survey.dem"), "ok")
    add("gzu_roi_px missing (optional)", "manifest", man_del("lazma.gzu_roi_px"), "ok")
    add("target_error zero", "manifest", man("requirements.target_error_mm", 0.0), "refuse",
        f"{Y}: requirements.target_error_mm")
    add("target_error a string", "manifest", man("requirements.target_error_mm", "15 mm"), "refuse",
        f"{Y}: requirements.target_error_mm")
    # ---- manifest: the file itself
    add("manifest empty", "manifest", raw(Y, b""), "refuse", Y)
    add("manifest binary garbage", "manifest", raw(Y, bytes(range(256)) * 4), "refuse", Y)
    add("manifest UTF-16", "manifest", raw(Y, lambda b: b.decode().encode("utf-16")), "refuse", Y)
    add("manifest with a BOM", "manifest", raw(Y, lambda b: b"\xef\xbb\xbf" + b), "ok")
    add("manifest CRLF", "manifest", raw(Y, lambda b: b.replace(b"\n", b"\r\n")), "ok")
    add("manifest as JSON", "manifest", lambda r: (r / Y).write_text(json.dumps(_yaml(r))), "ok")
    add("manifest tab indentation", "manifest", text(Y, lambda t: t.replace("  left:", "\tleft:", 1)), "refuse", Y)
    add("manifest duplicate key", "manifest", text(Y, lambda t: t + "id: other\n"), "refuse", f"{Y}: id")
    add("manifest a list", "manifest", raw(Y, b"- a\n- b\n"), "refuse", Y)
    add("manifest a folder", "manifest", both(rm(Y), lambda r: (r / Y).mkdir()), "refuse", Y)
    add("manifest missing", "manifest", rm(Y), "refuse", Y)
    add("manifest two documents", "manifest", text(Y, lambda t: t + "---\nid: x\n"), "refuse", Y)
    add("manifest symlink outside", "manifest", symlink(Y, lambda r: _base(r) / Y), "either", Y)

    # ---- images
    add("calibration image missing", "image", rm(CAL), "refuse", CAL)
    add("position folder missing", "image", rm("calibration/to_left"), "refuse", "calibration/to_left/left.png")
    add("lazma image missing", "image", rm("lazma/control_left.png"), "refuse", "lazma/control_left.png")
    add("image zero bytes", "image", raw(CAL, b""), "refuse", CAL)
    add("image truncated", "image", raw(CAL, lambda b: b[: len(b) // 2]), "refuse", CAL)
    add("image last byte cut", "image", raw(CAL, lambda b: b[:-1]), "refuse", CAL)
    add("image trailing junk after IEND", "image", raw(CAL, lambda b: b + b"junk" * 10), "ok")
    add("image JPEG bytes named .png", "image", encoded(".jpg", CAL), "refuse", CAL)
    add("image TIFF bytes named .png", "image", encoded(".tiff", CAL), "refuse", CAL)
    add("image a folder", "image", both(rm(CAL), lambda r: (r / CAL).mkdir()), "refuse", CAL)
    add("image corrupt pixels (CRC)", "image", raw(CAL, lambda b: b[:5000] + b"\0" * 64 + b[5064:]), "refuse", CAL)
    add("image wrong size", "image", img(CAL, resize(1000, 1000)), "refuse", CAL)
    add("left/right sizes differ (manifest and images)", "image",
        both(man("cameras.right.width", 800), man("cameras.right.height", 800), man("cameras.right.cx", 399.5),
             man("cameras.right.cy", 399.5), man("cameras.right.fx", 566.4), man("cameras.right.fy", 566.4),
             all_images(resize(800, 800), "calibration/to_left/right"),
             *(all_images(resize(800, 800), f"{d}/right") for d in (
                 "calibration/to_center", "calibration/to_right", "survey")),
             *(all_images(resize(800, 800), f"registration/pose_0{k}/right") for k in range(1, 7))),
        "either", f"{Y}: cameras")
    add("16-bit images (all)", "image", all_images(to16), "ok")
    add("RGB images (all)", "image", all_images(rgb), "ok")
    add("RGBA image", "image", img(CAL, rgba), "ok")
    add("palette image", "image", palette_png(CAL), "ok")
    add("16-bit and 8-bit mixed in a pair", "image", img("survey/right.png", to16), "ok")
    add("symlink escaping the folder", "image", symlink(CAL, lambda r: _base(r) / CAL), "refuse", CAL)
    add("symlink inside the folder", "image", _symlink_inside, "ok")
    add("folder symlink escaping", "image", symlink("calibration/to_left", lambda r: _base(r) / "calibration/to_left"),
        "refuse", "calibration/to_left")

    # ---- images that pass validation: only a stage can tell
    add("calibration image all black", "stage", img(CAL, black), "either", upfront=False)
    add("calibration images all noise", "stage", all_images(noise, "calibration"), "refuse", upfront=False)
    add("calibration images all white", "stage", all_images(white, "calibration"), "refuse", upfront=False)
    add("calibration left/right swapped", "stage", both(*(swap(f"calibration/{p}/left.png",
                                                               f"calibration/{p}/right.png")
                                                          for p in ("to_left", "to_center", "to_right"))),
        "either", upfront=False)
    add("calibration image of another position", "stage", copy_over("calibration/to_left/left.png", CAL),
        "either", upfront=False)
    add("registration images all black", "stage", all_images(black, "registration"), "refuse", upfront=False)
    add("registration image of one pose noise", "stage", img("registration/pose_03/left.png", noise), "either",
        upfront=False)
    add("registration poses swapped", "stage", both(swap("registration/pose_01/left.png",
                                                         "registration/pose_02/left.png"),
                                                    swap("registration/pose_01/right.png",
                                                         "registration/pose_02/right.png")), "refuse",
        "registration.poses", upfront=False)
    add("registration command mistyped", "stage", man("registration.poses.2.r_mm", 620.0), "refuse",
        "registration.poses", upfront=False)
    add("survey images all black", "stage", both(img("survey/left.png", black), img("survey/right.png", black)),
        "refuse", "survey/left.png", upfront=False)
    add("survey images noise", "stage", both(img("survey/left.png", noise), img("survey/right.png", noise)), "either",
        upfront=False)
    add("survey left/right swapped", "stage", swap("survey/left.png", "survey/right.png"), "either", upfront=False)
    add("lazma control noise", "stage", img("lazma/control_left.png", noise), "refuse", upfront=False)
    add("lazma control all white", "stage", img("lazma/control_left.png", white), "refuse", upfront=False)
    # align_lazma's consistency checks (issue 20): both LAZMA images named
    LZ = "lazma/reference_left.png, lazma/control_left.png"
    add("lazma control = reference", "stage", copy_over("lazma/reference_left.png", "lazma/control_left.png"),
        "refuse", LZ, upfront=False)
    add("lazma reference and control swapped", "stage", swap("lazma/reference_left.png", "lazma/control_left.png"),
        "refuse", LZ, upfront=False)
    add("lazma control at another command", "stage", man("lazma.control_command.r_mm", 635.29), "refuse", LZ,
        upfront=False)

    # ---- picks
    def picks(fn: Callable[[str], str]) -> Callable[[Path], None]:
        return text(PICKS, fn)

    add("picks header missing", "picks", picks(lambda t: "\n".join(_picks_rows(t)) + "\n"), "refuse", PICKS)
    add("picks extra column", "picks", picks(lambda t: "\n".join(
        [HEADER + ",note"] + [r + ",x" for r in _picks_rows(t)]) + "\n"), "refuse", PICKS)
    add("picks extra x_ column", "picks", picks(lambda t: "\n".join(
        [HEADER + ",x_note"] + [r + ",x" for r in _picks_rows(t)]) + "\n"), "ok")
    add("picks columns reordered", "picks", picks(lambda t: "id,kind,x_right,y_right,x_left,y_left\n"
                                                  + "\n".join(_picks_rows(t)) + "\n"), "refuse", PICKS)
    add("picks NaN", "picks", picks(lambda t: t.replace("321.2501", "nan")), "refuse", f"{PICKS}: line 2")
    add("picks empty cell", "picks", picks(lambda t: t.replace("321.2501", "")), "refuse", f"{PICKS}: line 2")
    add("picks decimal comma", "picks", picks(lambda t: t.replace("321.2501", '"321,2501"')), "refuse",
        f"{PICKS}: line 2")
    add("picks pixel outside", "picks", picks(lambda t: t.replace("321.2501", "1500.0")), "refuse",
        f"{PICKS}: line 2")
    add("picks pixel negative", "picks", picks(lambda t: t.replace("321.2501", "-3.0")), "refuse", f"{PICKS}: line 2")
    add("picks duplicate ids", "picks", picks(lambda t: t.replace("T02,", "T01,")), "refuse", f"{PICKS}: line 3")
    add("picks empty file", "picks", picks(lambda t: ""), "refuse", PICKS)
    add("picks header only", "picks", picks(lambda t: HEADER + "\n"), "either", PICKS)
    add("picks targets only", "picks", picks(lambda t: "\n".join(
        [HEADER] + [r for r in _picks_rows(t) if ",target," in r]) + "\n"), "either")
    add("picks manual only", "picks", picks(lambda t: "\n".join(
        [HEADER] + [r for r in _picks_rows(t) if ",manual," in r]) + "\n"), "either")
    add("picks BOM", "picks", raw(PICKS, lambda b: b"\xef\xbb\xbf" + b), "ok")
    add("picks CRLF", "picks", raw(PICKS, lambda b: b.replace(b"\n", b"\r\n")), "ok")
    add("picks CR only", "picks", raw(PICKS, lambda b: b.replace(b"\n", b"\r")), "ok")
    add("picks no final newline", "picks", raw(PICKS, lambda b: b.rstrip(b"\n")), "ok")
    add("picks blank lines", "picks", picks(lambda t: t.replace("\nT02", "\n\n \nT02")), "ok")
    add("picks spaces around fields", "picks", picks(lambda t: t.replace(",", " , ")), "ok")
    add("picks semicolons", "picks", picks(lambda t: t.replace(",", ";")), "refuse", PICKS)
    add("picks tabs", "picks", picks(lambda t: t.replace(",", "\t")), "refuse", PICKS)
    add("picks UTF-16", "picks", raw(PICKS, lambda b: b.decode().encode("utf-16")), "refuse", PICKS)
    add("picks latin-1 id", "picks", raw(PICKS, lambda b: b.replace(b"T01,", b"T\xe901,")), "refuse", PICKS)
    add("picks kind capitalised", "picks", picks(lambda t: t.replace("T01,target", "T01,Target")), "refuse",
        f"{PICKS}: line 2")
    add("picks short row", "picks", picks(lambda t: t.replace(",532.4588", "")), "refuse", f"{PICKS}: line 2")
    add("picks binary", "picks", raw(PICKS, bytes(range(256))), "refuse", PICKS)
    add("picks a symlink outside", "picks", symlink(PICKS, lambda r: _base(r) / PICKS), "refuse",
        f"{Y}: survey.picks")
    add("picks missing", "picks", rm(PICKS), "refuse", PICKS)
    add("picks on the image border", "picks", picks(lambda t: t.replace("321.2501,529.8751", "-0.5,1023.5")), "ok")
    add("picks off the epipolar line", "picks", picks(lambda t: t.replace("532.4588", "582.4588")), "ok")
    add("dem_picks outside the grid", "picks", text(DEM_PICKS, lambda t: t.strip().splitlines()[0]
                                                    + "\nD9,target,5000.0,5000.0\n"), "ok")
    add("dem_picks NaN", "picks", text(DEM_PICKS, lambda t: t.strip().splitlines()[0] + "\nD9,target,nan,800\n"),
        "refuse", f"{DEM_PICKS}: line 2")
    add("dem_picks bad header", "picks", text(DEM_PICKS, lambda t: "id,kind,x,y\n" + "\n".join(
        t.strip().splitlines()[1:]) + "\n"), "refuse", DEM_PICKS)
    add("dem_picks id also in picks.csv", "picks", text(DEM_PICKS, lambda t: t.strip().splitlines()[0]
                                                        + "\nT01,target,-100.0,800.0\n"), "refuse", DEM_PICKS)
    add("dem_picks empty", "picks", raw(DEM_PICKS, b""), "refuse", DEM_PICKS)
    add("dem_picks header only", "picks", raw(DEM_PICKS, b"id,kind,x_oskm,y_oskm\n"), "ok")

    # ---- the folder and out/
    add("session folder is a file", "folder", session_is_file, "refuse", "")
    add("session folder missing", "folder", lambda r: shutil.rmtree(r), "refuse", "")
    add("truth/ absent", "folder", lambda r: None, "ok")
    add("junk files beside the inputs", "folder", _junk_files, "ok")
    add("out/ is a file", "folder", _out_is_file, "refuse", upfront=False)
    add("out/.lock is a folder", "folder", _lock_is_dir, "refuse", upfront=False)
    add("--out not writable (/proc)", "folder", lambda r: None, "refuse", "/proc/bad_inputs_out",
        upfront=False, args=("--out", "/proc/bad_inputs_out"))
    add("--out inside an input folder", "folder", lambda r: None, "refuse", upfront=False,
        args=("--out", "{root}/calibration/out"), out="calibration/out")
    add("--out is the session folder", "folder", lambda r: None, "refuse", upfront=False,
        args=("--out", "{root}"), out=".")
    add("out/run.json garbage", "folder", raw("out/run.json", b"\x00garbage{"), "ok", upfront=False)
    add("out/run.json a list", "folder", raw("out/run.json", b"[1, 2, 3]\n"), "ok", upfront=False)
    add("out/run.json wrong types", "folder", raw("out/run.json", json.dumps(
        {"format": "stereo-session/1", "stages": [], "hash_cache": "x", "images_checked": 5}).encode()), "ok",
        upfront=False)
    add("out/ staging leftovers of a killed run", "folder", _staging_leftover, "ok", upfront=False)
    add("out/ journal of an interrupted commit", "folder", _journal_leftover, "ok", upfront=False)
    add("out/metrics/orient.json garbage", "folder", raw("out/metrics/orient.json", b"{garbage"), "ok", upfront=False)
    add("out/metrics/orient.json a list", "folder", raw("out/metrics/orient.json", b"[]"), "ok", upfront=False)
    add("out/orientation.json a list", "folder", raw("out/orientation.json", b"[]"), "ok", upfront=False)
    add("out/orientation.json deleted", "folder", rm("out/orientation.json"), "ok", upfront=False)
    add("out/orientation.json corrupted", "folder", raw("out/orientation.json", b'{"format": "stereo-sess'), "ok",
        upfront=False)
    add("--only a stage whose input is missing", "folder", rm("out/registration.json"), "refuse",
        "registration.json", upfront=False, args=("--only", "build_dem"))
    add("--until an unknown stage", "folder", lambda r: None, "refuse", "--until", upfront=False,
        args=("--until", "orientt"))
    return C


# --------------------------------------------------------------------------- running


def _tree(root: Path, skip_out: str | None = None) -> dict[str, str]:
    """Relative path → sha256 of every file under root (symlinks: 'link:<target>')."""
    out: dict[str, str] = {}
    if not root.is_dir():
        return out
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if skip_out and (rel == skip_out or rel.startswith(skip_out + "/")):
            continue
        if p.is_symlink():
            out[rel] = f"link:{os.readlink(p)}"
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _stage_outputs() -> dict[str, list[str]]:
    """Stage → the out/ paths (files, or folders ending in /) it writes, plus its metrics file."""
    from pipeline.engine.config import load_pipeline
    pipe = load_pipeline()
    return {n: [pipe.artifacts[a] for a in s.outputs] + [f"metrics/{n}.json"] for n, s in pipe.stages.items()}


def _owner(rel: str, outputs: dict[str, list[str]]) -> str | None:
    for stage, paths in outputs.items():
        for p in paths:
            if rel == p or (p.endswith("/") and rel.startswith(p)):
                return stage
    return None


def _partial(out: Path) -> list[str]:
    """Files in out/ a finished run must not leave: staging, temporary, journal, empty, unparsable."""
    bad = []
    if not out.is_dir():
        return bad
    for p in sorted(out.rglob("*")):
        rel = p.relative_to(out).as_posix()
        if rel.startswith((".staging", ".trash")) or ".tmp" in p.name or rel == ".journal.json":
            bad.append(rel)
            continue
        if not p.is_file() or rel == ".lock":
            continue
        data = p.read_bytes()
        if not data:
            bad.append(f"{rel} (empty)")
        elif p.suffix == ".json":
            try:
                json.loads(data)
            except ValueError:
                bad.append(f"{rel} (bad JSON)")
        elif p.suffix == ".png" and not _png_is_complete(data):
            bad.append(f"{rel} (incomplete PNG)")
    return bad


def _run(args: list[str], timeout: float = 3600) -> dict[str, Any]:
    t0 = time.perf_counter()
    try:
        r = subprocess.run([PY, "-m", "pipeline", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
        code, err = r.returncode, r.stderr
    except subprocess.TimeoutExpired as exc:
        code, err = -9, (exc.stderr or b"").decode(errors="replace") if isinstance(exc.stderr, bytes) else ""
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    return {"code": code, "last": lines[-1] if lines else "", "traceback": "Traceback" in err,
            "seconds": round(time.perf_counter() - t0, 1),
            "warnings": [ln.strip() for ln in lines if ln.lstrip().startswith("warning:")][:20]}


def good_run(base: Path) -> Path:
    """A copy of the session run once (engine-cached between sweeps): the earlier outputs."""
    good = WORK / "_good"
    if good.exists() and (good / "session.yaml").read_bytes() != (base / "session.yaml").read_bytes():
        shutil.rmtree(good)
    if not good.exists():
        shutil.copytree(base, good, ignore=shutil.ignore_patterns("out", "truth"))
    r = _run(["run", str(good)])
    if r["code"] != 0:
        raise SystemExit(f"the good run failed: {r}")
    return good


def run_case(case: Case, base: Path, good: Path, outputs: dict[str, list[str]]) -> dict[str, Any]:
    root = WORK / "cases" / re.sub(r"[^A-Za-z0-9_.-]+", "_", case.name).strip("_")
    if root.is_dir() and not root.is_symlink():
        shutil.rmtree(root)
    elif root.exists() or root.is_symlink():
        root.unlink()
    shutil.copytree(base, root, ignore=shutil.ignore_patterns("out", "truth"))
    shutil.copytree(good / "out", root / "out", ignore=shutil.ignore_patterns(".lock"))
    case.breaker(root)
    before_out = _tree(root / "out")            # what the run starts from (a broken out/ file included)
    out_dir = root / case.out
    before_sel = _tree(out_dir) if case.out != "out" else None
    inputs_before = _tree(root, skip_out="out") if root.is_dir() else {}
    args = [a.replace("{root}", str(root)) for a in case.args]
    v = _run(["validate", str(root)])
    r = _run(["run", str(root), *args])
    res: dict[str, Any] = {"name": case.name, "group": case.group, "expect": case.expect, "where": case.where,
                           "upfront": case.upfront, "validate": v, "run": r}
    problems: list[str] = []
    for label, x in (("validate", v), ("run", r)):
        if x["code"] == 1:
            problems.append(f"{label} exit 1")
        if x["code"] == -9:
            problems.append(f"{label} timed out")
        if x["traceback"]:
            problems.append(f"{label} traceback")
        if x["code"] == 2:
            m = ERROR_LINE.match(x["last"])
            if not m:
                problems.append(f"{label}: last line not 'error: <where>: <what>'")
            elif case.where and not x["last"].startswith(f"error: {case.where}"):
                problems.append(f"{label}: names {m.group('where')!r}, not {case.where!r}")
    if case.expect == "ok" and r["code"] != 0:
        problems.append(f"run exit {r['code']}, expected 0")
    if case.expect == "refuse" and r["code"] != 2:
        problems.append(f"run exit {r['code']}, expected 2")
    if case.expect == "either" and r["code"] not in (0, 2):
        problems.append(f"run exit {r['code']}")
    if case.upfront and case.expect == "refuse" and v["code"] != 2:
        problems.append(f"validate exit {v['code']}: not refused up front")
    if case.expect == "ok" and v["code"] != 0:
        problems.append(f"validate exit {v['code']}, expected 0")
    # out/: earlier outputs kept, nothing partial
    ran: set[str] = set()
    rj = root / "out" / "run.json"
    try:
        if rj.is_file() and _tree(root / "out").get("run.json") != before_out.get("run.json"):
            last = json.loads(rj.read_text()).get("last_run", {})
            ran = {n for n, rec in last.items() if rec.get("status") == "ran"}
    except (OSError, ValueError, AttributeError):
        pass
    after_out = _tree(root / "out") if (root / "out").is_dir() else {}
    if (root / "out").is_dir():
        leftovers = (".staging/", ".trash/", ".journal.json")
        kept = [f for f in before_out if f not in ALWAYS_REWRITTEN and not f.startswith(leftovers)
                and ".tmp" not in f and _owner(f, outputs) not in ran]
        lost = [f for f in kept if f not in after_out]
        changed = [f for f in kept if f in after_out and after_out[f] != before_out[f]]
        if lost:
            problems.append(f"lost {len(lost)} earlier outputs ({', '.join(lost[:3])})")
        if changed:
            problems.append(f"changed {len(changed)} earlier outputs of stages that did not run "
                            f"({', '.join(changed[:3])})")
        for stage in ran:
            for p in outputs.get(stage, []):
                if not (p.endswith("/") or (root / "out" / p).exists()):
                    problems.append(f"stage {stage} ran but {p} is missing")
        partial = _partial(root / "out")
        if partial:
            problems.append(f"partial files: {', '.join(partial[:3])}")
    if before_sel is not None and case.out != ".":
        made = sorted(set(_tree(out_dir)) - set(before_sel))
        if made and r["code"] != 0:
            problems.append(f"wrote {len(made)} files into {case.out}")
    if root.is_dir():
        inputs_after = _tree(root, skip_out="out")
        if case.out not in ("out", "."):
            inputs_after = {k: v for k, v in inputs_after.items() if not k.startswith(case.out + "/")}
            inputs_before = {k: v for k, v in inputs_before.items() if not k.startswith(case.out + "/")}
        touched = sorted(k for k in set(inputs_before) | set(inputs_after)
                         if inputs_before.get(k) != inputs_after.get(k))
        if touched and case.out != ".":
            problems.append(f"wrote outside out/: {', '.join(touched[:3])}")
    res["ran"] = sorted(ran)
    res["problems"] = problems
    try:                    # what the run said about itself (for exit 0 on odd input: warnings, verdicts)
        mj = json.loads((root / case.out / "metrics.json").read_text()) if r["code"] == 0 else {}
        res["verdicts"] = {k: v for k, v in mj.items() if k.startswith("verdict.")}
        res["warnings"] = mj.get("warnings.count")
    except (OSError, ValueError, AttributeError):
        pass
    if root.is_dir() and not root.is_symlink():
        shutil.rmtree(root)
    elif root.exists():
        root.unlink()
    return res


def table(results: list[dict[str, Any]]) -> str:
    """Markdown: case, expected, validate exit, run exit, run's last line, problems."""
    def cell(s: str) -> str:
        s = s.replace("|", "\\|")
        return s if len(s) <= 150 else s[:147] + "..."
    rows = ["| case | expect | validate | run | run's last stderr line | problems |",
            "| --- | --- | --- | --- | --- | --- |"]
    for r in results:
        tb = " (traceback)" if r["run"]["traceback"] or r["validate"]["traceback"] else ""
        rows.append(f"| {cell(r['name'])} | {r['expect']} | {r['validate']['code']} | {r['run']['code']}{tb} | "
                    f"`{cell(r['run']['last'])}` | {cell('; '.join(r['problems'])) or 'ok'} |")
    n_bad = sum(1 for r in results if r["problems"])
    rows.append("")
    rows.append(f"{len(results)} cases, {len(results) - n_bad} without problems, {n_bad} with problems.")
    return "\n".join(rows)


def compare(old: list[dict[str, Any]], new: list[dict[str, Any]]) -> str:
    """Markdown: the cases whose exit codes, last line or problems differ between two sweeps."""
    def cell(s: str) -> str:
        s = s.replace("|", "\\|")
        return s if len(s) <= 110 else s[:107] + "..."
    before = {r["name"]: r for r in old}
    rows = ["| case | before: validate, run | before: run's last line; problems | after: validate, run | "
            "after: run's last line; problems |", "| --- | --- | --- | --- | --- |"]
    for r in new:
        b = before.get(r["name"])
        if b is None:
            rows.append(f"| {cell(r['name'])} | (new case) | | {r['validate']['code']}, {r['run']['code']} | "
                        f"`{cell(r['run']['last'])}`; {cell('; '.join(r['problems'])) or 'ok'} |")
            continue
        same = (b["validate"]["code"], b["run"]["code"], b["run"]["last"][:100], b["problems"]) == (
            r["validate"]["code"], r["run"]["code"], r["run"]["last"][:100], r["problems"])
        if not same:
            rows.append(f"| {cell(r['name'])} | {b['validate']['code']}, {b['run']['code']} | "
                        f"`{cell(b['run']['last'])}`; {cell('; '.join(b['problems'])) or 'ok'} | "
                        f"{r['validate']['code']}, {r['run']['code']} | `{cell(r['run']['last'])}`; "
                        f"{cell('; '.join(r['problems'])) or 'ok'} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", help="only the cases whose name matches this regular expression")
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    ap.add_argument("--table", type=Path, help="also write the markdown table here")
    ap.add_argument("--json", type=Path, default=WORK / "results.json")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"),
                    help="print the cases that differ between two --json files, and exit")
    a = ap.parse_args(argv)
    if a.compare:
        print(compare(*(json.loads(p.read_text()) for p in a.compare)))
        return 0
    all_cases = cases()
    names = [c.name for c in all_cases]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise SystemExit(f"duplicate case names: {sorted(dup)}")
    sel = [c for c in all_cases if not a.cases or re.search(a.cases, c.name)]
    if a.list:
        for c in sel:
            print(f"{c.group:9s} {c.expect:7s} {c.name}")
        return 0
    from simulator import ensure_session
    base = Path(ensure_session("bench_small"))
    os.environ["BAD_INPUTS_BASE"] = str(base)
    WORK.mkdir(parents=True, exist_ok=True)
    good = good_run(base)
    outputs = _stage_outputs()
    results = []
    for k, c in enumerate(sel, 1):
        try:
            res = run_case(c, base, good, outputs)
        except Exception as exc:  # a breaker of this script that failed: say so, go on
            res = {"name": c.name, "group": c.group, "expect": c.expect, "where": c.where, "upfront": c.upfront,
                   "validate": {"code": None, "last": "", "traceback": False, "seconds": 0},
                   "run": {"code": None, "last": "", "traceback": False, "seconds": 0},
                   "problems": [f"sweep error: {exc!r}"]}
        results.append(res)
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(results, indent=1))
        flag = "ok" if not res["problems"] else "; ".join(res["problems"])
        print(f"[{k}/{len(sel)}] {c.name}: validate {res['validate']['code']}, run {res['run']['code']} "
              f"({res['run']['seconds']} s): {res['run']['last'][:120]} -> {flag}", file=sys.stderr, flush=True)
    md = table(results)
    if a.table:
        a.table.write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
