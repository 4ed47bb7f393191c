"""Content hashes for cache keys: files, folders, parameters and code versions."""

from __future__ import annotations

import ast
import hashlib
import json
import os
from functools import lru_cache
from pathlib import Path
from typing import Any

from pipeline.engine.config import PROJECT_ROOT

_CHUNK = 1 << 20


class HashCache:
    """sha256 of files, remembered by (size, mtime_ns) so a rerun does not re-read them.

    The table is persisted in ``run.json`` (``hash_cache``)."""

    def __init__(self, table: dict[str, list[Any]] | None = None):
        self.table: dict[str, list[Any]] = dict(table or {})

    def file(self, path: Path) -> str:
        st = path.stat()
        key = str(path.resolve())
        hit = self.table.get(key)
        if hit and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            return hit[2]
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            while chunk := fh.read(_CHUNK):
                h.update(chunk)
        digest = h.hexdigest()
        self.table[key] = [st.st_size, st.st_mtime_ns, digest]
        return digest

    def path(self, path: Path, skip: tuple[str, ...] = ()) -> str | None:
        """Hash of a file, or of a folder (sorted relative names and file hashes); None if absent."""
        if path.is_file():
            return self.file(path)
        if not path.is_dir():
            return None
        h = hashlib.sha256()
        for p in sorted(path.rglob("*")):
            rel = p.relative_to(path).as_posix()
            if p.is_file() and not any(rel == s or rel.startswith(s.rstrip("/") + "/") for s in skip):
                h.update(rel.encode() + b"\0" + self.file(p).encode() + b"\n")
        return h.hexdigest()


def params_hash(params: Any) -> str:
    """Hash of a parameter model's values (descriptions are not part of it)."""
    data = params.model_dump(mode="json") if hasattr(params, "model_dump") else params
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


@lru_cache(maxsize=8192)
def _module_file(name: str) -> Path | None:
    """The project source file of a module name (None: not a project module). Remembered: the
    stages import the same names (a rerun asks ~6,400 times)."""
    parts = name.split(".")
    if parts[0] not in ("pipeline", "stages", "simulator"):
        return None
    base = PROJECT_ROOT.joinpath(*parts)
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand
    return None


CODE_INDEX = PROJECT_ROOT / ".cache" / "code_index.json"
"""Each project source file's imports and ``CODE_DATA`` by file version (path, mtime, size),
kept between runs: parsing the ~75 files of the stages is most of a rerun's time (about 1 s)."""
_index: dict[str, list[list[str]]] | None = None
_index_dirty = False


def _version_key(path: str, mtime_ns: int, size: int) -> str:
    return f"{path}|{mtime_ns}|{size}"


def _indexed(path: str, mtime_ns: int, size: int) -> tuple[frozenset[str], tuple[str, ...]]:
    """(imports, CODE_DATA) of one file version: from :data:`CODE_INDEX`, else parsed (and added)."""
    global _index, _index_dirty
    if _index is None:
        try:
            loaded = json.loads(CODE_INDEX.read_text(encoding="utf-8"))
            _index = loaded if isinstance(loaded, dict) else {}
        except (OSError, ValueError):
            _index = {}
    key = _version_key(path, mtime_ns, size)
    hit = _index.get(key)
    if isinstance(hit, list) and len(hit) == 2 and all(isinstance(x, list) for x in hit):
        return frozenset(hit[0]), tuple(hit[1])
    imports, data = _imports_of(path, mtime_ns, size), _data_of(path, mtime_ns, size)
    _index[key] = [sorted(imports), list(data)]
    _index_dirty = True
    return imports, data


