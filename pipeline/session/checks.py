"""Checks of a parsed manifest that its types do not carry: unique names and ArUco ids, poses
the arm can reach, the cameras' geometry (principal point, focal length, a radial distortion
that is a lens), boards whose dots and markers fit, arm marks that span a plane, a DEM grid of
sane size. Each refusal is a :class:`ManifestError` naming the field."""

from __future__ import annotations

import math

import numpy as np

from pipeline.common.errors import ManifestError
from pipeline.session.models import (
    ID_RE,
    MANIFEST,
    MAX_CAMERA_SIDE,
    MAX_DEM_CELLS,
    MAX_PSKM_MM,
    MIN_DEM_SIDE,
    CameraSpec,
    CommandSpec,
    Manifest,
)

__all__ = ["check_manifest", "RADIAL_FACTOR"]


def check_manifest(m: Manifest) -> None:
    """Every check of this module on a schema-valid manifest (the first failure raises)."""
    names = [b.name for b in m.test_object.boards]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ManifestError(f"{MANIFEST}: test_object.boards", f"duplicate board name {dup[0]!r}")
    poses = [p.name for p in m.registration.poses]
    dup = sorted({n for n in poses if poses.count(n) > 1})
    if dup:
        raise ManifestError(f"{MANIFEST}: registration.poses", f"duplicate pose name {dup[0]!r}")
    if len(poses) < 3:
        raise ManifestError(f"{MANIFEST}: registration.poses", f"at least 3 poses are needed, got {len(poses)}")
    named = [(f"registration.poses.{k}.name", n) for k, n in enumerate(poses)]
    named += [(f"calibration.positions.{k}", n) for k, n in enumerate(m.calibration.positions)]
    for where, name in named:       # each is a folder name (calibration/<position>/, registration/<pose>/)
        if not ID_RE.match(name) or set(name) == {"."}:
            raise ManifestError(f"{MANIFEST}: {where}", f"{name!r}: pose and position names are folder names: "
                                                        "[A-Za-z0-9._-]{1,64}, not . or ..")
    ids: dict[tuple[str, int], str] = {}
    for b in m.test_object.boards:
        for mk in b.aruco.markers:
            key = (b.aruco.dictionary, mk.id)
            if key in ids:
                raise ManifestError(f"{MANIFEST}: test_object.boards.{b.name}.aruco",
                                    f"duplicate ArUco id {mk.id} (also on {ids[key]})")
            ids[key] = f"board {b.name}"
    for name, am in m.manipulator.marks_pskm_mm.items():
        key = (m.manipulator.dictionary, am.id)
        if key in ids:
            raise ManifestError(f"{MANIFEST}: manipulator.marks_pskm_mm.{name}",
                                f"duplicate ArUco id {am.id} (also on {ids[key]})")
        ids[key] = f"mark {name}"
    import cv2  # local: only for the dictionary names
    for where, dname in [("manipulator.dictionary", m.manipulator.dictionary)] + [
            (f"test_object.boards.{b.name}.aruco.dictionary", b.aruco.dictionary) for b in m.test_object.boards]:
        if not hasattr(cv2.aruco, dname) or not dname.startswith("DICT_"):
            raise ManifestError(f"{MANIFEST}: {where}", f"unknown ArUco dictionary {dname!r}")
    for side in ("left", "right"):
        c = getattr(m.cameras, side)
        if not (0 <= c.cx < c.width and 0 <= c.cy < c.height):
            raise ManifestError(f"{MANIFEST}: cameras.{side}", "principal point outside the image")
    if (m.cameras.left.width, m.cameras.left.height) != (m.cameras.right.width, m.cameras.right.height):
        raise ManifestError(f"{MANIFEST}: cameras", "left and right image sizes differ")
    lim = m.manipulator.limits
    for k in ("az_deg", "r_mm", "h_mm"):
        lo, hi = getattr(lim, k)
        if hi < lo:
            raise ManifestError(f"{MANIFEST}: manipulator.limits.{k}", "limits must be [min, max]")
    if lim.r_mm[0] < 0:
        raise ManifestError(f"{MANIFEST}: manipulator.limits.r_mm", "a radius cannot be negative")
    if lim.az_deg[0] < -360 or lim.az_deg[1] > 360:
        raise ManifestError(f"{MANIFEST}: manipulator.limits.az_deg", "azimuth limits must lie in [-360, 360] degrees")
    distinct = {(p.az_deg, p.r_mm, p.h_mm) for p in m.registration.poses}
    if len(distinct) < 3:
        raise ManifestError(f"{MANIFEST}: registration.poses", f"only {len(distinct)} distinct commands among the "
                                                               "poses: registration needs at least 3")
    # every command in the manifest must be one the arm can execute
    commands: list[tuple[str, CommandSpec]] = [(f"registration.poses.{k}", p)
                                               for k, p in enumerate(m.registration.poses)]
    commands.append(("lazma.control_command", m.lazma.control_command))
    for where, c in commands:
        for k in ("az_deg", "r_mm", "h_mm"):
            lo, hi = getattr(lim, k)
            v = getattr(c, k)
            if not lo <= v <= hi:
                raise ManifestError(f"{MANIFEST}: {where}.{k}",
                                    f"{v:g} is outside manipulator.limits.{k} [{lo:g}, {hi:g}]")
    _check_ranges(m)
    roi = m.lazma.gzu_roi_px
    if roi is not None:
        w, h = m.cameras.left.width, m.cameras.left.height
        if not (0 <= roi[0] <= roi[2] < w and 0 <= roi[1] <= roi[3] < h):
            raise ManifestError(f"{MANIFEST}: lazma.gzu_roi_px", "must be [x0, y0, x1, y1] inside the image")


