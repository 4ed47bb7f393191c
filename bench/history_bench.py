"""Bench figures of the session-history change tests (issue #16).

1. False alarms: N Monte Carlo reruns of ``orient`` + ``register_arm`` on one session, the
   detections perturbed by the σ orient assumes (``bench/montecarlo.py``'s perturbation:
   dots by ``sigma_px`` under orient's variance components × σ0, arm marks by ``sigma_px`` ×
   √variance_factor). Every pair of reruns is an unchanged pair; each group is tested with
   twice the nominal session's propagated covariance (both reruns have it) at the stated
   level, with each rerun's own fixed components (a rerun may hold a radial term at its prior).
   Reported per group: the false-alarm rate (it should be the level; the check asks for it
   within a factor of 2) with its jackknife standard error over the reruns (the pairs share
   reruns: on Gaussian draws, 40 reruns (780 pairs) leave a 1 % rate uncertain by ±0.9 %, and
   one bench in ten shows more than 2 %; hence 200 reruns), and
   ``√mean(χ²/dof)``, the variance-inflation factor that would make the tests exact.
2. Detection: 600 of the pairs with one physical change applied to the newer rerun's estimates
   (the right camera turned about each of its axes, the left principal point moved, the
   arm's radial scale and offset changed, the whole rig turned about OSKM Z, the DEM bias
   moved); per kind the smallest change flagged in its group in 95 % of the pairs (a grid of
   sizes, interpolated).
3. The rendered test series (``bench/history_series.py``): every pair's verdicts against the
   true changes.

The DEM bias is not rerun (the DEM does not depend on the detections); its false-alarm rate
comes from pairs of bootstrap resamples of hist_a's own dense − manual differences
(:func:`dem_bias_false_alarms`), and its detection size from its own σ.

Usage: ``python bench/history_bench.py [--n 200] [--workers 2] [--level 0.01] [--no-series]``
(prints JSON).
"""
from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing
import os
import shutil
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench import montecarlo as mc  # noqa: E402
from bench.history_series import EXPECTED_GROUPS, TEST_SERIES, prepare  # noqa: E402
from pipeline.common.io import read_json  # noqa: E402
from pipeline.photogrammetry.geometry import Transform, rotvec_to_matrix  # noqa: E402
from pipeline.photogrammetry.rig import Registration, Rig, load_registration, load_rig  # noqa: E402
from pipeline.qa.history import (  # noqa: E402
    GROUPS,
    GroupEstimate,
    change_test,
    dem_bias_group,
    history_summary,
    load_record,
    order_records,
    rig_group_values,
)
from pipeline.session.manifest import load_session  # noqa: E402

CHAIN = ("orient", "register_arm")


# --------------------------------------------------------------------------- physical changes


def _rot(axis: int, deg: float) -> np.ndarray:
    v = np.zeros(3)
    v[axis] = np.radians(deg)
    return rotvec_to_matrix(v)


def turn_right_camera(rig: Rig, reg: Registration, axis: int, deg: float) -> tuple[Rig, Registration]:
    """The right camera turned by ``deg`` about its own axis ``axis`` (0 x, 1 y, 2 z)."""
    M = _rot(axis, -deg)   # points in the turned camera's frame: X' = M X
    o2r = rig.osk_to_right
    return replace(rig, osk_to_right=Transform(M @ o2r.R, M @ o2r.t, o2r.src, o2r.dst)), reg


def shift_left_pp(rig: Rig, reg: Registration, axis: int, px: float) -> tuple[Rig, Registration]:
    """The left principal point moved by ``px`` along x (axis 0) or y (1)."""
    c = rig.left
    return replace(rig, left=c.with_params(cx=c.cx + (px if axis == 0 else 0.0),
                                           cy=c.cy + (px if axis == 1 else 0.0))), reg


def scale_arm(rig: Rig, reg: Registration, pct: float) -> tuple[Rig, Registration]:
    """The arm's radial scale changed by ``pct`` %."""
    return rig, replace(reg, r_scale=reg.r_scale * (1.0 + pct / 100.0))


def offset_arm(rig: Rig, reg: Registration, mm: float) -> tuple[Rig, Registration]:
    """The arm's radial offset changed by ``mm``."""
    return rig, replace(reg, dr_mm=reg.dr_mm + mm)


def turn_rig(rig: Rig, reg: Registration, deg: float) -> tuple[Rig, Registration]:
    """Both cameras turned by ``deg`` about OSKM Z through the left camera (the mast turned):
    the cameras' frame in OSKM moves, the test-object frame moves with it."""
    M = _rot(2, deg)
    c = (reg.osk_to_oskm @ rig.osk_to_left.inverse()).t
    T = Transform(M, c - M @ c, "oskm", "oskm")
    return rig, replace(reg, osk_to_oskm=T @ reg.osk_to_oskm)


