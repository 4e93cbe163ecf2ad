"""`semmap bench overload`: live replay at twice what the analyzer sustains, for minutes.

First the analyzer's ceiling is measured in the same run (``Detector.infer`` alone on the flight's
frames at the analyzer's scale). Then the services run as in `semmap process`, but the replay is
live (real time, drop-on-congestion frames) at ``factor`` times that ceiling, looping the flight
for ``minutes``. Every few seconds the resident memory of each service process is sampled from
``/proc``. Reported: frames published, finished and dropped (per reason, from the services'
counters), end-to-end latency of the finished frames, and memory at the start, the end and the
peak, per service. The analyzer keeps a short queue per drone and drops the oldest frames, so its
memory stays flat and the frames it works on are the newest.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import tempfile
import time
from pathlib import Path
from typing import Any

from common.bus import Bus
from common.config import BusConfig
from services.bench.pipeline import _bundle, _DetectorOnly
from services.process import ProcessOptions, Topology, drop_counts, service_stats, watch

__all__ = ["run"]


def _rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


async def _run(bundle: Path, out: Path, rate: float, minutes: float, period_s: float) -> dict[str, Any]:
    top = Topology(out, ProcessOptions())
    try:
        await top.start("router", "router")
        bus = await Bus.open(BusConfig(connect=(top.endpoint,), listen=("tcp/127.0.0.1:0",)))
        try:
            services = [await top.start("mapper", "mapper", "--out", str(out), "--no-journal"),
                        await top.start("projector", "projector", "--bundle", str(bundle)),
                        await top.start("analyzer", "analyzer", "--bundle", str(bundle))]  # fmt: skip
            for name in ("mapper", "projector", "analyzer"):
                missing = await watch(top, asyncio.ensure_future(bus.wait_alive([name], 300.0)), f"starting {name}")
                assert not missing, f"{name} did not come up"
            flight_s = json.loads((bundle / "bundle.json").read_text())["frames"] / \
                json.loads((bundle / "bundle.json").read_text())["fps"]  # fmt: skip
            loops = max(1, int(minutes * 60 * rate / flight_s) + 1)
            rep_path = out / "replay.json"
            replay = await top.start("replay", "replay", "--bundle", str(bundle), f"--rate={rate}",
                                     f"--loops={loops}", f"--max-frames={int(minutes * 60 * rate * 5)}",
                                     "--report", str(rep_path))  # fmt: skip
            top.procs.remove(replay)
            samples: dict[str, list[float]] = {p.name: [] for p in services}
            t0 = time.monotonic()
            while replay.proc.returncode is None and time.monotonic() - t0 < minutes * 60:
                for p in services:
                    m = _rss_mib(p.proc.pid)
                    if m is not None:
                        samples[p.name].append(m)
                with contextlib.suppress(TimeoutError):  # sampling period, not synchronisation
                    await asyncio.wait_for(replay.proc.wait(), period_s)
                if top.dead():
                    await watch(top, asyncio.ensure_future(asyncio.sleep(0)), "overloaded")
            seconds = time.monotonic() - t0
            await top.stop([replay])
            stats = await service_stats(bus)
        finally:
            await bus.close()
        await top.stop(top.procs)
    finally:
        await top.stop(top.procs, timeout=10.0)
    rep = json.loads(rep_path.read_text())
    return {"seconds": seconds, "memory": samples, "replay": rep, "drops": drop_counts(stats, [rep]), "stats": stats}


def run(minutes: float = 3.0, factor: float = 2.0, frames: int = 150, period_s: float = 5.0) -> list[dict[str, Any]]:
    bundle = _bundle(frames)
    det_fps = _DetectorOnly(bundle, min(frames, 40)).fps()
    fps = json.loads((bundle / "bundle.json").read_text())["fps"]
    rate = factor * det_fps / fps
    with tempfile.TemporaryDirectory(prefix="semmap-overload-") as tmp:
        res = asyncio.run(_run(bundle, Path(tmp), rate, minutes, period_s))
    rep = res["replay"]
    lat = rep["latency"].get("end_to_end", {})
    out: list[dict[str, Any]] = [{
        "name": "overload",
        "factor": factor,
        "detector_only_fps": det_fps,
        "input_fps": fps * rate,
        "seconds": res["seconds"],
        "frames_published": rep["frames_published"],
        "frames_finished": rep["frames_done"],
        "finished_fps": rep["frames_done"] / res["seconds"] if res["seconds"] else 0.0,
        "p50_latency_ms": lat.get("p50_ms"),
        "p95_latency_ms": lat.get("p95_ms"),
        "max_latency_ms": lat.get("max_ms"),
        "drops": res["drops"],
    }]  # fmt: skip
    for name, mem in res["memory"].items():
        if mem:
            half = mem[len(mem) // 2 :]
            # flat means no growth once warm: the second half's rise is the figure to watch
            out.append({"name": f"memory.{name}", "start_mib": mem[0], "end_mib": mem[-1], "peak_mib": max(mem),
                        "second_half_growth_mib": half[-1] - half[0], "series_mib": [round(m) for m in mem],
                        "samples": len(mem)})  # fmt: skip
    return out
