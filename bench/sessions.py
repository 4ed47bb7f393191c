"""Working copies of rendered sessions for the benchmarks (shared by run_bench and robustness)."""

from __future__ import annotations

import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WORK = ROOT / ".cache" / "bench_runs"
"""Where the benchmarks run their sessions (never in the render cache itself)."""


def prepare(name: str, seed: int | None, label: str | None = None) -> Path:
    """A fresh copy (without out/) of a rendered session under WORK/<label>, rendered on first use.

    Parameters
    ----------
    name : str
        A scene name (``sample_sessions/<name>``) or a scene file.
    seed : int, optional
        The scene's seed (default: its own).
    label : str, optional
        The copy's folder name (default ``name`` or ``name-s<seed>``).
    """
    from simulator import ensure_session
    src = Path(ensure_session(name, seed=seed))
    dst = WORK / (label or (f"{name}-s{seed}" if seed is not None else name))
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("out"))
    return dst
