"""The capture thread's hand-over to the event loop (services.sources.capture), on real video files
decoded by OpenCV and a real event loop that is kept busy."""

from __future__ import annotations

import asyncio
from pathlib import Path

import cv2
import numpy as np

from services.sources.capture import HANDOVER, Capture, CapturedFrame

FRAMES = 50


def _clip(path: Path, fps: float) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (64, 48))
    for i in range(FRAMES):
        img = np.zeros((48, 64, 3), np.uint8)
        for bit in range(6):  # frame i shows i in binary: 8 px wide columns, white for a 1
            if i >> bit & 1:
                img[:, bit * 8 : bit * 8 + 8] = 255
        w.write(img)
    w.release()
    return path


def _level(f: CapturedFrame) -> int:
    """The frame's index, read back from its columns."""
    img = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    return sum(1 << bit for bit in range(6) if img[:, bit * 8 + 2 : bit * 8 + 6].mean() > 128)


def _run(cap: Capture, block_s: float) -> tuple[list[CapturedFrame], list[str], bool]:
    """Start ``cap``, keep the loop busy for up to ``block_s`` (the capture thread's join), then
    run it until the file ends: the frames handed on, the errors, whether the thread was still
    going when the loop came back."""

    async def main() -> tuple[list[CapturedFrame], list[str], bool]:
        loop = asyncio.get_running_loop()
        frames: list[CapturedFrame] = []
        errors: list[str] = []
        ended = loop.create_future()
        cap.start(loop, frames.append, lambda r: ended.set_result(r), errors.append)
        assert cap.thread is not None
        cap.thread.join(block_s)  # the loop is busy (a put blocked on a congested link)
        alive = cap.thread.is_alive()
        await asyncio.wait_for(ended, 10.0)
        return frames, errors, alive

    try:
        return asyncio.run(main())
    finally:
        cap.close()


def test_a_live_source_keeps_its_newest_frames_for_a_busy_loop_and_counts_the_rest(tmp_path: Path) -> None:
    """Each frame was a loop callback of its own with its JPEG, as many as came while the loop was
    busy; now at most HANDOVER wait, the newest, and the others are counted stale. (A file played at
    its own rate stands in for a live source here: it does not wait for the loop.)"""
    cap = Capture(str(_clip(tmp_path / "fast.mp4", 500.0)), realtime=True, max_fps=0.0, jpeg_quality=90)
    assert not cap.waits
    frames, errors, alive = _run(cap, 10.0)
    assert not alive  # the whole clip was played while the loop was busy
    assert [f.seq for f in frames] == list(range(HANDOVER))  # seq counts what was handed on
    assert [_level(f) for f in frames] == list(range(FRAMES - HANDOVER, FRAMES))  # the newest
    assert errors.count("stale") == FRAMES - HANDOVER
    stamps = [f.stamp_ns for f in frames]
    assert stamps == sorted(stamps)


def test_a_file_played_as_fast_as_it_decodes_waits_for_the_loop_and_loses_no_frame(tmp_path: Path) -> None:
    cap = Capture(str(_clip(tmp_path / "all.mp4", 10.0)), realtime=False, max_fps=0.0, jpeg_quality=90)
    assert cap.waits
    frames, errors, alive = _run(cap, 0.5)
    assert alive  # it waited for room while the loop was busy, HANDOVER frames ahead
    assert [f.seq for f in frames] == list(range(FRAMES))
    assert [_level(f) for f in frames] == list(range(FRAMES))
    assert errors == []
