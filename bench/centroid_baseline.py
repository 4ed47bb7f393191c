"""The issue's baseline, side by side with ours in one run: cv2.stereoCalibrate on plain
grey-centroid dot centres.

For every dot our detector identified (``out/marks/`` of a session that has been run),
the grey centroid is taken in a circular window around our detected position: weights
``max(b − I, 0)`` (b the median grey of a ring just outside the dot), re-centred on the
centroid until it stops moving. No perspective-bias correction, no conic fit, no lens
model: what a plain blob detector delivers. The identities are ours (so both sets hold
the same dots).

Three solutions from the same run, scored against ``truth/`` with ``pipeline.qa.evaluate``:

* ``ours``: our joint adjustment (``stages.orient.solve``) on our detections;
* ``opencv_ours``: ``stages.orient.opencv_crosscheck`` (calibrateCamera + stereoCalibrate) on our detections;
* ``opencv_centroid``: the same cross-check on the grey centroids.

And the dot centre errors of both detectors (``pipeline.qa.evaluate.score_marks``).

Usage: ``python bench/centroid_baseline.py SESSION`` (SESSION has ``out/`` and ``truth/``).
Prints one JSON object (flat keys, see :func:`main`).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.photogrammetry.adjustment import Observations  # noqa: E402
from pipeline.qa.evaluate import score_cameras, score_marks  # noqa: E402
from pipeline.common.images import read_gray  # noqa: E402
from pipeline.common.io import read_json, write_dots_csv  # noqa: E402
from pipeline.session.manifest import Session, load_session  # noqa: E402
from stages.orient import Params, opencv_crosscheck, read_observations, solve  # noqa: E402


def grey_centroids(img: np.ndarray, xy0: np.ndarray, radius_px: np.ndarray, window: float = 1.3,
                   ring: tuple[float, float] = (1.3, 1.6), iterations: int = 5) -> np.ndarray:
    """Intensity-weighted centroids of dark dots on a bright background.

    Parameters
    ----------
    img : (H, W) float image
    xy0 : (N, 2) start positions, px (OpenCV convention: pixel centres at integers)
    radius_px : (N,) dot radius in the image, px (the window scales with it)
    window : float
        Window radius in dot radii (circular, whole pixels inside it).
    ring : (2,) float
        Inner and outer radius (dot radii) of the ring whose median grey is the background b.
    iterations : int
        Re-centring passes (the window follows the centroid).

    Returns
    -------
    (N, 2) centroids, px (NaN where the window leaves the image).
    """
    h, w = img.shape
    out = np.full((len(xy0), 2), np.nan)
    for n, (c, r) in enumerate(zip(np.asarray(xy0, float), np.asarray(radius_px, float))):
        R = int(np.ceil(ring[1] * r)) + 1
        for _ in range(iterations):
            x0, y0 = int(round(c[0])), int(round(c[1]))
            if x0 - R < 0 or y0 - R < 0 or x0 + R >= w or y0 + R >= h:
                c = np.array([np.nan, np.nan])
                break
            yy, xx = np.mgrid[y0 - R:y0 + R + 1, x0 - R:x0 + R + 1]
            patch = img[y0 - R:y0 + R + 1, x0 - R:x0 + R + 1].astype(float)
            d = np.hypot(xx - c[0], yy - c[1])
            b = float(np.median(patch[(d >= ring[0] * r) & (d <= ring[1] * r)]))
            wgt = np.where(d <= window * r, np.clip(b - patch, 0.0, None), 0.0)
            s = wgt.sum()
            if s <= 0:
                c = np.array([np.nan, np.nan])
                break
            new = np.array([(wgt * xx).sum() / s, (wgt * yy).sum() / s])
            moved = float(np.hypot(*(new - c)))
            c = new
            if moved < 1e-4:
                break
        out[n] = c
    return out


def _radius_px(obs: Observations, sel: np.ndarray, radius_mm: float, pitch_mm: float) -> np.ndarray:
    """Per observation of one image: the dot radius in px, from the image distance to the
    nearest dot of the same board (≈ one pitch)."""
    xy = obs.xy[sel]
    boards = np.array([lab.split("(")[0] for lab in np.asarray(obs.label)[sel]])
    r = np.empty(len(xy))
    for n in range(len(xy)):
        same = np.flatnonzero(boards == boards[n])
        d = np.linalg.norm(xy[same] - xy[n], axis=1)
        d = d[d > 0]
        r[n] = (d.min() if d.size else 10.0 * radius_mm) * radius_mm / pitch_mm
    return r


def centroid_observations(s: Session, obs: Observations) -> Observations:
    """The same dots as ``obs`` with grey-centroid centres (σ 1 px: stereoCalibrate is unweighted)."""
    boards = {b.name: b for b in s.manifest.test_object.boards}
    b0 = next(iter(boards.values()))
    radius_mm, pitch_mm = b0.dots.diameter_mm / 2.0, b0.dots.pitch_mm
    xy = obs.xy.copy()
    for k, rel in enumerate(obs.images):
        sel = obs.image_index == k
        img = read_gray(s.path(rel), rel)
        xy[sel] = grey_centroids(img, obs.xy[sel], _radius_px(obs, sel, radius_mm, pitch_mm))
    keep = np.all(np.isfinite(xy), axis=1)
    return replace(obs, xy=xy, sigma=np.ones(len(obs))).subset(keep)


def _write_marks(folder: Path, obs: Observations, marks_src: Path, det: dict) -> None:
    """marks/ of the centroid detector: calibration images from ``obs``, the other images'
    CSVs copied (so evaluate.score_marks sees every file)."""
    for rel, info in det["images"].items():
        dst = folder / "marks" / info["marks_csv"]
        dst.parent.mkdir(parents=True, exist_ok=True)
        if rel not in obs.images:
            shutil.copy(marks_src / info["marks_csv"], dst)
    for k, rel in enumerate(obs.images):
        sel = np.flatnonzero(obs.image_index == k)
        rows = []
        for q in sel:
            board, ij = obs.label[q].split("(")
            i, j = (int(v) for v in ij.rstrip(")").split(","))
            rows.append((board, i, j, float(obs.xy[q, 0]), float(obs.xy[q, 1]), 1.0))
        write_dots_csv(folder / "marks" / det["images"][rel]["marks_csv"], rows)


def main(argv: list[str] | None = None) -> dict:
    """Run the comparison on one session; returns (and prints) one flat JSON object.

    Keys: ``session``, ``seconds``; ``<detector>.dot_err_px.{n,median,p99,rms,max}`` for
    ``ours`` and ``centroid``; ``<solution>.<figure>`` for ``ours``, ``opencv_ours``,
    ``opencv_centroid`` with figures ``left.focal_err_px``, ``right.focal_err_px``,
    ``left.pp_err_px``, ``right.pp_err_px``, ``baseline_err_mm``, ``rel_rotation_err_deg``,
    ``pose_err_mm`` (and the per-side pose figures); ``<solution>.rms_px``.
    """
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("session", type=Path)
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    root = a.session.resolve()
    s = load_session(root)
    out_dir = root / "out"
    truth_dir = root / "truth"
    truth = read_json(truth_dir / "truth.json", "truth/truth.json")
    p = Params()
    obs, det, positions = read_observations(s, out_dir / "detections.json", out_dir / "marks", p.min_dots_per_image)
    reference = s.manifest.calibration.reference_position
    nominal = {side: s.camera(side) for side in ("left", "right")}
    log = logging.getLogger("centroid_baseline")
    fit_k3 = "k3" in p.intrinsics
    res: dict = {"session": str(root)}

    adj, _, _ = solve(s, obs, positions, p)
    sol = adj.solution
    ours = {"cameras": {side: sol.camera(side).to_json() for side in ("left", "right")},
            "left_to_right": sol.left_to_right.to_json(), "osk_to_left": sol.osk_to_left.to_json(),
            "osk_to_right": sol.osk_to_right.to_json()}
    res.update({f"ours.{k}": v for k, v in score_cameras(ours, truth).items()})
    res["ours.rms_px"] = float(np.sqrt(np.mean(np.sum(adj.residuals_px[adj.inliers] ** 2, 1))))
    cv_ours, _ = opencv_crosscheck(obs, positions, reference, nominal, fit_k3, log)
    cobs = centroid_observations(s, obs)
    cv_cen, _ = opencv_crosscheck(cobs, positions, reference, nominal, fit_k3, log)
    for name, d in (("opencv_ours", cv_ours), ("opencv_centroid", cv_cen)):
        if d is None:
            res[f"{name}.failed"] = True
            continue
        res.update({f"{name}.{k}": v for k, v in score_cameras(d, truth).items()})
        res[f"{name}.rms_px"] = d["rms_px"]
    with tempfile.TemporaryDirectory() as tmp:
        _write_marks(Path(tmp), cobs, out_dir / "marks", det)
        cen = score_marks(Path(tmp), truth_dir)
    mine = score_marks(out_dir, truth_dir)
    for name, sc in (("ours", mine), ("centroid", cen)):
        res.update({f"{name}.{k}": v for k, v in sc.items() if k.startswith("dot_err_px.")})
    res["centroid.n_dots"] = len(cobs)
    res["seconds"] = time.perf_counter() - t0
    print(json.dumps(res, sort_keys=True))
    return res


if __name__ == "__main__":
    main()