CHANGES: dict[str, tuple[str, str, Callable[..., tuple[Rig, Registration]], tuple, np.ndarray]] = {
    "right_camera_rot_x": ("relative_orientation", "deg", turn_right_camera, (0,), np.geomspace(0.002, 0.5, 40)),
    "right_camera_rot_y": ("relative_orientation", "deg", turn_right_camera, (1,), np.geomspace(0.002, 0.5, 40)),
    "right_camera_rot_z": ("relative_orientation", "deg", turn_right_camera, (2,), np.geomspace(0.002, 0.5, 40)),
    "left_principal_point_x": ("interior_left", "px", shift_left_pp, (0,), np.geomspace(0.02, 5.0, 40)),
    "left_principal_point_y": ("interior_left", "px", shift_left_pp, (1,), np.geomspace(0.02, 5.0, 40)),
    "arm_radial_scale": ("kinematics", "%", scale_arm, (), np.geomspace(0.005, 3.0, 40)),
    "arm_radial_offset": ("kinematics", "mm", offset_arm, (), np.geomspace(0.05, 30.0, 40)),
    "rig_yaw_about_oskm_z": ("bsk_to_oskm", "deg", turn_rig, (), np.geomspace(0.002, 0.5, 40)),
}
"""kind → (group it shows in, unit, change function, its fixed arguments, sizes tried)."""


# --------------------------------------------------------------------------- reruns


def _values(rig: Rig, reg: Registration) -> dict[str, Any]:
    """Picklable group values: {group: (value, rotation, fixed)}; ``fixed``: the components this
    rerun held at a prior (a rerun may fix a radial term the nominal run estimated)."""
    return {g: (e.value, e.rotation, e.fixed) for g, e in rig_group_values(rig, reg).items()}


