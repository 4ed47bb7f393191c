"""The DEM by image texture: ``build_dem`` on rendered sessions with the true orientation and
registration (as ``bench/dem_sigma.py``), its cells scored against the truth
(:func:`pipeline.qa.evaluate.score_dem`'s cells and figures) in classes of the texture that the
left camera sees where each cell lies.

A cell's texture is ``t = s / σ_n`` at the pixel where its true surface point projects into the
raw left image (the true camera): ``s`` the standard deviation of the noise-free image signal over
the refinement's Gaussian window (``MatchParams.refine_sigma_px``), estimated as
``√max(v − σ_n² (1 − Σw²), 0)`` from the image's Gaussian-weighted local variance ``v`` (the noise
adds ``σ_n² (1 − Σw²)`` to the weighted variance of a window whose weights ``w`` sum to 1), and
``σ_n`` the image noise the simulator put there: shot noise, read noise and quantisation of the
scene's ``effects`` (``σ_n² = I / full_well + (read / full_well)² + q² / 12`` in [0, 1] units, ``q``
one DN). The raw image is used, not the rectified one, because its noise is white with that known
variance; rectification only resamples it (near 1:1).

Per class: scored cells, completeness, the mean and RMS of the error (mm), the RMS of err/σ and
the fraction beyond 3σ. Also the figures of the whole DEM (completeness, RMSE, max |err|, err/σ
RMS, frac > 3σ) and, when ``dem.json`` gives the pipeline's own noise model (``noise_a_left``,
``noise_b_left``), its σ over the true one at the left image's median intensity.

Usage: ``python bench/dem_texture.py SESSION_FOLDER... [--scene SCENE.yaml]... [--param NAME=JSON]
[--npz FILE]`` (rendered session folders, e.g. under ``$STEREO_CACHE``; the scene of each is
found from the folder name, ``<scene>-<hash>``, in ``sample_sessions/`` or ``bench/scenes/``
unless ``--scene`` gives it; nothing is rendered here).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import stages.build_dem as build_dem  # noqa: E402
from bench.dem_completeness import _scored_mask, _truth_at_cells  # noqa: E402
from pipeline.artifacts import read_dem_raster  # noqa: E402
from pipeline.common.images import read_gray  # noqa: E402
from pipeline.common.io import read_json  # noqa: E402
from pipeline.photogrammetry.dem.grid import DemGrid  # noqa: E402
from pipeline.photogrammetry.dem.products import project_cells  # noqa: E402
from pipeline.photogrammetry.rig import load_registration, load_rig  # noqa: E402
from pipeline.qa import evaluate  # noqa: E402
from pipeline.session.manifest import load_session  # noqa: E402
from simulator.config import load_scene  # noqa: E402
from tests.stages.test_build_dem import make_ctx, write_true_geometry  # noqa: E402

EDGES = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, np.inf)
"""Class bounds of the texture ratio ``t`` (signal std / noise std over the window)."""
KEYS = ("completeness", "rmse_mm", "abs_err_mm.max", "normalized_rms", "normalized_median_abs",
        "frac_over_3sigma", "bias_mm", "cells_scored")


def scene_of(session: Path) -> Path:
    """The scene file of a cached render ``<scene>-<hash>``."""
    stem = session.name.rsplit("-", 1)[0]
    for p in (ROOT / "sample_sessions" / stem / "scene.yaml", ROOT / "bench" / "scenes" / f"{stem}.yaml"):
        if p.is_file():
            return p
    raise SystemExit(f"error: {session}: no scene file for {stem!r} (give --scene)")


def true_noise_sigma(img: np.ndarray, scene: Path) -> np.ndarray:
    """(H, W) the simulator's noise σ at each pixel of an image ([0, 1] units)."""
    sc = load_scene(scene)
    fx = sc.effects
    q = 1.0 / (255 if sc.image.bit_depth == 8 else 65535)
    var = np.clip(img, 0, 1) / fx.full_well_e + (fx.read_noise_e / fx.full_well_e) ** 2 + q * q / 12
    return np.sqrt(var).astype(np.float32)


def texture_ratio(img: np.ndarray, sigma_n: np.ndarray, window_px: float) -> np.ndarray:
    """(H, W) signal std over a Gaussian window (σ ``window_px``) divided by the noise σ."""
    I = np.asarray(img, np.float32)
    mu = cv2.GaussianBlur(I, (0, 0), window_px)
    v = np.maximum(cv2.GaussianBlur(I * I, (0, 0), window_px) - mu * mu, 0)
    sw2 = 1.0 / (4 * np.pi * window_px ** 2)
    noise_var = cv2.GaussianBlur(sigma_n * sigma_n, (0, 0), window_px) * (1 - sw2)
    return np.sqrt(np.maximum(v - noise_var, 0) / noise_var)


