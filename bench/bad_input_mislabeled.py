"""Mislabeled inputs (issue 20): files that parse but are the wrong ones. Every case is a file
manipulation of the bench_small copy; "another session" is the same bench rendered with
another seed (``simulator.ensure_session("bench_small", seed=2)``: another rig, arm error,
terrain and noise), rendered on first use.

The issue's goal for each: exit 2 naming the files (``where``), or, for an image a stage can
set aside, exit 0 with a warning naming it (``warns``) and the accuracy still within its goal.
"""
from __future__ import annotations

import functools
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import yaml
from bad_input_breakers import Case, both, copy_over, img, noise, swap

OTHER_SEED = 2
"""The seed of "another session" of the bench."""


@functools.cache
def other_session() -> Path:
    """bench_small rendered with :data:`OTHER_SEED` (the shared render cache applies)."""
    from simulator import ensure_session
    return Path(ensure_session(os.environ.get("BAD_INPUTS_OTHER_SCENE", "bench_small"), seed=OTHER_SEED))


def from_other(rel: str, dst: str | None = None) -> Callable[[Path], None]:
    """Replace ``dst`` (default ``rel``) by the other session's ``rel``."""
    def f(root: Path) -> None:
        (root / (dst or rel)).unlink()
        shutil.copyfile(other_session() / rel, root / (dst or rel))
    return f


def yawed(deg: float) -> Callable[[Path], None]:
    """survey/right.png as the right camera turned ``deg`` about its vertical axis, about its centre:
    warped by the homography of the pure rotation ``K R K⁻¹`` (K: the manifest's nominal right camera)."""
    def f(root: Path) -> None:
        c = yaml.safe_load((root / "session.yaml").read_text())["cameras"]["right"]
        K = np.array([[c["fx"], 0.0, c["cx"]], [0.0, c["fy"], c["cy"]], [0.0, 0.0, 1.0]])
        R = cv2.Rodrigues(np.array([0.0, np.radians(deg), 0.0]))[0]
        H = K @ R @ np.linalg.inv(K)
        img("survey/right.png", lambda a: cv2.warpPerspective(a, H, a.shape[1::-1], flags=cv2.INTER_LINEAR))(root)
    return f


def hide_arm_marks(a: np.ndarray) -> np.ndarray:
    """The image with every ArUco marker of the arm's dictionary (DICT_4X4_50) painted over, grown
    by half its side, with the median grey of the image: the LAZMA images of a session whose arm
    marks are out of view (as on bench/scenes/gzu_nomarks_small.yaml)."""
    u8 = a if a.dtype == np.uint8 else (a // 257).astype(np.uint8)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, _, _ = det.detectMarkers(u8)
    out = a.copy()
    fill = int(np.median(a))
    for q in corners:
        q = q.reshape(4, 2)
        c = q.mean(0)
        cv2.fillConvexPoly(out, np.rint(c + 1.5 * (q - c)).astype(np.int32), fill)
    return out


def control_moved(daz_deg: float, dr_mm: float) -> Callable[[Path], None]:
    """``lazma.control_command`` moved by (Δaz, Δr): the control image taken at another command than
    the manifest says."""
    def f(root: Path) -> None:
        m = yaml.safe_load((root / "session.yaml").read_text())
        c = m["lazma"]["control_command"]
        c["az_deg"] = float(c["az_deg"]) + daz_deg
        c["r_mm"] = float(c["r_mm"]) + dr_mm
        (root / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    return f


def _pair(top: str) -> tuple[str, str]:
    return f"{top}/left.png", f"{top}/right.png"


def mislabeled_cases() -> list[Case]:
    """One case per mislabeled-input class of issue 20 (calibration, registration, survey, LAZMA)."""
    C: list[Case] = []

    def add(name: str, breaker: Callable[[Path], None], where: str, warns: str = "") -> None:
        C.append(Case(f"mislabeled: {name}", "mislabeled", breaker, "either" if warns else "refuse", where,
                      upfront=False, warns=warns))

    cal_l, cal_r = _pair("calibration/to_left")
    ctr_l, ctr_r = _pair("calibration/to_center")
    p2_l, p2_r = _pair("registration/pose_02")
    p3_l, p3_r = _pair("registration/pose_03")
    ref, ctl = "lazma/reference_left.png", "lazma/control_left.png"
    # ---- calibration (detect_marks / orient)
    add("calibration left/right swapped in one position", swap(cal_l, cal_r), "calibration/to_left/")
    add("calibration same image in two slots (right = left)", copy_over(ctr_l, ctr_r), ctr_l)
    add("calibration same image in two positions", copy_over(cal_l, ctr_l), cal_l)
    add("calibration image of another session", from_other(ctr_l), "calibration/to_center/")
    add("calibration position of another session (both images)", both(from_other(ctr_l), from_other(ctr_r)),
        "calibration/")
    # ---- registration (detect_marks / register_arm)
    add("registration pose's images from another pose", both(copy_over(p2_l, p3_l), copy_over(p2_r, p3_r)), p2_l)
    add("registration same image in two slots (right = left)", copy_over(p3_l, p3_r), p3_l)
    add("registration left/right swapped in one pose", swap(p3_l, p3_r), "registration/pose_03/", warns="pose_03")
    add("registration left image of another pose", copy_over(p2_l, p3_l), p2_l)
    add("registration image of another session", from_other(p3_l), "registration/pose_03/", warns="pose_03")
    add("registration pose of another session (both images)", both(from_other(p3_l), from_other(p3_r)),
        "registration", warns="pose_03")
    # ---- survey (build_dem)
    add("survey right = copy of left", copy_over("survey/left.png", "survey/right.png"), "survey/")
    add("survey swapped", swap("survey/left.png", "survey/right.png"), "survey/")
    add("survey of another session", both(from_other("survey/left.png"), from_other("survey/right.png")),
        "survey/")
    add("survey right of another session", from_other("survey/right.png"), "survey/")
    add("survey noise", both(img("survey/left.png", noise), img("survey/right.png", noise)), "survey/")
    add("survey right camera yawed 0.3 deg", yawed(0.3), "survey/")
    add("survey right camera yawed -1 deg", yawed(-1.0), "survey/")
    # ---- LAZMA (align_lazma: another helper implements the refusals)
    add("lazma reference and control swapped", swap(ref, ctl), "lazma/")
    add("lazma reference given twice (control = reference)", copy_over(ref, ctl), "lazma/")
    add("lazma control of another session", from_other(ctl), "lazma/")
    add("lazma reference of another session", from_other(ref), "lazma/")
    # no arm mark visible: only the GZU tells the order (align_lazma.gzu_order, the GZU's half-turn
    # symmetry about the predicted axis against the swapped one): refused naming both files
    add("lazma swapped, arm marks hidden in both images",
        both(img(ref, hide_arm_marks), img(ctl, hide_arm_marks), swap(ref, ctl)), "lazma/")
    # no arm mark visible, the control image taken at another command: the registration images' GZU
    # locates it (align_lazma.control_position): refused naming the control image and the command
    for daz, dr in ((-1.0, 0.0), (0.0, -6.0)):
        add(f"lazma control at another command (az {daz:+g} deg, r {dr:+g} mm), arm marks hidden",
            both(img(ref, hide_arm_marks), img(ctl, hide_arm_marks), control_moved(daz, dr)), ctl)
    return C
