"""detect_marks.Params: the detector's fields come from pipeline.photogrammetry.marks.DetectorParams (one
place for the defaults), configs can override each of them, bad values are refused with the
field's name, and the declared values are what the cache key hashes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml
from pydantic import ValidationError

from pipeline.engine.config import load_pipeline, stage_module, stage_params
from pipeline.common.errors import ConfigError
from pipeline.engine.hashing import params_hash
from pipeline.photogrammetry.marks import DetectorParams
from stages.detect_marks import Params


def test_fields_and_defaults_come_from_the_dataclass():
    """Every DetectorParams field is a Params field with the dataclass's default, and
    Params().detector() is the default detector."""
    fields = {f.name: f.default for f in dataclasses.fields(DetectorParams)}
    for name, default in fields.items():
        assert name in Params.model_fields, name
        assert Params.model_fields[name].default == default, name
    assert Params().detector() == DetectorParams()
    assert {"prefit_cameras", "prefit_k3", "overlay_max_side"} <= set(Params.model_fields)


def _pipeline_with(tmp_path: Path, params: dict) -> Path:
    """configs/pipeline.yaml with ``params`` as detect_marks' parameters, written to ``tmp_path``."""
    decl = yaml.safe_load((Path(__file__).resolve().parents[2] / "configs" / "pipeline.yaml").read_text())
    decl["stages"]["detect_marks"]["params"] = params
    path = tmp_path / "pipeline.yaml"
    path.write_text(yaml.safe_dump(decl))
    return path


def test_yaml_override_reaches_the_detector(tmp_path):
    """A value in configs/pipeline.yaml reaches DetectorParams and changes the params hash."""
    pl = load_pipeline(_pipeline_with(tmp_path, {"edge_window": 0.6, "min_rays": 40, "prefit_k3": True}))
    s = pl.stages["detect_marks"]
    p = stage_params(s, stage_module(s))
    assert p.detector().edge_window == 0.6 and p.detector().min_rays == 40 and p.prefit_k3
    assert params_hash(p) != params_hash(Params())
    assert params_hash(p) == params_hash(Params(edge_window=0.6, min_rays=40, prefit_k3=True))


@pytest.mark.parametrize("params, field", [({"edge_window": "fast"}, "edge_window"),
                                           ({"no_such_field": 1}, "no_such_field")])
def test_bad_override_is_refused_naming_the_field(tmp_path, params, field):
    pl = load_pipeline(_pipeline_with(tmp_path, params))
    s = pl.stages["detect_marks"]
    with pytest.raises(ConfigError) as exc:
        stage_params(s, stage_module(s))
    assert f"stages.detect_marks.params.{field}" in exc.value.where


def test_params_are_frozen():
    """Stage parameters cannot be changed after construction."""
    with pytest.raises(ValidationError, match="frozen"):
        Params().edge_window = 1.0  # type: ignore[misc]
