"""Monte Carlo check of the propagated covariances of the target and LAZMA chain (issue 5).

One nominal pipeline run, then N reruns of the adjustment chain (``orient``,
``register_arm``, ``compute_targets``, ``align_lazma``; detection not rerun) on copies of
the marks folder whose centres are perturbed by their σ, with the operator picks perturbed
by the click σ. The spread of each target's OSKM position (raw and refined) and of the
LAZMA offset and final placement is compared with the covariance the nominal run
propagated for the same error sources:

* dots: ``sigma_px`` × ``orientation.json: sigma0`` (orient's covariance is scaled by σ0²),
* arm marks: ``sigma_px`` × √``registration.json: variance_factor``,
* picks: ``compute_targets.pick_sigma_px`` on each coordinate (raw), on the left pick
  (refined: the right one is matched again),
* the image matching (refined picks, LAZMA) and the DEM are not rerun, and the arm's radial
  error is not redrawn, so their parts of the covariance (``matching``, ``match``,
  ``fixed_radial_terms``) are left out of the comparison.

The figure per quantity is the ratio of RMS radii, ``√trace(MC covariance) / √trace(propagated)``;
the check passes when every ratio lies within ±``--tolerance`` of 1. Prints JSON.

Usage: ``python bench/montecarlo.py bench_small [--n 100] [--work DIR]`` (a scene name is
rendered or taken from the cache; a folder is used as it is).
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.config import load_pipeline, stage_module, stage_params  # noqa: E402
from pipeline.engine import RunOptions, run_session, stage_seed  # noqa: E402
from pipeline.io import read_json  # noqa: E402
from pipeline.kinematics import Command  # noqa: E402
from pipeline.session import load_session  # noqa: E402
from pipeline.stage import StageContext  # noqa: E402
from pipeline.targets import realized_point  # noqa: E402

CHAIN = ("orient", "register_arm", "compute_targets", "align_lazma")
log = logging.getLogger("montecarlo")


def perturb_marks(src: Path, dst: Path, rng: np.random.Generator, dot_scale: float, mark_scale: float) -> None:
    """Copy the marks folder with every centre moved by N(0, (sigma_px · scale)²) per axis."""
    for f in sorted(src.rglob("*.csv")):
        with open(f, newline="") as fh:
            rows = list(csv.reader(fh))
        head = rows[0]
        ix, iy, isg = head.index("x"), head.index("y"), head.index("sigma_px")
        scale = dot_scale if "board" in head else mark_scale
        out = [head]
        for r in rows[1:]:
            s = float(r[isg]) * scale
            r = list(r)
            r[ix] = f"{float(r[ix]) + rng.normal(0, s):.5f}"
            r[iy] = f"{float(r[iy]) + rng.normal(0, s):.5f}"
            out.append(r)
        g = dst / f.relative_to(src)
        g.parent.mkdir(parents=True, exist_ok=True)
        with open(g, "w", newline="") as fh:
            csv.writer(fh).writerows(out)


def _link_tree(src: Path, dst: Path, skip: set[Path]) -> None:
    """Replicate ``src`` under ``dst`` with hard links (copies across file systems); the
    session loader refuses symbolic links."""
    for f in src.rglob("*"):
        rel = f.relative_to(src)
        if rel.parts[0] in ("out", "truth") or rel in skip:
            continue
        g = dst / rel
        if f.is_dir():
            g.mkdir(parents=True, exist_ok=True)
            continue
        g.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(f, g)
        except OSError:
            shutil.copy2(f, g)


def session_view(root: Path, dst: Path, picks_rel: str, rng: np.random.Generator, sigma_px: float) -> None:
    """A copy of the session (hard links) with the picks file perturbed by N(0, sigma_px²)."""
    _link_tree(root, dst, {Path(picks_rel)})
    with open(root / picks_rel, newline="") as fh:
        rows = list(csv.reader(fh))
    out = [rows[0]]
    for r in rows[1:]:
        out.append(r[:2] + [f"{float(v) + rng.normal(0, sigma_px):.5f}" for v in r[2:6]] + r[6:])
    with open(dst / picks_rel, "w", newline="") as fh:
        csv.writer(fh).writerows(out)


def run_chain(session_root: Path, out: Path, nominal: Path) -> None:
    """Run the chain's stages directly on ``out`` (missing inputs, e.g. the DEM, from ``nominal``)."""
    pipe = load_pipeline()
    session = load_session(session_root, check_images=False)
    for name in CHAIN:
        s = pipe.stages[name]
        mod = stage_module(s)
        inputs: dict[str, Path] = {}
        for ref in s.inputs:
            if ref.kind == "session":
                inputs[ref.key] = session_root / ref.name
                continue
            rel = pipe.artifacts[ref.name].rstrip("/")
            p = out / rel if (out / rel).exists() else nominal / rel
            if p.exists():
                inputs[ref.name] = p
        outputs: dict[str, Path] = {}
        for a in s.outputs:
            p = out / pipe.artifacts[a].rstrip("/")
            (p if pipe.is_dir(a) else p.parent).mkdir(parents=True, exist_ok=True)
            outputs[a] = p
        ctx = StageContext(name, session, inputs, outputs, stage_params(s, mod), stage_seed(session.id, name), log)
        mod.run(ctx)


