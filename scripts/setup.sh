#!/usr/bin/env bash
# One set-up entry point: creates .venv, installs torch 2.13.0 first, then fd.
# Idempotent: a second run checks and returns in seconds.
# Usage: bash scripts/setup.sh [--dev] [--cuda] [--dry-run]
#   --cuda     the CUDA build of torch 2.13.0 (the same version; pyproject.toml's range
#              >=2.2,<2.15): PyPI's Linux x86_64 torch wheel IS the CUDA build (CUDA 13.0 and
#              its nvidia-* wheels, ≈ 3 GB), fetched from PyPI (or FD_TORCH_INDEX, e.g. a
#              mirror or https://download.pytorch.org/whl/cu126 for an older driver) with pip's
#              local configuration ignored, so a local CPU wheel cannot win. Needs an NVIDIA driver
#              for CUDA 13 (>= 580) to use the GPU; checks torch.version.cuda afterwards.
#   --dry-run  with --cuda: resolve and list what would be installed (pip --dry-run); install nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${FD_VENV:-.venv}"
PY="${PYTHON:-python3}"
EXTRA=""
CUDA=0
DRY=0
for arg in "$@"; do
  case "$arg" in
    --dev) EXTRA="[dev]" ;;
    --cuda) CUDA=1 ;;
    --dry-run) DRY=1 ;;
    *) echo "[setup] unknown option $arg (use --dev, --cuda, --dry-run)" >&2; exit 2 ;;
  esac
done
TORCH="torch==2.13.0"
TORCH_INDEX="${FD_TORCH_INDEX:-https://pypi.org/simple}"
if [ "$DRY" = 1 ]; then
  [ "$CUDA" = 1 ] || { echo "[setup] --dry-run goes with --cuda" >&2; exit 2; }
  report="${FD_SETUP_REPORT:-$(mktemp)}"
  if [ -x "$VENV/bin/python" ]; then PY="$VENV/bin/python"; fi
  "$PY" -m pip --isolated install --dry-run --ignore-installed --quiet --report "$report" \
    --index-url "$TORCH_INDEX" "$TORCH"
  "$PY" - "$report" <<'PYEOF'
import json, sys
r = json.load(open(sys.argv[1]))
for i in r["install"]:
    m = i["metadata"]
    print(f"{m['name']}=={m['version']}  {i['download_info']['url'].rsplit('/', 1)[-1]}")
PYEOF
  exit 0
fi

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
# fd's own modules as bytecode, as pip compiles a regular install's (not an editable one's):
# where PYTHONDONTWRITEBYTECODE is set, every fd process would compile them again (≈ 0.1 s of
# CPU each). Changed files only, hidden folders (.venv, .git) left out; a source edited later
# is compiled in memory as usual.
"$VENV/bin/python" -m compileall -q -x '/\.' . >/dev/null
CUDA_TAG=""
if [ "$CUDA" = 1 ]; then CUDA_TAG="[cuda]"; fi
stamp="$VENV/.fd-setup-stamp$EXTRA$CUDA_TAG"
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
if [ "$CUDA" = 1 ]; then
  echo "[setup] --cuda: $TORCH from $TORCH_INDEX (the CUDA build, ≈ 3 GB with its nvidia-* wheels)"
  "$VENV/bin/python" -m pip --isolated install -q --index-url "$TORCH_INDEX" "$TORCH" >>"$log" 2>&1 \
    || { cat "$log" >&2; echo "[setup] pip install $TORCH (CUDA) failed (log: $log)" >&2; exit 1; }
  cuda="$("$VENV/bin/python" -c 'import torch; print(torch.version.cuda or "")')"
  [ -n "$cuda" ] || { echo "[setup] --cuda installed a torch without CUDA ($("$VENV/bin/python" -c 'import torch; print(torch.__version__)')); is $TORCH_INDEX a CPU index?" >&2; exit 1; }
  echo "[setup] torch $("$VENV/bin/python" -c 'import torch; print(torch.__version__)') built for CUDA $cuda"
else
  # torch first, so the range in pyproject.toml takes this version: the CPU wheel where pip
  # finds one (this project's machines carry it locally); from PyPI alone on Linux x86_64 the
  # same pin resolves to the CUDA build (use --cuda to ask for it on purpose).
  pipi "$TORCH"
fi
pipi -e ".$EXTRA"
echo "$want" > "$stamp"
echo "[setup] done: $("$VENV/bin/fd" --version)"