def _classes(t: np.ndarray, mask: np.ndarray, z: np.ndarray, zt: np.ndarray, sigma: np.ndarray) -> list[dict]:
    out = []
    for lo, hi in zip(EDGES[:-1], EDGES[1:]):
        sel = mask & (t >= lo) & (t < hi)
        have = sel & np.isfinite(z)
        e = (z - zt)[have]
        r = e / sigma[have]
        out.append({"t": f"{lo:g}-{hi:g}", "scored": int(sel.sum()), "with_height": int(have.sum()),
                    "completeness": round(float(have.sum() / max(sel.sum(), 1)), 4),
                    "mean_err_mm": round(float(e.mean()), 3) if e.size else None,
                    "rms_err_mm": round(float(np.sqrt(np.mean(e * e))), 3) if e.size else None,
                    "max_abs_err_mm": round(float(np.abs(e).max()), 2) if e.size else None,
                    "rms_err_over_sigma": round(float(np.sqrt(np.mean(r * r))), 3) if r.size else None,
                    "frac_over_3sigma": round(float(np.mean(np.abs(r) > 3)), 4) if r.size else None})
    return out


def score(session: Path, scene: Path, params: dict[str, Any], npz: Path | None = None) -> dict:
    """build_dem on ``session`` with its true geometry; the DEM's figures by texture class."""
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        geom = write_true_geometry(session, work / "geometry")
        p = build_dem.Params(**params)
        build_dem.run(make_ctx(load_session(session), geom, work / "out", p))
        truth = read_json(session / "truth" / "truth.json")
        sc = evaluate.score_dem(work / "out", session / "truth", truth)
        out = work / "out"
        dmeta = read_json(out / "dem" / "dem.json")
        z = read_dem_raster(out / "dem" / "dem.tif", dmeta)
        sigma = read_dem_raster(out / "dem" / "dem_sigma.tif", dmeta)
        mask = _scored_mask(out, session / "truth", truth)
        zt = _truth_at_cells(out, session / "truth")
        grid = DemGrid.from_json(read_json(out / "dem" / "dem.json"))
        stats = read_json(out / "dem" / "dem.json")["stats"]
        rig, reg = load_rig(geom[0]), load_registration(geom[1])
    left = read_gray(session / "survey" / "left.png")
    sn = true_noise_sigma(left, scene)
    t_img = texture_ratio(left, sn, p.refine_sigma_px)
    uv = project_cells(grid, zt, rig.left, rig.osk_to_left @ reg.osk_to_oskm.inverse()).astype(np.float32)
    t = cv2.remap(t_img, np.nan_to_num(uv[..., 0], nan=-1), np.nan_to_num(uv[..., 1], nan=-1),
                  cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    t = np.where(np.isfinite(uv[..., 0]), t, np.nan)
    if npz is not None:
        np.savez_compressed(npz, z=z, z_true=zt, sigma=sigma, mask=mask, texture=t)
    res = {"session": session.name, "params": params, **{k: sc.get(k) for k in KEYS},
           "by_texture": _classes(t, mask, z, zt, sigma),
           "stats": {k: v for k, v in stats.items() if k.startswith(("noise", "texture", "sigma_d", "cells_sigma"))}}
    if "noise_b_left" in stats:
        mid = np.float32(np.median(left))
        est = np.sqrt(stats["noise_a_left"] + stats["noise_b_left"] * float(mid))
        res["noise_estimate_over_true"] = round(float(est / true_noise_sigma(np.array([mid]), scene)[0]), 3)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="+", type=Path)
    ap.add_argument("--scene", action="append", type=Path, default=[],
                    help="the scene file of each session, in order (default: from the folder name)")
    ap.add_argument("--npz", type=Path, help="save the cell maps (z, z_true, σ, mask, texture) here (one session)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=JSON", help="a build_dem parameter")
    a = ap.parse_args()
    params = {k: json.loads(v) for k, v in (p.split("=", 1) for p in a.param)}
    for k, s in enumerate(a.sessions):
        scene = a.scene[k] if k < len(a.scene) else scene_of(s)
        print(json.dumps(score(s, scene, params, a.npz)), flush=True)


if __name__ == "__main__":
    main()
