"""Parameters: presets (configs/presets/), the ``params`` command, and run.json's record of
every stage's resolved values."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import pipeline.engine.config as config
from pipeline.cli import main
from pipeline.common.errors import ConfigError
from pipeline.engine.config import effective_params, load_pipeline, load_preset, preset_names, stage_module


def test_shipped_presets_resolve():
    """fast and careful exist; every value they set is a known parameter of a known stage
    with the right type, and differs from what the run would use without them."""
    assert {"fast", "careful"} <= set(preset_names())
    base = effective_params()
    for name in ("fast", "careful"):
        eff = effective_params(preset=name)
        set_here = {(st, k) for st, ps in eff.items() for k, v in ps.items() if v.source == "preset"}
        assert set_here, name
        for st, k in set_here:
            assert eff[st][k].value != base[st][k].value, (name, st, k)


def test_fast_is_coarser_and_careful_is_finer():
    fast, careful, base = (effective_params(preset=p) for p in ("fast", "careful", None))
    assert fast["build_dem"]["coarsen"].value == 2 and base["build_dem"]["coarsen"].value == 1
    assert fast["build_dem"]["refine_iterations"].value < base["build_dem"]["refine_iterations"].value
    assert careful["build_dem"]["lr_scale"].value == 1 < base["build_dem"]["lr_scale"].value
    assert careful["build_dem"]["block_size"].value > base["build_dem"]["block_size"].value


def test_bad_presets_are_refused_naming_the_file(tmp_path: Path, monkeypatch):
    (tmp_path / "presets").mkdir()
    monkeypatch.setattr(config, "CONFIG_DIR", tmp_path)
    (tmp_path / "presets" / "typo.yaml").write_text("build_dem:\n  cell_mn: 10\n")
    with pytest.raises(ConfigError) as e:
        effective_params(preset="typo")
    assert e.value.where == "configs/presets/typo.yaml: build_dem.cell_mn"
    (tmp_path / "presets" / "wrongtype.yaml").write_text("build_dem:\n  refine_iterations: many\n")
    with pytest.raises(ConfigError) as e:
        effective_params(preset="wrongtype")
    assert e.value.where == "configs/presets/wrongtype.yaml: build_dem.refine_iterations"
    (tmp_path / "presets" / "nostage.yaml").write_text("build_dtm:\n  cell_mm: 10\n")
    with pytest.raises(ConfigError) as e:
        load_pipeline(None, load_preset("nostage"))
    assert e.value.where == "configs/presets/nostage.yaml: build_dtm"
    with pytest.raises(ConfigError) as e:
        load_preset("../pipeline")
    assert "no preset file" in e.value.what


def _cli(capsys, *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_params_command(minimal_session: Path, capsys):
    code, out, err = _cli(capsys, "params", str(minimal_session), "--preset", "fast")
    assert code == 0, err
    assert "  coarsen: 2  # preset" in out
    assert "  block_size: 3  # default" in out
    code, out, err = _cli(capsys, "params", str(minimal_session), "--json")
    assert code == 0, err
    assert json.loads(out)["build_dem"]["cell_mm"] == 5.0
    code, out, err = _cli(capsys, "params", str(minimal_session), "--preset", "nope")
    assert code == 2 and err.strip().splitlines()[-1].startswith("error: --preset nope: no preset")


def test_run_json_records_resolved_parameters(minimal_session: Path, capsys):
    """After a run, run.json holds every parameter value of each stage that ran (defaults
    included), and ``params`` shows where the effective values differ from it."""
    _cli(capsys, "run", str(minimal_session), "--only", "detect_marks", "--preset", "fast")
    rj = json.loads((minimal_session / "out" / "run.json").read_text())
    assert rj["preset"] == "fast"
    rec = rj["stages"]["detect_marks"]
    assert rec["params"] == {k: v.value for k, v in effective_params(preset="fast")["detect_marks"].items()}
    code, out, err = _cli(capsys, "params", str(minimal_session))
    assert "  rays_per_px: 1.0  # default; last run: 0.5" in out
    # the recorded values are what the stage's Params would be built from: a lock file
    mod = stage_module(load_pipeline(None, load_preset("fast")).stages["detect_marks"])
    assert mod.Params(**rec["params"]).model_dump(mode="json") == rec["params"]
