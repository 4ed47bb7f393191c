"""Reading a session's files safely: paths that stay inside the session folder, YAML without
duplicate keys or alias bombs, and the picks CSVs (``survey/picks.csv``, ``survey/dem_picks.csv``)
as typed records. Every refusal names the file (and line) or the manifest field."""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from pipeline.common.errors import InputFileError, ManifestError, SessionError
from pipeline.photogrammetry.geometry import Camera
from pipeline.session.models import ID_RE, MANIFEST, MAX_CSV_BYTES, MAX_CSV_ROWS, MAX_YAML_NODES


@dataclass(frozen=True)
class Pick:
    """One operator pick (``survey/picks.csv``): pixel pair, OpenCV convention."""

    id: str
    kind: str
    left: tuple[float, float]
    right: tuple[float, float]


@dataclass(frozen=True)
class DemPick:
    """A target picked on the DEM (``survey/dem_picks.csv``): OSKM X, Y (mm)."""

    id: str
    kind: str
    x_oskm: float
    y_oskm: float


def safe_path(root: Path, rel: str, field_name: str | None = None) -> Path:
    """Resolve a path of the session; it must be relative and stay inside the session (symlinks too).

    Parameters
    ----------
    root : Path
        The session folder.
    rel : str
        The path, relative to ``root``.
    field_name : str, optional
        The manifest field that gave the path (its refusals name ``session.yaml: <field>``);
        None for a path of the layout (``calibration/<position>/left.png``): its refusals name the path.

    Raises
    ------
    ManifestError, InputFileError
        An absolute path, ``..``, a backslash, or a symlink that leaves the session folder.
    """
    def refuse(what: str) -> SessionError:
        return ManifestError(f"{MANIFEST}: {field_name}", what) if field_name else InputFileError(rel, what)

    if not isinstance(rel, str) or not rel:
        raise refuse("path must be a non-empty string")
    p = Path(rel)
    if p.is_absolute() or rel.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", rel):
        raise refuse(f"path {rel!r} is absolute")
    if ".." in p.parts:
        raise refuse(f"path {rel!r} leaves the session folder")
    if "\\" in rel:
        raise refuse(f"path {rel!r} has a backslash: paths are separated by /")
    full = root / p
    real_root = root.resolve()
    if full.exists() or full.is_symlink():
        real = full.resolve()
        if real != real_root and real_root not in real.parents:
            raise refuse(f"path {rel!r} leaves the session folder (symlink)" if field_name else
                         "a symlink (or a folder on its path) that leaves the session folder")
    return full


class _ManifestLoader(yaml.SafeLoader):
    """PyYAML's safe loader without the implicit timestamp type: ``taken_at`` (and any other
    date-like value) stays the text the operator wrote, so the schema checks it as text."""


class _FastManifestLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):  # type: ignore[misc]
    """:class:`_ManifestLoader` on LibYAML's parser where PyYAML has it: the same nodes for 7× less
    CPU (17 → 2.5 ms on bench_small's session.yaml); its syntax errors say less, so a document it
    refuses is parsed again by the Python one, for the message."""


_ManifestLoader.yaml_implicit_resolvers = _FastManifestLoader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag != "tag:yaml.org,2002:timestamp"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}


def _node_key(node: yaml.Node) -> str:
    return str(node.value) if isinstance(node, yaml.ScalarNode) else f"<{node.id} key>"


def _check_yaml_tree(root: yaml.Node) -> None:
    """Refuse duplicate mapping keys (naming the key's path and lines), recursive aliases,
    and documents whose alias expansion exceeds :data:`MAX_YAML_NODES` nodes."""
    sizes: dict[int, int] = {}
    on_path: set[int] = set()

    def walk(node: yaml.Node, path: str) -> int:
        if id(node) in sizes:
            return sizes[id(node)]
        if id(node) in on_path:
            raise ManifestError(f"{MANIFEST}: {path or '<document>'}", "recursive YAML alias")
        on_path.add(id(node))
        n = 1
        if isinstance(node, yaml.MappingNode):
            seen: dict[str, int] = {}
            for k, v in node.value:
                key = _node_key(k)
                if key != "<<" and key in seen:
                    raise ManifestError(f"{MANIFEST}: {path + '.' if path else ''}{key}",
                                        f"duplicate key (lines {seen[key]} and {k.start_mark.line + 1}); "
                                        "YAML would silently keep the last value")
                seen[key] = k.start_mark.line + 1
                n += walk(k, path) + walk(v, f"{path + '.' if path else ''}{key}")
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                n += walk(v, f"{path}.{i}" if path else str(i))
        on_path.discard(id(node))
        if n > MAX_YAML_NODES:
            raise ManifestError(f"{MANIFEST}: {path or '<document>'}",
                                f"more than {MAX_YAML_NODES} YAML nodes once aliases are expanded")
        sizes[id(node)] = n
        return n

    walk(root, "")