def _save_index() -> None:
    """Write :data:`CODE_INDEX` (atomically; a read-only checkout just parses every run)."""
    global _index_dirty
    if not _index_dirty or _index is None:
        return
    try:
        CODE_INDEX.parent.mkdir(parents=True, exist_ok=True)
        tmp = CODE_INDEX.with_name(f"{CODE_INDEX.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(_index), encoding="utf-8")
        os.replace(tmp, CODE_INDEX)
        _index_dirty = False
    except OSError:
        pass


def _local_imports(path: Path) -> frozenset[str]:
    st = path.stat()
    return _indexed(str(path), st.st_mtime_ns, st.st_size)[0]


def _is_main_guard(node: ast.AST) -> bool:
    """``if __name__ == "__main__":`` (what runs a module as a script is not its code)."""
    return (isinstance(node, ast.If) and isinstance(node.test, ast.Compare)
            and isinstance(node.test.left, ast.Name) and node.test.left.id == "__name__"
            and any(isinstance(c, ast.Constant) and c.value == "__main__" for c in node.test.comparators))


def _package_of(path: Path) -> list[str]:
    """The dotted package (as parts) that a project source file belongs to."""
    parts = list(path.resolve().relative_to(PROJECT_ROOT).with_suffix("").parts)
    return parts[:-1] if parts[-1] != "__init__" else parts[:-1]


@lru_cache(maxsize=512)
def _parsed(path: str, mtime_ns: int, size: int) -> ast.Module:
    """A source file's syntax tree, parsed once per file version (its imports and its
    ``CODE_DATA`` are read from the same tree: parsing is most of a rerun's time)."""
    return ast.parse(Path(path).read_text(encoding="utf-8"))


@lru_cache(maxsize=512)
def _imports_of(path: str, mtime_ns: int, size: int) -> frozenset[str]:
    """Module names a source file imports, relative imports resolved, the ``__main__`` block
    left out (parsed once per file version)."""
    tree = _parsed(path, mtime_ns, size)
    try:
        package = _package_of(Path(path))
    except ValueError:          # outside the project: relative imports cannot be resolved
        package = []
    names: set[str] = set()
    todo: list[ast.AST] = [tree]
    while todo:
        node = todo.pop()
        if _is_main_guard(node):
            continue
        todo.extend(ast.iter_child_nodes(node))
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
            else:
                if not package or node.level - 1 > len(package):
                    continue
                up = package[:len(package) - (node.level - 1)]
                base = ".".join(up + ([node.module] if node.module else []))
            if not base:
                continue
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
    return frozenset(names)


@lru_cache(maxsize=512)
def _data_of(path: str, mtime_ns: int, size: int) -> tuple[str, ...]:
    """Project-relative data paths a source file declares in a top-level literal
    ``CODE_DATA = [...]`` (templates, scripts: files that change what the code does)."""
    tree = _parsed(path, mtime_ns, size)
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "CODE_DATA" for t in node.targets):
            v = ast.literal_eval(node.value)
            return tuple(str(x) for x in v)
    return ()


@lru_cache(maxsize=64)
def code_files(module: str) -> list[Path]:
    """The project source files a stage module's code consists of: its own, every project
    module it imports (absolute or relative), transitively, and the data files they declare
    (``CODE_DATA``); imports in a ``__main__`` block are left out."""
    files: set[str] = set()
    todo = [module]
    while todo:
        f = _module_file(todo.pop())
        if f is None or str(f) in files:
            continue
        files.add(str(f))
        todo.extend(_local_imports(f))
    for src in list(files):
        st = Path(src).stat()
        for rel in _indexed(src, st.st_mtime_ns, st.st_size)[1]:
            d = PROJECT_ROOT / rel
            files.update(str(p) for p in ([d] if d.is_file() else sorted(d.rglob("*"))) if p.is_file())
    _save_index()
    return sorted(Path(f) for f in files)


def code_version(module: str) -> str:
    """Hash of the files of :func:`code_files` (paths and contents); the same files, unchanged
    (path, size, mtime), are not read again in one process."""
    files = sorted(str(f) for f in code_files(module))
    return _files_digest(tuple((f, st.st_mtime_ns, st.st_size) for f in files for st in [os.stat(f)]))


@lru_cache(maxsize=256)
def _files_digest(versions: tuple[tuple[str, int, int], ...]) -> str:
    """sha256 of the files' project-relative paths and contents, in the order given."""
    h = hashlib.sha256()
    for f, _, _ in versions:
        h.update(Path(f).relative_to(PROJECT_ROOT).as_posix().encode() + b"\0" + Path(f).read_bytes())
    return h.hexdigest()


module_source = _module_file
"""The project source file of a module name (None: not a project module)."""
parsed = _parsed
"""A source file's syntax tree by (path, mtime_ns, size), parsed once per file version."""


def combine(*parts: str) -> str:
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()
