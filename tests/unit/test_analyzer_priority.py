"""The detector runs in a niced thread of its own, so that on a small machine inference takes the
cores that transport, decoding and the other services leave instead of making them wait (2 cores,
`semmap bench pipeline`: the transport fraction 0.046 -> 0.027, the pipeline 0.86 -> 0.99 of the
detector alone). Decoding stays at the services' priority: it is part of the frame's transport."""

from __future__ import annotations

import asyncio
import os
import threading
from typing import Any

import cv2
import numpy as np
import pytest

from common.config import ConfigError
from common.messages import Frame
from services.analyzer import service
from services.analyzer.service import Analyzer, lower_priority
from services.analyzer.settings import AnalyzerSettings

pytestmark = pytest.mark.skipif(not hasattr(os, "setpriority"), reason="per-thread priorities are Linux's")


def _nice() -> int:
    """The calling thread's niceness (Linux: PRIO_PROCESS with a thread id is that thread)."""
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


def test_lower_priority_nices_the_calling_thread_and_the_threads_it_starts_not_the_others() -> None:
    base = _nice()
    seen: dict[str, int] = {}

    def child() -> None:
        seen["child"] = _nice()

    def worker() -> None:
        lower_priority(5)
        seen["worker"] = _nice()
        t = threading.Thread(target=child)
        t.start()
        t.join()

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == {"worker": min(base + 5, 19), "child": min(base + 5, 19)}
    assert _nice() == base


def test_lower_priority_zero_changes_nothing() -> None:
    base = _nice()
    seen: list[int] = []
    t = threading.Thread(target=lambda: (lower_priority(0), seen.append(_nice())))
    t.start()
    t.join()
    assert seen == [base]


class _Recorder:
    """A detector stand-in that records the niceness of the thread it is run on (the test is about
    the threads around the detector, not the network)."""

    memo = None

    def __init__(self) -> None:
        self.nice: list[int] = []

    def infer_batch(self, images: list[Any], scale: float | None) -> list[Any]:
        self.nice.append(_nice())
        return [("heatmap", img.shape) for img in images]


def test_inference_runs_niced_and_decoding_at_the_services_priority(monkeypatch: pytest.MonkeyPatch) -> None:
    base = _nice()
    decoded_at: list[int] = []
    real_decode = service.decode_image

    def recording_decode(frame: Frame) -> Any:
        decoded_at.append(_nice())
        return real_decode(frame)

    monkeypatch.setattr(service, "decode_image", recording_decode)
    an = Analyzer(AnalyzerSettings(nice=7, share=False))
    rec = _Recorder()
    an.models = [("crowd", rec)]
    ok, jpg = cv2.imencode(".jpg", np.full((48, 64, 3), 128, np.uint8))
    assert ok
    good = Frame(drone="d1", seq=1, stamp_ns=1, width=64, height=48, encoding="jpeg", data=jpg.tobytes())
    bad = Frame(drone="d1", seq=2, stamp_ns=2, width=64, height=48, encoding="jpeg", data=b"\xff\xd8 not a jpeg")
    try:
        out = asyncio.run(an._work([(good, None), (bad, None)]))
    finally:
        an.pool.shutdown()
    assert rec.nice == [min(base + 7, 19)]
    assert decoded_at == [base, base]
    assert out[0][0] == [("crowd", ("heatmap", (48, 64, 3)))]
    assert getattr(out[1][0], "reason", None) == "image"  # the bad frame's error, not a heatmap
    assert _nice() == base


@pytest.mark.parametrize("nice", [-1, 20])
def test_nice_out_of_range_is_refused_naming_the_field(nice: int) -> None:
    with pytest.raises(ConfigError, match=rf"analyzer\.nice .*{nice}"):
        AnalyzerSettings(nice=nice)
