#!/usr/bin/env bash
# Wheels of every dependency (and of the build backend) into wheelhouse/, so that the image
# build installs with --no-index. Run on the host, which reaches the package index; the wheels
# must suit the image's Python (3.11 on Debian bookworm, the same as python:3.11-slim).
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
"$PY" -m pip wheel --quiet --wheel-dir wheelhouse . "setuptools>=68" wheel
rm -f wheelhouse/pacekeeper-*.whl  # the project itself is installed from the source in the image
echo "wheelhouse: $(ls wheelhouse/*.whl | wc -l) wheels, $(du -sh wheelhouse | cut -f1)"
