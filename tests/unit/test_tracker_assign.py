"""Frame completion from Progress records, and rendezvous assignment of drones to instances."""

from __future__ import annotations

import asyncio
from dataclasses import replace

from hypothesis import given
from hypothesis import strategies as st

from common.messages import REFUSED, ROOM, Progress
from services.analyzer.assign import Assignment, owner
from services.sources.tracker import FrameTracker


def _p(stage: str, seq: int, status: str = "ok", label: str = "", labels: tuple[str, ...] = (), t: int = 0) -> Progress:
    return Progress(drone="d1", seq=seq, stamp_ns=1, stage=stage, label=label, labels=labels, status=status,
                    arrive_ns=1_000_000 + t, done_ns=2_000_000 + t)  # fmt: skip


def test_a_frame_is_done_when_every_label_reached_the_mapper_or_was_dropped() -> None:
    tr = FrameTracker()
    for s in range(4):
        tr.published("d1", s, 0, stamp_ns=1)
    tr.on_progress(_p("analyzer", 0, labels=("crowd", "vehicle")))
    tr.on_progress(_p("projector", 0, label="crowd"))
    tr.on_progress(_p("mapper", 0, label="crowd"))
    assert tr.in_flight == 4  # "vehicle" of frame 0 is still on its way
    tr.on_progress(_p("projector", 0, status="telemetry_gap", label="vehicle"))
    assert ("d1", 0) in tr.done
    tr.on_progress(_p("analyzer", 1, status="image"))  # dropped at the analyzer: done
    tr.on_progress(_p("analyzer", 2, labels=("crowd",)))
    tr.on_progress(_p("projector", 2, label="crowd"))  # projected, not yet fused
    tr.on_progress(_p("analyzer", 2, labels=("crowd",)))  # a second analyzer's record: a duplicate
    assert tr.done == {("d1", 0), ("d1", 1)} and tr.in_flight == 2 and tr.duplicates == 1
    rep = tr.report()
    assert rep["drops"] == {"projector.telemetry_gap": 1, "analyzer.image": 1}
    assert rep["latency"]["end_to_end"]["count"] == 2
    tr2 = FrameTracker(complete_at="projector")
    tr2.published("d1", 2, 0, stamp_ns=1)
    tr2.on_progress(_p("analyzer", 2, labels=("crowd",)))
    tr2.on_progress(_p("projector", 2, label="crowd"))
    assert tr2.in_flight == 0


def test_a_second_final_record_of_a_label_is_a_duplicate_at_the_projector_and_the_mapper() -> None:
    """The first final record of a label is kept (its drop counted under its stage), a later one
    for that label is counted a duplicate and changes nothing."""
    tr = FrameTracker()
    tr.published("d1", 0, 0, stamp_ns=1)
    tr.on_progress(_p("analyzer", 0, labels=("crowd", "vehicle")))
    tr.on_progress(_p("projector", 0, label="crowd"))
    tr.on_progress(_p("projector", 0, status="telemetry_gap", label="crowd"))  # another instance's, late
    tr.on_progress(_p("projector", 0, label="vehicle"))
    tr.on_progress(_p("mapper", 0, status="stale", label="vehicle"))
    tr.on_progress(_p("mapper", 0, label="vehicle"))
    assert tr.duplicates == 2 and tr.report()["drops"] == {"mapper.stale": 1} and tr.in_flight == 1
    tr.on_progress(_p("mapper", 0, label="crowd"))
    assert ("d1", 0) in tr.done and tr.in_flight == 0


def test_a_refused_record_finishes_nothing() -> None:
    """Not the analyzer's drop, nor the projector's (which finishes its label): nothing was done."""
    tr = FrameTracker()
    for s in range(2):
        tr.published("d1", s, 0, stamp_ns=1)
    tr.on_progress(_p("analyzer", 0, status=REFUSED))
    tr.on_progress(_p("analyzer", 1, labels=("crowd",)))
    tr.on_progress(_p("projector", 1, status=REFUSED, label="crowd"))
    assert tr.in_flight == 2 and not tr.done and tr.report()["drops"] == {} and tr.duplicates == 0
    tr.on_progress(_p("analyzer", 0, status="image"))
    tr.on_progress(_p("projector", 1, status="telemetry_gap", label="crowd"))
    assert tr.in_flight == 0 and tr.counters.get("progress.refused") == 2


