"""Three analyzers share four drones; one is stopped mid-stream; every frame is processed exactly once.

Real processes (`semmap run analyzer`) and real Zenoh peers on 127.0.0.1. The test publishes each
drone's frames with at most two unfinished at a time (as lossless replay does) and counts the
analyzers' Progress records per frame. It sends the first frame once every analyzer's stats say it
sees all three: an instance that has not yet seen another's token takes that one's drones too, and
a frame in that moment is processed twice (counted as ``duplicates``, as services/share.py says);
this test is about a leave, which must lose and duplicate nothing.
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
import msgpack
import numpy as np

from common.bus import Bus, Intake, Overflow, Qos
from common.counters import Counters
from common.messages import Frame, Progress, decode
from services.analyzer.assign import owner

from .conftest import peer_cfg

DRONES = ["d1", "d2", "d3", "d4"]
FRAMES = 36
STOP_AT = 12


def _jpeg(rng: np.random.Generator) -> bytes:
    img = rng.integers(0, 255, (192, 256, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


async def _wait_views(bus: Bus, instances: list[str], timeout: float) -> None:
    """Until each instance's ``@stats`` lists every one of ``instances`` as live."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    for inst in instances:
        seen: list[str] = []
        while sorted(seen) != sorted(instances):
            assert loop.time() < deadline, f"{inst} sees {seen}, not {instances}"
            replies = await bus.get(bus.keys.stats("analyzer", inst), timeout=5.0)
            seen = next((msgpack.unpackb(p)["share"]["live_instances"] for _, p in replies), [])


def test_three_analyzers_share_four_drones_and_a_stop_loses_no_frame(endpoint: str, tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs = []
    for i in range(3):
        log = (tmp_path / f"a{i}.log").open("wb")
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "services.cli", "run", "analyzer", "--connect", endpoint, "--listen",
             "tcp/127.0.0.1:0", "--instance", f"an{i}", "--lossless", "--scale", "default", "--threads", "1",
             "--backend", "eager"],
            stdout=log, stderr=subprocess.STDOUT, env=env,
        ))  # fmt: skip

    async def main() -> tuple[dict[tuple[str, int], list[str]], str]:
        bus = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            counters = Counters()
            progress = Intake("progress", 10_000, Overflow.REJECT_NEW, counters)
            bus.subscribe(bus.keys.progress_of_stage("analyzer"), progress)
            missing = await bus.wait_alive(["analyzer"], timeout=180.0, count=3)
            assert not missing, "the analyzers did not come up"
            await _wait_views(bus, [f"an{i}" for i in range(3)], timeout=60.0)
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
            victim = owner("d1", [f"an{i}" for i in range(3)])
            assert victim is not None
            stopped = False
            while any(sent[d] < FRAMES for d in DRONES):
                for d in DRONES:
                    if sent[d] < FRAMES and sent[d] - finished[d] < 2:
                        f = Frame(drone=d, seq=sent[d], stamp_ns=1_000 + sent[d], width=256, height=192,
                                  encoding="jpeg", data=data[sent[d] % 4])  # fmt: skip
                        bus.put(bus.keys.frame(d), f, Qos.DATA)
                        sent[d] += 1
                if not stopped and min(sent.values()) >= STOP_AT:
                    procs[int(victim[-1])].send_signal(signal.SIGTERM)
                    stopped = True
                changed.clear()
                if any(sent[d] < FRAMES and sent[d] - finished[d] >= 2 for d in DRONES):
                    await asyncio.wait_for(changed.wait(), 60.0)
            while sum(finished.values()) < len(DRONES) * FRAMES:
                changed.clear()
                await asyncio.wait_for(changed.wait(), 60.0)
            progress.close()
            task.cancel()
            return done, victim
        finally:
            await bus.close()

    try:
        done, victim = asyncio.run(main())
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(timeout=60)
    counts = Counter(len(v) for v in done.values())
    assert len(done) == len(DRONES) * FRAMES and counts == {1: len(DRONES) * FRAMES}, counts
    # every drone was served, the stopped instance served d1 before the stop and never after it
    by_d1 = [done[("d1", s)][0] for s in range(FRAMES)]
    assert by_d1[0] == victim and by_d1[-1] != victim
    switch = next(s for s, inst in enumerate(by_d1) if inst != victim)
    assert all(inst != victim for inst in by_d1[switch:]), by_d1
    log = (tmp_path / f"a{victim[-1]}.log").read_text()
    assert "counters:" in log  # the stopped analyzer shut down cleanly and counted what it had
