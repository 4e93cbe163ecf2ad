"""`semmap demo`: the whole system on an embedded default, in one command.

1. Simulate (or reuse, when the same flight was simulated before into ``DIR/bundles``) a flight over
   the ``square`` scene (two crowds at known places) whose passes cover every crowd: 100 m above
   the take-off point, gimbal -75 degrees, 10 m/s, 5 frames per second, 1280x720. With
   ``--drones 2`` a second drone flies the same scene across the first one's lines at the same time.
2. ``semmap process`` the bundles: every service a separate process over Zenoh on loopback, ending
   in ``crowd.kml``, ``crowd.geojson``, ``preview.png`` and ``report.json`` (with the score against
   the truth) in ``DIR``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict
from pathlib import Path
from typing import Any

from common.documents import json_loads
from common.files import write_atomic
from common.sim.flight import FlightPlan

from .process import ProcessOptions, process

__all__ = ["demo_plan", "run_demo"]

log = logging.getLogger(__name__)
HEADINGS = ("ns", "ew")


def demo_plan(drone_index: int) -> FlightPlan:
    return FlightPlan(pattern="cover", heading=HEADINGS[drone_index % 2], altitude=100.0, pitch=-75.0, speed=10.0,
                      fps=5.0)  # fmt: skip


def _bundle(root: Path, scene: str, seed: int, i: int) -> Path:
    from common.sim.bundle import simulate

    plan = demo_plan(i)
    drone = f"sim{i + 1}"
    out = root / drone
    key = {"scene": scene, "seed": seed, "drone": drone, "plan": asdict(plan), "generator": 2}
    meta_path = out / "bundle.json"
    if meta_path.exists():
        try:
            old = json_loads(meta_path.read_text())
        except (OSError, ValueError):  # not ours to reuse: simulated again
            old = None
        if isinstance(old, dict) and old.get("demo_key") == key:
            log.info("reusing the simulated flight in %s", out)
            return out
    simulate(out, scene_name=scene, seed=seed, frames=0, plan=plan, drone=drone, force=True)  # the whole cover flight
    meta = json.loads(meta_path.read_text())
    meta["demo_key"] = key
    write_atomic(meta_path, json.dumps(meta, indent=1))
    return out


def run_demo(out: Path, *, drones: int = 1, scene: str = "square", seed: int = 0,
             opts: ProcessOptions | None = None) -> dict[str, Any]:  # fmt: skip
    """Simulate (or reuse) the demo flights and process them into ``out``; the report."""
    if not 1 <= drones <= 2:
        msg = f"drones must be 1 or 2, got {drones}"
        raise ValueError(msg)
    bundles = [_bundle(out / "bundles", scene, seed, i) for i in range(drones)]
    return process(bundles, out, opts)
