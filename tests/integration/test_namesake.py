"""Two live instances of one service never share a name: the second refuses to start, unless the
first goes within Zenoh's lease (a process started again before its predecessor's end is seen)."""

from __future__ import annotations

import asyncio
import logging

import pytest

from common import runtime
from common.bus import Bus
from common.config import BusConfig, ConfigError
from common.counters import Counters
from common.runtime import Context, serve

from .conftest import free_port, peer_cfg


class Probe:
    """A service that declares itself ready and runs until told to return."""

    name = "probe"

    def __init__(self) -> None:
        self.counters = Counters()
        self.done = asyncio.Event()
        self.started = asyncio.Event()

    async def warm_up(self) -> None:
        pass

    async def run(self, ctx: Context) -> None:
        self.started.set()
        ctx.ready()
        await self.done.wait()


def _pair(endpoint: str) -> tuple[BusConfig, BusConfig]:
    """Two namesakes: the second connects to the first directly as well as to the first peer, so
    it knows the first's token when its session opens (peers meet through gossip otherwise, and a
    namesake that a session has not met yet goes unseen: docs/design.md)."""
    first_ep = f"tcp/127.0.0.1:{free_port()}"
    first = BusConfig(root="semmap", listen=(first_ep,), connect=(endpoint,), instance="p0")
    second = BusConfig(root="semmap", listen=("tcp/127.0.0.1:0",), connect=(endpoint, first_ep), instance="p0")
    return first, second


async def _instances(watcher: Bus) -> list[str]:
    return [watcher.keys.parse(k).instance for k in await watcher.alive_now(watcher.keys.alive_of("probe"))]


def test_a_second_instance_of_one_name_refuses_to_start(endpoint: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runtime, "NAMESAKE_WAIT_S", 1.0)

    async def main() -> None:
        watcher = await Bus.open(peer_cfg(endpoint, first=True))
        first, second, other = Probe(), Probe(), Probe()
        cfg_a, cfg_b = _pair(endpoint)
        a = asyncio.create_task(serve(first, cfg_a))
        assert not await watcher.wait_alive(["probe"], timeout=10)
        with pytest.raises(ConfigError, match="bus.instance 'p0': another probe of that name is live"):
            await asyncio.wait_for(serve(second, cfg_b), 10)
        assert not second.started.is_set()  # it never declared a token or took an input
        c = asyncio.create_task(serve(other, peer_cfg(endpoint, first=False, instance="p1")))
        assert not await watcher.wait_alive(["probe"], timeout=10, count=2)  # another name starts
        assert sorted(await _instances(watcher)) == ["p0", "p1"]
        first.done.set()
        other.done.set()
        assert await a == 0 and await c == 0
        await watcher.close()

    asyncio.run(main())


class _Waiting(logging.Handler):
    """Sets ``event`` when the runtime says it waits for a namesake to go."""

    def __init__(self, event: asyncio.Event) -> None:
        super().__init__()
        self.event = event

    def emit(self, record: logging.LogRecord) -> None:
        if "waiting up to" in record.getMessage():
            self.event.set()  # logged on the loop's own thread


def test_an_instance_started_again_waits_for_its_predecessor_to_go(endpoint: str) -> None:
    async def main() -> None:
        watcher = await Bus.open(peer_cfg(endpoint, first=True))
        tokens: list[bool] = []
        back = asyncio.Event()

        def on_change(key: str, up: bool) -> None:
            tokens.append(up)
            if tokens == [True, False, True]:
                back.set()

        old, new = Probe(), Probe()
        cfg_a, cfg_b = _pair(endpoint)
        a = asyncio.create_task(serve(old, cfg_a))
        assert not await watcher.wait_alive(["probe"], timeout=10)
        watcher.watch_alive(watcher.keys.alive("probe", "p0"), on_change)
        waiting = asyncio.Event()
        handler = _Waiting(waiting)
        logging.getLogger("common.runtime").addHandler(handler)
        try:
            b = asyncio.create_task(serve(new, cfg_b))
            await asyncio.wait_for(waiting.wait(), 10)
        finally:
            logging.getLogger("common.runtime").removeHandler(handler)
        assert not new.started.is_set()  # the name is taken: it waits
        old.done.set()
        assert await a == 0
        await asyncio.wait_for(new.started.wait(), 10)  # the old token went: it starts
        await asyncio.wait_for(back.wait(), 10)  # one token of that name at a time
        new.done.set()
        assert await b == 0
        await watcher.close()

    asyncio.run(main())
