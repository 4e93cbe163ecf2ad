"""The analyzer's optional overlay: the newest frame with its heatmap, for a person to look at.

``--overlay-port P`` serves it on its own thread as MJPEG over HTTP (``http://host:P/`` streams,
``/frame.jpg`` is one picture); ``--overlay-dir D`` writes ``D/<drone>.png`` (atomically, at most
twice a second per drone). The composite is made in the worker thread that ran the model; JPEG
encoding happens in the HTTP thread, only when someone watches.
"""

from __future__ import annotations

import http.server
import logging
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from common.files import remove_stale_temporaries, write_atomic

__all__ = ["Overlay", "compose"]

log = logging.getLogger(__name__)
U8 = NDArray[np.uint8]
BOUNDARY = "semmapframe"


def compose(img: U8, heatmap: Any, threshold: float = 0.5) -> U8:
    """``img`` with the heatmap's probabilities drawn over it (colour where p >= ``threshold``)."""
    h, w = img.shape[:2]
    m = np.array([[heatmap.stride[0], 0.0, heatmap.offset[0]], [0.0, heatmap.stride[1], heatmap.offset[1]]])
    prob = cv2.warpAffine(heatmap.prob.astype(np.float32), m, (w, h), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)  # fmt: skip
    colour = cv2.applyColorMap(np.clip(prob * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_JET)
    mask = (prob >= threshold)[..., None]
    out = np.where(mask, cv2.addWeighted(img, 0.5, colour, 0.5, 0.0), img)
    return np.asarray(out, dtype=np.uint8)


class Overlay:
    def __init__(self, *, port: int = 0, directory: str = "", host: str = "127.0.0.1") -> None:
        self.port = port
        self.directory = Path(directory) if directory else None
        self.host = host
        self._lock = threading.Lock()
        self._newest: U8 | None = None
        self._changed = threading.Condition(self._lock)
        self._written: dict[str, float] = {}
        self._server: http.server.ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    def update(self, drone: str, img: U8, heatmap: Any) -> None:
        pic = compose(img, heatmap)
        with self._changed:
            self._newest = pic
            self._changed.notify_all()
        if self.directory is not None:
            now = time.monotonic()
            if now - self._written.get(drone, 0.0) >= 0.5:
                self._written[drone] = now
                self.directory.mkdir(parents=True, exist_ok=True)
                ok, buf = cv2.imencode(".png", pic)
                if ok:  # a picture to look at, rewritten twice a second: not fsynced
                    write_atomic(self.directory / f"{drone}.png", buf.tobytes(), fsync=False)

    def forget(self, drone: str) -> None:
        """Forget ``drone`` (a drone the analyzer keeps no state for: idle for ``drone_idle_s``):
        when its picture was last written, and the picture, so that the folder holds the drones kept
        (with drones coming and going for months, one file each of every id ever seen otherwise)."""
        self._written.pop(drone, None)
        if self.directory is not None:
            try:
                (self.directory / f"{drone}.png").unlink(missing_ok=True)
            except OSError as err:  # a picture to look at: the analyzer goes on
                log.warning("overlay: %s.png of a drone no longer kept not removed: %s", drone, err)

    def _jpeg(self, wait: bool, timeout: float = 5.0) -> bytes | None:
        with self._changed:
            if wait:
                self._changed.wait(timeout)
            pic = self._newest
        if pic is None:
            return None
        ok, buf = cv2.imencode(".jpg", pic, [cv2.IMWRITE_JPEG_QUALITY, 80])
        return buf.tobytes() if ok else None

    def start(self) -> None:
        if self.directory is not None:
            remove_stale_temporaries(self.directory)  # of an analyzer killed mid-write
        if not self.port:
            return
        overlay = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, format: str, *args: Any) -> None:
                log.debug("overlay: " + format, *args)

            def do_GET(self) -> None:
                if self.path.startswith("/frame.jpg"):
                    data = overlay._jpeg(wait=False)
                    if data is None:
                        self.send_error(503, "no frame yet")
                        return
                    self.send_response(200)
                    self.send_header("Content-Type", "image/jpeg")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                    return
                self.send_response(200)
                self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
                self.end_headers()
                try:
                    while overlay._server is not None:
                        data = overlay._jpeg(wait=True)
                        if data is None:
                            continue
                        head = f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(data)}\r\n\r\n"
                        self.wfile.write(head.encode() + data + b"\r\n")
                except (BrokenPipeError, ConnectionResetError):
                    return

        self._server = http.server.ThreadingHTTPServer((self.host, self.port), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, name="overlay-http", daemon=True)
        self._thread.start()
        log.info("overlay on http://%s:%d/", self.host, self.port)

    def stop(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            with self._changed:
                self._changed.notify_all()
            server.shutdown()
            server.server_close()
