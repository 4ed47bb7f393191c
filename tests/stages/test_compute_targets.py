"""Stage compute_targets on bench_small: fed orientation and registration (see
test_register_arm), the session's own operator picks, errors scored against truth."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.common.io import read_json
from pipeline.photogrammetry.kinematics import Command, command_to_oskm
from stages.build_dem import Params as build_dem_params
from tests.stages.test_register_arm import feed, run_stage

INPUTS = ["session:survey", "orientation", "registration", "dem", "dem_meta"]


def truth(session_root: Path) -> dict:
    return json.loads((session_root / "truth" / "truth.json").read_text())


def realized(cmd: dict, kin: dict) -> np.ndarray:
    """Where the simulated arm puts the GZU centre for a command (OSKM, mm)."""
    return command_to_oskm(Command(cmd["az_deg"], cmd["r_mm"] * kin["r_scale"] + kin["dr_mm"], cmd["h_mm"]))


@pytest.fixture(scope="module")
def fed_targets(bench_small_session: Path, tmp_path_factory) -> tuple[Path, object]:
    """Fed out/ with the simulator's DEM standing in for build_dem, then compute_targets."""
    out = feed(bench_small_session, tmp_path_factory.mktemp("fed_tg") / "out")
    (out / "dem").mkdir(exist_ok=True)
    shutil.copy(bench_small_session / "truth" / "dem_truth.tif", out / "dem" / "dem.tif")
    # the truth grid with build_dem's least height σ of a pick (what build_dem writes in dem.json)
    meta = {**read_json(bench_small_session / "truth" / "dem_truth.json"),
            "pick_sigma_floor_mm": build_dem_params().pick_sigma_floor_mm}
    (out / "dem" / "dem.json").write_text(json.dumps(meta))
    res = run_stage("compute_targets", bench_small_session, out, INPUTS, ["targets"])
    return out, res


def errors(out: Path, session_root: Path, source: str, key: str = "xyz_oskm") -> dict[str, float]:
    est = read_json(out / "targets.json")["targets"]
    t = truth(session_root)["targets"]
    return {k: float(np.linalg.norm(np.asarray(e[key] if key in e else e["raw"][key]) - t[k]["xyz_oskm"]))
            for k, e in est.items() if e["source"] == source and e.get("xyz_oskm") is not None}


def test_pick_targets_accuracy(fed_targets, bench_small_session: Path):
    """Refined pick targets: 3-D error in OSKM ≤ 2.5 mm RMS and ≤ 4 mm max; all refined."""
    out, res = fed_targets
    err = np.array(list(errors(out, bench_small_session, "picks").values()))
    assert len(err) == 5 and res.metrics["n_refined"] == 5
    assert np.sqrt(np.mean(err ** 2)) <= 2.5 and err.max() <= 4.0


def test_refinement_beats_raw(fed_targets, bench_small_session: Path):
    """Refinement along the epipolar line lowers the RMS error below the raw picks'."""
    out, _ = fed_targets
    est = read_json(out / "targets.json")["targets"]
    t = truth(bench_small_session)["targets"]
    raw = [np.linalg.norm(np.asarray(e["raw"]["xyz_oskm"]) - t[k]["xyz_oskm"]) for k, e in est.items()
           if e["source"] == "picks"]
    ref = list(errors(out, bench_small_session, "picks").values())
    assert np.sqrt(np.mean(np.square(ref))) < np.sqrt(np.mean(np.square(raw)))


def test_command_miss_through_true_kinematics(fed_targets, bench_small_session: Path):
    """Commands (radial error compensated) put the simulated arm's GZU within 4 mm of each target."""
    out, _ = fed_targets
    est = read_json(out / "targets.json")["targets"]
    tr = truth(bench_small_session)
    miss = [np.linalg.norm(realized(e["command"], tr["kinematic_error"]) - tr["targets"][k]["xyz_oskm"])
            for k, e in est.items() if e.get("command")]
    assert len(miss) == 8 and max(miss) <= 4.0


