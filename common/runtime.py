"""Service lifecycle: the bus, warm-up, readiness, signals, graceful drain and shutdown, counters.

A service is an object with a ``name``, ``counters`` (:class:`Counters`), ``async warm_up()``
(load the model, the grid, ...; before anything is declared) and ``async run(ctx)``. ``run``
subscribes, then calls ``ctx.ready()``, which declares the liveliness token
``<root>/@alive/<service>/<instance>`` (so whoever waits for the token knows the service is warm and
listening), and works until ``ctx.stopping`` is set; then it drains what it has queued and returns.
The runtime installs SIGINT/SIGTERM handlers while the service runs (never at import; a second
signal while it drains cancels the drain: exit 1, as a second Ctrl-C is meant), answers
``<root>/@stats/<service>/<instance>`` with the counters, and on exit logs them and, given a
``stats_file`` (``semmap run <service> --stats-file F``), writes there what ``@stats`` would answer
then, as JSON: the counters after the drain (a query before the stop misses what the drain does: the
mapper's final publication and files).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import re
import signal
import socket
import time
from collections.abc import Awaitable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import msgpack

from .bus import Bus
from .config import BusConfig, ConfigError
from .counters import Counters, Latencies
from .files import write_atomic
from .keys import KeyExprError, check_name

__all__ = ["Context", "Service", "default_instance", "instance_name", "run_service", "serve"]

log = logging.getLogger(__name__)

DRAIN_TIMEOUT_S = 30.0
NAMESAKE_WAIT_S = 12.0  # Zenoh's lease (10 s) and a margin: how long a predecessor's token may outlive it


class Service(Protocol):
    name: str
    counters: Counters

    async def warm_up(self) -> None: ...

    async def run(self, ctx: Context) -> None: ...


def _chunk(text: str) -> str:
    """``text`` with every character a key chunk may not hold made ``-``."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", text)


def default_instance() -> str:
    """``<host>-<pid>``, reduced to the characters a key chunk may hold."""
    return _chunk(f"{socket.gethostname()}-{os.getpid()}")[:60]


def instance_name(value: str) -> str:
    """The instance id ``value`` asks for: ``{host}`` in it becomes this host's name (so replicas
    of one container definition get distinct ids that their healthcheck can name too); empty
    gives :func:`default_instance`. :class:`ConfigError` if the result is not a valid name."""
    if not value:
        return default_instance()
    name = value.replace("{host}", _chunk(socket.gethostname()))
    try:
        return check_name("instance", name)
    except KeyExprError as err:
        raise ConfigError(f"bus.instance {value!r}: {err}") from None