def _resends(tr: FrameTracker) -> list[tuple[str, list[int]]]:
    sent: list[tuple[str, list[int]]] = []
    tr.on_resend = lambda drone, seqs: sent.append((drone, seqs))
    return sent


def test_a_frame_the_analyzer_refused_is_due_again_at_its_next_record_of_the_drone_not_finished() -> None:
    tr = FrameTracker(complete_at="analyzer")
    sent = _resends(tr)
    for s in range(5):
        tr.published("d1", s, 0, stamp_ns=1)
    tr.on_progress(_p("analyzer", 2, status=REFUSED))
    tr.on_progress(_p("analyzer", 3, status=REFUSED))
    tr.on_progress(_p("projector", 0, label="crowd"))  # another stage's record: nothing due
    assert tr.in_flight == 5 and not tr.done and sent == [] and tr.report()["drops"] == {}
    tr.on_progress(_p("analyzer", 0, labels=("crowd",)))  # it took a frame since: both go again
    assert sent == [("d1", [2, 3])] and tr.in_flight == 4
    tr.on_progress(_p("analyzer", 2, status=REFUSED))  # refused again: due again by the same rule
    tr.on_progress(_p("analyzer", 3, labels=("crowd",)))  # (its own record: not due any more)
    assert sent == [("d1", [2, 3]), ("d1", [2])]
    tr.on_progress(_p("analyzer", 2, labels=("crowd",)))
    tr.on_progress(_p("analyzer", 1, labels=("crowd",)))
    assert sent == [("d1", [2, 3]), ("d1", [2])] and tr.in_flight == 1  # frame 4 is on its way
    tr.on_progress(_p("analyzer", 2, status=REFUSED))  # late, of a frame finished: changes nothing
    tr.on_progress(_p("analyzer", 4, status=REFUSED))
    tr.sent_again("d1", 4)  # a service restarted: every unfinished frame went, the refused one too
    tr.on_progress(_p("analyzer", 4, labels=("crowd",)))
    assert len(sent) == 2 and tr.in_flight == 0
    assert tr.counters.get("progress.refused") == 5 and tr.counters.get("progress.refused_late") == 1


def test_a_frame_whose_heatmap_or_regions_a_stage_refused_is_not_finished_and_is_due_again() -> None:
    """A refused heatmap (regions) is not a projector's (mapper's) drop, which finishes its label: the
    frame goes again when that stage next reports one of the drone's; the analyzer computes it
    again, the labels done already are reported twice (duplicates), the refused one finishes it."""
    tr = FrameTracker()
    sent = _resends(tr)
    for s in range(3):
        tr.published("d1", s, 0, stamp_ns=1)
    both = ("crowd", "vehicle")
    tr.on_progress(_p("analyzer", 0, labels=both))
    tr.on_progress(_p("projector", 0, label="crowd"))
    tr.on_progress(_p("projector", 0, status=REFUSED, label="vehicle"))
    tr.on_progress(_p("mapper", 0, label="crowd"))
    tr.on_progress(_p("mapper", 1, label="crowd"))  # the mapper's records make nothing of the projector's due
    assert tr.in_flight == 3 and sent == []
    tr.on_progress(_p("projector", 1, status="telemetry_gap", label="crowd"))  # a drop: it took one
    assert sent == [("d1", [0])] and tr.in_flight == 3
    tr.on_progress(_p("analyzer", 0, labels=both))  # the frame again: computed again
    tr.on_progress(_p("projector", 0, label="crowd"))
    tr.on_progress(_p("projector", 0, label="vehicle"))
    tr.on_progress(_p("mapper", 0, label="crowd"))  # acknowledged as a duplicate by the mapper
    tr.on_progress(_p("mapper", 0, status=REFUSED, label="vehicle"))
    assert tr.in_flight == 3 and tr.duplicates == 3
    tr.on_progress(_p("mapper", 2, label="crowd"))  # (of a frame still waiting for its analyzer record)
    assert sent == [("d1", [0]), ("d1", [0])]
    tr.on_progress(_p("mapper", 0, label="vehicle"))
    assert ("d1", 0) in tr.done and tr.in_flight == 2
    assert tr.report()["drops"] == {"projector.telemetry_gap": 1}


