"""`semmap bench pipeline`: the whole dataflow, end to end, against the detector alone, in one run.

A 1280x720 `cover` flight over the `square` scene (simulated once into ``.cache/bench/``) goes
through `semmap process` (every service a process over Zenoh on loopback, lossless replay). The
same frames go through ``Detector.infer`` alone, in this process, at the scale the analyzer
chooses from telemetry, before the pipeline and again after it: ``detector_only_fps`` (from the
mean time per frame of the two; both in ``detector_only_fps_before_after``) is the ceiling of the
pipeline's ``fps``. Measuring on both sides keeps a shared machine's drift in speed (seen at 10-20 %
within minutes) from biasing the ratio one way.

- ``fps``: frames finished by the mapper per second of replay (sustained, lossless).
- ``transport_fraction``: (encoding + Zenoh + decoding) per frame over the per-frame time: the
  frame's, heatmap's and regions' times from publication to arrival (measured in the receiving
  callback, so queueing is not counted), plus every stage's msgpack/JPEG encode and decode time.
- ``p50_latency_ms``, ``p95_latency_ms``: frame published -> the mapper has fused its regions, with
  ``window`` frames in flight (2 by default: the analyzer works on one while the projector and the
  mapper finish the one before; larger windows only add queueing).
One line per stage follows (``stage.<name>``: p50/p95 ms).
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.bundle import load_bundle, read_frames
from common.camera import camera_for_frame
from common.telemetry import read_track

__all__ = ["run"]

CACHE = Path(os.environ.get("SEMMAP_BENCH_CACHE", ".cache/bench"))


def _bundle(frames: int) -> Path:
    from common.sim.bundle import simulate
    from services.demo import demo_plan

    out = CACHE / f"pipeline_{frames}"
    if not (out / "bundle.json").exists():
        simulate(out, scene_name="square", seed=0, frames=frames, plan=demo_plan(0), progress=False, force=True)
    return out


class _DetectorOnly:
    """``Detector.infer`` alone on the bundle's frames, at the analyzer's scale: the detector and
    the frames loaded once, timed as often as asked."""

    def __init__(self, bundle_dir: Path, n: int) -> None:
        from common.model import load_detector

        b = load_bundle(bundle_dir)
        track = read_track(b.telemetry)
        self.det = load_detector()
        cam = camera_for_frame(b.camera, b.camera.width, b.camera.height)
        imgs = [img for (_, img), _k in zip(read_frames(b), range(n), strict=False)]
        self.imgs = imgs[: len(imgs) // 2]
        rel, pitch = float(np.nanmedian(track.rel_alt)), float(np.nanmedian(track.pitch))
        self.scale = self.det.scale_from_gsd(self.det.frame_gsd(rel, pitch, cam.fx), 0.12)
        self.det.infer(imgs[0], self.scale)  # warm

    def fps(self) -> float:
        t0 = time.perf_counter()
        for img in self.imgs:
            self.det.infer(img, self.scale)
        return len(self.imgs) / (time.perf_counter() - t0)


def run(frames: int = 150, window: int = 2, encoding: str = "bgr8") -> list[dict[str, Any]]:
    """``encoding``: how the replay publishes frames (``bgr8``, raw pixels, no codec: what `semmap
    process` sends between services on one machine; ``jpeg``: what crosses a network link)."""
    from services.process import ProcessOptions, process

    bundle = _bundle(frames)
    alone = _DetectorOnly(bundle, frames)
    before = alone.fps()
    with tempfile.TemporaryDirectory(prefix="semmap-bench-") as tmp:
        opts = ProcessOptions(groundstation=False, frame_encoding=encoding,
                              replay_args=(f"--window={window}",))  # fmt: skip
        rep = process([bundle], Path(tmp) / "out", opts)
    after = alone.fps()
    det_fps = 2.0 / (1.0 / before + 1.0 / after)  # the mean time per frame of the two
    lat = rep["latency"]
    per_frame_ms = 1000.0 / rep["fps"] if rep["fps"] > 0 else float("inf")
    transport_ms = sum(lat[k]["mean_ms"] for k in ("transport.frame", "transport.heatmap", "transport.regions")
                       if k in lat)  # fmt: skip
    codec_ms = lat["codec"]["mean_ms"] * lat["codec"]["count"] / max(rep["frames_done"], 1) if "codec" in lat else 0.0
    e2e = lat.get("end_to_end", {})
    out: list[dict[str, Any]] = [
        {
            "name": "pipeline",
            "fps": rep["fps"],
            "detector_only_fps": det_fps,
            "detector_only_fps_before_after": [before, after],
            "fps_over_detector_only": rep["fps"] / det_fps if det_fps else 0.0,
            "transport_fraction": (transport_ms + codec_ms) / per_frame_ms,
            "transport_ms_per_frame": transport_ms,
            "codec_ms_per_frame": codec_ms,
            "p50_latency_ms": e2e.get("p50_ms"),
            "p95_latency_ms": e2e.get("p95_ms"),
            "frames": rep["frames_done"],
            "window": window,
            "encoding": encoding,
            "resolution": "1280x720",
            "inference_scale": alone.scale,
            "drops": rep["drops"],
            "iou": rep.get("iou"),
            "machine": f"{platform.machine()} {os.cpu_count()} cpus",
        }
    ]
    for stage, v in lat.items():
        out.append({"name": f"stage.{stage}", "p50_ms": v["p50_ms"], "p95_ms": v["p95_ms"], "mean_ms": v["mean_ms"],
                    "count": v["count"]})  # fmt: skip
    return out


if __name__ == "__main__":
    for line in run():
        print(json.dumps(line))
