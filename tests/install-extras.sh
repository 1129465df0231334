#!/bin/sh
# What some tests need beyond `pip install ".[test]"` (tests/extras.py lists them): MAVProxy, Debian's
# Chromium, and Foxglove's MCAP reader. Run it in the project's venv, from the project's root:
#     sh tests/install-extras.sh
set -eu
cd "$(dirname "$0")/.."

# MAVProxy's core needs only these; the map and 3-D modules' vtk, OpenCV and matplotlib, which it lists
# unconditionally on x86_64 and aarch64, are left out.
python -m pip install -q --no-deps "MAVProxy>=1.8,<2"
python -m pip install -q "pynmeagps" "defusedxml>=0.7"

# Debian's Chromium, for the review report in a real browser.
if ! command -v chromium >/dev/null 2>&1; then
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >/dev/null
fi

# A C compiler, for the filter kernel's ahead-of-time build (companion/estimation/ukf_kernel_api.py); the
# tests of the in-process JIT fallback and of the numpy steps need none.
if ! command -v cc >/dev/null 2>&1; then
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq gcc >/dev/null
fi
# and this Python's headers (a Debian python3 has them in python3-dev; a built one has them already)
if ! python -c "import os, sysconfig; raise SystemExit(not os.path.exists(os.path.join(sysconfig.get_paths()['include'], 'Python.h')))"; then
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq python3-dev >/dev/null
fi

# Foxglove's own MCAP reader (@mcap/core).
npm ci --prefix tests/foxglove_reader --no-audit --no-fund --loglevel=error
