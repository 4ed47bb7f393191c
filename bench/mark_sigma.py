"""How honest the arm-mark centres' σ is: detected centres of the registration images against
the simulator's truth (``truth/marks/<image path>.csv``), each error divided by its σ.

Detection as the stage ``detect_marks`` does it, with the library functions: (1) every
calibration image with the nominal cameras (the quick first pass), (2) the cameras' prefit
(:func:`stages.detect_marks.prefit_camera`), (3) every registration image with the prefit
cameras. Step 3 is repeated for each detector variant asked for (``--variant``: detector
settings that change only the σ, such as the systematic terms of
:func:`pipeline.photogrammetry.marks.arm.center_covariance`; the script checks that the centres
do not move).

Per session and pooled, for each variant: the number of marks, the error RMS (px per
coordinate), and of the normalized error ``z = err/σ`` per coordinate (x and y of each mark):
its RMS (1 for an honest σ with Gaussian errors), 95th percentile and max of ``|z|`` (1.96 and,
for 1000 coordinates, ≈ 3.3) and the fraction with ``|z| > 3`` (0.27 %).

Sessions (positional): a scene name (``bench_small``), a scene file
(``bench/scenes/dim16.yaml``; ``bench/scenes/bench_small_ss4.yaml`` is bench_small rendered with
4×4 sub-pixels at edges instead of 2×2, another world for the pixel-lattice term), a session of
the history series (``hist_a`` … ``hist_e`` of :data:`bench.history_series.TEST_SERIES`,
``hist_x15`` = :data:`bench.history_series.HIST_X15`) or a rendered session folder;
``blur0.9:NAME`` is a copy of NAME with every image blurred by a Gaussian of σ 0.9 px
(:func:`bench.robustness.blur_images`). Renders come from the render cache (``$STEREO_CACHE``),
rendered on first use.

Also the sides' offsets from the true borders (the marker's corners projected from
``truth/truth.json``), binned by their sweep across the pixel lattice
(:func:`pipeline.photogrammetry.marks.arm.lattice_sweep_px`).

Usage: ``python bench/mark_sigma.py SESSION ... [--variant LABEL:FIELD=VALUE,... ...] [--csv FILE]
[--json FILE]``; without ``--variant`` the detector's defaults (label ``default``); main's σ before
the systematic terms: ``--variant main:mark_lattice_px=0,mark_neighbour_k=0``. ``--csv``: one row
per mark, with the mark's size, obliquity, place in the image and σ under each variant.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.common.images import read_gray  # noqa: E402
from pipeline.common.io import read_table_csv  # noqa: E402
from pipeline.photogrammetry.geometry import Camera  # noqa: E402
from pipeline.photogrammetry.marks import DetectorParams, arm_mark_models, board_model, detect_image  # noqa: E402
from pipeline.photogrammetry.marks.arm import lattice_sweep_px  # noqa: E402
from pipeline.session.manifest import Session, load_session  # noqa: E402
from stages.detect_marks import Params as DetectParams  # noqa: E402
from stages.detect_marks import prefit_camera  # noqa: E402

WORK = ROOT / ".cache" / "bench_runs"


# --------------------------------------------------------------------------- sessions


def resolve(spec: str) -> tuple[str, Path]:
    """(label, rendered session folder) of a session argument (see the module docstring)."""
    if spec.startswith("blur") and ":" in spec:
        head, rest = spec.split(":", 1)
        sigma = float(head[len("blur"):])
        label, src = resolve(rest)
        label = f"{label}+blur{sigma:g}"
        dst = WORK / f"mark_sigma-{label}"
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(src, dst, ignore=shutil.ignore_patterns("out"))
        from bench.robustness import blur_images
        blur_images(dst, sigma)
        return label, dst
    from bench import history_series as hs
    series = {s.name: s for s in (*hs.TEST_SERIES, hs.HIST_X15)}
    if spec in series:
        return spec, hs.render(series[spec])
    p = Path(spec)
    if p.is_dir() and (p / "session.yaml").is_file():
        return p.name, p
    from simulator import ensure_session
    return (p.stem if p.suffix in (".yaml", ".yml") else spec), Path(ensure_session(spec))


def registration_cameras(s: Session, dp: DetectorParams) -> dict[str, Camera]:
    """The cameras detect_marks uses on the registration images: the nominal ones refitted from
    the quick detection of the calibration images (steps 1–2 of the stage)."""
    m = s.manifest
    boards = {b.name: b for b in m.test_object.boards}
    models = {b.name: board_model(b) for b in m.test_object.boards}
    arms = arm_mark_models(m.manipulator)
    sp = DetectParams()
    nominal = {side: s.camera(side) for side in ("left", "right")}
    if not sp.prefit_cameras:
        return nominal
    dets: dict[str, list] = {"left": [], "right": []}
    for sides in s.calibration_images().values():
        for side, rel in sides.items():
            img = read_gray(s.path(rel), rel)
            dets[side].append((rel, detect_image(img, rel, nominal[side], list(models.values()), arms, dp, quick=True)))
    return {side: prefit_camera(nominal[side], dets[side], models, boards, sp.prefit_k3)[0] for side in nominal}


# --------------------------------------------------------------------------- marks


@dataclass(frozen=True)
class MarkRow:
    """One detected arm mark against its true centre.

    Attributes
    ----------
    session, image, mark : str
    err : (2,) detected − true centre, px
    sigma : dict[str, float]
        σ (px, per coordinate) reported under each variant (by label).
    method : str
        ``border lines`` or ``aruco``.
    cell_px : float
        Mean side of the marker's quadrilateral over its number of cells, px.
    aspect : float
        Shortest over longest side of the quadrilateral (1: seen square on).
    border_px : float
        Distance of the nearest corner to the image border, px.
    lattice_px : float
        Least, over the four sides, of the side's sweep across the nearest row, column or
        diagonal of the pixel lattice over its fitted stretch (px,
        :func:`pipeline.photogrammetry.marks.arm.lattice_sweep_px`; below
        ``mark_lattice_sweep_px``: a side whose edge points all meet the lattice at about the
        same phase).
    visible : float
        ``x_visible_frac`` of the truth (1: nothing hides the mark).
    side_err_px : (4,) float
        Distance of the middle of each detected side from the true border's line (px; the
        true corners projected from ``truth/truth.json``), NaN where the pose is not in the truth.
    side_sweep_px : (4,) float
        Each side's lattice sweep over its fitted stretch (px).
    """

    session: str
    image: str
    mark: str
    err: np.ndarray
    sigma: dict[str, float]
    method: str
    cell_px: float
    aspect: float
    border_px: float
    lattice_px: float
    visible: float
    side_err_px: np.ndarray
    side_sweep_px: np.ndarray


def lattice_extent_px(corners: np.ndarray, stretch: float = 0.7) -> float:
    """Least lattice sweep (px) of a quadrilateral's sides (4, 2) over the middle ``stretch``
    of each (the part the detector fits)."""
    d = np.roll(corners, -1, 0) - corners
    return min(lattice_sweep_px(stretch * v) for v in d)


def parse_variant(text: str) -> tuple[str, dict[str, float]]:
    """``LABEL:FIELD=VALUE,FIELD=VALUE`` → (label, detector fields); ``LABEL`` alone: the defaults."""
    label, _, rest = text.partition(":")
    fields = {}
    for item in filter(None, rest.split(",")):
        k, _, v = item.partition("=")
        if k not in DetectorParams.__dataclass_fields__:
            raise SystemExit(f"error: --variant {text}: {k!r} is no DetectorParams field")
        fields[k] = float(v)
    return label, fields


def true_corners_px(s: Session, truth: dict, pose: str, side: str, name: str) -> np.ndarray | None:
    """(4, 2) true image corners of an arm mark's marker (px, OpenCV), in no particular order,
    from the manifest's mark geometry and the truth's arm pose, camera pose and camera."""
    reg = truth.get("registration", {}).get(pose)
    if reg is None:
        return None
    mk = s.manifest.manipulator.marks_pskm_mm[name]
    n = np.asarray(mk.normal, float) / np.linalg.norm(mk.normal)
    up = np.asarray(mk.up, float) / np.linalg.norm(mk.up)
    right = np.cross(up, n)
    h = float(mk.size_mm) / 2
    signs = ((-1, -1), (1, -1), (1, 1), (-1, 1))
    P = np.array([np.asarray(mk.center, float) + h * (a * right + b * up) for a, b in signs])
    T = reg["pskm_to_oskm"]
    X = P @ np.asarray(T["R"]).T + np.asarray(T["t"])
    c2o = truth[f"{side}_to_oskm"]
    Xc = (X - np.asarray(c2o["t"])) @ np.asarray(c2o["R"])
    return Camera.from_json(truth["cameras"][side]).project_cam(Xc)


def side_errors_px(corners: np.ndarray, true: np.ndarray | None) -> np.ndarray:
    """(4,) distance (px) of the middle of each detected side (corners (4, 2)) from the line
    through the two true corners nearest its ends."""
    out = np.full(4, np.nan)
    if true is None:
        return out
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        ta, tb = (true[int(np.argmin(np.linalg.norm(true - c, axis=1)))] for c in (a, b))
        d = tb - ta
        if np.linalg.norm(d) > 0:
            out[k] = abs(float((0.5 * (a + b) - ta) @ np.array([-d[1], d[0]]) / np.linalg.norm(d)))
    return out


def session_marks(label: str, root: Path, variants: dict[str, dict[str, float]]) -> list[MarkRow]:
    """Every registration-image arm mark of one session that the truth lists, detected once per
    detector variant (the centres must not change between them)."""
    s = load_session(root)
    base = DetectParams().detector()
    params = {k: replace(base, **v) for k, v in variants.items()}
    names = list(variants)
    cams = registration_cameras(s, base)
    arms = arm_mark_models(s.manifest.manipulator)
    n_cells = {a.name: cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, a.dictionary)).markerSize + 2
               for a in arms}
    truth_json = json.loads((root / "truth" / "truth.json").read_text())
    rows: list[MarkRow] = []
    for pose, sides in s.registration_images().items():
        for side, rel in sides.items():
            img = read_gray(s.path(rel), rel)
            truth = {r["mark"]: r for r in read_table_csv(root / "truth" / "marks" / f"{rel}.csv")}
            dets = {v: detect_image(img, rel, cams[side], [], arms, params[v]).marks for v in names}
            first = dets[names[0]]
            for name, d in sorted(first.items()):
                if name not in truth:
                    continue
                for v in names[1:]:
                    if name not in dets[v] or not np.allclose(dets[v][name].xy, d.xy, atol=1e-9):
                        raise RuntimeError(f"{rel} {name}: the centre moved between variants {names[0]} and {v}")
                t = truth[name]
                sides_px = np.roll(d.corners, -1, 0) - d.corners
                lengths = np.linalg.norm(sides_px, axis=1)
                h, w = img.shape
                border = float(np.min(np.r_[d.corners[:, 0], d.corners[:, 1], w - 1 - d.corners[:, 0],
                                            h - 1 - d.corners[:, 1]]))
                rows.append(MarkRow(label, rel, name, d.xy - np.array([float(t["x"]), float(t["y"])]),
                                    {v: float(dets[v][name].sigma) for v in names}, d.method,
                                    float(np.mean(lengths)) / n_cells[name], float(lengths.min() / lengths.max()),
                                    border, lattice_extent_px(d.corners), float(t["x_visible_frac"]),
                                    side_errors_px(d.corners, true_corners_px(s, truth_json, pose, side, name)),
                                    np.array([lattice_sweep_px(0.7 * v) for v in sides_px])))
    return rows


# --------------------------------------------------------------------------- figures


def honesty(err: np.ndarray, sigma: np.ndarray) -> dict[str, float]:
    """Figures of the normalized errors of N marks.

    Parameters
    ----------
    err : (N, 2) detected − true centre, px
    sigma : (N,) σ per coordinate, px

    Returns
    -------
    dict: ``n`` (marks), ``err_rms_px`` (per coordinate), ``z_rms``, ``z_p95``, ``z_max``
    (of ``|err|/σ`` per coordinate) and ``frac_over_3``.
    """
    if len(err) == 0:
        return {"n": 0}
    z = np.abs(err / sigma[:, None]).ravel()
    return {"n": len(err), "err_rms_px": float(np.sqrt(np.mean(err ** 2))), "z_rms": float(np.sqrt(np.mean(z ** 2))),
            "z_p95": float(np.percentile(z, 95)), "z_max": float(z.max()), "frac_over_3": float(np.mean(z > 3))}


def table(rows: list[MarkRow], names: list[str]) -> dict[str, dict[str, dict[str, float]]]:
    """{variant: {session, 'pooled', 'pooled, a side along the lattice', 'pooled, no such side':
    honesty figures}} (along the lattice: a side sweeping less than the detector's
    ``mark_lattice_sweep_px``)."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    labels = list(dict.fromkeys(r.session for r in rows))
    sweep = DetectorParams().mark_lattice_sweep_px
    groups = {**{lab: (lambda r, lab=lab: r.session == lab) for lab in labels}, "pooled": lambda r: True,
              "pooled, a side along the lattice": lambda r: r.lattice_px < sweep,
              "pooled, no such side": lambda r: r.lattice_px >= sweep}
    for v in names:
        per: dict[str, dict[str, float]] = {}
        for lab, keep in groups.items():
            rs = [r for r in rows if keep(r)]
            per[lab] = honesty(np.array([r.err for r in rs]).reshape(-1, 2), np.array([r.sigma[v] for r in rs]))
        out[v] = per
    return out


