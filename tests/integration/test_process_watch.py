"""`semmap process` waits for the services' liveliness tokens with :func:`services.process.watch`,
which fails at once when a service dies meanwhile. The wait it gives up on is a real liveliness
subscription on a real Zenoh peer here: cancelled only after the run's bus had closed, it undeclared
its subscriber a second time and asyncio printed "Task exception was never retrieved ... ZError:
Undeclared subscriber" under the run's own error (`--clock-offset nan`, refused by the analyzer)."""

from __future__ import annotations

import asyncio
import gc
import sys
from pathlib import Path

import pytest

from common.bus import Bus
from services.process import ProcessError, ProcessOptions, Topology, _Proc, watch
from tests.integration.conftest import peer_cfg


async def _dies_while_waited_for(out: Path, endpoint: str) -> None:
    top = Topology(out, ProcessOptions())
    log_path = out / "logs" / "analyzer1.log"
    with log_path.open("wb") as f:
        f.write(b"semmap run analyzer: error: a setting it refused\n")
        proc = await asyncio.create_subprocess_exec(sys.executable, "-c", "import sys; sys.exit(2)", stdout=f)
    top.procs.append(_Proc("analyzer1", proc, log_path))
    bus = await Bus.open(peer_cfg(endpoint, first=True))
    try:
        waiter = asyncio.ensure_future(bus.wait_alive(["projector"], 300.0))
        with pytest.raises(ProcessError, match=r"analyzer1 \(exit 2\) stopped while waiting for projector"):
            await watch(top, waiter, "waiting for projector to come up")
    finally:
        await bus.close()
    await asyncio.sleep(0)  # anything the wait left scheduled runs (and fails) now


def test_a_service_that_dies_during_the_warm_up_wait_leaves_no_failed_task(
    tmp_path: Path, endpoint: str, caplog: pytest.LogCaptureFixture
) -> None:
    asyncio.run(_dies_while_waited_for(tmp_path, endpoint))
    gc.collect()  # a task whose exception nobody read is reported when it is collected
    assert not [r.getMessage() for r in caplog.records if "never retrieved" in r.getMessage()]
