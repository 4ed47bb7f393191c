"""align_lazma alone on rendered sessions, fed orientation and registration (the tests' ``feed``:
the simulator's rig and marks with 0.05 px noise, register_arm run on them), scored against the
simulator's window centre: miss (mm), sigma_mm, miss/σ, each method's offset error, the σ's
parts (``sigma_parts``), CPU time.

    STEREO_CACHE=/work/render_cache python bench/lazma_fed.py SESSION... [--param key=value ...]

SESSION: a rendered session folder or a scene (``bench/scenes/gzu_sectors_small.yaml``, rendered
into the cache when needed). ``--root DIR`` runs another checkout's code (e.g. the commit
before, for a before/after table; the fed inputs are the same for the same session).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if "--root" in sys.argv:     # another checkout's pipeline, stages and tests (e.g. main, for "before")
    ROOT = Path(sys.argv[sys.argv.index("--root") + 1]).resolve()
sys.path.insert(0, str(ROOT))


def _value(v: str):
    for f in (int, float):
        try:
            return f(v)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(v, v)


def sigma_parts(lz: dict) -> str:
    """The placement σ's parts as radii (mm): the rig, the registration (with its fixed radial
    terms), the fit's own matching σ, and the systematic parts (each per axis × √2)."""
    c = lz.get("cov_parts_mm") or {}

    def rad(*keys: str) -> float:
        return math.sqrt(max(0.0, sum(float(np.trace(np.asarray(c[k]))) for k in keys if k in c)))

    sysm = lz.get("systematic_mm") or {}
    st = sysm.get("total", 0.0)
    fit = math.sqrt(max(0.0, rad("match") ** 2 - 2 * st ** 2))
    each = ", ".join(f"{math.sqrt(2) * float(sysm.get(k, 0.0)):.3f}" for k in ("floor", "halves", "marks_vs_points",
                                                                            "sift", "higher_face"))
    return (f"{rad('rig'):.3f} / {rad('registration', 'fixed_radial_terms'):.3f} / {fit:.3f} / "
            f"{math.sqrt(2) * st:.3f} ({each})")


def hidden_marks_copy(src: Path, dst: Path) -> Path:
    """A copy of session ``src`` at ``dst`` with the arm marks painted over in its LAZMA images."""
    import shutil

    import cv2

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bad_input_mislabeled import hide_arm_marks

    shutil.copytree(src, dst)
    for f in sorted((dst / "lazma").glob("*.png")):
        cv2.imwrite(str(f), hide_arm_marks(cv2.imread(str(f), cv2.IMREAD_UNCHANGED)))
    return dst


def session_folder(s: str) -> Path:
    """A session folder, or a scene file or name rendered (cached) when needed."""
    p = Path(s)
    if p.suffix in (".yaml", ".yml") or not p.exists():
        from simulator import ensure_session
        p = Path(ensure_session(str(p)))
    return p


def main(argv: list[str] | None = None) -> int:
    from pipeline.common.io import read_json
    from tests.stages.test_align_lazma import INPUTS, miss_mm
    from tests.stages.test_register_arm import feed, run_stage

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sessions", nargs="+")
    ap.add_argument("--param", action="append", default=[], help="align_lazma parameter key=value")
    ap.add_argument("--root", default=str(ROOT), help="checkout whose code runs (default: this one)")
    ap.add_argument("--hide-marks", action="store_true", help="paint the ArUco arm marks over in both LAZMA "
                    "images (bench/bad_input_mislabeled.hide_arm_marks), on a copy of the session")
    a = ap.parse_args(argv)
    params = {k: _value(v) for k, v in (p.split("=", 1) for p in a.param)}
    print("| session | miss, mm | sigma_mm | miss/σ | method | points (surfaces) | offset error by method, mm "
          "| σ parts (radius, mm): rig / registration / fit / systematic "
          "(floor, halves, marks_vs_points, sift, higher_face) "
          "| CPU, s |")
    print("|---|---|---|---|---|---|---|---|---|")
    ratios = []
    for s in a.sessions:
        p = session_folder(s)
        t = json.loads((p / "truth" / "truth.json").read_text())
        src = p
        with tempfile.TemporaryDirectory() as tmp:
            if a.hide_marks:
                p = hidden_marks_copy(p, Path(tmp) / p.name)
            out = feed(p, Path(tmp) / "out")
            c0 = time.process_time()
            try:
                run_stage("align_lazma", p, out, INPUTS, ["lazma"], **params)
            except Exception as exc:  # a refusal is a result of the bench
                print(f"| {p.name} | refused: {type(exc).__name__}: {str(exc)[:120]} | | | | | | | |")
                continue
            cpu = time.process_time() - c0
            lz = read_json(out / "lazma.json")
        miss = miss_mm(lz, src)
        r = miss / lz["sigma_mm"]
        ratios.append(r)
        errs = ", ".join(f"{k} {np.linalg.norm(np.subtract(v['offset_oskm_mm'], t['lazma']['offset_oskm_mm'])):.3f}"
                         for k, v in lz["methods"].items() if isinstance(v, dict) and "offset_oskm_mm" in v)
        surf = ", ".join(f"{k} {n}" for k, n in (lz.get("surfaces") or {}).items())
        print(f"| {src.name} | {miss:.3f} | {lz['sigma_mm']:.3f} | {r:.2f} | {lz['method']} | {lz['n_inliers']}"
              f"{' (' + surf + ')' if surf else ''} | {errs} | {sigma_parts(lz)} | {cpu:.1f} |")
    if ratios:
        print(f"\nmiss/σ: RMS {math.sqrt(float(np.mean(np.square(ratios)))):.2f}, max {max(ratios):.2f} "
              f"over {len(ratios)} sessions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
