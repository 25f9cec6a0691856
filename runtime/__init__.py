"""VIAS runtime: a deterministic control loop for ONNX policies on the Ned2 twin or hardware."""

import os

# Headless offscreen rendering (camera images in logs) unless the user chose a GL backend.
os.environ.setdefault("MUJOCO_GL", "egl")
