"""`semmap bench mapping`: map quality of the whole system on the three scenes, both fusion rules,
exact and realistic telemetry.

For each scene (``square``, ``hills``, ``festival``): a ``cover`` flight (the demo's: 100 m, gimbal
-75, 10 m/s, 5 fps, 1280x720) simulated twice, with exact telemetry and with realistic noise (GPS
2 m horizontal / 1.2 m vertical as a correlated walk, gimbal angles 1 degree), into
``.cache/bench/``; each through ``semmap process`` once with ``--fusion evidence`` and once with
``--fusion union``. One line per run: IoU, precision, recall, ``iou_observed`` against the whole truth.
The two runs of a flight share a heatmap cache (the fusion rule does not change what the detector
sees): the second reuses the first's heatmaps where the backend chosen is the same
(``heatmaps_reused``), so its ``fps`` is the mapping's, not the detector's.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

__all__ = ["run"]

CACHE = Path(os.environ.get("SEMMAP_BENCH_CACHE", ".cache/bench"))
NOISE = {"exact": (0.0, 0.0, 0.0), "noisy": (2.0, 1.2, 1.0)}


def _bundle(scene: str, noise: str) -> Path:
    from common.sim.bundle import simulate
    from services.demo import demo_plan

    h, v, a = NOISE[noise]
    plan = replace(demo_plan(0), gps_sigma_h=h, gps_sigma_v=v, angle_sigma=a)
    out = CACHE / f"mapping_{scene}_{noise}"
    if not (out / "bundle.json").exists():
        simulate(out, scene_name=scene, seed=0, frames=0, plan=plan, progress=False, force=True)  # whole cover flight
    return out


def run(scenes: tuple[str, ...] = ("square", "hills", "festival"), fusions: tuple[str, ...] = ("evidence", "union"),
        noises: tuple[str, ...] = ("exact", "noisy")) -> list[dict[str, Any]]:  # fmt: skip
    from services.process import ProcessOptions, process

    out: list[dict[str, Any]] = []
    for scene in scenes:
        for noise in noises:
            bundle = _bundle(scene, noise)
            with tempfile.TemporaryDirectory(prefix="semmap-bench-heatmaps-") as memo:
                for fusion in fusions:
                    with tempfile.TemporaryDirectory(prefix="semmap-bench-") as tmp:
                        opts = ProcessOptions(fusion=fusion, groundstation=False, heatmap_cache=memo)
                        rep = process([bundle], Path(tmp), opts)
                    reused = sum(c.get("heatmaps.reused", 0) for c in rep.get("services", {}).values())
                    out.append({
                        "name": f"mapping.{scene}.{noise}.{fusion}",
                        **{k: rep.get(k) for k in ("iou", "precision", "recall", "iou_observed",
                                                   "truth_observed_fraction", "truth_area_m2", "pred_area_m2",
                                                   "frames", "fps")},
                        "heatmaps_reused": reused,
                    })  # fmt: skip
    return out
