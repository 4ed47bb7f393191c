"""Monte Carlo check of the propagated covariances of the target and LAZMA chain (issue 5).

One nominal pipeline run, then N reruns of the adjustment chain (``orient``,
``register_arm``, ``compute_targets``, and the LAZMA geometry by the library functions that
``align_lazma`` calls, on the nominal image motion; detection not rerun) on copies of
the marks folder whose centres are perturbed by their σ, with the operator picks perturbed
by the click σ. The spread of each target's OSKM position (raw and refined) and of the
LAZMA offset and final placement is compared with the covariance the nominal run
propagated for the same error sources:

* ``dots``: ``sigma_px`` × ``orientation.json: sigma0`` (orient's covariance is scaled by
  σ0²); propagated part ``rig`` (the rig, also through the registration);
* ``marks`` (arm marks): ``sigma_px`` × √``registration.json: variance_factor``;
  propagated part ``registration``;
* ``picks``: ``compute_targets.pick_sigma_px`` on each coordinate (raw), on the left pick
  (refined: the right one is matched again); propagated part ``picks``;
* the image matching (refined picks, LAZMA) and the DEM are not rerun (the GZU match is the
  same in every rerun: the same images and search box), and the arm's radial error is not
  redrawn, so their parts of the covariance (``matching``, ``match``,
  ``fixed_radial_terms``) are left out of the comparison.

``--sources`` selects the error sources (default all three), to test each part alone. The
figure per quantity is the ratio of RMS radii, ``√trace(MC covariance) / √trace(propagated)``;
the check passes when every target and LAZMA ratio lies within ±``--tolerance`` of 1. The
spread of the registration state (and, with ``dots``, of the rig state) is compared with its
propagated covariance per component as a diagnostic. Prints JSON.

The reruns run in a pool of ``--workers`` processes (default 2); each worker links the
session once and reuses it (and measures the LAZMA image motion once), and calls each
stage's ``run`` directly, as the stage is (the stages carry no flag for this script); the
reruns only skip orient's OpenCV cross-check, an ordinary parameter that does not change the
estimates. The LAZMA geometry of a rerun is computed by the library functions that
``align_lazma`` calls (``lazma_rerun``), on the nominal image motion.
Each rerun draws its noise from ``(seed, rerun index)``, so the result does not depend on
the number of workers.

Usage: ``python bench/montecarlo.py bench_small [--n 100] [--workers 2] [--work DIR]
[--sources dots,marks,picks]`` (a scene name is rendered or taken from the cache; a folder
is used as it is).
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.artifacts import read_checked as read_json  # noqa: E402  (typed read, plain dict)
from pipeline.engine.config import load_pipeline, stage_module, stage_params  # noqa: E402
from pipeline.engine.runner import RunOptions, run_session, stage_seed  # noqa: E402
from pipeline.engine.stage import StageContext  # noqa: E402
from pipeline.photogrammetry.geometry import matrix_to_rotvec  # noqa: E402
from pipeline.photogrammetry.kinematics import Command  # noqa: E402
from pipeline.photogrammetry.rig import REG_STATE_NAMES, RIG_STATE_NAMES, Registration, Rig, load_registration, load_rig  # noqa: E402
from pipeline.photogrammetry.targets import realized_point  # noqa: E402
from pipeline.session.manifest import load_session  # noqa: E402

CHAIN = ("orient", "register_arm", "compute_targets")
"""Stages rerun; the LAZMA alignment is recomputed by ``lazma_rerun`` from the nominal image motion."""
SOURCES = ("dots", "marks", "picks")
RERUN_PARAMS = {"orient": {"opencv_crosscheck": False}}
"""Parameter changes of the reruns (ordinary stage parameters): they skip the OpenCV cross-check,
which does not change the estimates."""
log = logging.getLogger("montecarlo")


# --------------------------------------------------------------------------- perturbed inputs


def perturb_marks(src: Path, dst: Path, rng: np.random.Generator, dot_scale: float, mark_scale: float,
                  dot_tau_px: float = 0.0, dot_a: float = 1.0) -> None:
    """Copy the marks folder with every centre moved by N(0, s²) per axis: for a dot
    ``s = dot_scale · √(dot_a·sigma_px² + dot_tau_px²)`` (the σ orient's covariance assumes: its
    detection σ under the variance components it estimated), for an arm mark
    ``s = mark_scale · sigma_px``. The noise is drawn whatever the scale, so a source
    switched off leaves the others' draws unchanged."""
    for f in sorted(src.rglob("*.csv")):
        with open(f, newline="") as fh:
            rows = list(csv.reader(fh))
        head = rows[0]
        ix, iy, isg = head.index("x"), head.index("y"), head.index("sigma_px")
        dots = "board" in head
        z = rng.normal(0.0, 1.0, (len(rows) - 1, 2))
        out = [head]
        for r, (zx, zy) in zip(rows[1:], z):
            s = dot_scale * float(np.sqrt(dot_a * float(r[isg]) ** 2 + dot_tau_px ** 2)) if dots \
                else mark_scale * float(r[isg])
            r = list(r)
            r[ix] = f"{float(r[ix]) + zx * s:.5f}"
            r[iy] = f"{float(r[iy]) + zy * s:.5f}"
            out.append(r)
        g = dst / f.relative_to(src)
        g.parent.mkdir(parents=True, exist_ok=True)
        with open(g, "w", newline="") as fh:
            csv.writer(fh).writerows(out)


