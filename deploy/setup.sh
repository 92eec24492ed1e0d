#!/usr/bin/env bash
# Set up vscbf on a Debian machine: system packages, a virtual environment in .venv,
# and the project installed into it (editable). Idempotent; quick when already done.
#   bash deploy/setup.sh          runtime only
#   bash deploy/setup.sh --dev    with the test and lint tools
set -euo pipefail
cd "$(dirname "$0")/.."

extras=""
dev=0
for arg in "$@"; do
  case "$arg" in
    --dev) extras="[dev]"; dev=1 ;;
    *) echo "setup.sh: unknown option '$arg' (known: --dev)" >&2; exit 2 ;;
  esac
done

# Debian packages: venv and headers for Python, libusb for pyrealsense2, EGL/Mesa for
# MuJoCo's headless CPU rendering.
debs=(python3 python3-venv python3-dev libusb-1.0-0 libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgles2)
# With --dev: Debian's Chromium for the dashboard's browser tests (Playwright drives
# /usr/bin/chromium; it never downloads a browser of its own) and a font to render text.
dev_debs=(chromium fonts-dejavu-core)
if [ "$dev" -eq 1 ]; then debs+=("${dev_debs[@]}"); fi
missing=()
if command -v dpkg-query >/dev/null 2>&1; then
  for p in "${debs[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
fi
if [ "${#missing[@]}" -gt 0 ]; then
  echo "setup.sh: installing Debian packages: ${missing[*]}"
  sudo_cmd=""
  [ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# A Python >= 3.11: the first of python3.11, python3 that is new enough.
py=""
for cand in python3.11 python3; do
  if command -v "$cand" >/dev/null 2>&1 &&
     "$cand" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)'; then
    py="$cand"; break
  fi
done
[ -n "$py" ] || { echo "setup.sh: no Python >= 3.11 found" >&2; exit 1; }

if [ ! -x .venv/bin/python ]; then
  "$py" -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".${extras}"
if [ -n "$extras" ]; then
  # The camera tests check recordings against librealsense itself (two pinned versions).
  bash deploy/setup-realsense-test-envs.sh
fi
echo "setup.sh: ready ($(.venv/bin/python --version), extras '${extras:-none}')"
