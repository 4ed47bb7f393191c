"""The cases of the adversarial sweep (``bench/bad_inputs.py``): every broken copy, by group
(manifest, image, stage, mislabeled, picks, folder)."""
from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bad_input_breakers import (
    CAL,
    DEM_PICKS,
    HEADER,
    PICKS,
    Case,
    _base,
    _dup_pose,
    _journal_leftover,
    _junk_files,
    _lock_is_dir,
    _out_is_file,
    _picks_rows,
    _rename_pose_folder,
    _same_commands,
    _staging_leftover,
    _symlink_inside,
    _yaml,
    all_images,
    black,
    both,
    copy_over,
    encoded,
    img,
    man,
    man_del,
    man_fn,
    noise,
    palette_png,
    poses_fn,
    raw,
    resize,
    rgb,
    rgba,
    rm,
    session_is_file,
    swap,
    symlink,
    text,
    to16,
    white,
)
from bad_input_mislabeled import mislabeled_cases


def _shift_gzu_x(mm: float) -> Callable[[dict], None]:
    """Move the GZU's centre and top face by ``mm`` along PSKM X (across the arm) in a manifest."""
    def f(m: dict) -> None:
        for key in ("gzu_center_pskm_mm", "gzu_top_pskm_mm"):
            m["manipulator"][key][0] += mm
    return f


def _swap_mark_ids(m: dict) -> None:
    """Exchange the ArUco ids of arm marks M1 and M2 in a manifest."""
    mk = m["manipulator"]["marks_pskm_mm"]
    mk["M1"]["id"], mk["M2"]["id"] = mk["M2"]["id"], mk["M1"]["id"]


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
        upfront=False, warns="pose_03")
    add("registration poses swapped", "stage", both(swap("registration/pose_01/left.png",
                                                         "registration/pose_02/left.png"),
                                                    swap("registration/pose_01/right.png",
                                                         "registration/pose_02/right.png")), "refuse",
        "registration.poses", upfront=False)
    add("registration command mistyped", "stage", man("registration.poses.2.r_mm", 620.0), "refuse",
        "registration.poses", upfront=False)
    # two arm marks' ids swapped in the manifest: on a symmetric layout each pose still fits one rigid
    # pose, the radial terms take up the rest (dr 105 mm, every command 106 mm off, exit 0 before)
    add("arm marks M1 and M2 ids swapped", "stage", man_fn(_swap_mark_ids), "refuse",
        "session.yaml: manipulator.marks_pskm_mm, registration.poses", upfront=False)
    # the GZU centre mistyped across the arm: the residuals several times their σ (register_arm.fit_sigma0)
    add("registration command h off by 10 mm", "stage", man("registration.poses.2.h_mm", -590.0), "refuse",
        "session.yaml: manipulator.gzu_center_pskm_mm, registration.poses", upfront=False)
    add("gzu_center_pskm_mm mistyped 20 mm across the arm", "stage", man_fn(_shift_gzu_x(20.0)), "refuse",
        "session.yaml: manipulator.gzu_center_pskm_mm, registration.poses", upfront=False)
    add("survey images all black", "stage", both(img("survey/left.png", black), img("survey/right.png", black)),
        "refuse", "survey/left.png", upfront=False)
    # issue 20: build_dem checks the survey pair against the rig before matching it (survey_checks.py)
    SV = "survey/left.png, survey/right.png"
    add("survey images noise", "stage", both(img("survey/left.png", noise), img("survey/right.png", noise)), "refuse",
        SV, upfront=False)
    add("survey left/right swapped", "stage", swap("survey/left.png", "survey/right.png"), "refuse", SV,
        upfront=False)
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
    C += mislabeled_cases()
    return C


# --------------------------------------------------------------------------- running