def link_tree(src: Path, dst: Path, skip: set[Path]) -> None:
    """Replicate ``src`` under ``dst`` with hard links (copies across file systems); the
    session loader refuses symbolic links. ``out/``, ``truth/`` and ``skip`` are left out."""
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


def write_picks(src: Path, dst: Path, rng: np.random.Generator, sigma_px: float) -> None:
    """The picks file with every pixel coordinate moved by N(0, sigma_px²) (a new file, never
    a link to the original)."""
    with open(src, newline="") as fh:
        rows = list(csv.reader(fh))
    out = [rows[0]]
    z = rng.normal(0.0, 1.0, (len(rows) - 1, 4))
    for r, zz in zip(rows[1:], z):
        out.append(r[:2] + [f"{float(v) + d * sigma_px:.5f}" for v, d in zip(r[2:6], zz)] + r[6:])
    tmp = dst.with_suffix(".tmp")
    with open(tmp, "w", newline="") as fh:
        csv.writer(fh).writerows(out)
    os.replace(tmp, dst)


def dot_variance(nominal: Path) -> tuple[float, float]:
    """Orient's variance components ``(a, τ px)``: its dot weights are ``1 / (a·sigma_px² + τ²)``
    and its covariance assumes those σ (times σ0). From ``orientation.json: x_variance_model``
    when written, else the additive model (a = 1) with τ recomputed the way orient computes it
    (:func:`pipeline.photogrammetry.variance_model.additive_variance` on the inlier residuals of
    ``orientation_residuals.csv``, whose ``sigma_px`` is the a-priori σ)."""
    o = read_json(nominal / "orientation.json")
    vm = o.get("x_variance_model")
    if isinstance(vm, dict) and isinstance(vm.get("tau_px"), (int, float)):
        return float(vm.get("a", 1.0)), float(vm["tau_px"])
    from pipeline.photogrammetry.variance_model import additive_variance
    with open(nominal / "orientation_residuals.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["status"] == "inlier"]
    r = np.array([[float(x["dx"]), float(x["dy"])] for x in rows])
    sg = np.array([float(x["sigma_px"]) for x in rows]) / float(o.get("sigma0", 1.0))
    return 1.0, additive_variance(r, sg, len(o["covariance"]["names"]))


# --------------------------------------------------------------------------- state deltas


def rig_delta(rig: Rig, rig0: Rig) -> np.ndarray:
    """(30,) rig-state increment taking ``rig0`` to ``rig`` (see RIG_STATE_NAMES)."""
    d = []
    for side in ("left", "right"):
        c, c0 = rig.camera(side), rig0.camera(side)
        d += [c.fx - c0.fx, c.fy - c0.fy, c.cx - c0.cx, c.cy - c0.cy, *(np.asarray(c.dist) - np.asarray(c0.dist))]
        T, T0 = rig.osk_to(side), rig0.osk_to(side)
        d += [*matrix_to_rotvec(T.R @ T0.R.T), *(T.t - T0.t)]
    return np.asarray(d, float)


def reg_delta(reg: Registration, reg0: Registration) -> np.ndarray:
    """(8,) registration-state increment taking ``reg0`` to ``reg`` (see REG_STATE_NAMES)."""
    T, T0 = reg.osk_to_oskm, reg0.osk_to_oskm
    return np.array([*matrix_to_rotvec(T.R @ T0.R.T), *(T.t - T0.t), reg.r_scale - reg0.r_scale,
                     reg.dr_mm - reg0.dr_mm])


# --------------------------------------------------------------------------- reruns


@dataclass(frozen=True)
class Setup:
    """What every rerun needs (picklable, sent once to each worker)."""

    root: Path
    nominal: Path
    work: Path
    picks_rel: str
    dot_scale: float
    mark_scale: float
    pick_sigma: float
    seed: int
    dot_tau_px: float = 0.0
    dot_a: float = 1.0


_W: dict[str, Any] = {}


def init_chain_worker(setup: Setup, chain: tuple[str, ...], copied: tuple[str, ...] = ()) -> None:
    """Per worker, once: OpenCV on one thread, the stage modules of ``chain`` with the rerun
    parameters, and a hard-linked view of the session in ``<work>/worker_<pid>/session``
    (the relative paths ``copied`` are real copies, for files a rerun rewrites). Fills ``_W``."""
    try:
        import cv2
        cv2.setNumThreads(1)
    except ImportError:
        pass
    logging.getLogger().setLevel(logging.WARNING)
    pipe = load_pipeline()
    stages = []
    for name in chain:
        s = pipe.stages[name]
        mod = stage_module(s)
        p = stage_params(s, mod)
        extra = {k: v for k, v in RERUN_PARAMS.get(name, {}).items() if k in type(p).model_fields}
        stages.append((name, s, mod, p.model_copy(update=extra)))
    wdir = setup.work / f"worker_{os.getpid()}"
    shutil.rmtree(wdir, ignore_errors=True)
    sess = wdir / "session"
    link_tree(setup.root, sess, {Path(c) for c in copied})
    for c in copied:
        shutil.copy(setup.root / c, sess / c)
    _W.update(setup=setup, pipe=pipe, stages=stages, wdir=wdir, sess=sess,
              session=load_session(sess, check_images=False))


def _init_worker(setup: Setup) -> None:
    """Per worker, once: :func:`init_chain_worker` for :data:`CHAIN` (the picks copied: each
    rerun rewrites them), the nominal rig and registration, the LAZMA image motion."""
    init_chain_worker(setup, CHAIN, (setup.picks_rel,))
    _W.update(rig0=load_rig(setup.nominal / "orientation.json"),
              reg0=load_registration(setup.nominal / "registration.json"),
              kin0=read_json(setup.nominal / "registration.json")["kinematic_error"],
              lz0=read_json(setup.nominal / "lazma.json"))
    _W["lazma"] = lazma_setup(_W["pipe"], _W["session"], _W["sess"], _W["rig0"], _W["reg0"])


def lazma_setup(pipe, session, root: Path, rig: Rig, reg: Registration) -> dict[str, Any]:
    """The LAZMA image motion of the nominal rig and registration, measured once (the reruns
    perturb the chain, not the images), with what ``lazma_rerun`` needs."""
    from pipeline.common.images import read_gray
    from pipeline.photogrammetry.lazma import direct_flow, gzu_search
    s = pipe.stages["align_lazma"]
    p = stage_params(s, stage_module(s))
    m = session.manifest
    control = m.lazma.control_command.command()
    rels = session.lazma_images()
    ref, ctl = read_gray(root / rels["reference"]), read_gray(root / rels["control"])
    search = gzu_search(ref.shape, control, reg, rig, m.manipulator.gzu_center_pskm_mm, m.manipulator.gzu_top_pskm_mm,
                        p.gzu_radius_mm, p.max_offset_mm)
    flow = direct_flow(ref, ctl, search, p.patch_mm, p.min_patches)
    return {"flow": flow, "search": search, "control": control, "params": p}


def lazma_rerun(lzs: dict[str, Any], rig: Rig, reg: Registration) -> dict[str, Any]:
    """What ``align_lazma`` computes from the same image motion under a rerun's rig and
    registration: the offset, the final command and the points used (library calls, as the stage)."""
    from pipeline.photogrammetry.lazma import final_command, fit_motion
    flow, search, control, p = lzs["flow"], lzs["search"], lzs["control"], lzs["params"]
    init = flow.uv_ref @ flow.init[:, :2].T + flow.init[:, 2]
    fit = fit_motion(flow.uv_ref, flow.uv_ctl, flow.info, rig, reg, control, search.z_top, search.z_bottom,
                     heights=p.geometry == "heights", init_ctl=init)
    return {"offset_oskm_mm": fit.geometry.offset_mm.tolist(), "n_inliers": int(fit.used.sum()),
            "final_command": final_command(fit.geometry, control, reg).to_json()}


def run_chain(out: Path) -> None:
    """Run the chain's stages on the worker's session view into ``out`` (inputs that the
    chain does not make, e.g. the DEM, from the nominal run)."""
    pipe, setup, session = _W["pipe"], _W["setup"], _W["session"]
    for name, s, mod, params in _W["stages"]:
        inputs: dict[str, Path] = {}
        for ref in s.inputs:
            if ref.kind == "session":
                inputs[ref.key] = _W["sess"] / ref.name
                continue
            rel = pipe.artifacts[ref.name].rstrip("/")
            p = out / rel if (out / rel).exists() else setup.nominal / rel
            if p.exists():
                inputs[ref.name] = p
        outputs: dict[str, Path] = {}
        for a in s.outputs:
            p = out / pipe.artifacts[a].rstrip("/")
            (p if pipe.is_dir(a) else p.parent).mkdir(parents=True, exist_ok=True)
            outputs[a] = p
        ctx = StageContext(name, session, inputs, outputs, params, stage_seed(session.id, name), log)
        mod.run(ctx)


def rerun(k: int) -> dict[str, Any]:
    """One rerun with the noise of ``(seed, k)``: the estimates it produced."""
    setup: Setup = _W["setup"]
    rng = np.random.default_rng([setup.seed, k])
    out = _W["wdir"] / "out"
    shutil.rmtree(out, ignore_errors=True)
    write_picks(setup.root / setup.picks_rel, _W["sess"] / setup.picks_rel, rng, setup.pick_sigma)
    perturb_marks(setup.nominal / "marks", out / "marks", rng, setup.dot_scale, setup.mark_scale, setup.dot_tau_px,
                  setup.dot_a)
    shutil.copy(setup.nominal / "detections.json", out / "detections.json")
    t0 = time.perf_counter()
    run_chain(out)
    res: dict[str, Any] = {"k": k, "seconds": time.perf_counter() - t0, "raw": {}, "refined": {}}
    for tid, e in read_json(out / "targets.json")["targets"].items():
        if e.get("source") == "picks" and e.get("xyz_oskm") is not None:
            res["refined"][tid] = e["xyz_oskm"]
            res["raw"][tid] = e["raw"]["xyz_oskm"]
    lz = lazma_rerun(_W["lazma"], load_rig(out / "orientation.json"), load_registration(out / "registration.json"))
    lz0, kin0 = _W["lz0"], _W["kin0"]
    ctl0 = realized_point(Command(**lz0["control_command"]), kin0["r_scale"], kin0["dr_mm"])
    fin = realized_point(Command(**lz["final_command"]), kin0["r_scale"], kin0["dr_mm"])
    res["offset"] = lz["offset_oskm_mm"]
    res["n_inliers"] = lz["n_inliers"]
    res["placement"] = (fin[:2] - ctl0[:2] + np.asarray(lz0["offset_oskm_mm"])).tolist()
    res["rig"] = rig_delta(load_rig(out / "orientation.json"), _W["rig0"]).tolist()
    res["reg"] = reg_delta(load_registration(out / "registration.json"), _W["reg0"]).tolist()
    return res


# --------------------------------------------------------------------------- comparison


def ratio(samples: np.ndarray, cov: np.ndarray) -> dict[str, float]:
    """RMS radius of the samples' spread against the propagated one."""
    mc = float(np.sqrt(np.trace(np.atleast_2d(np.cov(np.asarray(samples).T)))))
    pred = float(np.sqrt(max(np.trace(np.asarray(cov)), 0.0)))
    return {"mc_sigma_mm": mc, "propagated_sigma_mm": pred, "ratio": mc / pred if pred > 0 else float("nan")}


def parts_sum(parts: dict, keys: list[str]) -> np.ndarray:
    return sum(np.asarray(parts[k], float) for k in keys)


def state_ratios(samples: np.ndarray, cov: np.ndarray, names: tuple[str, ...]) -> dict[str, Any]:
    """Per component: MC σ / propagated σ (components with a propagated σ only)."""
    mc = np.std(np.asarray(samples), axis=0, ddof=1)
    pr = np.sqrt(np.clip(np.diag(cov), 0, None))
    per = {n: float(m / p) for n, m, p in zip(names, mc, pr) if p > 0 and m > 0}
    v = np.array(list(per.values()))
    return {"per_component": per, "min": float(v.min()) if v.size else None,
            "median": float(np.median(v)) if v.size else None, "max": float(v.max()) if v.size else None}


def compare(runs: list[dict], nominal: Path, sources: set[str], tolerance: float) -> dict[str, Any]:
    tg0 = read_json(nominal / "targets.json")["targets"]
    lz0 = read_json(nominal / "lazma.json")
    regj = read_json(nominal / "registration.json")
    keys = [p for s, p in (("dots", "rig"), ("marks", "registration"), ("picks", "picks")) if s in sources]
    res: dict[str, Any] = {"targets": {}}
    ratios = []
    for tid in sorted(runs[0]["refined"]):
        e = tg0[tid]
        row = {}
        for label, ent in (("raw", e["raw"]), ("refined", e)):
            s = np.array([r[label][tid] for r in runs if tid in r[label]])
            row[label] = ratio(s, parts_sum(ent["cov_parts_oskm"], keys))
            ratios.append(row[label]["ratio"])
        res["targets"][tid] = row
    lkeys = [p for p in keys if p != "picks"]
    if lkeys:
        res["lazma"] = {}
        for label, pk in (("offset", "cov_offset_parts_mm"), ("placement", "cov_parts_mm")):
            parts = lz0[pk]
            cov = parts_sum(parts, lkeys) if all(k in parts for k in lkeys) else np.asarray(parts["chain"], float)
            res["lazma"][label] = ratio(np.array([r[label] for r in runs]), cov)
            ratios.append(res["lazma"][label]["ratio"])
        # the registration state: arm marks (state_covariance_marks) and the rig through G
        C = np.zeros((8, 8))
        if "marks" in sources:
            C = C + np.asarray(regj["state_covariance_marks"]["matrix"], float)
        rig_cov = np.asarray(read_json(nominal / "orientation.json")["rig_covariance"]["matrix"], float)
        if "dots" in sources and "rig_jacobian" in regj:
            G = np.asarray(regj["rig_jacobian"]["matrix"], float)
            C = C + G @ rig_cov @ G.T
        res["registration_state"] = state_ratios(np.array([r["reg"] for r in runs]), C, REG_STATE_NAMES)
        if "dots" in sources:
            res["rig_state"] = state_ratios(np.array([r["rig"] for r in runs]), rig_cov, RIG_STATE_NAMES)
    r = np.array(ratios)
    res["summary"] = {"ratio_min": float(r.min()), "ratio_max": float(r.max()), "ratio_median": float(np.median(r)),
                      "within_tolerance": bool(np.all(np.abs(r - 1) <= tolerance)), "tolerance": tolerance}
    return res


def nominal_run(root: Path, nominal: Path) -> int:
    """The nominal run up to the chain's last stages (no report)."""
    for until in ("compute_targets", "align_lazma"):
        outcome = run_session(root, RunOptions(out=nominal, until=until, progress=False))
        if outcome.exit_code != 0:
            print(json.dumps({"error": str(outcome.failure)}))
            return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", help="session folder or scene name (e.g. bench_small)")
    ap.add_argument("--n", type=int, default=100, help="reruns")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--sources", default=",".join(SOURCES), help=f"comma-separated subset of {','.join(SOURCES)}")
    ap.add_argument("--work", type=Path, help="work folder (default: a temporary one); its nominal run is reused")
    ap.add_argument("--nominal", type=Path, help="an existing out/ folder of the session to use as the nominal run "
                                                 "(not rerun); default: run the pipeline into WORK/nominal")
    ap.add_argument("--tolerance", type=float, default=0.2)
    a = ap.parse_args(argv)
    sources = set(a.sources.split(","))
    if not sources or not sources <= set(SOURCES):
        ap.error(f"--sources: choose from {', '.join(SOURCES)}")
    root = Path(a.session)
    if not (root / "session.yaml").is_file():
        from simulator import ensure_session
        root = Path(ensure_session(a.session))
    work = a.work or Path(tempfile.mkdtemp(prefix="montecarlo."))
    nominal = a.nominal or work / "nominal"
    t0 = time.perf_counter()
    if a.nominal is None and nominal_run(root, nominal):
        return 2
    t_nominal = time.perf_counter() - t0
    orient = read_json(nominal / "orientation.json")
    reg = read_json(nominal / "registration.json")
    pick_sigma = float(read_json(nominal / "targets.json").get("pick_sigma_px", 0.3))
    dot_a, dot_tau = dot_variance(nominal)
    setup = Setup(root.resolve(), nominal.resolve(), work.resolve(),
                  load_session(root, check_images=False).manifest.survey.picks,
                  float(orient.get("sigma0", 1.0)) if "dots" in sources else 0.0,
                  float(np.sqrt(reg.get("variance_factor", 1.0))) if "marks" in sources else 0.0,
                  pick_sigma if "picks" in sources else 0.0, a.seed, dot_tau, dot_a)
    t1 = time.perf_counter()
    if a.workers > 1:
        for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[v] = "1"          # one BLAS thread per worker (the spawned workers read it)
        with ProcessPoolExecutor(a.workers, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_init_worker, initargs=(setup,)) as ex:
            runs = list(ex.map(rerun, range(a.n)))
    else:
        _init_worker(setup)
        runs = [rerun(k) for k in range(a.n)]
    t_reruns = time.perf_counter() - t1
    res: dict[str, Any] = {"session": str(root), "n": a.n, "workers": a.workers, "sources": sorted(sources),
                           "seconds": time.perf_counter() - t0, "seconds_nominal": t_nominal,
                           "seconds_reruns": t_reruns,
                           "seconds_per_rerun_median": float(np.median([r["seconds"] for r in runs])),
                           "scales": {"dots": setup.dot_scale, "dots_tau_px": setup.dot_tau_px, "dots_a": setup.dot_a,
                                      "marks": setup.mark_scale, "picks_px": setup.pick_sigma},
                           "lazma_inliers": {"min": min(r["n_inliers"] for r in runs),
                                             "max": max(r["n_inliers"] for r in runs),
                                             "nominal": read_json(nominal / "lazma.json")["n_inliers"]}}
    res.update(compare(runs, nominal, sources, a.tolerance))
    print(json.dumps(res, indent=1))
    for p in work.glob("worker_*"):
        shutil.rmtree(p, ignore_errors=True)
    if a.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