@dataclass
class Context:
    """What a running service gets from the runtime."""

    bus: Bus
    service: str
    instance: str
    counters: Counters
    latencies: Latencies = field(default_factory=Latencies)
    stopping: asyncio.Event = field(default_factory=asyncio.Event)
    extra_stats: dict[str, Any] = field(default_factory=dict)
    exit_code: int = 0
    _token: Any = None
    started_ns: int = field(default_factory=time.time_ns)

    def ready(self) -> None:
        """Declare this service warm and listening: its counters queryable
        ``<root>/@stats/<service>/<instance>`` and its liveliness token; idempotent."""
        if self._token is None:
            stats_key = self.bus.keys.stats(self.service, self.instance)

            async def answer_stats(key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
                return [(stats_key, msgpack.packb(self.stats(), use_bin_type=True))]

            self.bus.queryable(stats_key, answer_stats)
            self._token = self.bus.declare_token(self.bus.keys.alive(self.service, self.instance))
            log.info("%s/%s ready", self.service, self.instance)

    def stats(self) -> dict[str, Any]:
        return {
            "service": self.service,
            "instance": self.instance,
            "uptime_s": (time.time_ns() - self.started_ns) / 1e9,
            "counters": self.counters.snapshot(),
            "latencies": self.latencies.summary(),
            "bridge": self.bus.bridge.stats(),  # samples staged for the loop now and at most (a stalled loop)
            # a callable is read when the stats are asked for (a live view, not the one at start)
            **{k: (v() if callable(v) else v) for k, v in self.extra_stats.items()},
        }


async def serve(service: Service, cfg: BusConfig, stats_file: str | os.PathLike[str] | None = None) -> int:
    """Run ``service`` on a bus opened from ``cfg`` until it returns or a signal stops it; at exit
    its stats go to ``stats_file`` (JSON, written atomically) when given."""
    loop = asyncio.get_running_loop()
    instance = instance_name(cfg.instance)
    bus = await Bus.open(cfg)
    ctx = Context(bus=bus, service=service.name, instance=instance, counters=service.counters)
    signals = (signal.SIGINT, signal.SIGTERM)
    again = asyncio.Event()  # a second signal while draining: stop now (Ctrl-C twice)

    def on_signal() -> None:
        (again if ctx.stopping.is_set() else ctx.stopping).set()

    for sig in signals:
        loop.add_signal_handler(sig, on_signal)
    code = 0
    try:
        t0 = time.perf_counter()
        # a stop before the service is up ends it there: no token (a replay waiting for it would start)
        if not await _unless_stopping(service.warm_up(), ctx.stopping):
            log.info("%s/%s stopped during warm-up", service.name, instance)
            return code
        log.info("%s/%s warm in %.1f s", service.name, instance, time.perf_counter() - t0)
        if not await _unless_stopping(_no_namesake(bus, service.name, instance), ctx.stopping):
            log.info("%s/%s stopped before it was ready", service.name, instance)
            return code

        task = asyncio.create_task(service.run(ctx))
        await _until_done_or_set(task, ctx.stopping)
        if not task.done():
            log.info("%s/%s stopping: draining (a second signal stops it now)", service.name, instance)
            await _until_done_or_set(task, again, DRAIN_TIMEOUT_S)
            if not task.done():
                why = "a second signal" if again.is_set() else f"no drain in {DRAIN_TIMEOUT_S:.0f} s"
                log.warning("%s/%s cancelled: %s", service.name, instance, why)
                task.cancel()
        try:
            await task
        except asyncio.CancelledError:
            code = 1
        code = code or ctx.exit_code
    finally:
        for sig in signals:
            loop.remove_signal_handler(sig)
        await bus.close()
        log.info("%s/%s counters: %s", service.name, instance, service.counters.summary())
        if stats_file is not None:
            _write_stats(Path(stats_file), ctx)
    return code


def _write_stats(path: Path, ctx: Context) -> None:
    """``ctx.stats()`` as JSON into ``path`` (through a temporary file, fsynced: a reader sees all or
    none); a failure is logged, never raised over the service's own outcome."""
    try:
        write_atomic(path, json.dumps(ctx.stats(), default=str))
    except Exception as err:  # a disk error, or a service's extra_stats callable failing at exit
        log.error("%s/%s: could not write the stats to %s: %s", ctx.service, ctx.instance, path, err)


async def _until_done_or_set(task: asyncio.Future[Any], event: asyncio.Event, timeout: float | None = None) -> None:
    """Wait until ``task`` is done or ``event`` is set (or ``timeout`` passes); cancels neither."""
    waiter = asyncio.create_task(event.wait())
    try:
        await asyncio.wait({task, waiter}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
    finally:
        waiter.cancel()


async def _unless_stopping(work: Awaitable[None], stopping: asyncio.Event) -> bool:
    """Await ``work`` unless ``stopping`` is set first, which cancels it: whether it finished with
    no stop asked for (its error, if it raised, is raised)."""
    task = asyncio.ensure_future(work)
    await _until_done_or_set(task, stopping)
    if task.done():
        task.result()
        return not stopping.is_set()
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    return False


async def _no_namesake(bus: Bus, service: str, instance: str) -> None:
    """:class:`ConfigError` if another ``service`` of this instance name is live: two would ignore
    each other (sharing drones, each counts as the other) and both do every frame. A token of that
    name may be a predecessor's whose end the network has not noticed yet (a process killed and
    started again), so it is given Zenoh's lease to go."""
    key = bus.keys.alive(service, instance)
    if not await bus.alive_now(key):
        return
    log.warning("%s/%s: a live %s has this instance name; waiting up to %.0f s for it to go", service, instance,
                service, NAMESAKE_WAIT_S)  # fmt: skip
    if not await bus.wait_gone(key, NAMESAKE_WAIT_S):
        msg = (f"bus.instance {instance!r}: another {service} of that name is live; give each instance its own "
               f"(--instance NAME, or {{host}} in it for replicas)")  # fmt: skip
        raise ConfigError(msg)


def run_service(service: Service, cfg: BusConfig, stats_file: str | os.PathLike[str] | None = None) -> int:
    """The process entry of a service: ``asyncio.run(serve(...))``."""
    return asyncio.run(serve(service, cfg, stats_file))