def yaml_load_strict(text: str) -> Any:
    """Parse one YAML document as :func:`yaml.safe_load` does, after refusing duplicate keys,
    recursive aliases and alias bombs (:func:`_check_yaml_tree`); timestamps stay text.

    Raises
    ------
    ManifestError
        Those refusals; ``yaml.YAMLError`` for YAML syntax errors.
    """
    try:
        return _load_with(_FastManifestLoader, text)
    except yaml.YAMLError:
        return _load_with(_ManifestLoader, text)    # the Python parser's message (or its reading)


def _load_with(cls: type, text: str) -> Any:
    loader = cls(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_yaml_tree(node)
        return loader.construct_document(node)
    finally:
        loader.dispose()


# --------------------------------------------------------------------------- picks


PICKS_HEADER = ["id", "kind", "x_left", "y_left", "x_right", "y_right"]
DEM_PICKS_HEADER = ["id", "kind", "x_oskm", "y_oskm"]
PICK_KINDS = ("target", "manual")


def _read_csv(root: Path, rel: str, header: list[str]) -> list[dict[str, str]]:
    path = safe_path(root, rel)
    if not path.is_file():
        raise InputFileError(rel, "a folder, not a CSV file" if path.is_dir() else "file is missing")
    try:
        if path.stat().st_size > MAX_CSV_BYTES:
            raise InputFileError(rel, f"larger than {MAX_CSV_BYTES} bytes")
        with open(path, newline="", encoding="utf-8-sig") as fh:     # a spreadsheet's BOM is fine
            rows = list(csv.reader(fh))
    except UnicodeDecodeError as exc:
        raise InputFileError(rel, f"not UTF-8 text (a byte {exc.object[exc.start]:#04x})") from None
    except (OSError, csv.Error) as exc:
        raise InputFileError(rel, f"cannot read ({exc.__class__.__name__}: {exc})") from None
    if not rows:
        raise InputFileError(rel, "empty file (expected header " + ",".join(header) + ")")
    head = [h.strip() for h in rows[0]]
    core = [h for h in head if not h.startswith("x_") or h in header]
    if core != header:
        raise InputFileError(rel, f"bad header {','.join(head)!r}; expected {','.join(header)!r}")
    if len(rows) > MAX_CSV_ROWS + 1:
        raise InputFileError(rel, f"{len(rows) - 1} rows: more than {MAX_CSV_ROWS}")
    out = []
    seen: set[str] = set()
    for n, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(head):
            raise InputFileError(f"{rel}: line {n}", f"expected {len(head)} fields, got {len(row)}")
        rec = {h: c.strip() for h, c in zip(head, row)}
        if not rec["id"] or not ID_RE.match(rec["id"]):
            raise InputFileError(f"{rel}: line {n}", f"bad id {rec['id']!r}")
        if rec["id"] in seen:
            raise InputFileError(f"{rel}: line {n}", f"duplicate id {rec['id']!r}")
        seen.add(rec["id"])
        if rec["kind"] not in PICK_KINDS:
            raise InputFileError(f"{rel}: line {n}", f"kind must be one of {PICK_KINDS}, got {rec['kind']!r}")
        rec["_line"] = str(n)
        out.append(rec)
    return out


def _num(rec: dict[str, str], key: str, rel: str) -> float:
    try:
        v = float(rec[key])
    except ValueError:
        raise InputFileError(f"{rel}: line {rec['_line']}: {key}", f"not a number: {rec[key]!r}") from None
    if not math.isfinite(v):
        raise InputFileError(f"{rel}: line {rec['_line']}: {key}", "NaN or infinite")
    return v


def read_picks(root: Path, rel: str, cam_left: Camera, cam_right: Camera) -> list[Pick]:
    """Read ``survey/picks.csv``; coordinates must be numbers inside the image."""
    out = []
    for rec in _read_csv(root, rel, PICKS_HEADER):
        vals = {k: _num(rec, k, rel) for k in PICKS_HEADER[2:]}
        for side, cam in (("left", cam_left), ("right", cam_right)):
            x, y = vals[f"x_{side}"], vals[f"y_{side}"]
            if not (-0.5 <= x <= cam.width - 0.5 and -0.5 <= y <= cam.height - 0.5):
                raise InputFileError(f"{rel}: line {rec['_line']}",
                                     f"{side} coordinate ({x}, {y}) is outside the {cam.width}x{cam.height} image")
        out.append(Pick(rec["id"], rec["kind"], (vals["x_left"], vals["y_left"]),
                        (vals["x_right"], vals["y_right"])))
    return out


def read_dem_picks(root: Path, rel: str) -> list[DemPick]:
    """Read ``survey/dem_picks.csv`` (OSKM X, Y in mm)."""
    out = []
    for rec in _read_csv(root, rel, DEM_PICKS_HEADER):
        x, y = _num(rec, "x_oskm", rel), _num(rec, "y_oskm", rel)
        if max(abs(x), abs(y)) > 1e5:
            raise InputFileError(f"{rel}: line {rec['_line']}", f"({x:g}, {y:g}) mm is beyond ±100 m of OSKM")
        out.append(DemPick(rec["id"], rec["kind"], x, y))
    return out
