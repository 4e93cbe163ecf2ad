"""A lossless stage's notices of its full intake: a Progress record ``refused`` for an input it
refused, and ``room`` once it has room again for a drone it refused while it held none of it.

A lossless stage's intake (``Overflow.REJECT_NEW``) refuses an input it has no room for (its
``queue``, its bytes bound). The sender waits for that input's Progress record; without one it
learnt nothing, and a lossless replay waited ``idle_timeout_s`` and failed (until 2026-12-24). Now
the stage publishes, on its normal progress key, a record with status
:data:`~common.messages.REFUSED` for it: the replay sends the frame again (``tracker.py``) when the
stage next reports an input of that drone finished. A drone none of whose inputs the stage held
when it refused (refused for the bytes, or the groups, that every drone shares) has no such record
to come: the intake gives it room when it next takes an item (``on_room``) and the stage publishes a
record with status :data:`~common.messages.ROOM` for it, with the refused input's seq and stamp, on
which the replay sends again what that instance refused of the drone (until 2026-12-24 its frames
went again only when a service restarted). The drone and label come from the input's key, the seq
and stamp from the first bytes of its payload (:func:`~common.messages.peek_seq`: the rest, a
frame's pixels, is not decoded, nor handed over).

The other instances of the stage read the same key: :func:`share_record` gives them the records
their share takes (finished and refused ones; a room notice is for the replay only).
"""

from __future__ import annotations

import time

from common.bus import Delivery, Qos
from common.counters import Counters
from common.keys import KeyExprError
from common.limits import NameLimit
from common.messages import REFUSED, ROOM, MessageError, Progress, decode, peek_seq
from common.runtime import Context

__all__ = ["notify_refused", "notify_room", "share_record"]


def notify_refused(ctx: Context, stage: str, drones: NameLimit, notice: Delivery) -> bool:
    """Publish the ``refused`` record of the input ``notice`` stands for (the intake's
    ``on_refused``, on the event loop); whether it went out: not where its key is not a drone's
    input, its seq and stamp cannot be read from its first bytes, or its drone is one more than
    the stage keeps state for (its key would be one more, as for the inputs it drops)."""
    return _notify(ctx, stage, drones, notice, REFUSED)


def notify_room(ctx: Context, stage: str, drones: NameLimit, notice: Delivery) -> bool:
    """Publish the ``room`` record for the drone of the refused input ``notice`` stands for (the
    intake's ``on_room``, on the event loop), with that input's seq, stamp and label; whether it
    went out (as :func:`notify_refused`)."""
    return _notify(ctx, stage, drones, notice, ROOM)


def share_record(item: Delivery, counters: Counters) -> Progress | None:
    """The Progress record ``item`` (of the stage's progress key) carries, if it is one for the
    share: final (an input finished) or :data:`~common.messages.REFUSED`; None for a
    :data:`~common.messages.ROOM` notice (nothing about an input: for the replay) and for a payload
    that does not decode (counted ``progress.dropped.<reason>``)."""
    try:
        p = decode(item.payload, Progress)
    except MessageError as err:
        counters.inc(f"progress.dropped.{err.reason}")
        return None
    return p if p.final or p.status == REFUSED else None


def _notify(ctx: Context, stage: str, drones: NameLimit, notice: Delivery, status: str) -> bool:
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
        rec = Progress(drone=pk.drone, seq=seq, stamp_ns=stamp_ns, stage=stage, label=pk.label, status=status,
                       instance=ctx.instance, arrive_ns=notice.arrive_ns, done_ns=time.time_ns())  # fmt: skip
        ctx.bus.put(keys.progress(pk.drone, stage), rec, Qos.CONTROL)
    except MessageError:  # (not from the names of a parsed key and peeked integers: a stamp out of int64)
        return False
    return True
