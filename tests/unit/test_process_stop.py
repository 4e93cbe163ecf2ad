"""`semmap process` leaves no process of its own running when it fails: a service that dies during
the replays ends the run, and the replays (still waiting for the pipeline) are stopped with the
services. The services are stand-ins here (a sleeping Python, the projector one dying soon), the
bus a stub that sees every token at once."""

from __future__ import annotations

import asyncio
import gc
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
