#!/usr/bin/env bash
# Create or reuse .venv/ with the pinned packages, Debian's libusb-1.0-0 (open3d needs it) and Debian's
# chromium (the report tests' browser).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "setup: installing Debian's libusb-1.0-0 (needed by open3d)"
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0; }
fi
# Debian's chromium: the browser the report tests drive with Playwright (executable_path; Playwright
# downloads no browser of its own)
if [ ! -x /usr/bin/chromium ]; then
  echo "setup: installing Debian's chromium (for the report tests)"
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get install -y -qq --no-install-recommends chromium >/dev/null 2>&1 || \
    { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq --no-install-recommends chromium; }
fi
# Debian's gdal-bin: gdalinfo, GDAL's own view of the DEM GeoTIFFs (tests/stages/test_geotiff.py)
if ! command -v gdalinfo >/dev/null 2>&1; then
  echo "setup: installing Debian's gdal-bin (gdalinfo, for the GeoTIFF tests)"
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get install -y -qq --no-install-recommends gdal-bin >/dev/null 2>&1 || \
    { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq --no-install-recommends gdal-bin; }
fi
PY=${PYTHON:-python3}
UV_VERSION=0.13.15
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv/"
  "$PY" -m venv .venv
fi
stamp=".venv/.installed-$(sha256sum requirements.lock | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  echo "setup: installing pinned packages (requirements.lock)"
  # uv (from PyPI, pinned) installs the lock with parallel downloads and no byte-compiling: this
  # whole script from a fresh clone took 21.8 s CPU with uv (cold caches), 81.9 s with pip
  # (BENCHMARKS.md, "Test suite"). pip stays the fallback if uv cannot be installed or fails.
  if .venv/bin/python -m pip install -q --disable-pip-version-check "uv==$UV_VERSION" \
      && .venv/bin/uv pip install -q --python .venv/bin/python -r requirements.lock; then :
  else
    echo "setup: uv failed; installing with pip"
    .venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.lock
  fi
  rm -f .venv/.installed-*
  touch "$stamp"
fi
# Byte-compiled packages (uv does not compile; pip does): where PYTHONDONTWRITEBYTECODE is set (the CI
# machine's environment), no process writes a .pyc, so without this every `python -m pipeline`, test
# worker and pool worker compiles scipy, dash (open3d imports it), matplotlib, ... from source again:
# about 4 CPU s of each process's start (BENCHMARKS.md "Test suite, session 9"). Once per lock file,
# about 38 CPU s (both cores); a file that does not compile is left to Python (compiled on import).
cstamp=".venv/.compiled-$(sha256sum requirements.lock | cut -c1-16)"
if [ ! -f "$cstamp" ]; then
  echo "setup: byte-compiling the installed packages"
  .venv/bin/python -m compileall -q -j 0 .venv/lib/python*/site-packages > .venv/compileall.log 2>&1 || \
    echo "setup: some installed files did not byte-compile (.venv/compileall.log); they compile on import"
  rm -f .venv/.compiled-*
  touch "$cstamp"
fi
# The project itself, editable (the venv imports this checkout; `lunapipe` on .venv/bin), so that
# `python -m pipeline`, `lunapipe` and Dask workers started from any folder find it.
estamp=".venv/.editable-$(cat pyproject.toml | sha256sum | cut -c1-16)"
if [ ! -f "$estamp" ] || ! (cd / && "$OLDPWD/.venv/bin/python" -c 'import pipeline, sys; sys.exit(0 if pipeline.__file__.startswith(sys.argv[1]) else 1)' "$OLDPWD/") 2>/dev/null; then
  echo "setup: installing this project into .venv/ (editable; command: .venv/bin/lunapipe)"
  if [ -x .venv/bin/uv ]; then
    .venv/bin/uv pip install -q --python .venv/bin/python --no-deps -e .
  else
    .venv/bin/python -m pip install -q --disable-pip-version-check --no-deps -e .
  fi
  rm -f .venv/.editable-*
  touch "$estamp"
fi