def test_a_refusal_of_a_label_already_through_sends_nothing_again_one_still_needed_does() -> None:
    """The copy of a frame sent again for one label brings every label's heatmap again: a stage
    refusing one of a label that is through already (mapped) refused nothing that was needed, and
    its refusal makes the frame go again for nothing. A copy of a label the mapper still needs, which
    the projector had placed, is needed: its refusal still counts."""
    tr = FrameTracker()
    sent = _resends(tr)
    for s in range(4):
        tr.published("d1", s, 0, stamp_ns=1)
    both = ("crowd", "vehicle")
    tr.on_progress(_p("analyzer", 0, labels=both))
    tr.on_progress(_p("projector", 0, label="crowd"))
    tr.on_progress(_p("mapper", 0, label="crowd"))  # crowd of frame 0 is through
    tr.on_progress(_p("projector", 0, status=REFUSED, label="vehicle"))
    tr.on_progress(_p("projector", 1, status="telemetry_gap", label="crowd"))
    assert sent == [("d1", [0])]
    tr.on_progress(_p("analyzer", 0, labels=both))  # the copy: both heatmaps again
    tr.on_progress(_p("projector", 0, status=REFUSED, label="crowd"))  # the one not needed
    tr.on_progress(_p("mapper", 0, status=REFUSED, label="crowd"))  # (and its regions, were they placed)
    tr.on_progress(_p("projector", 0, label="vehicle"))
    tr.on_progress(_p("mapper", 1, status="too_far", label="crowd"))
    assert sent == [("d1", [0])] and tr.counters.get("progress.refused_late") == 2
    tr.on_progress(_p("mapper", 0, label="vehicle"))
    assert ("d1", 0) in tr.done
    # frame 2: the mapper refused its regions; the projector, which had placed it, refuses the copy
    tr.on_progress(_p("analyzer", 2, labels=("crowd",)))
    tr.on_progress(_p("projector", 2, label="crowd"))
    tr.on_progress(_p("mapper", 2, status=REFUSED, label="crowd"))
    tr.on_progress(_p("mapper", 3, status="too_far", label="crowd"))
    assert sent == [("d1", [0]), ("d1", [2])]
    tr.on_progress(_p("projector", 2, status=REFUSED, label="crowd"))  # the mapper still needs it
    tr.on_progress(_p("projector", 3, status="telemetry_gap", label="crowd"))
    assert sent == [("d1", [0]), ("d1", [2]), ("d1", [2])] and ("d1", 2) not in tr.done