def _dictionary_size(name: str) -> int:
    import cv2
    return int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0])


RADIAL_FACTOR = (0.2, 5.0)
"""Bounds of the radial distortion factor 1 + k1 r² + k2 r⁴ + k3 r⁶ inside the image: beyond
them a nominal camera is not a lens (a coefficient in other units, a typo)."""


def _check_radial(c: CameraSpec, where: str) -> None:
    """The nominal radial distortion over the image (out to its farthest corner): the factor
    stays within :data:`RADIAL_FACTOR` and the distorted radius grows with the radius (a model
    that folds over inside the image maps two image points onto one).

    Raises
    ------
    ManifestError
        Naming ``where`` (``cameras.<side>.dist``).
    """
    d = list(c.dist) + [0.0] * (5 - len(c.dist))
    k1, k2, k3 = d[0], d[1], d[4]
    corners = [((x - c.cx) / c.fx, (y - c.cy) / c.fy) for x in (-0.5, c.width - 0.5) for y in (-0.5, c.height - 0.5)]
    r_max = max(math.hypot(*p) for p in corners)
    r = np.linspace(0.0, r_max, 256)
    factor = 1 + k1 * r ** 2 + k2 * r ** 4 + k3 * r ** 6
    slope = 1 + 3 * k1 * r ** 2 + 5 * k2 * r ** 4 + 7 * k3 * r ** 6     # d(r·factor)/dr
    lo, hi = RADIAL_FACTOR
    bad = (factor < lo) | (factor > hi)
    if bad.any():
        i = int(np.argmax(bad))
        raise ManifestError(where, f"radial distortion factor {factor[i]:.3g} at normalized radius {r[i]:.2f} "
                                   f"(the image reaches {r_max:.2f}): outside [{lo:g}, {hi:g}], not a lens "
                                   "(coefficients in other units?)")
    if (slope <= 0).any():
        i = int(np.argmax(slope <= 0))
        raise ManifestError(where, f"the radial distortion folds over at normalized radius {r[i]:.2f} inside the "
                                   f"image (which reaches {r_max:.2f}): the model is not invertible there")