def ratio(samples: np.ndarray, cov: np.ndarray) -> dict[str, float]:
    """RMS radius of the samples' spread against the propagated one."""
    mc = float(np.sqrt(np.trace(np.cov(np.asarray(samples).T))))
    pred = float(np.sqrt(max(np.trace(np.asarray(cov)), 0.0)))
    return {"mc_sigma_mm": mc, "propagated_sigma_mm": pred, "ratio": mc / pred if pred > 0 else float("nan")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", help="session folder or scene name (e.g. bench_small)")
    ap.add_argument("--n", type=int, default=100, help="reruns")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--work", type=Path, help="work folder (default: a temporary one)")
    ap.add_argument("--tolerance", type=float, default=0.2)
    a = ap.parse_args(argv)
    root = Path(a.session)
    if not (root / "session.yaml").is_file():
        from simulator import ensure_session
        root = Path(ensure_session(a.session))
    work = a.work or Path(tempfile.mkdtemp(prefix="montecarlo."))
    nominal = work / "nominal"
    t0 = time.perf_counter()
    outcome = run_session(root, RunOptions(out=nominal))
    if outcome.exit_code != 0:
        print(json.dumps({"error": str(outcome.failure)}))
        return 2
    orient = read_json(nominal / "orientation.json")
    reg = read_json(nominal / "registration.json")
    tg0 = read_json(nominal / "targets.json")["targets"]
    lz0 = read_json(nominal / "lazma.json")
    pick_sigma = float(read_json(nominal / "targets.json").get("pick_sigma_px", 0.3))
    dot_scale = float(orient.get("sigma0", 1.0))
    mark_scale = float(np.sqrt(reg.get("variance_factor", 1.0)))
    picks_rel = load_session(root, check_images=False).manifest.survey.picks
    kin0 = reg["kinematic_error"]
    control = Command(**lz0["control_command"])
    ctl0 = realized_point(control, kin0["r_scale"], kin0["dr_mm"])
    rng = np.random.default_rng(a.seed)
    raw: dict[str, list] = {}
    ref: dict[str, list] = {}
    offs, places = [], []
    for k in range(a.n):
        run_dir = work / f"run_{k:03d}"
        shutil.rmtree(run_dir, ignore_errors=True)
        sess = run_dir / "session"
        out = run_dir / "out"
        session_view(root, sess, picks_rel, rng, pick_sigma)
        perturb_marks(nominal / "marks", out / "marks", rng, dot_scale, mark_scale)
        shutil.copy(nominal / "detections.json", out / "detections.json")
        run_chain(sess, out, nominal)
        for tid, e in read_json(out / "targets.json")["targets"].items():
            if e.get("source") == "picks" and e.get("xyz_oskm") is not None:
                ref.setdefault(tid, []).append(e["xyz_oskm"])
                raw.setdefault(tid, []).append(e["raw"]["xyz_oskm"])
        lz = read_json(out / "lazma.json")
        offs.append(lz["offset_oskm_mm"])
        fin = realized_point(Command(**lz["final_command"]), kin0["r_scale"], kin0["dr_mm"])
        places.append(fin[:2] - ctl0[:2] + np.asarray(lz0["offset_oskm_mm"]))
        shutil.rmtree(run_dir)
    res: dict = {"session": str(root), "n": a.n, "seconds": time.perf_counter() - t0,
                 "scales": {"dots": dot_scale, "marks": mark_scale, "picks_px": pick_sigma}, "targets": {}}
    ratios = []
    for tid in sorted(ref):
        e = tg0[tid]
        parts = e["cov_parts_oskm"]
        raw_cov = np.add(np.add(e["raw"]["cov_parts_oskm"]["rig"], e["raw"]["cov_parts_oskm"]["registration"]),
                         e["raw"]["cov_parts_oskm"]["picks"])
        ref_cov = np.add(np.add(parts["rig"], parts["registration"]), parts["picks"])
        row = {"raw": ratio(np.array(raw[tid]), raw_cov), "refined": ratio(np.array(ref[tid]), ref_cov)}
        ratios += [row["raw"]["ratio"], row["refined"]["ratio"]]
        res["targets"][tid] = row
    res["lazma"] = {"offset": ratio(np.array(offs), lz0["cov_offset_parts_mm"]["chain"]),
                    "placement": ratio(np.array(places), lz0["cov_parts_mm"]["chain"])}
    ratios += [res["lazma"]["offset"]["ratio"], res["lazma"]["placement"]["ratio"]]
    r = np.array(ratios)
    res["summary"] = {"ratio_min": float(r.min()), "ratio_max": float(r.max()), "ratio_median": float(np.median(r)),
                      "within_tolerance": bool(np.all(np.abs(r - 1) <= a.tolerance)), "tolerance": a.tolerance}
    print(json.dumps(res, indent=1))
    if a.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
