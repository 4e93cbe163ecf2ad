"""Video from a camera device, a file or a stream URL (OpenCV) -> JPEG frames with their capture time.

The capture runs on its own thread: ``grab()`` (the frame is taken; ``stamp_ns = time.time_ns()``
right then), ``retrieve()``, JPEG encoding, then the frame waits in a hand-over of at most
:data:`HANDOVER` frames until the event loop takes it, ``(seq, stamp_ns, width, height, jpeg)``:
one loop callback is pending at a time and takes every frame waiting. ``seq`` counts the frames
handed on from 0. While the loop is busy (a put blocked on a congested link), a live source's
oldest waiting frame makes room for the newest (counted ``stale``: live video is worth its newest
frame), and a file played as fast as it decodes waits for room (every frame of it is wanted).
Until 2026-12-24 each frame was a loop callback of its own, its JPEG with it, as many as came
while the loop was busy. A file plays
at its own frame rate (``realtime``) or as fast as it decodes; ``max_fps`` skips frames (a live
source is still grabbed at its rate, so no stale frames pile up in the driver). The end of a file
ends the input (the service keeps running); a live camera or stream that stops giving frames (a
USB camera unplugged, an RTSP downlink dropping) is opened again, ``seq`` counting on.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2

from common.config import ConfigError

from .reopen import reopen

__all__ = ["HANDOVER", "Capture", "CapturedFrame", "open_capture"]

log = logging.getLogger(__name__)

HANDOVER = 8  # frames that wait for the event loop at most (a few MB of JPEG at 4K)


@dataclass(frozen=True)
class CapturedFrame:
    seq: int
    stamp_ns: int
    width: int
    height: int
    jpeg: bytes


def open_capture(source: str) -> Any:
    """An opened ``cv2.VideoCapture`` of a device index (``"0"``), a file or a URL; ConfigError if not."""
    src: int | str = int(source) if source.isdigit() else source
    cap = cv2.VideoCapture(src)
    if not cap.isOpened():
        cap.release()
        raise ConfigError(f"ingest.video: OpenCV cannot open {source!r}")
    return cap


class Capture:
    """The capture thread of one source."""

    def __init__(self, source: str, *, realtime: bool, max_fps: float, jpeg_quality: int) -> None:
        self.source = source
        self.cap = open_capture(source)
        fps = float(self.cap.get(cv2.CAP_PROP_FPS))
        self.is_file = not source.isdigit() and "://" not in source
        self.period_s = 1.0 / fps if realtime and self.is_file and fps > 0 else 0.0
        self.min_gap_ns = round(1e9 / max_fps) if max_fps > 0 else 0
        self.quality = jpeg_quality
        # a file played as fast as it decodes waits for room in the hand-over; a live source does not
        self.waits = self.is_file and not self.period_s
        self.stop = threading.Event()
        self.thread: threading.Thread | None = None
        self._room = threading.Condition()
        self._waiting: collections.deque[tuple[int, int, int, bytes]] = collections.deque()  # stamp, w, h, jpeg
        self._stale = 0  # live frames that made room for newer ones, not yet told to the loop
        self._scheduled = False  # a loop callback is pending
        self._seq = 0  # frames handed on (on the loop's thread)

    def start(
        self,
        loop: asyncio.AbstractEventLoop,
        on_frame: Callable[[CapturedFrame], None],
        on_end: Callable[[str], None],
        on_error: Callable[[str], None],
        on_reopened: Callable[[int], None] | None = None,
    ) -> None:
        """Run the capture thread. A file ends the input at its end (``on_end``); a live source
        (device or URL) that stops giving frames is reported (``on_error("link_lost")``) and opened
        again on :mod:`.reopen`'s schedule (``on_reopened(tries)``), until :meth:`close`."""

        def run() -> None:
            reason = "stopped"
            try:
                while not self.stop.is_set():
                    reason = self._play(loop, on_frame, on_error)
                    if self.stop.is_set() or self.is_file:
                        break
                    loop.call_soon_threadsafe(on_error, "link_lost")
                    log.warning("video input %s lost (%s): opening it again", self.source, reason)
                    tries = self._reopen()
                    if tries and on_reopened is not None:
                        loop.call_soon_threadsafe(on_reopened, tries)
            finally:
                self.cap.release()
                if not self.stop.is_set():
                    loop.call_soon_threadsafe(on_end, reason)

        self.thread = threading.Thread(target=run, name=f"capture-{self.source}", daemon=True)
        self.thread.start()

    def _play(
        self,
        loop: asyncio.AbstractEventLoop,
        on_frame: Callable[[CapturedFrame], None],
        on_error: Callable[[str], None],
    ) -> str:
        """Grab and hand on frames until the source gives none or :meth:`close`; why it stopped."""
        last_ns = -(1 << 62)
        next_t = time.monotonic()
        try:
            while not self.stop.is_set():
                if self.period_s:  # play a file at its own rate
                    delay = next_t - time.monotonic()
                    if delay > 0 and self.stop.wait(delay):
                        break
                    next_t = max(next_t + self.period_s, time.monotonic() - self.period_s)
                if not self.cap.grab():
                    return "end of the video"
                stamp = time.time_ns()
                if stamp - last_ns < self.min_gap_ns:
                    continue
                ok, img = self.cap.retrieve()
                if not ok or img is None:
                    loop.call_soon_threadsafe(on_error, "retrieve_failed")
                    continue
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
                if not ok:
                    loop.call_soon_threadsafe(on_error, "encode_failed")
                    continue
                last_ns = stamp
                self._offer(loop, (stamp, int(img.shape[1]), int(img.shape[0]), buf.tobytes()), on_frame, on_error)
        except cv2.error as err:  # a broken stream ends this opening, not the service
            return f"capture error: {err}"
        return "stopped"

    def _offer(self, loop: asyncio.AbstractEventLoop, frame: tuple[int, int, int, bytes],
               on_frame: Callable[[CapturedFrame], None], on_error: Callable[[str], None]) -> None:  # fmt: skip
        """Put a frame in the hand-over (making or waiting for room) and make sure a loop callback
        will take it."""
        with self._room:
            while self.waits and len(self._waiting) >= HANDOVER and not self.stop.is_set():
                self._room.wait(0.1)
            if len(self._waiting) >= HANDOVER:
                self._waiting.popleft()
                self._stale += 1
            self._waiting.append(frame)
            if self._scheduled:
                return
            self._scheduled = True
        loop.call_soon_threadsafe(self._deliver, on_frame, on_error)

    def _deliver(self, on_frame: Callable[[CapturedFrame], None], on_error: Callable[[str], None]) -> None:
        """On the loop: hand on every waiting frame, in order, and count the stale ones."""
        with self._room:
            frames, self._waiting = self._waiting, collections.deque()
            stale, self._stale = self._stale, 0
            self._scheduled = False
            self._room.notify_all()
        for _ in range(stale):
            on_error("stale")
        for stamp, width, height, jpeg in frames:
            on_frame(CapturedFrame(self._seq, stamp, width, height, jpeg))
            self._seq += 1

    def _reopen(self) -> int:
        """Open the live source again, waiting between tries; the tries it took (0: stopped first)."""
        self.cap.release()
        again = reopen(lambda: open_capture(self.source), self.stop)
        if again is None:
            return 0
        self.cap, tries = again
        return tries

    def close(self, timeout: float = 5.0) -> None:
        self.stop.set()
        if self.thread is None:
            self.cap.release()
        else:
            self.thread.join(timeout)
