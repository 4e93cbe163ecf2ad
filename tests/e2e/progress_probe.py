"""`python -m tests.e2e.progress_probe ENDPOINT STAGE N TIMEOUT`: exits 0 once ``N`` progress messages of
``STAGE`` (e.g. ``mapper``) have arrived through the router at ``ENDPOINT``, 1 when ``TIMEOUT`` seconds
pass first. It prints ``subscribed`` once its subscription is declared.

A test starts it where the test itself cannot reach the router (inside a network namespace) and waits
for its exit: the scenario's next step waits on the pipeline's progress, not on a sleep."""

from __future__ import annotations

import asyncio
import sys

from common.bus import Bus, Intake, Overflow
from common.config import BusConfig
from common.counters import Counters
from services.health import probe_config


async def wait_for_progress(endpoint: str, stage: str, n: int, timeout: float) -> bool:
    """``True`` once ``n`` progress messages of ``stage`` came through ``endpoint`` within ``timeout`` s."""
    bus = await Bus.open(probe_config(BusConfig(connect=(endpoint,)), timeout))
    try:
        progress = Intake("progress", max(n, 1), Overflow.REJECT_NEW, Counters())
        bus.subscribe(bus.keys.progress_of_stage(stage), progress)
        print("subscribed", flush=True)

        async def count() -> None:
            for _ in range(n):
                await progress.get()

        try:
            await asyncio.wait_for(count(), timeout)
        except TimeoutError:
            return False
        return True
    finally:
        await bus.close()


if __name__ == "__main__":
    endpoint, stage, n, timeout = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    sys.exit(0 if asyncio.run(wait_for_progress(endpoint, stage, n, timeout)) else 1)
