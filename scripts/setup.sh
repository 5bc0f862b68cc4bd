#!/usr/bin/env bash
# Create .venv (Python 3.11, as in Blender 4.2-5.0) with bpy and the test tools,
# then build the example scene.  Safe to run again: it only adds what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3.11}
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
if ! .venv/bin/python -c 'import sys; assert sys.version_info[:2] == (3, 11)' 2>/dev/null; then
    echo "error: .venv must use Python 3.11 (the bpy 5.0 module's version); remove .venv and set PYTHON" >&2
    exit 1
fi

# bpy 5.0.1 requires numpy < 2, like the numpy Blender itself ships.
# Requirements already satisfied are left as they are (no download).
.venv/bin/python -m pip install --disable-pip-version-check -q \
    bpy==5.0.1 "numpy<2" scipy openexr pytest matplotlib scikit-image
# Dask's distributed scheduler, for the cluster tests only: the core and the
# extension zip never need it.
.venv/bin/python -m pip install --disable-pip-version-check -q distributed

.venv/bin/python scripts/make_example.py
