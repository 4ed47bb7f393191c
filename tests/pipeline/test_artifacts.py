"""Typed artifacts (pipeline/artifacts): round trips, the extra-key policy, the spec's
mandatory fields, and the per-target verdict rule."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from pipeline import FORMAT
from pipeline.artifacts import (SCHEMAS, DemCompare, DemMeta, Detections, Evaluation, Lazma, MetricsSummary,
                                Orientation, Registration, RunState, StageMetrics, Targets, overall_verdict,
                                read_artifact, read_lazma, read_orientation, read_targets, target_verdict,
                                write_artifact)
from pipeline.common.errors import InputFileError

T = {"R": np.eye(3), "t": np.array([1.0, 2.0, 3.0])}
CAM = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.5, "cx": 31.5, "cy": 23.5, "dist": np.zeros(5)}
CMD = {"az_deg": 10.0, "r_mm": 700.0, "h_mm": -500.0}

EXAMPLES = {
    Orientation: {"cameras": {"left": CAM, "right": CAM}, "left_to_right": T, "bsk_to_osk": T, "osk_to_left": T,
                  "osk_to_right": T, "to_left_to_osk": T, "to_center_to_osk": T, "baseline_mm": np.float64(200.0),
                  "parameters": [{"name": "left.fx", "value": 50.0, "sigma": 0.1, "unit": "px"}],
                  "rms_px": 0.04, "n_observations": np.int64(1678), "n_rejected": 0,
                  "rig_covariance": {"names": ["a", "b"], "matrix": np.eye(2)},
                  "x_variance_model": {"a": 1.0}},
    Registration: {"osk_to_oskm": T, "kinematic_error": {"r_scale": 1.006, "dr_mm": 0.45, "estimated": {"r_scale": True}},
                   "poses": [{"name": "pose_01", "command": CMD, "used": True,
                              "residual_mm": {"xyz": [0.1, -0.2, 0.0], "norm": 0.22}}], "rms_mm": 1.2},
    Targets: {"targets": {"T1": {"source": "picks", "xyz_oskm": [1.0, 2.0, 3.0], "cov_oskm": np.eye(3),
                                 "command": CMD, "reachable": True, "placement_radius_3sigma_mm": 3.6,
                                 "verdict": "pass", "raw": {"xyz_oskm": [1.1, 2.0, 3.0]}},
                          "T2": {"source": "dem", "xyz_oskm": None, "command": None, "reachable": False,
                                 "reason": "outside the DEM", "verdict": "unreachable"}},
              "kinematic_compensation": {"r_scale": 1.0, "dr_mm": 0.0}, "requirement_mm": 15.0},
    Lazma: {"image_shift_px": [-8.0, 0.9], "offset_oskm_mm": [-7.5, 0.6], "final_command": CMD, "sigma_mm": 0.02,
            "matched_points": {"reference_px": [[1.0, 2.0]], "control_px": [[3.0, 4.0]]}, "roi_px": [1, 2, 3, 4]},
    DemMeta: {"origin_mm": [-697.5, 302.5], "cell_mm": 5.0, "shape": [180, 220], "frame": "oskm",
              "flags": {"file": "dem_flags.tif", "bits": {"1": "shadow: …"}}},
    DemCompare: {"n_manual_points": 2, "dense_at_points": {"n": 2, "rms": 1.0, "points": {
        "M1": {"xyz_oskm": [0.0, 0.0, 0.0], "dense_z_mm": None, "dense_minus_point_mm": None}}}},
    Detections: {"images": {"calibration/a/left.png": {"rel": "calibration/a/left.png", "kind": "calibration",
                                                       "side": "left", "boards": {"floor": {"accepted": True,
                                                                                            "n_dots": 63}},
                                                       "rejected": [{"kind": "dot", "board": "floor", "i": 1, "j": 2,
                                                                     "reason": "too small"}]}}},
    StageMetrics: {"stage": "orient", "seconds": 1.5, "metrics": {"rms_px": 0.04}, "verdicts": {},
                   "warnings": ["w"], "details": {"any": [1, 2]}},
    MetricsSummary: {"orient.rms_px": 0.04, "verdict.target": "pass", "warnings.count": 0},
    RunState: {"stages": {"orient": {"status": "ran", "reason": "", "seconds": 1.0}}, "warnings": []},
    Evaluation: {"targets": {"per_target": {"T1": {"err_mm": 1.0}}, "err_mm.max": 1.0},
                 "headline": {"target_err_max_mm": {"value": 1.0, "goal": "≤ 5 mm", "verdict": "meets"}}},
}


@pytest.mark.parametrize("cls", list(EXAMPLES), ids=lambda c: c.__name__)
def test_round_trip(cls, tmp_path):
    """build (numpy allowed) → write → read gives the same model and the same JSON, with the
    spec's header (format, session_id) first."""
    m = cls.build(EXAMPLES[cls], "s-1")
    p = tmp_path / "a.json"
    write_artifact(p, m)
    raw = json.loads(p.read_text())
    assert list(raw)[:2] == ["format", "session_id"] and raw["format"] == FORMAT and raw["session_id"] == "s-1"
    back = read_artifact(cls, p)
    assert back == m
    write_artifact(tmp_path / "b.json", back)
    assert json.loads((tmp_path / "b.json").read_text()) == raw


