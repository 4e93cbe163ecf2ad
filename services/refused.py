"""A lossless stage's notice that its full intake refused an input: a Progress record ``refused``.

A lossless stage's intake (``Overflow.REJECT_NEW``) refuses an input it has no room for (its
``queue``, its bytes bound). The sender waits for that input's Progress record; without one it
learnt nothing, and a lossless replay waited ``idle_timeout_s`` and failed (until 2026-12-24). Now
the stage publishes, on its normal progress key, a record with status
:data:`~common.messages.REFUSED` for it: the replay sends the frame again (``tracker.py``). The
drone and label come from the input's key, the seq and stamp from the first bytes of its payload
(:func:`~common.messages.peek_seq`: the rest, a frame's pixels, is not decoded, nor handed over).
"""

from __future__ import annotations

import time

from common.bus import Delivery, Qos
from common.keys import KeyExprError
from common.limits import NameLimit
from common.messages import REFUSED, MessageError, Progress, peek_seq
from common.runtime import Context

__all__ = ["notify_refused"]


def notify_refused(ctx: Context, stage: str, drones: NameLimit, notice: Delivery) -> bool:
    """Publish the ``refused`` record of the input ``notice`` stands for (the intake's
    ``on_refused``, on the event loop); whether it went out: not where its key is not a drone's
    input, its seq and stamp cannot be read from its first bytes, or its drone is one more than
    the stage keeps state for (its key would be one more, as for the inputs it drops)."""
    keys = ctx.bus.keys
    try:
        pk = keys.parse(notice.key)
    except KeyExprError:
        return False
    head = peek_seq(notice.payload)
    if not pk.drone or head is None or not drones.keeps(pk.drone):
        return False
    seq, stamp_ns = head
    try:
        rec = Progress(drone=pk.drone, seq=seq, stamp_ns=stamp_ns, stage=stage, label=pk.label, status=REFUSED,
                       instance=ctx.instance, arrive_ns=notice.arrive_ns, done_ns=time.time_ns())  # fmt: skip
        ctx.bus.put(keys.progress(pk.drone, stage), rec, Qos.CONTROL)
    except MessageError:  # (not from the names of a parsed key and peeked integers: a stamp out of int64)
        return False
    return True
