"""How honest the DEM's per-cell σ is: ``build_dem`` on rendered sessions with the true orientation
and registration (written from truth/ like the tests do, so the σ is judged apart from the
orientation's errors), scored by :func:`pipeline.qa.evaluate.score_dem`: DEM RMSE, completeness,
the RMS and median |·| of err/σ (1 and 0.67 for honest Gaussian σ) and the fraction of cells beyond
3σ (0.27 %). Prints one JSON line per session.

Usage: ``python bench/dem_sigma.py SESSION_FOLDER...`` (rendered session folders, e.g. under
``$STEREO_CACHE``; nothing is rendered here).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import stages.build_dem as build_dem  # noqa: E402
from pipeline.common.io import read_json  # noqa: E402
from pipeline.qa.evaluate import score_dem  # noqa: E402
from pipeline.session.manifest import load_session  # noqa: E402
from tests.stages.test_build_dem import make_ctx, write_true_geometry  # noqa: E402

KEYS = ("rmse_mm", "completeness", "normalized_rms", "normalized_median_abs", "frac_over_3sigma", "normalized_n")


def score(session: Path) -> dict:
    """build_dem on ``session`` with its true geometry, and the DEM score's σ figures."""
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        geom = write_true_geometry(session, work / "geometry")
        build_dem.run(make_ctx(load_session(session), geom, work / "out"))
        sc = score_dem(work / "out", session / "truth", read_json(session / "truth" / "truth.json"))
        stats = read_json(work / "out" / "dem" / "dem.json")["stats"]
    return {"session": session.name, **{k: sc.get(k) for k in KEYS},
            "sigma_d_px_median": stats.get("sigma_d_px_median"),
            "height_per_disparity_mm_median": stats.get("height_per_disparity_mm_median")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="+", type=Path)
    for s in ap.parse_args().sessions:
        print(json.dumps(score(s)), flush=True)


if __name__ == "__main__":
    main()
