"""Named random streams derived from one session seed.

Each part of a render (terrain, picks, sensor noise of one image, ...) draws
from its own stream, ``stream(seed, "name")``, so adding a draw in one part
never changes another part, and the same scene and seed give the same bytes.
"""
from __future__ import annotations

import zlib

import numpy as np

__all__ = ["stream"]


def stream(seed: int, name: str) -> np.random.Generator:
    """A numpy Generator for the named stream of ``seed`` (stable across runs and platforms)."""
    key = zlib.crc32(name.encode("utf-8"))
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), key])))
