"""Experiment: survey-pair checks on a rendered scene with the true geometry (evaluation only)."""
import json, sys, time
from pathlib import Path
import numpy as np, cv2
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.common.images import read_gray
from pipeline.photogrammetry.geometry import Camera, Transform
from pipeline.photogrammetry.rig import Rig
from pipeline.photogrammetry.dense import stereo_rectify
from pipeline.photogrammetry import survey_checks as sc
from pipeline.photogrammetry.checks import check_line
from pipeline.session.manifest import load_session

def true_rig(root):
    t = json.loads((root / "truth" / "truth.json").read_text())
    cam = lambda s: Camera.from_json(t["cameras"][s])
    T = lambda k, a, b: Transform.from_json(t[k], a, b)
    return Rig(cam("left"), cam("right"), T("osk_to_left", "osk", "left"), T("osk_to_right", "osk", "right"),
               T("bsk_to_osk", "bsk", "osk")), T("osk_to_oskm", "osk", "oskm")

def grid_xy(root):
    s = load_session(root)
    d = s.manifest.survey.dem
    return None if d is None else (d.x_mm[0], d.x_mm[1], d.y_mm[0], d.y_mm[1])

def run(root, left, right, label, rig, reg, gxy):
    t0 = time.perf_counter()
    rect = stereo_rectify(rig.left, rig.right, rig.left_to_right)
    m = sc.sparse_matches(left, right)
    f = sc.pair_geometry(m.uv_left, m.uv_right, rig, rect, m.scale, (250.0, 1e4))
    r = sc.pair_geometry(m.uv_right, m.uv_left, rig, rect, m.scale, (250.0, 1e4))
    cs = sc.survey_pair_checks(m, f, r)
    dt = time.perf_counter() - t0
    print(f"== {label}: {len(m.uv_left)} matches ({m.n_left},{m.n_right}) fwd {f.consistent.sum()} rev {r.consistent.sum()} "
          f"in_area {f.in_area.sum()} {dt:.1f}s")
    for c in cs:
        print("   ", c.result, f"{c.measured}", "thr", c.threshold, c.name)
    return cs

if __name__ == "__main__":
    root = Path(sys.argv[1]); other = Path(sys.argv[2]) if len(sys.argv) > 2 else None
    rig, reg = true_rig(root); gxy = grid_xy(root)
    L = read_gray(root / "survey/left.png", "l"); R = read_gray(root / "survey/right.png", "r")
    run(root, L, R, "good", rig, reg, gxy)
    if "--good-only" in sys.argv: sys.exit()
    run(root, L, L.copy(), "copy", rig, reg, gxy)
    run(root, R, L, "swapped", rig, reg, gxy)
    rng = np.random.default_rng(0)
    run(root, rng.random(L.shape).astype(np.float32), rng.random(L.shape).astype(np.float32), "noise", rig, reg, gxy)
    run(root, L, read_gray(root / "calibration/to_center/right.png", "c"), "right=calib pose", rig, reg, gxy)
    from pipeline.photogrammetry.geometry import rotvec_to_matrix
    K = rig.right.K
    for ax, deg in (([1, 0, 0], 0.5), ([1, 0, 0], 1.0), ([0, 0, 1], 1.0), ([0, 1, 0], 2.0)):
        H = K @ rotvec_to_matrix(np.radians(deg) * np.array(ax, float)) @ np.linalg.inv(K)
        Rw = cv2.warpPerspective(R, H, R.shape[::-1], flags=cv2.INTER_LINEAR)
        run(root, L, Rw, f"right camera turned {deg} deg about {ax}", rig, reg, gxy)
    if other:
        OL = read_gray(other / "survey/left.png", "ol"); OR = read_gray(other / "survey/right.png", "or")
        if OL.shape != L.shape:
            OL = cv2.resize(OL, L.shape[::-1], interpolation=cv2.INTER_AREA); OR = cv2.resize(OR, L.shape[::-1], interpolation=cv2.INTER_AREA)
        run(root, OL, OR, "other session pair", rig, reg, gxy)
        run(root, L, OR, "right of other session", rig, reg, gxy)
