"""Paired read/write functions for the pipeline's files (JSON, marks CSV, float TIFF)."""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import FORMAT
from pipeline.common.errors import InputFileError


def _clean(obj: Any) -> Any:
    """JSON-safe copy: numpy → Python, NaN/inf → None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_json(path: Path, data: dict[str, Any], session_id: str | None = None) -> None:
    """Write an output JSON (with ``format`` and ``session_id`` first), via a temp file + rename."""
    body: dict[str, Any] = {"format": FORMAT}
    if session_id is not None:
        body["session_id"] = session_id
    body.update(data)
    atomic_write_text(path, json.dumps(_clean(body), indent=1, allow_nan=False) + "\n")


def atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def read_json(path: Path, rel: str | None = None) -> dict[str, Any]:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputFileError(rel or str(path), "file is missing") from None
    except (OSError, ValueError) as exc:
        raise InputFileError(rel or str(path), f"cannot read JSON ({exc.__class__.__name__})") from None


DOT_COLUMNS = ["board", "i", "j", "x", "y", "sigma_px"]
MARK_COLUMNS = ["mark", "x", "y", "sigma_px"]


def write_dots_csv(path: Path, rows: Iterable[tuple[str, int, int, float, float, float]]) -> None:
    """``board,i,j,x,y,sigma_px`` (pixels, OpenCV convention)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(DOT_COLUMNS)
        for b, i, j, x, y, s in rows:
            w.writerow([b, int(i), int(j), f"{x:.4f}", f"{y:.4f}", f"{s:.4f}"])


def write_marks_csv(path: Path, rows: Iterable[tuple[str, float, float, float]]) -> None:
    """``mark,x,y,sigma_px``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(MARK_COLUMNS)
        for m, x, y, s in rows:
            w.writerow([m, f"{x:.4f}", f"{y:.4f}", f"{s:.4f}"])


def read_table_csv(path: Path) -> list[dict[str, str]]:
    """Rows of a CSV with a header (dots and arm marks)."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def write_float_tif(path: Path, arr: np.ndarray) -> None:
    """float32 (rows, cols) TIFF (NaN where unknown)."""
    import tifffile
    path.parent.mkdir(parents=True, exist_ok=True)
    tifffile.imwrite(path, np.asarray(arr, dtype=np.float32))


def read_float_tif(path: Path) -> np.ndarray:
    import tifffile
    return tifffile.imread(path).astype(np.float32)
