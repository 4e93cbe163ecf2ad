"""services.refused.share_record: which Progress records of a stage's key the share takes, as the
analyzer's and the projector's _on_progress read them."""

from __future__ import annotations

from common.bus import Delivery
from common.counters import Counters
from common.messages import REFUSED, ROOM, Progress, encode
from services.refused import share_record


def _item(status: str) -> Delivery:
    p = Progress(drone="d1", seq=3, stamp_ns=7, stage="analyzer", label="", status=status, instance="a1",
                 arrive_ns=1, done_ns=2)  # fmt: skip
    return Delivery("semmap/d1/@progress/analyzer", encode(p), 0)


def test_a_final_or_refused_record_is_the_shares_and_a_room_notice_is_not() -> None:
    counters = Counters()
    for status in ("ok", "evicted", REFUSED):
        p = share_record(_item(status), counters)
        assert p is not None and (p.drone, p.seq, p.stamp_ns, p.status) == ("d1", 3, 7, status)
    assert share_record(_item(ROOM), counters) is None
    assert counters.snapshot() == {}


def test_a_payload_that_does_not_decode_is_counted_by_reason() -> None:
    counters = Counters()
    assert share_record(Delivery("semmap/d1/@progress/analyzer", b"\xc1", 0), counters) is None
    assert counters.get("progress.dropped.not_msgpack") == 1
