"""The analyzer's inference scale comes from the telemetry of the frame's own time: lossless replay
sends telemetry ahead of the frames by a margin that depends on timing, so the newest sample would
scale the same frame differently from run to run (seen through the heatmap cache: the noisy flights
of `semmap bench mapping` analysed a third of their frames at another working size the second time)."""

from __future__ import annotations

import asyncio
import math
import re

import numpy as np
import pytest

from common.camera import camera_for_frame
from common.config import ConfigError
from common.messages import CameraInfo, Frame, MessageError
from common.model import load_detector
from common.model.detector import Detector
from services.analyzer.service import Analyzer, DroneView
from services.analyzer.settings import AnalyzerSettings

S = 1_000_000_000


@pytest.fixture(scope="module")
def analyzer() -> Analyzer:
    an = Analyzer(AnalyzerSettings(backend="eager", share=False))
    an.models = [("crowd", load_detector(backend="eager"))]
    return an


def _expected(height: float, pitch: float) -> float:
    cam = CameraInfo(drone="d1", stamp_ns=0, width=1280, height=720, focal_mm=6.72, sensor_w_mm=9.6, sensor_h_mm=5.4)
    fx = camera_for_frame(cam, 1280, 720).fx
    return Detector.scale_from_gsd(Detector.frame_gsd(height, pitch, fx))


@pytest.mark.parametrize("order", ["in order", "reversed"])
def test_a_frame_is_scaled_by_the_telemetry_of_its_time_not_the_newest(analyzer: Analyzer, order: str) -> None:
    drone = f"d-{order.replace(' ', '')}"
    view = analyzer.views[drone]
    view.camera = CameraInfo(drone=drone, stamp_ns=0, width=1280, height=720, focal_mm=6.72, sensor_w_mm=9.6,
                             sensor_h_mm=5.4)  # fmt: skip
    heights = [(0, 100.0), (1 * S, 100.0), (2 * S, 50.0)]  # descending after 2 s
    pitches = [(0, -75.0), (2 * S, -60.0)]
    for t, h in heights if order == "in order" else heights[::-1]:
        view.add(view.heights, t, h)
    for t, p in pitches if order == "in order" else pitches[::-1]:
        view.add(view.pitches, t, p)
    # everything up to 2 s has arrived; the frame of 1.5 s is scaled by the samples of 1 s and 0 s
    assert analyzer.scale_for(drone, 1280, 720, int(1.5 * S)) == pytest.approx(_expected(100.0, -75.0))
    assert analyzer.scale_for(drone, 1280, 720, int(2.5 * S)) == pytest.approx(_expected(50.0, -60.0))
    # a frame older than every sample takes the oldest one
    assert analyzer.scale_for(drone, 1280, 720, -S) == pytest.approx(_expected(100.0, -75.0))
    assert _expected(100.0, -75.0) != pytest.approx(_expected(50.0, -60.0))  # the two are told apart


def test_without_height_or_camera_the_default_scale_is_used(analyzer: Analyzer) -> None:
    view = analyzer.views["d-nothing"]
    view.add(view.pitches, 0, -75.0)
    assert analyzer.scale_for("d-nothing", 1280, 720, S) is None  # no camera, no height
    assert DroneView.at([], S) is None


def test_the_series_keep_a_bounded_window() -> None:
    from services.analyzer.service import VIEW_SAMPLES

    view = DroneView()
    for i in range(VIEW_SAMPLES + 10):
        view.add(view.heights, i * S, float(i))
    assert len(view.heights) == VIEW_SAMPLES and view.heights[0] == (10 * S, 10.0)


