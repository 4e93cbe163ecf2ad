"""The analyzer's frame intake is bounded in payload bytes, every drone together."""

from __future__ import annotations

import asyncio

from common.bus import MAX_BYTES, Delivery
from common.keys import Keys
from services.analyzer.service import Analyzer
from services.analyzer.settings import AnalyzerSettings

KEYS = Keys()
JPEG = 800_000  # a q90 1080p frame, bytes (a raw bgr8 one: 6.2 MB)


def test_the_frame_intake_holds_at_most_queue_bytes_of_frames_over_all_drones() -> None:
    """Lossless, 32 frames queued per drone: 8 drones of 4 JPEG frames each fit the item bounds
    (26 MB), and ``queue_bytes`` for 10 frames refuses the other 22, counted as lost. Bounded in
    items only, 256 drones of 32 raw frames were 50 GB."""

    async def main() -> tuple[Analyzer, int, int, int]:
        an = Analyzer(AnalyzerSettings(share=False, lossless=True, queue_bytes=10 * JPEG))
        frames = an.frames_intake()
        for i in range(4):
            for d in range(8):
                frames.put(Delivery(KEYS.frame(f"d{d}"), bytes(JPEG), i))
        plain = Analyzer(AnalyzerSettings(share=False))
        for analyzer in (an, plain):
            analyzer.pool.shutdown()
        return an, len(frames), frames.held_bytes, plain.frames_intake().max_bytes

    an, queued, held, default = asyncio.run(main())
    assert queued == 10 and held == 10 * JPEG
    assert an.counters.get("frames.received") == 32 and an.counters.get("frames.dropped.lost") == 22
    assert default == MAX_BYTES
