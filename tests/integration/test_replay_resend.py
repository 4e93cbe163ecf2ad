"""The lossless replay's resend to a restarted service, on real Zenoh peers: the telemetry it sends
again must leave no hole in what the service holds, so every frame still in flight, and every frame
after them, can be placed in time.

The replay publishes each frame's telemetry (up to the frame's time plus ``lookahead_s``) before it
waits for room in its window; a service that dies while the replay waits has missed telemetry
ahead of the last frame published. Here a stand-in projector (a Zenoh peer with the projector's
liveliness token, its telemetry buffer the projector's own ``TelemetryBuffer``) lets the window
fill, dies, comes back with an empty buffer and then finishes every frame it is sent.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from common.bundle import load_bundle
from common.bus import Bus, Delivery, Qos
from common.messages import Frame, Gimbal, Gps, Progress, decode
from common.sim.bundle import simulate
from common.sim.flight import FlightPlan
from services.projector.sync import TelemetryBuffer
from services.sources.replay import Replay
from services.sources.settings import ReplaySettings
from tests.integration.conftest import peer_cfg
from tests.integration.helpers import TIMEOUT_S, running

WINDOW = 2
FRAMES = 8


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A cover flight at one frame every 2 s (the e2e flight's rate), exact telemetry at 10 Hz,
    the telemetry clock 0.5 s ahead of the video's, small frames."""
    plan = FlightPlan(pattern="cover", speed=10.0, fps=0.5, gps_sigma_h=0.0, gps_sigma_v=0.0, angle_sigma=0.0,
                      clock_offset_s=0.5)  # fmt: skip
    out = tmp_path_factory.mktemp("resend") / "bundle"
    simulate(out, plan=plan, frames=FRAMES, width=320, height=180, progress=False)
    return out


class _StandIn:
    """One life of a projector: its token, the telemetry it received and the frames it was sent."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.telemetry = TelemetryBuffer()
        self.frames: dict[int, Frame] = {}
        self.got_frame = asyncio.Event()
        self.got_telemetry = asyncio.Event()
        bus.listen(bus.keys.all_telemetry, self._on_telemetry)
        bus.listen(bus.keys.all_frames, self._on_frame)
        self.token = bus.declare_token(bus.keys.alive("projector", "projector"))
        self.finishing = False

    def _on_telemetry(self, item: Delivery) -> None:
        if item.key.endswith("/gps"):
            self.telemetry.add(decode(item.payload, Gps))
        elif item.key.endswith("/gimbal"):
            self.telemetry.add(decode(item.payload, Gimbal))
        self.got_telemetry.set()

    def _on_frame(self, item: Delivery) -> None:
        f = decode(item.payload, Frame)
        self.frames[f.seq] = f
        self.got_frame.set()
        if self.finishing:
            self.finish(f)

    def finish(self, f: Frame) -> None:
        keys = self.bus.keys
        for stage, label, labels in (("analyzer", "", ("crowd",)), ("projector", "crowd", ())):
            p = Progress(drone=f.drone, seq=f.seq, stamp_ns=f.stamp_ns, stage=stage, label=label, labels=labels,
                         status="ok", arrive_ns=1, done_ns=2)  # fmt: skip
            self.bus.put(keys.progress(f.drone, stage), p, Qos.CONTROL)

    async def until_telemetry(self, t_ns: int) -> None:
        while self.telemetry.newest_ns < t_ns:
            self.got_telemetry.clear()
            await asyncio.wait_for(self.got_telemetry.wait(), TIMEOUT_S)

    async def until_frames(self, n: int) -> None:
        while len(self.frames) < n:
            self.got_frame.clear()
            await asyncio.wait_for(self.got_frame.wait(), TIMEOUT_S)


def test_a_restarted_service_gets_every_frame_again_with_telemetry_to_place_each(bundle: Path, endpoint: str) -> None:
    b = load_bundle(bundle)
    offset_ns = round(b.clock_offset_s * 1e9)

    async def scenario() -> tuple[_StandIn, dict[str, int]]:
        first = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            life1 = _StandIn(first)
            replay = Replay(ReplaySettings(bundle=str(bundle), lossless=True, encoding="bgr8", window=WINDOW,
                                           wait_for=("projector",), complete_at="projector"))  # fmt: skip
            async with running(replay, peer_cfg(endpoint, first=False, instance="replay")) as ctx:
                await life1.until_frames(WINDOW)  # the window is full: nothing finishes in this life
                # the replay publishes the next frame's telemetry, then waits for room: the stand-in
                # dies once it holds that telemetry, so the next life cannot have it from the live stream
                await life1.until_telemetry(b.frame_stamp_ns(WINDOW) + offset_ns)
                life1.token.undeclare()
                second = await Bus.open(peer_cfg(endpoint, first=False, instance="projector2"))
                try:
                    life2 = _StandIn(second)
                    life2.finishing = True
                    await life2.until_frames(WINDOW)  # the unfinished frames, sent again
                    for f in list(life2.frames.values()):
                        life2.finish(f)
                    await life2.until_frames(FRAMES)
                    done = await replay.tracker.wait(lambda: len(replay.tracker.done) == FRAMES, TIMEOUT_S)
                    assert done, replay.tracker.missing()
                    counters = {k: ctx.counters.get(k) for k in ("frames.resent", "frames.published")}
                finally:
                    await second.close()
        finally:
            await first.close()
        return life2, counters

    life2, counters = asyncio.run(scenario())
    assert counters["frames.resent"] >= WINDOW, counters
    assert sorted(life2.frames) == list(range(FRAMES))
    # every frame the restarted service was sent can be placed in time, as the projector places it
    placed = {seq: life2.telemetry.pose_at(f.stamp_ns + offset_ns) for seq, f in sorted(life2.frames.items())}
    assert not [(seq, p) for seq, p in placed.items() if isinstance(p, str)], placed
