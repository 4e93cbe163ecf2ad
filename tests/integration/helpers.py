"""Running services on real Zenoh peers inside a test, and waiting for what they publish.

:func:`running` runs a service the way ``common.runtime.serve`` does (bus, warm-up, ``run(ctx)``,
readiness, drain on stop) but stops it by setting ``ctx.stopping`` instead of a signal, so that
several services can share one test's event loop. :class:`Collector` gathers the messages of a
key expression and waits, without sleeping, until what it has gathered satisfies a condition.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any, Generic, TypeVar

from common.bus import Bus, Intake, Overflow
from common.config import BusConfig
from common.counters import Counters
from common.messages import Message, decode
from common.runtime import Context, Service

M = TypeVar("M", bound=Message)
TIMEOUT_S = 10.0


def small_flight(folder: Path, frames: int, **kw: Any) -> Path:
    """A simulated bundle in ``folder / "bundle"``: ``frames`` 320 x 180 frames of a cover flight at
    0.5 fps, its telemetry exact (no noise), for a lossless replay to send (``kw``: more of
    :func:`~common.sim.bundle.simulate`'s arguments)."""
    from common.sim.bundle import simulate
    from common.sim.flight import FlightPlan

    plan = FlightPlan(pattern="cover", speed=10.0, fps=0.5, gps_sigma_h=0.0, gps_sigma_v=0.0, angle_sigma=0.0)
    out = folder / "bundle"
    simulate(out, plan=plan, frames=frames, width=320, height=180, progress=False, **kw)
    return out


@contextlib.asynccontextmanager
async def running(service: Service, cfg: BusConfig) -> AsyncIterator[Context]:
    """``service`` running on a bus of ``cfg`` (ready once its liveliness token is out); on exit it
    is stopped, drained and its bus closed."""
    bus = await Bus.open(cfg)
    ctx = Context(bus=bus, service=service.name, instance=cfg.instance or service.name, counters=service.counters)
    task: asyncio.Task[None] | None = None
    try:
        await service.warm_up()
        task = asyncio.create_task(service.run(ctx))
        yield ctx
    finally:
        ctx.stopping.set()
        try:
            if task is not None:
                await asyncio.wait_for(task, TIMEOUT_S)
        finally:
            await bus.close()  # also when the service did not stop: an open session keeps the test process alive


class Collector(Generic[M]):
    """Every ``cls`` message put on ``key_expr``, decoded, in arrival order (with their keys)."""

    def __init__(self, bus: Bus, key_expr: str, cls: type[M]) -> None:
        self.cls = cls
        self.intake = Intake(f"test.{cls.KIND}", 100_000, Overflow.REJECT_NEW, Counters())
        self.items: list[tuple[str, M]] = []
        bus.subscribe(key_expr, self.intake)

    @property
    def messages(self) -> list[M]:
        return [m for _, m in self.items]

    async def until(self, done: Callable[[list[M]], bool], timeout: float = TIMEOUT_S) -> list[M]:
        """Gather until ``done(messages)``; ``TimeoutError`` (with what came) after ``timeout`` s."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while not done(self.messages):
            left = deadline - loop.time()
            try:
                item = await asyncio.wait_for(self.intake.get(), max(left, 0.0))
            except TimeoutError:
                msg = f"gave up after {timeout} s with {len(self.items)} {self.cls.KIND} messages: {self.messages}"
                raise TimeoutError(msg) from None
            assert item is not None
            self.items.append((item.key, decode(item.payload, self.cls)))
        return self.messages


def held_in_first_batch(analyzer: Any) -> tuple[asyncio.Event, asyncio.Event]:
    """``analyzer``'s (a services.analyzer Analyzer) first batch waits, once it has begun (the first
    event), for the second to be set."""
    begun, go = asyncio.Event(), asyncio.Event()
    process = analyzer._process

    async def held(ctx: Any, items: Any) -> None:
        if not begun.is_set():
            begun.set()
            await go.wait()
        await process(ctx, items)

    analyzer._process = held
    return begun, go
