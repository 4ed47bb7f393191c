"""The report's typed blocks (tables, figures, notes, folded details) and sections.

A section builder returns a :class:`Section` holding blocks; the templates
(``reports/_blocks.html.j2``) draw them. Text is escaped by the template engine.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

Block = dict[str, Any]


def fmt(v: Any, digits: int = 4) -> str:
    """Cell text: numbers with sensible precision, ``—`` for None/NaN."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            return "—"
        a = abs(f)
        if a == 0:
            return "0"
        if a >= 1e5 or a < 1e-3:
            return f"{f:.{digits - 1}e}"
        if a >= 100:
            return f"{f:.1f}"
        if a >= 1:
            return f"{f:.{digits - 1}f}"
        return f"{f:.{digits}f}"
    if isinstance(v, (list, tuple)) and len(v) <= 6 and all(isinstance(x, (int, float)) or x is None for x in v):
        return "[" + ", ".join(fmt(x) for x in v) + "]"
    if isinstance(v, (dict, list, tuple)):
        s = json.dumps(v, default=str)
        return s if len(s) <= 160 else s[:157] + "…"
    return str(v)


def cell(text: Any, cls: str = "", data: str = "") -> dict[str, str]:
    """A table cell with a CSS class (``pass``, ``fail``, ``num``, ``muted``) and an optional
    ``data-v`` attribute (machine-readable value, e.g. a verdict)."""
    return {"text": text if isinstance(text, str) else fmt(text), "cls": cls, "data": data}


def verdict_cell(v: str | None) -> dict[str, str]:
    v = v or "unknown"
    return cell(v.upper(), {"pass": "pass", "fail": "fail"}.get(v, "muted"), v)


def table(title: str, columns: Sequence[str], rows: Iterable[Sequence[Any]], note: str = "",
          numeric: bool = True, id: str = "") -> Block:
    """A table; plain values are formatted with :func:`fmt` (numbers right-aligned)."""
    out = []
    for r in rows:
        out.append([c if isinstance(c, dict) else cell(c, "num" if numeric and isinstance(c, (int, float, np.number))
                                                        and not isinstance(c, bool) else "") for c in r])
    return {"kind": "table", "title": title, "columns": list(columns), "rows": out, "note": note, "id": id}


def kv(title: str, items: Iterable[tuple[str, Any]], note: str = "") -> Block:
    return table(title, ["quantity", "value"], [(k, v) for k, v in items], note)


def figure(title: str, uri: str, reading: str = "", alt: str = "", width: str = "") -> Block:
    """A figure with its one-line reading (what to look at, units)."""
    return {"kind": "figure", "title": title, "uri": uri, "caption": reading, "alt": alt or title, "width": width}


def row(*blocks: Block) -> Block:
    """Blocks side by side (two or three figures)."""
    return {"kind": "row", "blocks": [b for b in blocks if b]}


def gallery(title: str, items: list[tuple[str, str]], note: str = "") -> Block:
    return {"kind": "gallery", "title": title, "items": [{"uri": u, "caption": c} for u, c in items], "note": note}


def note(text: str, level: str = "info") -> Block:
    """A paragraph (level ``info``, ``warn``, ``error``)."""
    return {"kind": "note", "text": text, "level": level}


def no_figure(title: str, why: str) -> Block:
    """What replaces a figure without data: one line saying why."""
    return note(f"{title}: no figure — {why}.", "muted")


def listing(title: str, lines: Sequence[str], level: str = "warn") -> Block:
    return {"kind": "list", "title": title, "items": list(lines), "level": level}


def pre(title: str, text: str) -> Block:
    return {"kind": "pre", "title": title, "text": text}


def heatmap(title: str, names: Sequence[str], cells: list[list[tuple[str, str]]], note: str = "") -> Block:
    """A correlation matrix drawn as a coloured HTML table (no image to render)."""
    return {"kind": "heatmap", "title": title, "names": list(names), "cells": cells, "note": note}


def details(title: str, blocks: Sequence[Block]) -> Block:
    """Blocks folded in a closed ``<details>``."""
    return {"kind": "details", "title": title, "blocks": [b for b in blocks if b]}


def raw_json(title: str, obj: Any, limit: int = 200_000, path: Any = None) -> Block:
    """The raw JSON of an artifact, folded; long matrices are cut. With ``path`` (the file the
    artifact was read from) the file's own text is shown, as written (the pipeline writes
    ``json.dumps(…, indent=1)``: the same text as ``obj``'s dump, without dumping it again);
    ``obj`` when the file cannot be read."""
    text = None
    if path is not None:
        try:
            text = Path(path).read_text(encoding="utf-8").rstrip("\n")
        except (OSError, UnicodeDecodeError):
            text = None
    if text is None:
        text = json.dumps(obj() if callable(obj) else obj, indent=1, default=str)
    if len(text) > limit:
        text = text[:limit] + f"\n… ({len(text) - limit} more characters in the file)"
    return details(title, [pre("", text)])


@dataclass
class Section:
    """One stage's part of the page (or the first screen)."""

    id: str
    title: str
    stages: list[str]
    blocks: list[Block] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    reading: str = ""
    """One line under the title: what this section says about the session."""
    status: str = "ok"        # ok | partial | missing | failed
