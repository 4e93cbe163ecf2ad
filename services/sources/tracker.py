"""Which frames the pipeline has finished, from the stages' Progress records.

A frame is finished when the analyzer dropped it, or, for every label the analyzer published,
when the projector dropped that heatmap or the mapper took (or refused) its regions. With
``complete_at="projector"`` (no mapper running) a projector record finishes the label. The
tracker also turns the records' wall-clock times into per-stage latencies and transport times.

A record is the frame's when its drone, seq *and* ``stamp_ns`` are the frame's (every stage copies
the frame's capture stamp into its records): another flight under the same drone id (a second
replay, a source numbered from 0 again after a reboot), or an earlier run's late record, shares
seqs but not stamps; its records are counted ``progress.other_run`` and ignored. Until 2026-12-24
the seq alone decided, so such a record finished a frame that was lost (never sent again) or that
was still in the pipeline.

A record ``refused`` (a lossless stage's full intake refused the frame, or its heatmap or regions
of a label) finishes nothing: the frame waits to be sent again, and is due (``on_resend``, with
the drone's other frames then due) when that stage next reports an input of that drone finished
(``ok`` or dropped: it has taken something since, so there is room again), from the instance that
refused it or of a later frame (:meth:`FrameTracker._due`); the frame's own record from another
instance clears it. It is sent again, not the heatmap: the analyzer computes it again
and a stage that had finished it reports it again (a duplicate: the mapper acknowledges regions it
applied, ``regions.duplicates``); a frame refused again is due again by the same rule. A stage that refused
a drone while it held none of its inputs (its bytes bound, shared by every drone) has no record of
that drone to come: it publishes a record ``room`` (with the refused input's seq and stamp) once it
has room again, which finishes nothing (counted ``progress.room``) and makes due what that instance
refused of the drone. Not on a
timer: a stage slower than the timer got every unfinished frame again each time. A refusal of a
frame already finished (another instance's, late), or of a label of it that is through (the copy
sent again for another label brings that one's input too), changes nothing (``progress.refused_late``;
until 2026-12-24 the frame went again for it, and again while such copies were refused); of a frame
one of whose stages reported it already, it does: the analyzer may refuse the copy sent again for
the projector, the projector the one sent again for the mapper.

What it holds is bounded (:data:`KEEP`): the newest ``keep`` finished frames (a late duplicate
record of one of them is still counted) and the newest ``keep`` unfinished ones; an older
unfinished frame (a live pipeline drops frames without a record: a full queue) is forgotten,
counted ``frames.forgotten``, and its late records are ignored. The report's counts cover every
frame. Until 2026-12-24 every frame of the run stayed, with its records (1.2 kB a frame).
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from common.counters import Counters, Latencies
from common.messages import REFUSED, ROOM, Progress
from common.newest import NewestSet

__all__ = ["KEEP", "FrameTracker"]

log = logging.getLogger(__name__)

KEEP = 4096  # finished frames kept, and unfinished ones (at 30 fps over two minutes of each)


@dataclass
class _FrameState:
    stamp_ns: int
    pub_ns: int
    encode_ms: float = 0.0
    labels: tuple[str, ...] | None = None
    analyzer: Progress | None = None
    projector: dict[str, Progress] = field(default_factory=dict)
    mapper: dict[str, Progress] = field(default_factory=dict)
    done_ns: int = 0
    refused: set[tuple[str, str]] = field(default_factory=set)  # (stage, label) refused, not yet sent again


class FrameTracker:
    def __init__(self, complete_at: str = "mapper", counters: Counters | None = None,
                 on_done: Callable[[str, int], None] | None = None, keep: int = KEEP,
                 on_resend: Callable[[str, list[int]], None] | None = None) -> None:  # fmt: skip
        if complete_at not in ("analyzer", "projector", "mapper"):
            msg = f"complete_at must be analyzer, projector or mapper, got {complete_at!r}"
            raise ValueError(msg)
        self.complete_at = complete_at
        self.keep = max(keep, 1)
        self.frames: dict[tuple[str, int], _FrameState] = {}  # the unfinished and the newest finished
        self.done: NewestSet[tuple[str, int]] = NewestSet(self.keep)  # the newest ``keep`` finished frames
        self._open: dict[tuple[str, int], None] = {}  # the unfinished frames, oldest first
        self.published_count = 0
        self.done_count = 0
        self.done_per_drone: Counter[str] = Counter()
        self.drops: Counter[str] = Counter()
        self.duplicates = 0
        self.counters = counters if counters is not None else Counters()
        self.latencies = Latencies()
        self.changed = asyncio.Event()
        self.on_done = on_done  # called with (drone, seq) when a frame is finished
        self.on_resend = on_resend  # called with (drone, seqs) when refused frames are to be sent again
        # per stage, per drone: the frames it refused, each with the instances that refused it,
        # waiting for a record that makes them due (:meth:`_due`)
        self._refused: dict[str, dict[str, dict[int, set[str]]]] = {}

    def published(self, drone: str, seq: int, pub_ns: int, encode_ms: float = 0.0, *, stamp_ns: int) -> None:
        """Frame ``seq`` of ``drone``, captured at ``stamp_ns``, went out at ``pub_ns`` (wall clock)."""
        key = (drone, seq)
        if key not in self.frames:
            self.published_count += 1
            self._open[key] = None
            if len(self._open) > self.keep:  # the oldest unfinished one is given up
                oldest = next(iter(self._open))
                del self._open[oldest], self.frames[oldest]
                self.counters.inc("frames.forgotten")
        self.frames[key] = _FrameState(stamp_ns, pub_ns, encode_ms)

    @property
    def in_flight(self) -> int:
        """Frames published and not finished (of the newest ``keep``)."""
        return len(self._open)

    def on_progress(self, p: Progress) -> None:
        if p.status == ROOM:  # the stage has room again for the drone: what it refused goes again
            self.counters.inc(f"progress.{ROOM}")
            self._due(p)
            return
        self._apply(p)
        if p.final:  # the stage took an input of the drone: what it refused of it may come again
            self._due(p)

    def _apply(self, p: Progress) -> None:
        st = self.frames.get((p.drone, p.seq))
        if st is None:
            return  # a frame of another replay, or from before we started
        if p.stamp_ns != st.stamp_ns:  # the same seq of another flight under this drone id
            self.counters.inc("progress.other_run")
            log.debug("%s progress of %s frame %d stamped %d, not %d: another run's, ignored", p.stage, p.drone,
                      p.seq, p.stamp_ns, st.stamp_ns)  # fmt: skip
            return
        if not p.final:
            self._on_refused(p, st)
            return
        st.refused.discard((p.stage, p.label))
        if p.stage == "analyzer":
            if st.analyzer is not None:
                self.duplicates += 1
                return
            st.analyzer = p
            st.labels = p.labels if p.ok else ()
            if not p.ok:
                self.drops[f"analyzer.{p.status}"] += 1
            self.latencies.add("transport.frame", (p.arrive_ns - st.pub_ns) / 1e6)
            self.latencies.add("analyzer", (p.done_ns - p.arrive_ns) / 1e6)
            self.latencies.add("analyzer.infer", p.work_ms)
            self.latencies.add("codec", st.encode_ms + p.decode_ms + p.encode_ms)
            self.latencies.add("codec.source", st.encode_ms)
            self.latencies.add("codec.analyzer", p.decode_ms + p.encode_ms)
        elif p.stage == "projector":
            if not self._first_of_label("projector", st.projector, p):
                return
            if st.analyzer is not None:
                self.latencies.add("transport.heatmap", (p.arrive_ns - st.analyzer.done_ns) / 1e6)
            self.latencies.add("projector", (p.done_ns - p.arrive_ns) / 1e6)
            self.latencies.add("codec", p.decode_ms + p.encode_ms)
            self.latencies.add("codec.projector", p.decode_ms + p.encode_ms)
        else:
            if not self._first_of_label("mapper", st.mapper, p):
                return
            prj = st.projector.get(p.label)
            if prj is not None:
                self.latencies.add("transport.regions", (p.arrive_ns - prj.done_ns) / 1e6)
            self.latencies.add("mapper", (p.done_ns - p.arrive_ns) / 1e6)
            self.latencies.add("codec", p.decode_ms)
            self.latencies.add("codec.mapper", p.decode_ms)
        self._check(p.drone, p.seq, st)

    def _first_of_label(self, stage: str, records: dict[str, Progress], p: Progress) -> bool:
        """Keep ``p``, a final record of the per-label ``stage`` (projector, mapper), in ``records``
        by its label, counting its drop (``drops["<stage>.<status>"]``) where it says one; False,
        counted a duplicate, where that label has one already."""
        if p.label in records:
            self.duplicates += 1
            return False
        records[p.label] = p
        if not p.ok:
            self.drops[f"{stage}.{p.status}"] += 1
        return True

    def _on_refused(self, p: Progress, st: _FrameState) -> None:
        """Stage ``p.stage`` refused frame ``p.seq`` (or its input of ``p.label``): due again at its next record."""
        self.counters.inc(f"progress.{REFUSED}")
        # of a frame finished (another instance's, late), or of a label of it that is through (a copy
        # sent again for another label brings every label's input again): nothing needed was refused
        if (p.drone, p.seq) in self.done or (p.label and self._label_done(st, p.label)):
            self.counters.inc(f"progress.{REFUSED}_late")
            return
        st.refused.add((p.stage, p.label))
        self._refused.setdefault(p.stage, {}).setdefault(p.drone, {}).setdefault(p.seq, set()).add(p.instance)

    def _due(self, p: Progress) -> None:
        """``p``'s stage finished an input of its drone: what an instance of it refused of the drone
        goes again (what is still refused) where that instance is ``p``'s (it has taken an input
        since, so there is room) or ``p`` is of a later frame (the stage went on without it). Not
        every refusal at any instance's record: with instances sharing the drones, each gets every
        frame, and one busy with its own drones refuses the frames of another's, which that one
        takes and analyzes; until 2026-12-24 its record of an earlier frame sent them again, and
        they were analyzed twice or more. A drone none of whose frames in flight the stage took (it
        refuses for its bytes too, ``queue_bytes``, which every drone shares) has no record to wait
        for: the stage's record ``room`` (:data:`~common.messages.ROOM`, one per input it takes while
        such drones wait) stands for it, and what that instance refused of the drone goes again;
        until 2026-12-24 its frames went again only when a service restarted."""
        per = self._refused.get(p.stage)
        waiting = per.get(p.drone) if per else None
        if per and waiting:
            later = p.status != ROOM  # (a room record carries the refused frame's seq: nothing is later)
            seqs = [s for s, by in waiting.items() if p.instance in by or (later and s < p.seq)]
            self._resend(p.drone, p.stage, per, seqs)

    def _resend(self, drone: str, stage: str, per: dict[str, dict[int, set[str]]], seqs: list[int]) -> None:
        """Send frames ``seqs`` of ``drone`` again where ``stage`` still refuses them; they wait no more."""
        waiting = per[drone]
        for seq in seqs:
            del waiting[seq]
        if not waiting:
            del per[drone]
        due: list[int] = []
        for seq in seqs:
            st = self.frames.get((drone, seq))
            if st is None or (drone, seq) in self.done:
                continue
            left = {r for r in st.refused if r[0] == stage}
            if left:
                st.refused -= left
                due.append(seq)
        if due and self.on_resend is not None:
            self.on_resend(drone, due)

    def sent_again(self, drone: str, seq: int) -> None:
        """Frame ``seq`` went again (to a service that restarted): what refused it is answered too."""
        st = self.frames.get((drone, seq))
        if st is not None:
            st.refused.clear()

    def _label_done(self, st: _FrameState, label: str) -> bool:
        prj = st.projector.get(label)
        if prj is not None and (not prj.ok or self.complete_at == "projector"):
            return True
        return label in st.mapper

    def _check(self, drone: str, seq: int, st: _FrameState) -> None:
        if (drone, seq) in self.done or st.analyzer is None or st.labels is None:
            return
        if self.complete_at != "analyzer" and not all(self._label_done(st, lab) for lab in st.labels):
            return
        key = (drone, seq)
        if (oldest := self.done.add(key)) is not None:
            self.frames.pop(oldest, None)
        self._open.pop(key, None)
        self.done_count += 1
        self.done_per_drone[drone] += 1
        last = max([st.analyzer.done_ns] + [q.done_ns for q in (*st.projector.values(), *st.mapper.values())])
        st.done_ns = last
        self.latencies.add("end_to_end", (last - st.pub_ns) / 1e6)
        if self.on_done is not None:
            self.on_done(drone, seq)
        self.changed.set()

    async def wait(self, predicate: Any, timeout: float | None) -> bool:
        """Wait until ``predicate()`` holds; False if no progress arrived for ``timeout`` seconds."""
        while not predicate():
            self.changed.clear()
            try:
                await asyncio.wait_for(self.changed.wait(), timeout)
            except TimeoutError:
                return bool(predicate())
        return True

    def missing(self) -> list[tuple[str, int]]:
        """The unfinished frames (of the newest ``keep``)."""
        return sorted(self._open)

    def report(self) -> dict[str, Any]:
        return {
            "frames_published": self.published_count,
            "frames_done": self.done_count,
            "frames_missing": self.published_count - self.done_count,
            "done_per_drone": dict(self.done_per_drone),
            "drops": dict(self.drops),
            "duplicates": self.duplicates,
            "latency": self.latencies.summary(),
        }
