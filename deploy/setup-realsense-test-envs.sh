#!/usr/bin/env bash
# Create the two throwaway environments that the camera tests use to make and check
# RealSense recordings with librealsense itself (pyrealsense2's software device and
# recorder; playback of our own .bag):
#   .venv-rs257  pyrealsense2 2.57.7  (writes and plays ROS1 .bag)
#   .venv-rs259  pyrealsense2 2.59.1  (writes rosbag2 .db3)
# Two environments because one Python can hold only one pyrealsense2. Each gets numpy
# only besides. Idempotent; quick when already done. Needs libusb-1.0 (Debian
# libusb-1.0-0, see deploy/setup.sh).
set -euo pipefail
cd "$(dirname "$0")/.."

py=""
for cand in python3.11 python3; do
  if command -v "$cand" >/dev/null 2>&1 &&
     "$cand" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 9) else 1)'; then
    py="$cand"; break
  fi
done
[ -n "$py" ] || { echo "setup-realsense-test-envs.sh: no python3 found" >&2; exit 1; }

make_env() {  # make_env DIR PIN
  local dir="$1" pin="$2"
  if [ -x "$dir/bin/python" ] && "$dir/bin/python" - "$pin" <<'PY' 2>/dev/null
import sys
import importlib.metadata as m
sys.exit(0 if m.version("pyrealsense2") == sys.argv[1].split("==")[1] else 1)
PY
  then
    echo "setup-realsense-test-envs.sh: $dir already has $pin"
    return
  fi
  echo "setup-realsense-test-envs.sh: creating $dir with $pin"
  "$py" -m venv "$dir"
  "$dir/bin/python" -m pip install -q --upgrade pip
  "$dir/bin/python" -m pip install -q "$pin" "numpy>=1.24"
  "$dir/bin/python" -c 'import pyrealsense2 as rs; rs.software_device(); print("pyrealsense2", rs.__version__ if hasattr(rs, "__version__") else "?", "ok")'
}

make_env .venv-rs257 "pyrealsense2==2.57.7.10387"
make_env .venv-rs259 "pyrealsense2==2.59.1.11053"
