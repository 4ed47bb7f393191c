"""Is the LAZMA σ's geometry part (rig + registration) the right size? align_lazma on rendered
sessions, fed as in ``bench/lazma_fed.py`` with several seeds (each seed: another draw of the rig
from its covariance and of the arm marks' detection noise, register_arm run on them), and once
with the true geometry (the simulator's rig and registration). Per seed, the geometry part's
realisation is the placement error with the estimated geometry minus that with the true one;
it is compared with the propagated chain covariance (``cov_parts_mm``: chain + fixed radial
terms) of the same run. The matching part's realisation is the error with the true geometry,
compared with the match part (``cov_parts_mm.match``, systematic part included).

    STEREO_CACHE=/work/render_cache python bench/lazma_geometry_mc.py SESSION... [--seeds 8]

Prints one table row per session: the RMS over seeds of the geometry part's realisation (mm,
radius) against the RMS of its propagated σ (radius), their ratio, the Mahalanobis RMS per
axis (1 when the covariance is right), and the matching part (error with the true geometry
against its σ; its parts as radii: the fit's own σ and each systematic part × √2).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def placement_error(lz: dict, session: Path) -> np.ndarray:
    """(2,) mm, OSKM: where the final command puts the simulated GZU, minus the window centre."""
    from tests.stages.test_align_lazma import realized

    t = json.loads((session / "truth" / "truth.json").read_text())
    p = realized(lz["final_command"], t["kinematic_error"])
    return np.asarray(p[:2], float) - np.asarray(t["lazma_window_center_oskm_mm"], float)[:2]


def true_geometry(session: Path, fed: Path, out: Path) -> Path:
    """A copy of the fed folder ``fed`` with the simulator's rig and registration (the fed
    covariances kept, so the stage runs the same way)."""
    from pipeline.common.io import read_json, write_json
    from tests.stages.test_register_arm import write_fed_orientation

    t = json.loads((session / "truth" / "truth.json").read_text())
    shutil.copytree(fed, out)

    class _Zero:
        def normal(self, loc, scale, size):
            return np.zeros(size)

    write_fed_orientation(session, out, _Zero())        # type: ignore[arg-type]
    reg = read_json(out / "registration.json")
    reg["osk_to_oskm"] = t["osk_to_oskm"]
    reg["kinematic_error"]["r_scale"] = t["kinematic_error"]["r_scale"]
    reg["kinematic_error"]["dr_mm"] = t["kinematic_error"]["dr_mm"]
    write_json(out / "registration.json", reg, t["session_id"])
    return out


def main(argv: list[str] | None = None) -> int:
    from lazma_fed import session_folder

    from pipeline.common.io import read_json
    from tests.stages.test_align_lazma import INPUTS
    from tests.stages.test_register_arm import feed, run_stage

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sessions", nargs="+")
    ap.add_argument("--seeds", type=int, default=8, help="fed draws per session (seeds 7, 8, ...)")
    ap.add_argument("--json", default=None, help="write every realisation here")
    a = ap.parse_args(argv)
    print("| session | geometry part: RMS realised, mm | RMS propagated σ, mm | ratio | Mahalanobis RMS per axis "
          "| max |g|/σ | match part: error with true geometry, mm | its σ, mm | of which fit / floor / halves / "
          "marks_vs_points / sift, mm | miss/σ (est. geometry): RMS, max |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for s in a.sessions:
        p = session_folder(s)
        with tempfile.TemporaryDirectory() as tmp:
            fed0 = feed(p, Path(tmp) / "fed0", seed=7)
            tru = true_geometry(p, fed0, Path(tmp) / "true")
            run_stage("align_lazma", p, tru, INPUTS, ["lazma"])
            lz_t = read_json(tru / "lazma.json")
            e_t = placement_error(lz_t, p)
            c_match = np.asarray(lz_t["cov_parts_mm"]["match"])
            g_real, g_sig, mah, ratios, rec = [], [], [], [], []
            for k in range(a.seeds):
                out = feed(p, Path(tmp) / f"fed{k + 7}", seed=k + 7) if k else fed0
                run_stage("align_lazma", p, out, INPUTS, ["lazma"])
                lz = read_json(out / "lazma.json")
                e = placement_error(lz, p)
                parts = lz["cov_parts_mm"]
                C = np.asarray(parts["chain"]) + np.asarray(parts["fixed_radial_terms"])
                g = e - e_t
                g_real.append(float(g @ g))
                g_sig.append(float(np.trace(C)))
                mah.append(float(g @ np.linalg.solve(C, g)) / 2)
                ratios.append(float(np.linalg.norm(e)) / lz["sigma_mm"])
                rec.append({"seed": k + 7, "g_mm": g.tolist(), "cov_chain": C.tolist(), "e_mm": e.tolist(),
                            "sigma_mm": lz["sigma_mm"], "cov_parts_mm": {q: np.asarray(v).tolist()
                                                                         for q, v in parts.items()}})
        sp = lz_t["systematic_mm"]
        fit_r = lz_t["methods"].get("combined", lz_t["methods"].get("direct", {})).get("sigma_match_mm", float("nan"))
        comp = " / ".join(f"{v:.3f}" for v in [fit_r] + [math.sqrt(2) * sp[q] for q in
                                                         ("floor", "halves", "marks_vs_points", "sift")])
        rr = math.sqrt(np.mean(g_real))
        rs = math.sqrt(np.mean(g_sig))
        gmax = max(math.sqrt(x / y) for x, y in zip(g_real, g_sig))
        row = {"session": p.name, "e_true": e_t.tolist(), "c_match": c_match.tolist(), "systematic_mm": sp,
               "fit_sigma_mm": fit_r, "realisations": rec}
        rows.append(row)
        print(f"| {p.name} | {rr:.4f} | {rs:.4f} | {rr / rs:.2f} | {math.sqrt(np.mean(mah)):.2f} | {gmax:.2f} "
              f"| {np.linalg.norm(e_t):.4f} | {math.sqrt(np.trace(c_match)):.4f} | {comp} "
              f"| {math.sqrt(np.mean(np.square(ratios))):.2f}, {max(ratios):.2f} |", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
