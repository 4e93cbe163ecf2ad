"""The lossless replay's resend to a restarted service, on real Zenoh peers: the telemetry it sends
again must leave no hole in what the service holds, so every frame still in flight, and every frame
after them, can be placed in time.

The replay publishes each frame's telemetry (up to the frame's time plus ``lookahead_s``) before it
waits for room in its window; a service that dies while the replay waits has missed telemetry
ahead of the last frame published. Here a stand-in projector (a Zenoh peer with the projector's
liveliness token, its telemetry buffer the projector's own ``TelemetryBuffer``) lets the window
fill, dies, comes back with an empty buffer and then finishes every frame it is sent. Each frame
must find its telemetry already there when it arrives (the projector waits only ``wait_s`` for it),
whatever the bundle's clock offset: the replay sends a sample with the frame of the same moment.
"""

from __future__ import annotations

import asyncio
import json
import shutil
from collections.abc import Callable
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
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A cover flight at one frame every 2 s (the e2e flight's rate), exact telemetry at 10 Hz,
    the telemetry clock 0.5 s ahead of the video's, small frames."""
    plan = FlightPlan(pattern="cover", speed=10.0, fps=0.5, gps_sigma_h=0.0, gps_sigma_v=0.0, angle_sigma=0.0,
                      clock_offset_s=0.5)  # fmt: skip
    out = tmp_path_factory.mktemp("resend") / "bundle"
    simulate(out, plan=plan, frames=FRAMES, width=320, height=180, progress=False)
    return out


@pytest.fixture(params=[0.5, 3.0, -3.0], ids=lambda s: f"clock offset {s:+} s")
def bundle(flight: Path, tmp_path: Path, request: pytest.FixtureRequest) -> Path:
    """The flight with its clock offset as given (0.5 s is the true one; a wrong one is still what
    the replay and the projector both go by)."""
    out = tmp_path / "bundle"
    shutil.copytree(flight, out)
    meta = json.loads((out / "bundle.json").read_text())
    meta["clock"]["offset_s"] = request.param
    (out / "bundle.json").write_text(json.dumps(meta))
    return out


class _StandIn:
    """One life of a projector: its token, the telemetry it received and the frames it was sent."""

    def __init__(self, bus: Bus, offset_ns: int) -> None:
        self.bus = bus
        self.offset_ns = offset_ns
        self.telemetry = TelemetryBuffer()
        self.frames: dict[int, Frame] = {}
        self.on_arrival: dict[int, object] = {}  # each frame's placement when it arrived (last copy)
        self.got_frame = asyncio.Event()
        self.got_telemetry = asyncio.Event()
        # one subscriber for frames and telemetry, so that they are seen in the order they were sent
        bus.listen(f"{bus.keys.root}/**", self._on_sample)
        self.token = bus.declare_token(bus.keys.alive("projector", "projector"))
        self.finishing = False

    def _on_sample(self, item: Delivery) -> None:
        if item.key.endswith("/camera/frame"):
            self._on_frame(item)
            return
        if item.key.endswith("/telemetry/gps"):
            self.telemetry.add(decode(item.payload, Gps))
        elif item.key.endswith("/telemetry/gimbal"):
            self.telemetry.add(decode(item.payload, Gimbal))
        else:
            return
        self.got_telemetry.set()

    def _on_frame(self, item: Delivery) -> None:
        f = decode(item.payload, Frame)
        self.frames[f.seq] = f
        self.on_arrival[f.seq] = self.telemetry.pose_at(f.stamp_ns + self.offset_ns)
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
            try:
                await asyncio.wait_for(self.got_telemetry.wait(), TIMEOUT_S)
            except TimeoutError:
                short_s = (t_ns - self.telemetry.newest_ns) / 1e9
                msg = f"the replay waits with its telemetry sent up to {short_s:.1f} s before the next frame's time"
                raise AssertionError(msg) from None

    async def until_frames(self, n: int) -> None:
        while len(self.frames) < n:
            self.got_frame.clear()
            await asyncio.wait_for(self.got_frame.wait(), TIMEOUT_S)


def test_a_restarted_service_gets_every_frame_again_with_telemetry_to_place_each(bundle: Path, endpoint: str) -> None:
    b = load_bundle(bundle)
    offset_ns = round(b.clock_offset_s * 1e9)

    async def scenario() -> tuple[_StandIn, _StandIn, dict[str, int]]:
        first = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            life1 = _StandIn(first, offset_ns)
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
                    life2 = _StandIn(second, offset_ns)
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
        return life1, life2, counters

    life1, life2, counters = asyncio.run(scenario())
    assert counters["frames.resent"] >= WINDOW, counters
    assert sorted(life2.frames) == list(range(FRAMES))
    # every frame the restarted service was sent can be placed in time, as the projector places it
    # (but for the frames taken before the first sample: with the telemetry clock 3 s behind the video's,
    # the first two; life1 has every sample, subscribed before the replay began)
    first = life1.telemetry.gps.t[0]
    before = {seq for seq, f in life2.frames.items() if f.stamp_ns + offset_ns < first}
    assert len(before) == (2 if offset_ns < 0 else 0), before
    placed = {seq: life2.telemetry.pose_at(f.stamp_ns + offset_ns) for seq, f in sorted(life2.frames.items())}
    assert {seq for seq, p in placed.items() if isinstance(p, str)} == before, placed
    # and each could be placed the moment it arrived, in both lives (WAIT: not yet)
    for life in (life1, life2):
        late = {seq: p for seq, p in sorted(life.on_arrival.items()) if isinstance(p, str) and seq not in before}
        assert not late, late


def test_another_runs_progress_for_the_same_seq_does_not_stop_a_resend(flight: Path, endpoint: str) -> None:
    """Another flight under the same drone id (a second replay, an earlier run's late records)
    numbers its frames from 0 too: its Progress for the seqs this replay has in flight, stamped with
    its own frames' times, must not finish this replay's frames, so a restarted service still gets
    them again. Until 2026-12-24 the tracker matched records by drone and seq: frame 0 was taken for
    finished and never sent again."""
    b = load_bundle(flight)
    offset_ns = round(b.clock_offset_s * 1e9)

    async def scenario() -> tuple[_StandIn, dict[str, int], set[tuple[str, int]]]:
        first = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            life1 = _StandIn(first, offset_ns)
            replay = Replay(ReplaySettings(bundle=str(flight), lossless=True, encoding="bgr8", window=WINDOW,
                                           wait_for=("projector",), complete_at="projector"))  # fmt: skip
            async with running(replay, peer_cfg(endpoint, first=False, instance="replay")) as ctx:
                await life1.until_frames(WINDOW)  # frames 0 and 1 in flight, the window full
                key = first.keys.progress(replay.drone, "analyzer")
                for seq in range(WINDOW):  # the other run dropped its frames 0 and 1 at the analyzer
                    f = life1.frames[seq]
                    foreign = Progress(drone=f.drone, seq=seq, stamp_ns=f.stamp_ns + 1_000_000_000, stage="analyzer",
                                       label="", status="image", arrive_ns=1, done_ns=2)  # fmt: skip
                    first.put(key, foreign, Qos.CONTROL)
                # then this run's frame 1 is dropped for real, on the same key after the foreign records:
                # once the replay counts it finished, it has seen the foreign ones too
                f1 = life1.frames[1]
                own = Progress(drone=f1.drone, seq=1, stamp_ns=f1.stamp_ns, stage="analyzer", label="",
                               status="image", arrive_ns=1, done_ns=2)  # fmt: skip
                first.put(key, own, Qos.CONTROL)
                assert await replay.tracker.wait(lambda: (replay.drone, 1) in replay.tracker.done, TIMEOUT_S)
                life1.token.undeclare()  # the projector restarts: frame 0 never finished and must go again
                second = await Bus.open(peer_cfg(endpoint, first=False, instance="projector2"))
                try:
                    life2 = _StandIn(second, offset_ns)
                    life2.finishing = True  # every frame it gets finishes (on the event loop: none came yet)
                    done = await replay.tracker.wait(lambda: len(replay.tracker.done) == FRAMES, TIMEOUT_S)
                    assert done, replay.tracker.missing()
                    counters = {k: ctx.counters.get(k) for k in ("frames.resent", "progress.other_run")}
                    finished = set(replay.tracker.done)
                finally:
                    await second.close()
        finally:
            await first.close()
        return life2, counters, finished

    life2, counters, finished = asyncio.run(scenario())
    # frame 0 sent again (frame 1 was finished before the restart), the others as they come
    assert sorted(life2.frames) == [0, *range(2, FRAMES)], f"sent after the restart: {sorted(life2.frames)}"
    assert counters["frames.resent"] >= 1, counters
    assert counters["progress.other_run"] == WINDOW, counters
    assert finished == {(b.drone, s) for s in range(FRAMES)}


def test_a_long_lossless_replay_keeps_only_the_frames_still_in_flight(flight: Path, endpoint: str) -> None:
    """What a lossless replay keeps to send again is its unfinished frames, at most its window of
    them: until 2026-12-24 a frame left that store only when a service restarted, so every frame of
    the flight stayed in memory with its pixels (a 1280x720 bgr8 frame is 2.7 MB)."""
    loops = 4
    total = FRAMES * loops

    async def scenario() -> tuple[list[int], int, int]:
        first = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            life = _StandIn(first, 0)
            life.finishing = True  # every frame it gets finishes
            replay = Replay(ReplaySettings(bundle=str(flight), lossless=True, encoding="bgr8", window=WINDOW,
                                           wait_for=("projector",), complete_at="projector", loops=loops))  # fmt: skip
            kept: list[int] = []
            on_frame = life._on_frame

            def seen(item: Delivery) -> None:  # what the replay keeps as each frame arrives
                kept.append(len(replay._unfinished))
                on_frame(item)

            life._on_frame = seen  # type: ignore[method-assign]
            async with running(replay, peer_cfg(endpoint, first=False, instance="replay")):
                done = await replay.tracker.wait(lambda: replay.tracker.report()["frames_done"] == total, TIMEOUT_S)
                assert done, replay.tracker.missing()
                return kept, len(replay._unfinished), replay.tracker.report()["frames_published"]
        finally:
            await first.close()

    kept, left, published = asyncio.run(scenario())
    assert published == total and len(kept) == total
    assert max(kept) <= WINDOW, kept
    assert left == 0


def test_the_tokens_live_at_the_start_send_nothing_again_however_late_their_report_comes(
    flight: Path, endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A token subscriber reports the tokens already there on a thread of its own, at any time: one
    that came after the first frames were published was taken for a service that came up, and they
    were sent again for nothing (the long replay test above saw 34 arrivals of 32 frames on a loaded
    machine). Here the replay's token subscriber reports 0.5 s late, and the stand-in finishes no
    frame until that report is in."""
    real_watch = Bus.watch_alive

    def late_watch(self: Bus, key_expr: str, on_change: Callable[[str, bool], None]) -> object:
        loop = asyncio.get_running_loop()
        return real_watch(self, key_expr, lambda key, up: loop.call_later(0.5, on_change, key, up))

    async def scenario() -> tuple[int, int]:
        first = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            life = _StandIn(first, 0)
            replay = Replay(ReplaySettings(bundle=str(flight), lossless=True, encoding="bgr8", window=WINDOW,
                                           wait_for=("projector",), complete_at="projector"))  # fmt: skip
            arrivals = 0
            on_frame, on_alive = life._on_frame, replay._on_alive
            reported = asyncio.Event()

            def seen(item: Delivery) -> None:
                nonlocal arrivals
                arrivals += 1
                on_frame(item)

            def alive(key: str, up: bool) -> None:
                on_alive(key, up)
                reported.set()

            life._on_frame = seen  # type: ignore[method-assign]
            replay._on_alive = alive  # type: ignore[method-assign]
            monkeypatch.setattr(Bus, "watch_alive", late_watch)
            async with running(replay, peer_cfg(endpoint, first=False, instance="replay")):
                await life.until_frames(WINDOW)  # the window is full: its frames unfinished
                await asyncio.wait_for(reported.wait(), TIMEOUT_S)
                life.finishing = True
                for f in list(life.frames.values()):
                    life.finish(f)
                done = await replay.tracker.wait(lambda: replay.tracker.report()["frames_done"] == FRAMES, TIMEOUT_S)
                assert done, replay.tracker.missing()
            return arrivals, replay.counters.get("frames.resent")
        finally:
            await first.close()

    arrivals, resent = asyncio.run(scenario())
    assert resent == 0 and arrivals == FRAMES, (arrivals, resent)
