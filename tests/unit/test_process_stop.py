"""`semmap process` leaves no process of its own running when it fails: a service that dies during
the replays ends the run, and the replays (still waiting for the pipeline) are stopped with the
services. The services are stand-ins here (a sleeping Python, the projector one dying soon), the
bus a stub that sees every token at once. And the report holds the services' counters after their
drain, not before their stop (stand-ins that count more by their exit than they answered)."""

from __future__ import annotations

import asyncio
import gc
import json
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from services import process as proc_mod
from services.process import ProcessError, ProcessOptions, Topology, _Proc


class _Bus:
    async def wait_alive(self, services: Any, timeout: float | None = None, count: int = 1) -> set[str]:
        return set()

    async def close(self) -> None:
        return None


def test_a_service_that_dies_during_the_replays_ends_the_run_and_stops_the_replays(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    started: list[_Proc] = []

    async def start(self: Topology, name: str, service: str, *args: str) -> _Proc:
        # the projector dies once the replays run; everything else waits (a replay for its frames)
        code = (
            "import sys, time; time.sleep(1.5); sys.exit(7)"
            if service == "projector"
            else "import time; time.sleep(60)"
        )
        log_path = self.out / "logs" / f"{name}.log"
        with log_path.open("wb") as f:
            p = await asyncio.create_subprocess_exec(sys.executable, "-c", code, stdout=f, stderr=f)
        pr = _Proc(name, p, log_path)
        self.procs.append(pr)
        started.append(pr)
        return pr

    async def open_bus(cfg: Any) -> _Bus:
        return _Bus()

    monkeypatch.setattr(Topology, "start", start)
    monkeypatch.setattr(proc_mod.Bus, "open", open_bus)
    # what the run reads of a bundle before the replays end
    bundles: Any = [SimpleNamespace(drone=d, path=tmp_path / d, clock_offset_s=0.0) for d in ("d1", "d2")]
    try:
        with pytest.raises(ProcessError, match="projector"):
            asyncio.run(proc_mod._process(bundles, tmp_path / "out", ProcessOptions()))
        assert {p.name for p in started} >= {"replay-d1", "replay-d2", "mapper", "router"}
        assert [p.name for p in started if p.proc.returncode is None] == []
        gc.collect()  # a future whose exception nobody read is reported when it is collected
        assert not [r.getMessage() for r in caplog.records if "never retrieved" in r.getMessage()]
    finally:
        for p in started:  # whatever the run left behind
            if p.proc.returncode is None:
                p.proc.kill()


# a service stand-in: ready once its SIGTERM handler is in; on SIGTERM it "drains" (its final counters)
# and writes them where `semmap run --stats-file` writes a service's stats at exit
_SERVICE = """
import json, signal, sys
from pathlib import Path
path, service, instance, final = sys.argv[1:]
def stop(*_):
    Path(path).write_text(json.dumps({"service": service, "instance": instance, "counters": json.loads(final)}))
    sys.exit(0)
signal.signal(signal.SIGTERM, stop)
print("ready", flush=True)
signal.pause()
"""
_REPLAY = """
import json, sys
from pathlib import Path
Path(sys.argv[1]).write_text(json.dumps({"drone": sys.argv[2], "frames_published": 3, "frames_done": 3,
                                         "drops": {}, "seconds": 1.0, "latency": {}}))
"""


def test_the_report_holds_the_services_counters_after_their_drain(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """report.json said mapper maps.published 286 and files.written 210 where the mapper's exit log
    said 287 and 211: the counters came from an @stats query before the stops, and the mapper
    publishes and writes its last map while it drains. Here every service's @stats answer is one
    short of what it counts by its exit; the report has the counts at exit."""
    final = {  # service/instance -> its counters at exit
        "mapper/mapper": {"maps.published": 287, "files.written": 211},
        "groundstation/groundstation": {"maps.received": 287, "maps.accepted": 287},
        "projector/projector": {"regions.published": 3},
        "analyzer/analyzer1": {"frames.processed": 3},
        "router/router": {},
    }
    queried = {key: {"counters": {k: v - 1 for k, v in c.items()}} for key, c in final.items()}
    started: list[_Proc] = []

    async def start(self: Topology, name: str, service: str, *args: str) -> _Proc:
        if service == "replay":
            report = args[args.index("--report") + 1]
            p = await asyncio.create_subprocess_exec(sys.executable, "-c", _REPLAY, report, name)
        else:
            stats = self.out / "logs" / f"{name}.stats.json"  # Topology.stats_file(name)
            counters = json.dumps(final[f"{service}/{name}"])
            argv = (sys.executable, "-c", _SERVICE, str(stats), service, name, counters)
            p = await asyncio.create_subprocess_exec(*argv, stdout=asyncio.subprocess.PIPE)
            assert p.stdout is not None and await p.stdout.readline() == b"ready\n"
        pr = _Proc(name, p, self.out / "logs" / f"{name}.log")
        self.procs.append(pr)
        started.append(pr)
        return pr

    async def open_bus(cfg: Any) -> _Bus:
        return _Bus()

    async def service_stats(bus: Any) -> dict[str, Any]:
        return queried

    monkeypatch.setattr(Topology, "start", start)
    monkeypatch.setattr(proc_mod.Bus, "open", open_bus)
    monkeypatch.setattr(proc_mod, "service_stats", service_stats)
    monkeypatch.setattr(proc_mod, "_preview", lambda *a: None)  # no bundle files to draw here
    bundles: Any = [SimpleNamespace(drone="d1", path=tmp_path / "d1", clock_offset_s=0.0, truth=None)]
    try:
        report = asyncio.run(proc_mod._process(bundles, tmp_path / "out", ProcessOptions()))
    finally:
        for p in started:
            if p.proc.returncode is None:
                p.proc.kill()
    assert report["services"]["mapper/mapper"] == {"maps.published": 287, "files.written": 211}
    assert report["services"] == final
    assert json.loads((tmp_path / "out" / "report.json").read_text())["services"] == report["services"]