def test_writer_refuses_undeclared_keys_and_allows_extensions():
    with pytest.raises(ValidationError, match="undeclared keys"):
        Lazma.build({**EXAMPLES[Lazma], "offset_mm": [1, 2]})
    with pytest.raises(ValidationError, match="undeclared keys"):      # nested records too
        Targets.build({"targets": {"T1": {**EXAMPLES[Targets]["targets"]["T1"], "sigma": 1.0}}})
    assert Lazma.build({**EXAMPLES[Lazma], "x_note": "free"}).model_extra == {"x_note": "free"}


def test_write_revalidates_a_mutated_model(tmp_path):
    m = Lazma.build(EXAMPLES[Lazma], "s")
    bad = m.model_copy(update={"sigma_mm": "not a number"})
    with pytest.raises(ValidationError):
        write_artifact(tmp_path / "l.json", bad)
    assert not (tmp_path / "l.json").exists()


def test_reader_ignores_unknown_keys(tmp_path):
    p = tmp_path / "lazma.json"
    p.write_text(json.dumps({"format": FORMAT, "session_id": "s", **EXAMPLES[Lazma], "method_offsets": {"a": 1}}))
    lz = read_lazma(p)
    assert lz.offset_oskm_mm == [-7.5, 0.6] and lz.model_extra == {"method_offsets": {"a": 1}}


@pytest.mark.parametrize("key", ["cameras", "left_to_right", "bsk_to_osk", "osk_to_left", "osk_to_right",
                                 "baseline_mm", "parameters", "rms_px", "n_observations", "n_rejected"])
def test_orientation_spec_fields_are_mandatory(key, tmp_path):
    d = Orientation.build(EXAMPLES[Orientation], "s").model_dump(mode="json", exclude_unset=True)
    d.pop(key)
    p = tmp_path / "orientation.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputFileError) as e:
        read_orientation(p)
    assert e.value.where == f"orientation.json: {key}"


@pytest.mark.parametrize("cls, key", [(Lazma, "final_command"), (Lazma, "image_shift_px"), (Lazma, "sigma_mm"),
                                      (Targets, "targets"), (DemMeta, "origin_mm"), (DemMeta, "shape"),
                                      (Registration, "osk_to_oskm")])
def test_spec_fields_are_mandatory(cls, key, tmp_path):
    d = cls.build(EXAMPLES[cls], "s").model_dump(mode="json", exclude_unset=True)
    d.pop(key)
    p = tmp_path / "a.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputFileError) as e:
        read_artifact(cls, p)
    assert e.value.where.endswith(f": {key}")


def test_reader_names_a_mistyped_field(tmp_path):
    d = Targets.build(EXAMPLES[Targets], "s").model_dump(mode="json", exclude_unset=True)
    d["targets"]["T1"]["command"]["r_mm"] = "far"
    p = tmp_path / "targets.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputFileError) as e:
        read_targets(p)
    assert e.value.where == "targets.json: targets.T1.command.r_mm"


def test_reader_refuses_another_format(tmp_path):
    p = tmp_path / "lazma.json"
    p.write_text(json.dumps({"format": "stereo-session/2", **EXAMPLES[Lazma]}))
    with pytest.raises(InputFileError, match="is not"):
        read_lazma(p)


def test_positions_are_checked_as_transforms():
    with pytest.raises(ValidationError):
        Orientation.build({**EXAMPLES[Orientation], "to_right_to_osk": {"R": "eye"}})
    o = Orientation.build(EXAMPLES[Orientation])
    assert sorted(o.position_to_osk()) == ["to_center", "to_left"]


def test_target_verdicts():
    tg = Targets.build(EXAMPLES[Targets]).targets
    assert target_verdict(tg["T1"], 15.0) == "pass" and target_verdict(tg["T1"], 3.0) == "fail"
    assert target_verdict(tg["T2"], 15.0) == "unreachable"
    assert overall_verdict(tg, 15.0) == "pass" and overall_verdict(tg, 3.0) == "fail"
    assert overall_verdict({"T2": tg["T2"]}, 15.0) == "fail"          # nothing reachable


def test_real_run_files_read_and_rewrite_identically(sample_run: Path, tmp_path):
    """Every JSON artifact of a real bench_small run reads with its schema, and writing the model
    back gives the same JSON (no key lost, none added); the per-target verdicts are what the
    stage's verdict is made of."""
    paths = {"detections": "detections.json", "orientation": "orientation.json",
             "registration": "registration.json", "dem_meta": "dem/dem.json", "dem_compare": "dem/compare.json",
             "targets": "targets.json", "lazma": "lazma.json"}
    assert set(paths) == set(SCHEMAS)
    for name, rel in paths.items():
        m = read_artifact(SCHEMAS[name], sample_run / rel)
        assert not m.model_extra or all(k.endswith("_to_osk") for k in m.model_extra), (name, m.model_extra)
        write_artifact(tmp_path / "x.json", m)
        assert json.loads((tmp_path / "x.json").read_text()) == json.loads((sample_run / rel).read_text()), name
    tg = read_targets(sample_run / "targets.json")
    stage = read_artifact(StageMetrics, sample_run / "metrics" / "compute_targets.json")
    assert stage.verdicts["target"] == overall_verdict(tg.targets, tg.requirement_mm)
    for f in ["metrics.json", "evaluation.json", "run.json"] + [f"metrics/{p.name}" for p in
                                                               (sample_run / "metrics").glob("*.json")]:
        cls = {"metrics.json": MetricsSummary, "evaluation.json": Evaluation, "run.json": RunState}.get(f, StageMetrics)
        read_artifact(cls, sample_run / f)