def test_the_frame_takes_the_telemetry_of_its_time_on_the_telemetry_clock() -> None:
    """The clock offset the projector places a frame with (telemetry clock = video clock + offset)
    picks the analyzer's samples too: a frame stamped 1.5 s on the video clock with telemetry 1 s
    ahead was taken at telemetry 2.5 s, after the descent."""
    settings = AnalyzerSettings(backend="eager", share=False, clock_offset_s=1.0, drone_clock_offsets=("d-own=-1.0",))
    an = Analyzer(settings)
    an.models = [("crowd", load_detector(backend="eager"))]
    for drone in ("d-any", "d-own"):
        view = an.views[drone]
        view.camera = CameraInfo(drone=drone, stamp_ns=0, width=1280, height=720, focal_mm=6.72, sensor_w_mm=9.6,
                                 sensor_h_mm=5.4)  # fmt: skip
        for t, h, p in ((0, 100.0, -75.0), (1 * S, 100.0, -75.0), (2 * S, 50.0, -60.0), (3 * S, 50.0, -60.0)):
            view.add(view.heights, t, h)
            view.add(view.pitches, t, p)
    assert an.scale_for("d-any", 1280, 720, int(1.5 * S)) == pytest.approx(_expected(50.0, -60.0))
    # a drone's own offset overrides the default: 2.5 s on its video clock is 1.5 s of telemetry
    assert an.scale_for("d-own", 1280, 720, int(2.5 * S)) == pytest.approx(_expected(100.0, -75.0))
    # without an offset the same frame takes the samples of its stamp
    assert Analyzer(AnalyzerSettings(backend="eager", share=False)).clock.telemetry_ns("d-any", 7) == 7


def test_a_frame_too_small_for_the_network_at_its_scale_is_dropped_not_the_service(analyzer: Analyzer) -> None:
    """Near the ground (take-off, landing) the telemetry scale is clipped at 0.05: a 1280x720 frame
    becomes 64x36, under the network's 128 px; so is a small frame at any scale. Such a frame is
    dropped with its reason; the others of the batch are analysed (the detector's error used to end
    the analyzer's run loop, and the service with it)."""
    drone = "d-low"
    view = analyzer.views[drone]
    view.camera = CameraInfo(drone=drone, stamp_ns=0, width=1280, height=720, focal_mm=6.72, sensor_w_mm=9.6,
                             sensor_h_mm=5.4)  # fmt: skip
    view.add(view.heights, 0, 3.0)  # 3 m above the take-off point, looking down
    view.add(view.pitches, 0, -90.0)
    low = analyzer.scale_for(drone, 1280, 720, S)
    assert low == pytest.approx(0.05)

    def frame(seq: int, w: int, h: int) -> Frame:
        return Frame(drone=drone, seq=seq, stamp_ns=S, width=w, height=h, encoding="bgr8",
                     data=np.full((h, w, 3), 90, np.uint8).tobytes())  # fmt: skip

    batch = [(frame(1, 1280, 720), low), (frame(2, 97, 61), None), (frame(3, 256, 192), None)]
    results = asyncio.run(analyzer._work(batch))
    for res, _, _ in results[:2]:
        assert isinstance(res, MessageError) and res.reason == "too_small"
    res = results[2][0]
    assert not isinstance(res, MessageError)
    assert [label for label, _ in res] == ["crowd"] and res[0][1].prob.shape == (9, 17)


@pytest.mark.parametrize(
    ("field", "value", "named"),
    [("drone_clock_offsets", ("d1",), "analyzer.drone_clock_offsets"),
     ("drone_clock_offsets", ("d1=soon",), "'d1=soon'"),
     ("drone_clock_offsets", ("=0.5",), "analyzer.drone_clock_offsets"),
     # an id no key carries matched no drone: the offset was taken and never used
     ("drone_clock_offsets", ("a/b=0.5",), "analyzer.drone_clock_offsets entry 'a/b=0.5': drone must match"),
     ("clock_offset_s", math.nan, "analyzer.clock_offset_s")],
)  # fmt: skip
def test_a_bad_clock_offset_is_refused_by_name(field: str, value: object, named: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(named)):
        AnalyzerSettings(**{field: value})  # type: ignore[arg-type]
