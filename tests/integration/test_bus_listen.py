"""Where a service listens: an endpoint it is told to listen on (``--listen``, a router's own) that
cannot be bound fails its start naming it; the default meeting point of the peers on a machine may
be taken. Real Zenoh sessions on 127.0.0.1, multicast scouting off."""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import Iterator

import pytest

from common.bus import Bus
from common.config import BusConfig, ConfigError

from .conftest import free_port

NOT_HERE = "tcp/192.0.2.1:7447"  # TEST-NET-1 (RFC 5737): an address no host of ours has


@contextlib.contextmanager
def _listening(port: int) -> Iterator[None]:
    """Loopback ``port`` taken by a plain listening socket."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        yield


@pytest.mark.parametrize("mode", ["peer", "router"])
@pytest.mark.parametrize("where", ["a port in use", "an address not on this host"])
def test_a_listen_endpoint_that_cannot_be_bound_fails_the_start_naming_it(mode: str, where: str) -> None:
    """`semmap run X --listen EP` with EP's port in use or its address on no interface of this host
    started all the same, listening on the other endpoints or on none (`listen/exit_on_failure` was
    false whatever the endpoints): nothing could reach the service where it was said to be."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}" if where == "a port in use" else NOT_HERE
    cfg = BusConfig(mode=mode, listen=("tcp/127.0.0.1:0", endpoint))
    with _listening(port), pytest.raises(ConfigError) as got:
        asyncio.run(Bus.open(cfg))
    text = str(got.value)
    assert text.startswith(
        f"could not open a Zenoh session ({mode} mode; connect to none; listen on "
        f"tcp/127.0.0.1:0, {endpoint}): Can not create a new TCP listener bound to {endpoint}: "
    )
    assert ".rs:" not in text, text  # fmt: skip


def test_peers_without_endpoints_start_when_the_meeting_point_is_taken() -> None:
    """The first peer on a machine listens on the default endpoint; a later one finds it taken (by
    the first, or by a peer of another program on this machine) and listens on a free port only,
    connected to it: that stays a start, not a failure."""

    async def main() -> None:
        first = await Bus.open(BusConfig(root="listen_test"))
        try:
            later = await Bus.open(BusConfig(root="listen_test"))
            await later.close()
        finally:
            await first.close()

    asyncio.run(main())
