"""Run build_dem on a rendered scene with the true geometry; print the checks (evaluation only)."""
import sys, time, json, logging
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import stages.build_dem as build_dem
from pipeline.session.manifest import load_session
from tests.stages.test_build_dem import make_ctx, write_true_geometry
from pipeline.photogrammetry.checks import check_line
root = Path(sys.argv[1]); work = Path(sys.argv[2])
geom = write_true_geometry(root, work / "geometry")
t = time.perf_counter()
res = build_dem.run(make_ctx(load_session(root), geom, work / "out"))
print("seconds", round(time.perf_counter() - t, 1), "known", res.metrics["known_fraction"])
meta = json.loads((work / "out/dem/dem.json").read_text())
for c in meta["checks"]:
    print(c["result"], c["name"], c["measured"], c["threshold"], c.get("evidence", "")[:300])
print(res.warnings)
