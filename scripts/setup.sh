#!/usr/bin/env bash
# One set-up entry point: creates .venv, installs torch 2.13.0 (CPU wheel) first, then fd.
# Idempotent: a second run checks and returns in seconds.
# Usage: bash scripts/setup.sh [--dev]
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${FD_VENV:-.venv}"
PY="${PYTHON:-python3}"
EXTRA=""
[ "${1:-}" = "--dev" ] && EXTRA="[dev]"

# open3d needs libusb-1.0 at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "[setup] installing Debian package libusb-1.0-0 (needed by open3d)"
    (apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -qq >/dev/null && apt-get install -y -qq libusb-1.0-0 >/dev/null; })
  else
    echo "[setup] open3d needs libusb-1.0; run: sudo apt-get install -y libusb-1.0-0" >&2
  fi
fi

# --dev: Slurm and munge for the one-node cluster of tests/test_executors_slurm.py (which skip
# with the reason without them).
if [ -n "$EXTRA" ] && ! command -v sbatch >/dev/null; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "[setup] installing Debian packages slurm-wlm munge (the Slurm tests' cluster)"
    (export DEBIAN_FRONTEND=noninteractive
     apt-get install -y -qq slurm-wlm munge >/dev/null 2>&1 || { apt-get update -qq >/dev/null && apt-get install -y -qq slurm-wlm munge >/dev/null; }) \
      || echo "[setup] could not install slurm-wlm munge: the Slurm tests will skip" >&2
  else
    echo "[setup] the Slurm tests need slurm-wlm and munge (and root): sudo apt-get install -y slurm-wlm munge" >&2
  fi
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
stamp="$VENV/.fd-setup-stamp$EXTRA"
want="$(cat pyproject.toml | sha1sum | cut -c1-12)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && "$VENV/bin/python" -c "import fd.cli, torch" 2>/dev/null; then
  echo "[setup] $VENV is up to date"
  exit 0
fi
log="$VENV/fd-setup.log"
pipi() { "$VENV/bin/python" -m pip install -q "$@" >>"$log" 2>&1 || { cat "$log" >&2; echo "[setup] pip install $* failed (log: $log)" >&2; exit 1; }; }
: > "$log"
echo "[setup] installing into $VENV (log: $log)"
pipi --upgrade pip
pipi "torch==2.13.0"   # the CPU wheel first, so the range in pyproject.toml pulls no CUDA build
pipi -e ".$EXTRA"
echo "$want" > "$stamp"
echo "[setup] done: $("$VENV/bin/fd" --version)"
