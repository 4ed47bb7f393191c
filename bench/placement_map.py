"""The placement-accuracy map of a run (``dem/placement_3sigma.tif``) as a PNG, with the
requirement's contour and the session's targets, and how the map compares with
``targets.json`` at the DEM-sourced targets.

    python bench/placement_map.py SESSION [--png docs/placement_3sigma_bench.png]

SESSION must have been run (``out/dem/placement_3sigma.tif``, ``out/targets.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.artifacts import read_dem_raster  # noqa: E402
from pipeline.common.io import read_json  # noqa: E402
from pipeline.photogrammetry.dem import DemGrid  # noqa: E402
from pipeline.photogrammetry.placement_map import nearest_many  # noqa: E402
from pipeline.photogrammetry.targets import DemGridInfo  # noqa: E402
from pipeline.session.manifest import load_session  # noqa: E402


def compare(out: Path) -> list[dict]:
    """Per DEM-sourced target: targets.json's 3σ radius and the map's pixel there (nearest cell)."""
    meta = read_json(out / "dem" / "dem.json")
    g = DemGrid.from_json(meta)
    pm = read_dem_raster(out / "dem" / "placement_3sigma.tif", meta)
    info = DemGridInfo((g.x0, g.y0), g.cell_mm, g.shape)
    rows = []
    for k, t in read_json(out / "targets.json")["targets"].items():
        if t.get("source") != "dem":
            continue
        v = float(nearest_many(pm, info, np.array([t["x_oskm_picked"]]), np.array([t["y_oskm_picked"]]))[0])
        rows.append({"id": k, "targets_json_mm": t.get("placement_radius_3sigma_mm"), "map_mm": v,
                     "reachable": t.get("reachable")})
    return rows


def figure(session: Path, png: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = session / "out"
    meta = read_json(out / "dem" / "dem.json")
    g = DemGrid.from_json(meta)
    pm = read_dem_raster(out / "dem" / "placement_3sigma.tif", meta)
    req = load_session(session, check_images=False).manifest.requirements.target_error_mm
    x0, x1, y0, y1 = g.bounds
    fig, ax = plt.subplots(figsize=(6.4, 4.6), dpi=100)
    im = ax.imshow(np.ma.masked_invalid(pm), origin="lower", extent=(x0, x1, y0, y1), cmap="viridis",
                   vmin=float(np.nanmin(pm)), vmax=max(float(np.nanpercentile(pm, 99)), req * 1.2))
    ax.set_facecolor("#d9d9d9")
    cs = ax.contour(g.xs, g.ys, np.ma.masked_invalid(pm), levels=[req], colors="red", linewidths=1.2)
    ax.clabel(cs, fmt={req: f"{req:g} mm"}, fontsize=8)
    for t in compare(out):
        tt = read_json(out / "targets.json")["targets"][t["id"]]
        ax.plot(tt["x_oskm_picked"], tt["y_oskm_picked"], "w+", ms=9, mew=1.5)
        ax.annotate(t["id"], (tt["x_oskm_picked"], tt["y_oskm_picked"]), color="white", fontsize=7,
                    xytext=(4, 4), textcoords="offset points")
    fig.colorbar(im, ax=ax, shrink=0.9).set_label("predicted 3σ placement radius, mm", fontsize=8)
    ax.set_xlabel("X_OSKM, mm", fontsize=8)
    ax.set_ylabel("Y_OSKM, mm", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_title(f"{session.name}: dem/placement_3sigma.tif (grey: out of reach or no height)", fontsize=9)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(png, dpi=100, metadata={"Software": None})
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("--png", type=Path, help="write the map there")
    a = ap.parse_args()
    rows = compare(a.session / "out")
    print(json.dumps(rows, indent=1))
    if a.png:
        figure(a.session, a.png)
        print(f"{a.png}: {a.png.stat().st_size / 1000:.0f} kB")


if __name__ == "__main__":
    main()