SWEEP_BINS_PX = (0.0, 0.1, 0.25, 0.5, 1.0, np.inf)


def side_table(rows: list[MarkRow]) -> list[dict[str, float]]:
    """Side offsets against the true borders, binned by lattice sweep (px): per bin the number of
    sides and their offset RMS (px). Marks partly hidden (``visible`` < 1) or taken from ArUco's
    corners (no border lines) are left out."""
    use = [r for r in rows if r.visible >= 1.0 and r.method == "border lines"]
    e = np.concatenate([r.side_err_px for r in use] or [np.empty(0)])
    w = np.concatenate([r.side_sweep_px for r in use] or [np.empty(0)])
    ok = np.isfinite(e)
    out = []
    for lo, hi in zip(SWEEP_BINS_PX[:-1], SWEEP_BINS_PX[1:]):
        k = ok & (w >= lo) & (w < hi)
        out.append({"sweep_from_px": lo, "sweep_to_px": hi, "n": int(k.sum()),
                    "offset_rms_px": float(np.sqrt(np.mean(e[k] ** 2))) if k.any() else float("nan")})
    return out


def write_rows(path: Path, rows: list[MarkRow], names: list[str]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["session", "image", "mark", "method", "ex_px", "ey_px", "cell_px", "aspect", "border_px",
                    "lattice_px", "visible", *[f"sigma_{v}" for v in names]])
        for r in rows:
            w.writerow([r.session, r.image, r.mark, r.method, f"{r.err[0]:.5f}", f"{r.err[1]:.5f}", f"{r.cell_px:.3f}",
                        f"{r.aspect:.4f}", f"{r.border_px:.1f}", f"{r.lattice_px:.2f}", f"{r.visible:.3f}",
                        *[f"{r.sigma[v]:.5f}" for v in names]])


