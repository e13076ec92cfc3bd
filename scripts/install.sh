#!/usr/bin/env bash
# Installs everything triags needs on a Debian machine, idempotently: the system libraries
# (Open3D's libusb, OpenMP, a C++ compiler, Python headers, chromium for the browser tests), the
# package with its test extra (pytest, ruff, viser, playwright), and
# the C++ CPU kernels (compiled once and cached). Safe to run again; it only adds what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
SUDO=""
if [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1; then SUDO=sudo; fi

missing=()
for pkg in libusb-1.0-0 libgomp1 g++; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
# Debian's chromium: the browser tests (tests/app/test_browser.py) drive it through Playwright,
# whose own browser download is not used. TRIAGS_NO_BROWSER=1 leaves it out (~100 MB).
if [ -z "${TRIAGS_NO_BROWSER:-}" ] && ! dpkg -s chromium >/dev/null 2>&1 && ! command -v chromium >/dev/null 2>&1; then
  missing+=("chromium")
fi
if ! "$PY" -c 'import sysconfig, os, sys; sys.exit(0 if os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")) else 1)'; then
  missing+=("python3-dev")
fi
if [ ${#missing[@]} -gt 0 ]; then
  echo "[install] apt packages: ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

# Debian's own Python refuses pip installs (PEP 668): then use a project venv and put its
# `triags` on the PATH, so that `triags demo` works right after this script.
if [ -z "${VIRTUAL_ENV:-}" ] && "$PY" -c 'import sys, sysconfig, os; sys.exit(0 if os.path.exists(os.path.join(sysconfig.get_paths()["stdlib"], "EXTERNALLY-MANAGED")) else 1)'; then
  echo "[install] $PY is managed by the system (PEP 668): installing into ./.venv"
  "$PY" -m venv .venv 2>/dev/null || { DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq python3-venv >/dev/null && "$PY" -m venv .venv; }
  PY="$PWD/.venv/bin/python"
  bindir=/usr/local/bin; [ -w "$bindir" ] || { bindir="$HOME/.local/bin"; mkdir -p "$bindir"; }
  ln -sf "$PWD/.venv/bin/triags" "$bindir/triags"
fi

echo "[install] python packages (torch is large the first time: ~5 GB, a few minutes)"
"$PY" -m pip install -q --disable-pip-version-check -e ".[dev,cuda]"
# the dev extra brings viser (triags view, --view) and playwright (the browser tests); check both
"$PY" -c 'import viser, playwright.sync_api' 2>/dev/null || "$PY" -m pip install -q --disable-pip-version-check viser playwright

echo "[install] building the C++ CPU kernels (cached after the first build)"
"$PY" -m triags.native.build
echo "[install] done. Try: triags demo"
