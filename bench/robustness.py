"""Robustness: the whole pipeline on sessions unlike the ones it was developed on.

``python bench/robustness.py`` runs and scores (``evaluate``) small sessions that differ from
``bench_small`` the way another renderer or another bench could:

* ``bench_small``: the reference;
* ``blur``: bench_small with every image blurred by a further Gaussian of σ = 0.9 px (PSF σ
  ≈ 1.1 px in all, a slightly defocused lens);
* ``dim16``: 16-bit PNGs, PSF σ 1.1 px, vignetting 0.45, exposure 0.7, twice the read noise
  and half the full well (``bench/scenes/dim16.yaml``);
* ``wide_lowsun``: wide-angle lenses (k1 ≈ −0.18, k2 ≈ 0.08 against a distortion-free nominal),
  22 mm dots, 26 mm markers, the sun at 35° so the plates shadow the arm marks
  (``bench/scenes/wide_lowsun.yaml``);
* ``dict5x5``: another ArUco dictionary (DICT_5X5_100, 36 mm markers) on the boards and the arm
  (``bench/scenes/dict5x5.yaml``);
* GZUs unlike the default finely textured one (issue 12), each at 1024 px (``_small``) and at
  2048 px, with control offsets up to ~30 mm (``bench/scenes/gzu_*.yaml``): ``gzu_checker``
  (a coarse 2 × 4 checker on each side face, a plain top; 16-bit, PSF 1.0 px, more read
  noise), ``gzu_stripes`` (plain faces with three painted stripes: edges only; 16-bit, noisy),
  ``gzu_stem`` (the top face half hidden by a thick stem; PSF 1.2 px).

Per variant also the LAZMA miss of the SIFT method on the same images and the stage's time.

Prints one JSON object: per variant the exit code, the error line when it failed, and the
headline figures of ``evaluate``.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

VARIANTS = {
    "bench_small": ("bench_small", None),
    "blur": ("bench_small", 0.9),
    "dim16": (str(ROOT / "bench" / "scenes" / "dim16.yaml"), None),
    "wide_lowsun": (str(ROOT / "bench" / "scenes" / "wide_lowsun.yaml"), None),
    "dict5x5": (str(ROOT / "bench" / "scenes" / "dict5x5.yaml"), None),
    **{g: (str(ROOT / "bench" / "scenes" / f"{g}.yaml"), None)
       for g in ("gzu_checker_small", "gzu_stripes_small", "gzu_stem_small", "gzu_checker", "gzu_stripes", "gzu_stem")},
}


def blur_images(root: Path, sigma_px: float) -> None:
    """Blur every image of a session folder in place (Gaussian, σ px; bit depth kept)."""
    for f in sorted(root.rglob("*.png")):
        if "truth" in f.relative_to(root).parts:
            continue
        im = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        top = np.iinfo(im.dtype).max
        out = cv2.GaussianBlur(im.astype(np.float64), (0, 0), sigma_px)
        cv2.imwrite(str(f), np.clip(np.rint(out), 0, top).astype(im.dtype))


def prepare(name: str) -> Path:
    """A fresh copy of the variant's rendered session (rendered on first use) in .cache/bench_runs/robust-NAME."""
    from bench.sessions import prepare as copy_session
    scene, blur = VARIANTS[name]
    dst = copy_session(scene, None, f"robust-{name}")
    if blur:
        blur_images(dst, blur)
    return dst


def run_variant(name: str) -> dict:
    from pipeline.qa.evaluate import headline
    session = prepare(name)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "pipeline", "run", str(session)], cwd=ROOT, env=env,
                       capture_output=True, text=True)
    out: dict = {"exit": r.returncode}
    if r.returncode != 0:
        out["error"] = (r.stderr.strip().splitlines() or [""])[-1]
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    out["warnings"] = len(warnings)
    e = subprocess.run([sys.executable, "-m", "pipeline", "evaluate", str(session)], cwd=ROOT, env=env,
                       capture_output=True, text=True)
    if e.returncode == 0:
        ev = json.loads((session / "out" / "evaluation.json").read_text())
        out["figures"] = {k: v["value"] for k, v in headline(ev).items() if isinstance(v.get("value"), (int, float))}
        rj = session / "out" / "run.json"
        if rj.exists():
            sec = json.loads(rj.read_text()).get("stages", {}).get("align_lazma", {}).get("seconds")
            if isinstance(sec, (int, float)):
                out["figures"]["align_lazma_s"] = sec
    return out


def main() -> None:
    names = sys.argv[1:] or list(VARIANTS)
    print(json.dumps({n: run_variant(n) for n in names}, indent=1))


if __name__ == "__main__":
    main()