def test_sigma_consistent_with_errors(fed_targets, bench_small_session: Path):
    """Normalized target errors (Mahalanobis per degree of freedom: 3 for a pick, 1 for a DEM
    pick, whose x, y are exact) have RMS in [0.5, 2] (the issue's goal), none above 4.5."""
    from pipeline.qa.evaluate import _normalized_error
    out, _ = fed_targets
    est = read_json(out / "targets.json")["targets"]
    t = truth(bench_small_session)["targets"]
    z = {k: _normalized_error(np.asarray(e["xyz_oskm"]) - t[k]["xyz_oskm"], np.asarray(e["cov_oskm"]))
         for k, e in est.items() if e.get("cov_oskm") is not None}
    assert len(z) == 8, z
    v = np.array(list(z.values()))
    assert 0.5 <= np.sqrt(np.mean(v ** 2)) <= 2.0 and v.max() <= 4.5, z


def test_dem_targets(fed_targets, bench_small_session: Path):
    """DEM picks take their height from the DEM: within 1 mm of the surface."""
    out, _ = fed_targets
    err = errors(out, bench_small_session, "dem")
    assert len(err) == 3 and max(err.values()) < 1.0


def test_targets_json_contract(fed_targets):
    """Each target carries the spec keys, a PSD covariance and a reason when unreachable; verdict set."""
    out, res = fed_targets
    est = read_json(out / "targets.json")["targets"]
    for k, e in est.items():
        for key in ("xyz_bsk", "xyz_osk", "xyz_oskm", "cov_oskm", "command", "reachable", "source", "raw"):
            assert key in e, (k, key)
        assert np.min(np.linalg.eigvalsh(np.asarray(e["cov_oskm"]))) >= -1e-9
        assert e["reachable"] or e["reason"]
    assert res.verdicts["target"] in ("pass", "fail")


def test_without_dem_dem_picks_fail_with_reason(fed_targets, bench_small_session: Path, tmp_path: Path):
    """Without the DEM inputs, each DEM pick is unreachable with a reason; picks still solve."""
    src, _ = fed_targets
    out = tmp_path / "out"
    shutil.copytree(src, out, ignore=shutil.ignore_patterns("dem"))
    run_stage("compute_targets", bench_small_session, out, INPUTS, ["targets"], refine=False)
    est = read_json(out / "targets.json")["targets"]
    dem = [e for e in est.values() if e["source"] == "dem"]
    assert dem and all(not e["reachable"] and "DEM" in e["reason"] and e["xyz_oskm"] is None for e in dem)
    assert all(e["xyz_oskm"] is not None for e in est.values() if e["source"] == "picks")


def test_non_corresponding_pick_is_flagged(fed_targets, bench_small_session: Path, tmp_path: Path):
    """A pick pair whose right point is 15 px off the epipolar line is flagged, not triangulated."""
    src, _ = fed_targets
    sess = tmp_path / "session"
    shutil.copytree(bench_small_session, sess, ignore=shutil.ignore_patterns("out", "calibration", "registration"))
    lines = (sess / "survey" / "picks.csv").read_text().splitlines()
    head, first = lines[0], lines[1].split(",")
    first[5] = f"{float(first[5]) + 15.0:.4f}"
    (sess / "survey" / "picks.csv").write_text("\n".join([head, ",".join(first)] + lines[2:]) + "\n")
    out = tmp_path / "out"
    shutil.copytree(src, out)
    run_stage("compute_targets", sess, out, INPUTS, ["targets"])
    e = read_json(out / "targets.json")["targets"][first[0]]
    assert e["flagged"] == "epipolar" and e["xyz_oskm"] is None and not e["reachable"]
    assert "do not correspond" in e["reason"]


def test_real_pipeline_targets(sample_run: Path):
    """End to end on bench_small: target error ≤ 4 mm RMS, ≤ 7 mm max; command miss ≤ 8 mm max."""
    ev = read_json(sample_run / "evaluation.json")["targets"]
    assert ev["err_mm.rms"] <= 4.0 and ev["err_mm.max"] <= 7.0
    assert ev["command_miss_mm.max"] <= 8.0


def test_cov_parts_add_up(fed_targets):
    """The covariance split by source adds up to cov_oskm (rig, registration, fixed radial terms,
    click, matching)."""
    out, _ = fed_targets
    for k, e in read_json(out / "targets.json")["targets"].items():
        if e["source"] == "picks":
            total = sum(np.asarray(v) for v in e["cov_parts_oskm"].values())
            assert np.allclose(total, e["cov_oskm"], rtol=1e-9, atol=1e-12), k
            assert set(e["cov_parts_oskm"]) >= {"rig", "registration", "picks", "matching"}
