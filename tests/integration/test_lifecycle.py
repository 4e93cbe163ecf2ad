"""A service's life under real signals: SIGTERM while it warms up ends it there, with no token;
SIGTERM while it runs drains it; either way the process exits 0 and the token is gone; given a
stats file, it writes its stats there at exit, after the drain."""

from __future__ import annotations

import asyncio
import json
import os
import signal
from pathlib import Path

import msgpack
import pytest

from common.bus import Bus
from common.counters import Counters
from common.runtime import Context, serve

from .conftest import peer_cfg


class Slow:
    """A service whose warm-up lasts until ``warmed`` is set and whose drain takes a moment."""

    name = "probe"

    def __init__(self) -> None:
        self.counters = Counters()
        self.warming = asyncio.Event()
        self.warmed = asyncio.Event()
        self.ran = asyncio.Event()
        self.drained = False

    async def warm_up(self) -> None:
        self.warming.set()
        await self.warmed.wait()  # a model that takes its time to load

    async def run(self, ctx: Context) -> None:
        self.ran.set()
        ctx.ready()
        await ctx.stopping.wait()
        await asyncio.sleep(0.2)
        self.drained = True


async def _tokens(watcher: Bus) -> list[str]:
    return await watcher.alive_now(watcher.keys.alive_of("probe"))


def test_sigterm_during_warm_up_ends_the_service_without_a_token(endpoint: str) -> None:
    async def main() -> None:
        watcher = await Bus.open(peer_cfg(endpoint, first=True))
        ups: list[str] = []
        watcher.watch_alive(watcher.keys.alive_of("probe"), lambda key, up: up and ups.append(key))
        slow = Slow()
        task = asyncio.create_task(serve(slow, peer_cfg(endpoint, first=False, instance="s0")))
        await asyncio.wait_for(slow.warming.wait(), 10)
        os.kill(os.getpid(), signal.SIGTERM)  # the runtime's handler, not the default: the test goes on
        # before: the warm-up ran on to its end (here: never), then the token was declared
        assert await asyncio.wait_for(task, 10) == 0
        assert not slow.ran.is_set() and ups == [] and await _tokens(watcher) == []
        await watcher.close()

    asyncio.run(main())


async def _running(
    endpoint: str, service: Slow, instance: str, stats_file: Path | None = None
) -> tuple[Bus, asyncio.Task[int]]:
    """A watcher peer, and ``service`` (warm at once) served until its token is up."""
    watcher = await Bus.open(peer_cfg(endpoint, first=True))
    service.warmed.set()
    task = asyncio.create_task(serve(service, peer_cfg(endpoint, first=False, instance=instance), stats_file))
    assert not await watcher.wait_alive(["probe"], timeout=10)
    return watcher, task


def test_sigterm_while_running_drains_and_the_token_goes(endpoint: str) -> None:
    async def main() -> None:
        slow = Slow()
        watcher, task = await _running(endpoint, slow, "s1")
        os.kill(os.getpid(), signal.SIGTERM)
        assert await asyncio.wait_for(task, 10) == 0
        assert slow.drained
        assert await watcher.wait_gone(watcher.keys.alive_of("probe"), timeout=10)
        await watcher.close()

    asyncio.run(main())


class Stuck(Slow):
    """A service whose drain would not end by itself (a peer that never answers)."""

    async def run(self, ctx: Context) -> None:
        self.ran.set()
        ctx.ready()
        await ctx.stopping.wait()
        await asyncio.Event().wait()


def test_a_second_signal_while_draining_stops_the_service_now(endpoint: str) -> None:
    async def main() -> None:
        watcher, task = await _running(endpoint, Stuck(), "s2")
        os.kill(os.getpid(), signal.SIGTERM)
        done, _ = await asyncio.wait({task}, timeout=0.5)
        assert not done  # draining, for up to DRAIN_TIMEOUT_S (30 s)
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C again
        assert await asyncio.wait_for(task, 5) == 1  # cancelled: not a clean drain
        assert await watcher.wait_gone(watcher.keys.alive_of("probe"), timeout=10)
        await watcher.close()

    asyncio.run(main())


class Publisher(Slow):
    """A service whose drain does work that counts (the mapper's last publication and files)."""

    async def run(self, ctx: Context) -> None:
        self.counters.inc("maps.published")
        self.ran.set()
        ctx.ready()
        await ctx.stopping.wait()
        self.counters.inc("maps.published")  # the final state, published while draining
        self.drained = True


def test_the_stats_file_holds_the_counters_after_the_drain_which_a_query_before_the_stop_misses(
    endpoint: str, tmp_path: Path
) -> None:
    """`semmap process` read its report's counters with an @stats query after the replays and
    before the stops: the mapper's last MapState and file write (its drain) were missing from it
    (maps.published 286 where the mapper's exit log said 287). At exit the service writes its
    stats to ``stats_file``: what @stats would answer then."""

    async def main() -> None:
        pub = Publisher()
        pub.warmed.set()
        watcher = await Bus.open(peer_cfg(endpoint, first=True))
        stats_file = tmp_path / "probe.stats.json"
        task = asyncio.create_task(serve(pub, peer_cfg(endpoint, first=False, instance="p0"), stats_file))
        assert not await watcher.wait_alive(["probe"], timeout=10)
        ((_, before),) = await watcher.get(watcher.keys.stats("probe", "p0"), timeout=10)
        assert msgpack.unpackb(before)["counters"] == {"maps.published": 1}
        assert not stats_file.exists()  # written at exit, not before
        os.kill(os.getpid(), signal.SIGTERM)
        assert await asyncio.wait_for(task, 10) == 0 and pub.drained
        final = json.loads(stats_file.read_text())
        assert (final["service"], final["instance"]) == ("probe", "p0")
        assert final["counters"] == {"maps.published": 2}
        assert [p.name for p in tmp_path.iterdir()] == ["probe.stats.json"]  # no temporary left
        await watcher.close()

    asyncio.run(main())


class BrokenStats(Publisher):
    """A service whose stats callable fails once it has stopped (its state torn down)."""

    async def run(self, ctx: Context) -> None:
        ctx.extra_stats["share"] = lambda: {"live": 1 // int(not self.drained)}
        await super().run(ctx)


def test_a_stats_file_that_cannot_be_made_does_not_change_the_service_s_outcome(
    endpoint: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Only OSError, TypeError and ValueError were caught: any other error of a stats callable at
    exit escaped serve's finally over the service's own clean exit."""

    async def main() -> None:
        watcher, task = await _running(endpoint, BrokenStats(), "b0", stats_file=tmp_path / "b0.stats.json")
        os.kill(os.getpid(), signal.SIGTERM)
        assert await asyncio.wait_for(task, 10) == 0
        await watcher.close()

    asyncio.run(main())
    assert not (tmp_path / "b0.stats.json").exists()
    assert any("could not write the stats" in r.getMessage() for r in caplog.records)
