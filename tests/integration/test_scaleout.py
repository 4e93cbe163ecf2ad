"""Analyzers share four drones; one joins and one is stopped mid-stream; every frame is processed
exactly once.

Real processes (`semmap run analyzer`) and real Zenoh peers on 127.0.0.1. The test publishes each
drone's frames with at most two unfinished at a time (as lossless replay does) and counts the
analyzers' Progress records per frame. Each analyzer starts on a running system (the first alone),
and frames go out as soon as the test sees the newcomer's token. ``an1``, which holds the drone the
joiner wins, applies liveliness changes 1 s late (``--alive-delay-s``, a slow network): it goes on
taking that drone's frames for a second after the joiner is up, so a join that moved the drone at
once would process them twice (checked: with the views ignored, 10-13 frames came twice). The last
``AFTER_VIEW`` frames of that drone go out only once ``an1``'s view names the joiner, so the joiner
has frames to take over however fast the others finish the rest (CI saw an1 finish all of them
within its second of delay).
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path

import cv2
import numpy as np

from common.bus import Bus, Delivery, Intake, Overflow, Qos
from common.counters import Counters
from common.messages import Frame, Progress, ShareView, decode
from services.analyzer.assign import owner

from .conftest import peer_cfg

DRONES = ["d1", "d2", "d3", "d4"]
NAMES = ["an0", "an1", "an2"]
FRAMES = 36
JOIN_AT = 8  # frames per drone sent before the third analyzer starts
STOP_AT = 20  # ... before the owner of d1 is stopped
AFTER_VIEW = 6  # the joiner's drone's last frames, sent once the view of its owner so far names the joiner


def _jpeg(rng: np.random.Generator) -> bytes:
    img = rng.integers(0, 255, (192, 256, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def _switches(by: list[str]) -> list[tuple[int, str]]:
    """Where the instance serving a drone changes: [(first seq, instance)]."""
    return [(s, inst) for s, inst in enumerate(by) if s == 0 or by[s - 1] != inst]


def test_analyzers_share_four_drones_and_a_join_and_a_stop_lose_or_repeat_no_frame(
    endpoint: str, tmp_path: Path
) -> None:
    # the drones move as the test expects with these names: the joiner wins d4 from an1, the owner
    # of d1 among all three is an0, and its drones go to an1 when it stops
    joiner, victim = NAMES[2], owner("d1", NAMES)
    heir = owner("d1", [n for n in NAMES if n != victim])
    assert owner("d4", NAMES[:2]) == "an1" and owner("d4", NAMES) == joiner and victim == "an0" and heir == "an1"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs: list[subprocess.Popen[bytes]] = []

    def start(name: str) -> None:
        log = (tmp_path / f"{name}.log").open("wb")
        slow = ["--alive-delay-s", "1.0"] if name == "an1" else []
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "services.cli", "run", "analyzer", "--connect", endpoint, "--listen",
             "tcp/127.0.0.1:0", "--instance", name, "--lossless", "--scale", "default", "--threads", "1",
             "--backend", "eager", *slow],
            stdout=log, stderr=subprocess.STDOUT, env=env,
        ))  # fmt: skip

    async def main() -> dict[tuple[str, int], list[str]]:
        bus = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            counters = Counters()
            progress = Intake("progress", 10_000, Overflow.REJECT_NEW, counters)
            bus.subscribe(bus.keys.progress_of_stage("analyzer"), progress)
            for n, name in enumerate(NAMES[:2], 1):
                start(name)
                assert not await bus.wait_alive(["analyzer"], timeout=180.0, count=n), f"{name} did not come up"
            rng = np.random.default_rng(0)
            data = [_jpeg(rng) for _ in range(4)]
            done: dict[tuple[str, int], list[str]] = defaultdict(list)
            finished: Counter[str] = Counter()
            sent: Counter[str] = Counter()
            changed = asyncio.Event()

            async def follow() -> None:
                async for item in progress:
                    p = decode(item.payload, Progress)
                    done[(p.drone, p.seq)].append(p.instance)
                    if len(done[(p.drone, p.seq)]) == 1:  # distinct frames: a duplicate must not end the wait
                        finished[p.drone] += 1
                    changed.set()

            task = asyncio.create_task(follow())
            named = asyncio.Event()  # the view of d4's owner before the join names the joiner

            def on_view(item: Delivery) -> None:
                view = decode(item.payload, ShareView)
                if view.instance == owner("d4", NAMES[:2]) and joiner in view.live:
                    named.set()
                    changed.set()

            bus.listen(bus.keys.shares_of("analyzer"), on_view, history=1)
            joined = stopped = False

            def held(d: str) -> bool:
                return d == "d4" and not named.is_set() and sent[d] >= FRAMES - AFTER_VIEW

            while any(sent[d] < FRAMES for d in DRONES):
                for d in DRONES:
                    if sent[d] < FRAMES and sent[d] - finished[d] < 2 and not held(d):
                        f = Frame(drone=d, seq=sent[d], stamp_ns=1_000 + sent[d], width=256, height=192,
                                  encoding="jpeg", data=data[sent[d] % 4])  # fmt: skip
                        bus.put(bus.keys.frame(d), f, Qos.DATA)
                        sent[d] += 1
                if not joined and min(sent.values()) >= JOIN_AT:
                    start(joiner)  # the frames sent go on being processed while it warms up
                    assert not await bus.wait_alive(["analyzer"], timeout=180.0, count=3), "the joiner did not come up"
                    joined = True
                if not stopped and min(sent.values()) >= STOP_AT:
                    procs[NAMES.index(victim)].send_signal(signal.SIGTERM)
                    stopped = True
                changed.clear()
                if any(sent[d] < FRAMES and (sent[d] - finished[d] >= 2 or held(d)) for d in DRONES):
                    await asyncio.wait_for(changed.wait(), 60.0)
            while sum(finished.values()) < len(DRONES) * FRAMES:
                changed.clear()
                await asyncio.wait_for(changed.wait(), 60.0)
            progress.close()
            task.cancel()
            return done
        finally:
            await bus.close()

    try:
        done = asyncio.run(main())
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(timeout=60)
    counts = Counter(len(v) for v in done.values())
    assert len(done) == len(DRONES) * FRAMES and counts == {1: len(DRONES) * FRAMES}, counts
    by = {d: [done[(d, s)][0] for s in range(FRAMES)] for d in DRONES}
    # each drone went the way the hash sends it, never back: an instance serves a drone it does not
    # win only until it sees the newcomer that does (an0 may serve d3, d4 at first)
    paths = {"d1": [victim, heir], "d2": [victim, heir], "d3": ["an0", "an1"], "d4": ["an0", "an1", joiner]}
    for d, path in paths.items():
        runs = [inst for _, inst in _switches(by[d])]
        assert runs[-1] == path[-1] and runs == [p for p in path if p in runs], (d, _switches(by[d]))
    assert _switches(by["d1"])[0][1] == victim
    assert min(s for s, inst in enumerate(by["d4"]) if inst == joiner) >= JOIN_AT  # not before it started
    assert min(s for s, inst in enumerate(by["d1"]) if inst == heir) >= STOP_AT - 2  # not before the stop
    log = (tmp_path / f"{victim}.log").read_text()
    assert "counters:" in log  # the stopped analyzer shut down cleanly and counted what it had
    assert "frames.duplicates" not in "".join((tmp_path / f"{n}.log").read_text() for n in NAMES)