def test_a_refusal_is_due_at_a_record_of_the_instance_that_refused_or_of_a_later_frame() -> None:
    """Analyzers sharing the drones each get every frame: an1, busy, refuses frames of an0's drone
    that an0 takes. an0's record of an earlier frame is no room at an1 (and an0 has them): nothing
    goes again; an0's record of the frame itself clears it; an1's own record, or a record of a later
    frame (the stage went on without the refused one), sends it again."""
    tr = FrameTracker(complete_at="analyzer")
    sent = _resends(tr)
    for s in range(7):
        tr.published("d1", s, 0, stamp_ns=1)
    tr.on_progress(replace(_p("analyzer", 2, status=REFUSED), instance="an1"))
    tr.on_progress(replace(_p("analyzer", 3, status=REFUSED), instance="an1"))
    tr.on_progress(replace(_p("analyzer", 1, labels=("crowd",)), instance="an0"))
    assert sent == []
    tr.on_progress(replace(_p("analyzer", 2, labels=("crowd",)), instance="an0"))  # frame 2 done, by an0
    assert sent == [] and ("d1", 2) in tr.done
    tr.on_progress(replace(_p("analyzer", 0, labels=("crowd",)), instance="an1"))  # an1 took one since
    assert sent == [("d1", [3])]
    tr.on_progress(replace(_p("analyzer", 5, status=REFUSED), instance="an1"))
    tr.on_progress(replace(_p("analyzer", 4, labels=("crowd",)), instance="an0"))
    assert sent == [("d1", [3])]
    tr.on_progress(replace(_p("analyzer", 6, labels=("crowd",)), instance="an0"))  # later than 5, without it
    assert sent == [("d1", [3]), ("d1", [5])]


def test_a_room_record_sends_again_what_that_instance_refused_of_the_drone_and_finishes_nothing() -> None:
    """A stage that refused a drone while it held none of its frames (its bytes bound, shared by
    every drone) publishes no record of that drone: its record ``room``, with the first refused
    frame's seq and stamp, stands for one. What that instance refused of the drone at that stage goes
    again, nothing else (another instance's refusals, another stage's); nothing is finished by it."""
    tr = FrameTracker(complete_at="analyzer")
    sent = _resends(tr)
    for s in range(4):
        tr.published("d1", s, 0, stamp_ns=1)
    tr.on_progress(replace(_p("analyzer", 0, status=REFUSED), instance="an1"))
    tr.on_progress(replace(_p("analyzer", 1, status=REFUSED), instance="an1"))
    tr.on_progress(replace(_p("analyzer", 3, status=REFUSED), instance="an0"))
    tr.on_progress(replace(_p("projector", 2, status=REFUSED, label="crowd"), instance="an1"))
    tr.on_progress(replace(_p("projector", 0, status=ROOM), instance="an0"))  # not the one that refused
    assert sent == []
    tr.on_progress(replace(_p("analyzer", 0, status=ROOM), instance="an1"))
    # not an0's refusal of frame 3 (a later frame: no room at an0), nor the projector's of frame 2
    assert sent == [("d1", [0, 1])]
    assert tr.in_flight == 4 and not tr.done and tr.duplicates == 0 and tr.report()["drops"] == {}
    tr.on_progress(replace(_p("analyzer", 0, status=ROOM), instance="an1"))  # nothing refused any more
    assert sent == [("d1", [0, 1])] and tr.counters.get("progress.room") == 3
    tr.on_progress(replace(_p("projector", 2, status=ROOM, label="crowd"), instance="an1"))
    assert sent == [("d1", [0, 1]), ("d1", [2])]
    tr.on_progress(replace(_p("analyzer", 0, labels=("crowd",)), instance="an1"))  # its own record after it
    assert ("d1", 0) in tr.done and tr.duplicates == 0 and len(sent) == 2


def test_wait_returns_on_progress_and_times_out_without() -> None:
    async def main() -> tuple[bool, bool]:
        tr = FrameTracker(complete_at="analyzer")
        tr.published("d1", 0, 0, stamp_ns=1)
        loop = asyncio.get_running_loop()
        loop.call_later(0.01, tr.on_progress, _p("analyzer", 0, labels=("crowd",)))
        ok = await tr.wait(lambda: tr.in_flight == 0, timeout=5.0)
        tr.published("d1", 1, 0, stamp_ns=1)
        stuck = await tr.wait(lambda: tr.in_flight == 0, timeout=0.05)
        return ok, stuck

    assert asyncio.run(main()) == (True, False)


@given(drones=st.lists(st.text("abcdef0123", min_size=1, max_size=6), min_size=1, max_size=30, unique=True),
       n=st.integers(2, 6), leave=st.integers(0, 5))  # fmt: skip
