"""Opening a lost live input again (a MAVLink serial port or TCP link, a camera or stream URL):
tries after waits of ``WAITS_S`` (then the last, repeated) until one opens or a stop is asked for.
One schedule for every input, on the input's own thread (``threading.Event.wait``: a stop ends the
wait at once)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TypeVar

from common.config import ConfigError

__all__ = ["WAITS_S", "reopen"]

T = TypeVar("T")

#: Waits before each try, seconds (then the last, repeated).
WAITS_S = (0.5, 1.0, 2.0, 5.0)


def reopen(open_input: Callable[[], T], stop: threading.Event) -> tuple[T, int] | None:
    """``open_input()`` after each wait until it returns (its :class:`ConfigError`: not yet, try
    again), with the tries it took; None when ``stop`` is set first."""
    tries = 0
    while not stop.wait(WAITS_S[min(tries, len(WAITS_S) - 1)]):
        tries += 1
        try:
            return open_input(), tries
        except ConfigError:
            continue
    return None