def print_table(res: dict[str, dict[str, dict[str, float]]]) -> None:
    for v, per in res.items():
        print(f"variant {v}")
        print(f"  {'session':<34} {'n':>4} {'err_rms_px':>10} {'z_rms':>6} {'z_p95':>6} {'z_max':>6} {'>3σ':>6}")
        for lab, h in per.items():
            if not h["n"]:
                print(f"  {lab:<34} {0:>4}")
                continue
            print(f"  {lab:<34} {h['n']:>4} {h['err_rms_px']:>10.4f} {h['z_rms']:>6.2f} {h['z_p95']:>6.2f} "
                  f"{h['z_max']:>6.2f} {100 * h['frac_over_3']:>5.1f}%")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="+", help="scene names, scene files, hist_* names, session folders; blurS:NAME")
    ap.add_argument("--variant", action="append", default=None,
                    help="LABEL:FIELD=VALUE,... detector settings to compare (repeatable; default: the defaults)")
    ap.add_argument("--csv", type=Path, default=None, help="write one row per mark here")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args(argv)
    variants = dict(parse_variant(v) for v in (args.variant or ["default"]))
    names = list(variants)
    rows: list[MarkRow] = []
    for spec in args.sessions:
        label, root = resolve(spec)
        rows += session_marks(label, root, variants)
        print(f"{label}: {root}", file=sys.stderr, flush=True)
    res = table(rows, names)
    print_table(res)
    if args.csv:
        write_rows(args.csv, rows, names)
    sides = side_table(rows)
    print("sides against the true borders (border-line marks seen whole), by lattice sweep over the fitted stretch:")
    for b in sides:
        print(f"  sweep [{b['sweep_from_px']:g}, {b['sweep_to_px']:g}) px: {b['n']:4d} sides, "
              f"offset RMS {b['offset_rms_px']:.3f} px")
    tilted = {}
    for lab in dict.fromkeys(r.session for r in rows):
        b = side_table([r for r in rows if r.session == lab])[-1]
        tilted[lab] = b
        print(f"  {lab}: {b['n']} sides sweeping ≥ 1 px, offset RMS {b['offset_rms_px']:.3f} px")
    if args.json:
        args.json.write_text(json.dumps({"marks": res, "sides": sides, "sides_sweeping_1px_per_session": tilted},
                                        indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
