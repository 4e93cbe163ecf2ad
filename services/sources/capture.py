"""Video from a camera device, a file or a stream URL (OpenCV) -> JPEG frames with their capture time.

The capture runs on its own thread: ``grab()`` (the frame is taken; ``stamp_ns = time.time_ns()``
right then), ``retrieve()``, JPEG encoding, then ``call_soon_threadsafe`` hands ``(seq, stamp_ns,
width, height, jpeg)`` to the event loop. ``seq`` counts the frames published from 0. A file plays
at its own frame rate (``realtime``) or as fast as it decodes; ``max_fps`` skips frames (a live
source is still grabbed at its rate, so no stale frames pile up in the driver). The end of a file
ends the input (the service keeps running); a live camera or stream that stops giving frames (a
USB camera unplugged, an RTSP downlink dropping) is opened again, ``seq`` counting on.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2

from common.config import ConfigError

from .reopen import reopen

__all__ = ["Capture", "CapturedFrame", "open_capture"]

log = logging.getLogger(__name__)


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
        self.stop = threading.Event()
        self.thread: threading.Thread | None = None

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
            seq = 0
            reason = "stopped"
            try:
                while not self.stop.is_set():
                    seq, reason = self._play(loop, on_frame, on_error, seq)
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
        seq: int,
    ) -> tuple[int, str]:
        """Grab and hand on frames until the source gives none or :meth:`close`; (the next seq, why)."""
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
                    return seq, "end of the video"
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
                frame = CapturedFrame(seq, stamp, int(img.shape[1]), int(img.shape[0]), buf.tobytes())
                loop.call_soon_threadsafe(on_frame, frame)
                seq += 1
        except cv2.error as err:  # a broken stream ends this opening, not the service
            return seq, f"capture error: {err}"
        return seq, "stopped"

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
