"""Free loopback ports for tests, apart per pytest-xdist worker.

``bind(0)`` and close hands out a port the kernel may give again at once: to another worker's
``bind(0)``, or to a Zenoh peer listening on port 0, before the test binds it (a test of another
worker then failed to listen, or two tests' peers met). Each worker takes its ports in turn from a
range of its own below the kernel's ephemeral ports (32768-60999 by default), checking that each
is free, so no two workers are handed one port and no ephemeral bind takes one.
"""

from __future__ import annotations

import itertools
import os
import socket

__all__ = ["free_port"]

_FIRST, _SPAN, _WORKERS = 20000, 1500, 8  # ports 20000-31999
_worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
_base = _FIRST + _SPAN * (int(_worker[2:]) % _WORKERS if _worker[2:].isdigit() else 0)
# from a place of this process's own: two test sessions at once (two checkouts) do not walk the
# range in step, each handed the port the other is about to bind
_turn = itertools.count(os.getpid() % _SPAN)


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port (TCP, or UDP with ``socket.SOCK_DGRAM``) nobody is bound to now."""
    for _ in range(_SPAN):
        port = _base + next(_turn) % _SPAN
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:  # in use (or a connection of an earlier test still in TIME_WAIT)
                continue
            return port
    with socket.socket(socket.AF_INET, kind) as s:  # the whole range taken: the kernel's choice
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