def rerun(k: int) -> dict[str, Any]:
    """One rerun (noise ``(seed, k)``) into ``<work>/runs/<k>/`` (orientation.json and
    registration.json kept, so that the figures can be recomputed without rerunning)."""
    setup: mc.Setup = mc._W["setup"]
    keep = setup.work / "runs" / str(k)
    if (keep / "registration.json").is_file():
        return {"k": k, "seconds": None, "dir": str(keep)}
    rng = np.random.default_rng([setup.seed, k])
    out = mc._W["wdir"] / "out"
    shutil.rmtree(out, ignore_errors=True)
    mc.perturb_marks(setup.nominal / "marks", out / "marks", rng, setup.dot_scale, setup.mark_scale,
                     setup.dot_tau_px, setup.dot_a)
    shutil.copy(setup.nominal / "detections.json", out / "detections.json")
    t0 = time.perf_counter()
    mc.run_chain(out)
    tmp = keep.with_name(f".{k}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for f in ("orientation.json", "registration.json"):
        shutil.copy(out / f, tmp / f)
    os.replace(tmp, keep)
    return {"k": k, "seconds": time.perf_counter() - t0, "dir": str(keep)}


def run_values(d: Path) -> dict[str, Any]:
    """The group values of one kept rerun, unchanged and under every change size."""
    rig, reg = load_rig(d / "orientation.json"), load_registration(d / "registration.json")
    changed = {kind: [_values(*fn(rig, reg, *args, float(s))) for s in sizes]
               for kind, (_g, _u, fn, args, sizes) in CHANGES.items()}
    return {"values": _values(rig, reg), "changed": changed}


def _estimate(nominal: GroupEstimate, v: tuple[np.ndarray, np.ndarray | None, tuple[bool, ...]]) -> GroupEstimate:
    """A rerun's estimate of a group: its own value, rotation and fixed components, the
    nominal session's covariance."""
    return replace(nominal, value=np.asarray(v[0], float), rotation=v[1], fixed=tuple(v[2]))


def _pair_rate(flag: np.ndarray) -> tuple[float, float]:
    """Rate of ``True`` over every pair ``i < j`` of an (n, n) symmetric flag matrix, and its
    jackknife standard error (each rerun left out in turn: the pairs share reruns, so they are
    not independent and a binomial error would be too small)."""
    n = flag.shape[0]
    f = np.triu(flag, 1).astype(float)
    total, pairs = f.sum(), n * (n - 1) / 2
    per = f.sum(axis=0) + f.sum(axis=1)
    loo = (total - per) / (pairs - (n - 1))
    se = float(np.sqrt((n - 1) / n * np.sum((loo - loo.mean()) ** 2)))
    return float(total / pairs), se


def false_alarms(runs: list[dict], nominal: dict[str, GroupEstimate], level: float) -> dict[str, Any]:
    """Per group, over every pair of reruns: the rate flagged at ``level`` (with its jackknife
    standard error) and at 0.05, and ``√mean(χ²/dof)``."""
    out: dict[str, Any] = {}
    n = len(runs)
    for g, e in nominal.items():
        if g == "dem_bias":
            continue
        p = np.ones((n, n))
        x2 = np.zeros((n, n))
        dof = 0
        for i, j in itertools.combinations(range(n), 2):
            t = change_test(_estimate(e, runs[i]["values"][g]), _estimate(e, runs[j]["values"][g]), level)
            p[i, j] = p[j, i] = t.p_value
            x2[i, j] = t.chi2 / t.dof if t.dof else 0.0
            dof = max(dof, t.dof)
        rate, se = _pair_rate(p < level)
        rate05, se05 = _pair_rate(p < 0.05)
        out[g] = {"pairs": n * (n - 1) // 2, "dof": dof, "rate": rate, "rate_se": se, "rate_at_0.05": rate05,
                  "rate_at_0.05_se": se05, "inflation": float(np.sqrt(np.sum(np.triu(x2, 1)) / (n * (n - 1) / 2))),
                  "within_x2": bool(level / 2 <= rate <= 2 * level)}
    return out


def _detection_pairs(n: int, k: int = 600, seed: int = 0) -> list[tuple[int, int]]:
    """Up to ``k`` distinct pairs of reruns, drawn once (the detection grid tests every change
    size on the same pairs)."""
    pairs = list(itertools.combinations(range(n), 2))
    if len(pairs) <= k:
        return pairs
    pick = np.random.default_rng(seed).choice(len(pairs), k, replace=False)
    return [pairs[int(q)] for q in np.sort(pick)]


def detection(runs: list[dict], nominal: dict[str, GroupEstimate], level: float, target: float = 0.95
              ) -> dict[str, Any]:
    """Per change kind: the detection rate in its group for each size, and the smallest size
    detected in ``target`` of the pairs (linear interpolation on the grid; None beyond it), on
    :func:`_detection_pairs`."""
    pairs = _detection_pairs(len(runs))
    out: dict[str, Any] = {}
    for kind, (g, unit, _fn, _args, sizes) in CHANGES.items():
        e = nominal[g]
        rates = []
        for si in range(len(sizes)):
            hit = [change_test(_estimate(e, runs[i]["values"][g]), _estimate(e, runs[j]["changed"][kind][si][g]),
                               level).flagged for i, j in pairs]
            rates.append(float(np.mean(hit)))
        rates_a = np.array(rates)
        smallest = None
        above = np.nonzero(rates_a >= target)[0]
        if above.size:
            k = int(above[0])
            if k == 0:
                smallest = float(sizes[0])
            else:
                r0, r1 = rates_a[k - 1], rates_a[k]
                smallest = float(sizes[k - 1] + (target - r0) / max(r1 - r0, 1e-9) * (sizes[k] - sizes[k - 1]))
        out[kind] = {"group": g, "unit": unit, "smallest_detected_95": smallest,
                     "sizes": [float(s) for s in sizes], "rates": rates}
    return out


def dem_bias_detection(nominal: dict[str, GroupEstimate], level: float, target: float = 0.95) -> float | None:
    """Smallest DEM-bias change detected in ``target`` of the pairs (1 dof, σ from the nominal
    session on both sides): the normal power solution ``(z_{1−α/2} + z_{target}) σ√2``."""
    from scipy.stats import norm
    e = nominal.get("dem_bias")
    if e is None:
        return None
    return float((norm.isf(level / 2) + norm.ppf(target)) * e.sigma[0] * np.sqrt(2.0))


def dem_bias_false_alarms(root: Path, level: float, n: int = 4000, seed: int = 0) -> dict[str, Any] | None:
    """False alarms of the DEM-bias test on unchanged pairs made by resampling one session's
    own (dense − manual) differences (``dem/compare.json``): each pair is two bootstrap draws
    of as many points, so both have the same true bias and the points' real, possibly
    non-Gaussian, scatter. Binomial standard error (the pairs are independent)."""
    cmp = root / "out" / "dem" / "compare.json"
    if not cmp.is_file():
        return None
    pts = read_json(cmp).get("dense_at_points", {}).get("points", {})
    d = np.array([float(v["dense_minus_point_mm"]) for v in pts.values() if v.get("dense_minus_point_mm") is not None])
    if d.size < 3:
        return None
    rng = np.random.default_rng(seed)

    def draw() -> GroupEstimate:
        g = dem_bias_group({"dense_at_points": {"points": {str(i): {"dense_minus_point_mm": float(v)}
                                                           for i, v in enumerate(rng.choice(d, d.size))}}})
        assert g is not None
        return g

    flags = np.array([change_test(draw(), draw(), level).flagged for _ in range(n)])
    rate = float(flags.mean())
    return {"pairs": n, "points": int(d.size), "rate": rate, "rate_se": float(np.sqrt(rate * (1 - rate) / n)),
            "within_x2": bool(level / 2 <= rate <= 2 * level)}


# --------------------------------------------------------------------------- the series


def series_figures(sessions: list[Path], level: float) -> dict[str, Any]:
    """Verdicts on the rendered series against the true changes (EXPECTED_GROUPS)."""
    recs = order_records([load_record(s) for s in sessions])
    summary, pairs = history_summary(recs, level=level)
    rows, ok = [], True
    for p in pairs:
        if p.kind != "consecutive":
            continue
        expect = EXPECTED_GROUPS.get((p.a, p.b))
        good = expect is not None and set(p.flagged) == expect
        ok &= good
        rows.append({"a": p.a, "b": p.b, "expected": sorted(expect or []), "flagged": p.flagged, "ok": good,
                     "lines": [t.line for t in p.tests.values() if t.flagged or p.a == "hist_a"],
                     "placement_all_mm": None if "all" not in p.placement_mm else
                     np.round(np.linalg.norm(p.placement_mm["all"], axis=1), 2).tolist()})
    return {"pairs": rows, "all_ok": ok}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200, help="Monte Carlo reruns")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--level", type=float, default=0.01)
    ap.add_argument("--no-series", action="store_true", help="skip the rendered series (uses hist_a only)")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    sessions = prepare(TEST_SERIES if not a.no_series else TEST_SERIES[:1])
    t_prep = time.perf_counter() - t0
    root = sessions[0]
    nominal_out = root / "out"
    nominal = load_record(root).groups
    orient = read_json(nominal_out / "orientation.json")
    regj = read_json(nominal_out / "registration.json")
    dot_a, dot_tau = mc.dot_variance(nominal_out)
    import hashlib
    key = hashlib.sha256((nominal_out / "orientation.json").read_bytes() + (nominal_out / "registration.json")
                         .read_bytes() + f"seed={a.seed}".encode()).hexdigest()[:12]
    work = ROOT / ".cache" / "history_bench" / key     # reruns kept: figures recomputed without rerunning
    work.mkdir(parents=True, exist_ok=True)
    setup = mc.Setup(root.resolve(), nominal_out.resolve(), work.resolve(),
                     load_session(root, check_images=False).manifest.survey.picks,
                     float(orient.get("sigma0", 1.0)), float(np.sqrt(regj.get("variance_factor", 1.0))), 0.0,
                     a.seed, dot_tau, dot_a)
    t1 = time.perf_counter()
    try:
        if a.workers > 1:
            for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ[v] = "1"
            with ProcessPoolExecutor(a.workers, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=mc.init_chain_worker, initargs=(setup, CHAIN)) as ex:
                runs = list(ex.map(rerun, range(a.n)))
        else:
            mc.init_chain_worker(setup, CHAIN)
            runs = [rerun(k) for k in range(a.n)]
    finally:
        for w in work.glob("worker_*"):
            shutil.rmtree(w, ignore_errors=True)
    t_runs = time.perf_counter() - t1
    secs = [r["seconds"] for r in runs if r["seconds"] is not None]
    runs = [run_values(Path(r["dir"])) for r in runs]
    res: dict[str, Any] = {
        "session": str(root), "n": a.n, "level": a.level, "seconds_prepare": t_prep, "seconds_reruns": t_runs,
        "seconds_per_rerun_median": float(np.median(secs)) if secs else None, "reruns_cached": a.n - len(secs),
        "scales": {"dots": setup.dot_scale, "dots_tau_px": dot_tau, "dots_a": dot_a, "marks": setup.mark_scale},
        "false_alarms": false_alarms(runs, nominal, a.level),
        "detection": detection(runs, nominal, a.level),
        "dem_bias_smallest_detected_95_mm": dem_bias_detection(nominal, a.level),
        "dem_bias_false_alarms": dem_bias_false_alarms(root, a.level),
        "groups": GROUPS,
    }
    if not a.no_series:
        res["series"] = series_figures(sessions, a.level)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
