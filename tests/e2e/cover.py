"""What the end-to-end modules' cover flights share (test_process's and test_bundle_make's: the
`square` scene, `--pattern cover`, 100 m up, gimbal -75, the simulator's camera at 1280 x 720), and
the analyzer settings their bounds were measured with."""

from __future__ import annotations

from common.model.detector import Detector
from common.sim.bundle import default_camera

# one backend and one arithmetic for every run, on any machine: the bounds were measured with fp32
# heatmaps, and a CPU with bf16 would otherwise use it ("auto" would pick a backend by timing)
FP32 = ("--backend=eager", "--bf16=off")
# the inference scale that the flight's true telemetry gives every frame
TRUE_SCALE = Detector.scale_from_gsd(Detector.frame_gsd(100.0, -75.0, default_camera(1280, 720)[0].fx))
