#!/usr/bin/env bash
# Sets up .venv on a fresh machine: the project's own install step, used by `make test` and `make demo`.
#   scripts/setup.sh [--browser]
# Environment: PYTHON (interpreter for the venv, default python3), TORCH_SPEC (the torch packages
# to install when the venv has no torch; CUDA users point it at their build, e.g.
# TORCH_SPEC="torch==2.14.1 torchvision==0.29.1 --index-url <your CUDA index>").
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
# timm imports torchvision, and torchvision wheels pin one torch release: this pair is the one
# that installs from the package index here without pulling anything else.
TORCH_SPEC=${TORCH_SPEC:-"torch==2.14.1 torchvision==0.29.1"}
want_browser=0
[ "${1:-}" = "--browser" ] && want_browser=1

say() { printf '[setup] %s\n' "$*"; }

if [ ! -x .venv/bin/python ]; then
    say "creating .venv with $PYTHON"
    "$PYTHON" -m venv .venv
fi
PIP=(.venv/bin/python -m pip --disable-pip-version-check -q)

if ! .venv/bin/python -c "import torch, torchvision" >/dev/null 2>&1; then
    say "installing $TORCH_SPEC (override with TORCH_SPEC=...)"
    # shellcheck disable=SC2086
    "${PIP[@]}" install $TORCH_SPEC
fi

# open3d's Linux wheel links against libusb-1.0 (Debian package libusb-1.0-0).
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        say "installing libusb-1.0-0 (needed by open3d)"
        apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
    else
        say "open3d needs libusb-1.0: run   sudo apt-get install -y libusb-1.0-0   and re-run"
        exit 1
    fi
fi

if [ "$want_browser" = 1 ] && ! command -v chromium >/dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        say "installing chromium (for the browser tests; nothing is downloaded by the tests)"
        apt-get install -y -q chromium >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q chromium >/dev/null; }
    else
        say "browser tests need chromium: run   sudo apt-get install -y chromium   (they are skipped without it)"
    fi
fi

stamp=.venv/.i2ploc-installed
sum=$(sha256sum pyproject.toml | cut -c1-16)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$sum" ] || ! .venv/bin/python -c "import orchestrator, models" >/dev/null 2>&1; then
    say "installing i2ploc and its dependencies into .venv"
    "${PIP[@]}" install -e '.[dev]'
    echo "$sum" > "$stamp"
fi