def _check_ranges(m: Manifest) -> None:
    """Ranges the schema's types do not carry: sizes, geometry and ids that a later stage
    would otherwise trip over (each refusal names the field)."""
    for side in ("left", "right"):
        c = getattr(m.cameras, side)
        where = f"{MANIFEST}: cameras.{side}"
        if c.width > MAX_CAMERA_SIDE or c.height > MAX_CAMERA_SIDE:
            raise ManifestError(f"{where}.width", f"{c.width}x{c.height} exceeds {MAX_CAMERA_SIDE} pixels a side")
        for k in ("fx", "fy"):
            f = getattr(c, k)
            if not 0.01 * max(c.width, c.height) <= f <= 100 * max(c.width, c.height):
                raise ManifestError(f"{where}.{k}", f"{f:g} px is not a focal length for a {c.width}x{c.height} "
                                                    "image (0.01 to 100 times its larger side)")
        if any(abs(d) > 1e4 for d in c.dist):
            raise ManifestError(f"{where}.dist", "distortion coefficient beyond ±1e4")
        _check_radial(c, f"{where}.dist")
    t = np.asarray(m.rig_nominal.left_to_right.t, float)
    if not 1.0 <= math.hypot(*t) <= 1e5:
        raise ManifestError(f"{MANIFEST}: rig_nominal.left_to_right.t",
                            f"baseline {math.hypot(*t):g} mm: must be between 1 mm and 100 m")
    for b in m.test_object.boards:
        where = f"{MANIFEST}: test_object.boards.{b.name}"
        d = b.dots
        if d.count[0] * d.count[1] > 100_000:
            raise ManifestError(f"{where}.dots.count", f"{d.count[0]}x{d.count[1]} dots: more than 100000")
        if d.diameter_mm >= d.pitch_mm:
            raise ManifestError(f"{where}.dots.diameter_mm", f"{d.diameter_mm:g} mm dots would touch at a "
                                                             f"{d.pitch_mm:g} mm pitch")
        last = [d.first_mm[i] + d.pitch_mm * (d.count[i] - 1) for i in (0, 1)]
        r = d.diameter_mm / 2
        if min(d.first_mm) - r < -1e-6 or any(last[i] + r > b.size_mm[i] + 1e-6 for i in (0, 1)):
            raise ManifestError(f"{where}.dots", f"the dot grid ({d.first_mm} + {d.pitch_mm:g} mm × {d.count}) "
                                                 f"does not fit on the {b.size_mm} mm board")
        if min(b.size_mm) <= 0:
            raise ManifestError(f"{where}.size_mm", "board sides must be positive")
        n_ids = _dictionary_size(b.aruco.dictionary) if b.aruco.dictionary.startswith("DICT_") else 0
        for j, mk in enumerate(b.aruco.markers):
            if mk.id >= n_ids:
                raise ManifestError(f"{where}.aruco.markers.{j}.id",
                                    f"id {mk.id} is not in {b.aruco.dictionary} (ids 0..{n_ids - 1})")
            h = mk.size_mm / 2
            if not (h - 1e-6 <= mk.center_mm[0] <= b.size_mm[0] - h + 1e-6
                    and h - 1e-6 <= mk.center_mm[1] <= b.size_mm[1] - h + 1e-6):
                raise ManifestError(f"{where}.aruco.markers.{j}.center_mm",
                                    f"marker {mk.id} ({mk.size_mm:g} mm) does not fit on the {b.size_mm} mm board")
    n_ids = _dictionary_size(m.manipulator.dictionary)
    for name, am in m.manipulator.marks_pskm_mm.items():
        where = f"{MANIFEST}: manipulator.marks_pskm_mm.{name}"
        if am.id >= n_ids:
            raise ManifestError(f"{where}.id",
                                f"id {am.id} is not in {m.manipulator.dictionary} (ids 0..{n_ids - 1})")
        nv, up = np.asarray(am.normal, dtype=np.float64), np.asarray(am.up, dtype=np.float64)
        for k, v in (("normal", nv), ("up", up)):
            if np.linalg.norm(v) < 1e-9:
                raise ManifestError(f"{where}.{k}", "zero vector")
        if np.linalg.norm(np.cross(nv / float(np.linalg.norm(nv)), up / float(np.linalg.norm(up)))) < 0.1:
            raise ManifestError(f"{where}.up", "parallel to the normal: the mark's orientation is undefined")
    pskm = [(f"marks_pskm_mm.{name}.center", am.center) for name, am in m.manipulator.marks_pskm_mm.items()]
    pskm += [(k, getattr(m.manipulator, k)) for k in ("gzu_center_pskm_mm", "gzu_top_pskm_mm")]
    for where, point in pskm:
        if max(abs(x) for x in point) > MAX_PSKM_MM:
            raise ManifestError(f"{MANIFEST}: manipulator.{where}", f"{list(point)} mm: a point on the arm's last "
                                                                   f"link beyond ±{MAX_PSKM_MM / 1000:g} m of PSKM")
    centres = np.asarray([mk.center for mk in m.manipulator.marks_pskm_mm.values()], float)
    if np.linalg.matrix_rank(centres[1:] - centres[0], tol=1.0) < 2:
        raise ManifestError(f"{MANIFEST}: manipulator.marks_pskm_mm",
                            "the mark centres are (nearly) collinear: three marks must span a plane")
    g = m.survey.dem
    if g is not None:
        cells = ((g.x_mm[1] - g.x_mm[0]) / g.cell_mm) * ((g.y_mm[1] - g.y_mm[0]) / g.cell_mm)
        if cells > MAX_DEM_CELLS:
            raise ManifestError(f"{MANIFEST}: survey.dem", f"{cells:.3g} cells of {g.cell_mm:g} mm: more than "
                                                           f"{MAX_DEM_CELLS}")
        if max(abs(v) for v in (*g.x_mm, *g.y_mm)) > 1e5:
            raise ManifestError(f"{MANIFEST}: survey.dem", "grid bounds beyond ±100 m")
        rows = max(1, round((g.y_mm[1] - g.y_mm[0]) / g.cell_mm))     # as DemGrid.from_extent tiles it
        cols = max(1, round((g.x_mm[1] - g.x_mm[0]) / g.cell_mm))
        if min(rows, cols) < MIN_DEM_SIDE:
            raise ManifestError(f"{MANIFEST}: survey.dem", f"{rows}x{cols} cells of {g.cell_mm:g} mm: a DEM needs "
                                                           f"at least {MIN_DEM_SIDE} cells along X and along Y")
