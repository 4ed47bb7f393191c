"""Stage parameters generated from library settings dataclasses (pipeline.engine.stage.dataclass_params)."""
from __future__ import annotations

import dataclasses

import pytest
from pydantic import ValidationError

from pipeline.engine.stage import dataclass_params, settings
from pipeline.photogrammetry.dem import DemParams
from pipeline.photogrammetry.dem.dense import MatchParams


@dataclasses.dataclass(frozen=True)
class A:
    x: float = 1.0
    n: int = 3


@dataclasses.dataclass(frozen=True)
class B:
    y: tuple[float, float] = (0.5, 2.0)


def test_fields_types_and_defaults_come_from_the_dataclasses():
    P = dataclass_params("P", A, B, defaults={"n": 7})
    p = P()
    assert (p.x, p.n, p.y) == (1.0, 7, (0.5, 2.0))
    assert settings(A, P(x=2.5)) == A(2.5, 7)
    with pytest.raises(ValidationError):
        P(n="many")
    with pytest.raises(ValidationError):
        P(z=1)  # unknown keys are refused
    with pytest.raises(ValidationError):
        p.x = 3.0  # frozen


def test_clashes_and_unknown_defaults_are_refused():
    with pytest.raises(TypeError, match="more than one"):
        dataclass_params("P", A, A)
    with pytest.raises(TypeError, match="unknown fields"):
        dataclass_params("P", A, defaults={"q": 1})


def test_build_dem_ships_the_library_defaults_but_one():
    from stages.build_dem import Params, match_params
    p = Params()
    assert settings(DemParams, p) == DemParams()
    assert match_params(p) == dataclasses.replace(MatchParams(), lr_scale=2)
    assert match_params(Params(block_size=5)).block_size == 5