def test_rendezvous_moves_only_the_drones_of_the_instance_that_left(drones: list[str], n: int, leave: int) -> None:
    instances = [f"i{k}" for k in range(n)]
    gone = instances[leave % n]
    before = {d: owner(d, instances) for d in drones}
    after = {d: owner(d, [i for i in instances if i != gone]) for d in drones}
    for d in drones:
        if before[d] != gone:
            assert after[d] == before[d]
        assert after[d] != gone


def test_assignment_follows_liveliness_and_always_counts_itself() -> None:
    a = Assignment("me")
    a.update("me", False)
    assert a.live == {"me"} and a.mine("anything")
    a.update("other", True)
    assert a.generation == 1 and a.live == {"me", "other"}
    a.update("other", True)
    assert a.generation == 1
    mine = [d for d in (f"d{k}" for k in range(40)) if a.mine(d)]
    assert 0 < len(mine) < 40


def test_a_progress_of_another_run_with_the_same_seq_finishes_nothing() -> None:
    """Two flights under one drone id (a second replay, a source numbered from 0 again) share
    seqs, not stamps: a record whose stamp is not the frame's is another run's and is ignored."""
    tr = FrameTracker()
    tr.published("d1", 0, 0, stamp_ns=1)
    tr.published("d1", 1, 0, stamp_ns=5)
    tr.on_progress(_p("analyzer", 0, labels=("crowd",)))
    foreign = replace(_p("analyzer", 1, status="image"), stamp_ns=7)  # the other run dropped its frame 1
    tr.on_progress(foreign)
    tr.on_progress(replace(_p("mapper", 0, label="crowd"), stamp_ns=9))  # and fused its frame 0
    assert tr.done == set() and tr.in_flight == 2 and tr.missing() == [("d1", 0), ("d1", 1)]
    assert tr.counters.get("progress.other_run") == 2 and tr.duplicates == 0 and tr.drops == {}
    # the frame's own records still finish it, also after another run's
    tr.on_progress(replace(_p("analyzer", 1, status="image"), stamp_ns=5))
    tr.on_progress(_p("projector", 0, label="crowd"))
    tr.on_progress(_p("mapper", 0, label="crowd"))
    assert tr.done == {("d1", 0), ("d1", 1)} and tr.in_flight == 0
    assert tr.report()["drops"] == {"analyzer.image": 1}


def test_a_long_run_keeps_a_bounded_number_of_frames_and_counts_every_one() -> None:
    """Hours of frames: the tracker keeps the newest 4,096 finished frames (a late duplicate of one
    still counts) and the newest 4,096 unfinished ones (a live pipeline drops frames without a
    record); until 2026-12-24 it kept every frame with its records. The report counts all."""
    tr = FrameTracker(complete_at="analyzer")
    n = 3 * 4096
    for s in range(n):
        tr.published("d1", s, 0, stamp_ns=1)
        tr.on_progress(_p("analyzer", s, labels=("crowd",)))
    assert len(tr.frames) <= 4096 and len(tr.done) <= 4096
    rep = tr.report()
    assert (rep["frames_published"], rep["frames_done"], rep["frames_missing"]) == (n, n, 0)
    assert rep["done_per_drone"] == {"d1": n} and tr.in_flight == 0
    tr.on_progress(_p("analyzer", n - 10, labels=("crowd",)))  # a late second record of a recent frame
    assert tr.duplicates == 1
    for s in range(n, 2 * n):  # published, never finished: dropped on the way without a record
        tr.published("d1", s, 0, stamp_ns=1)
    assert len(tr.frames) <= 2 * 4096 and tr.in_flight <= 4096
    assert tr.report()["frames_missing"] == n and tr.counters.get("frames.forgotten") == n - 4096
    tr.on_progress(_p("analyzer", 2 * n - 1, labels=("crowd",)))  # the newest still finish
    assert tr.report()["frames_done"] == n + 1
