"""The survey consistency checks of build_dem (issue 20) on rendered scenes: their values on the good
pair (a full build_dem, so the picks checks too) and on wrong pairs made from it (the pair check only),
against their thresholds. True orientation and registration (from truth/), as tests/stages/test_build_dem.py.

    python bench/survey_checks.py [SCENE ...]     (default: the small scenes of bench/scenes/ and bench_small)

Prints one markdown row per scene for BENCHMARKS.md ("Survey consistency checks").
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import stages.build_dem as build_dem  # noqa: E402
from pipeline.common.images import read_gray  # noqa: E402
from pipeline.photogrammetry.geometry import rotvec_to_matrix  # noqa: E402
from pipeline.photogrammetry.rig import load_rig  # noqa: E402
from pipeline.photogrammetry.survey_checks import check_survey_pair  # noqa: E402
from pipeline.session.manifest import load_session  # noqa: E402
from simulator import ensure_session  # noqa: E402
from tests.stages.test_build_dem import make_ctx, write_true_geometry  # noqa: E402

SMALL = ["bench_small", "bench_small@2", "lowtex10_512", "lowtex10_small", "lowtex_small", "lowtex10_flat16", "dict5x5",
         "gzu_checker_small", "gzu_stem_small", "gzu_stripes_small", "bench_small_ss4"]
GOOD = ("survey_matches", "survey_rows", "survey_reversed", "survey_yaw", "picks_rays", "picks_agree", "picks_worst")


def _scene(name: str) -> Path:
    """A rendered scene: a name of bench/scenes/ or sample_sessions/, ``NAME@SEED`` at another seed."""
    name, _, seed = name.partition("@")
    p = ROOT / "bench" / "scenes" / f"{name}.yaml"
    return Path(ensure_session(str(p) if p.exists() else name, int(seed) if seed else None))


def _turned(img: np.ndarray, K: np.ndarray, axis, deg: float) -> np.ndarray:
    H = K @ rotvec_to_matrix(np.radians(deg) * np.asarray(axis, float)) @ np.linalg.inv(K)
    return cv2.warpPerspective(img, H, img.shape[::-1], flags=cv2.INTER_LINEAR)


def _fmt(v) -> str:
    return "–" if v is None else f"{v:.3g}"


def main(names: list[str]) -> None:
    other = _scene("bench_small@2")
    print("| scene | px | good: matches / rows px / reversed / yaw ° / picks rays / picks agree / picks worst σ | "
          "copy | swapped | noise | right pitched 0.5° | right rolled 1° | right yawed 0.3° | right of bench_small s2 "
          "| pair check s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        root = _scene(name)
        with tempfile.TemporaryDirectory() as tmp:
            geom = write_true_geometry(root, Path(tmp) / "geometry")
            try:
                build_dem.run(make_ctx(load_session(root), geom, Path(tmp) / "out"))
                cs = {c["name"].split(".")[1]: c for c in
                      json.loads((Path(tmp) / "out/dem/dem.json").read_text())["checks"]}
                good = " / ".join(f"{_fmt(cs[k]['measured'])}" + ("" if cs[k]["result"] == "pass" else
                                                                  f" **{cs[k]['result']}**") for k in GOOD)
            except Exception as exc:          # a false refusal: the row says so
                good = f"**refused**: {exc}"
            rig = load_rig(geom[0])
        L, R = read_gray(root / "survey/left.png", "l"), read_gray(root / "survey/right.png", "r")
        rng = np.random.default_rng(1)
        oR = read_gray(other / "survey/right.png", "o")
        oR = oR if oR.shape == L.shape else cv2.resize(oR, L.shape[::-1], interpolation=cv2.INTER_AREA)
        bad = {"copy": (L, L.copy()), "swapped": (R, L),
               "noise": (rng.random(L.shape).astype(np.float32), rng.random(L.shape).astype(np.float32)),
               "pitch": (L, _turned(R, rig.right.K, [1, 0, 0], 0.5)),
               "roll": (L, _turned(R, rig.right.K, [0, 0, 1], 1.0)),
               "yaw": (L, _turned(R, rig.right.K, [0, 1, 0], 0.3)),
               "other": (L, oR) if root != other else None}
        cells, secs = [], []
        for _, pair in bad.items():
            if pair is None:
                cells.append("(itself)")
                continue
            t = time.perf_counter()
            cs2 = check_survey_pair(pair[0], pair[1], rig, 250.0)
            secs.append(time.perf_counter() - t)
            verdict = "refused" if any(c.result == "fail" for c in cs2) else "**PASSED**"
            cells.append(f"{' / '.join(_fmt(c.measured) for c in cs2)} {verdict}")
        print(f"| {name} | {L.shape[1]} | {good} | {' | '.join(cells)} | {np.median(secs):.1f} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:] or SMALL)
