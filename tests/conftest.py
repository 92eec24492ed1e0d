"""Test-wide set-up: MuJoCo renders headless on the CPU through EGL (osmesa is absent)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
