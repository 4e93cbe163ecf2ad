"""Which frames the mapper applied: a frame is its seq and its stamp; seqs of an old snapshot
(without stamps) match any stamp; the sorted columns and the latest frames answer alike."""

from __future__ import annotations

import asyncio
import json
import logging
import re
from pathlib import Path

import numpy as np
import pytest

from services.mapper.applied import MERGE_MIN, Applied
from services.mapper.journal import Journal
from services.mapper.service import Mapper
from services.mapper.settings import MapperSettings

T0 = 1_700_000_000_000_000_000


def test_a_frame_is_its_seq_and_its_stamp() -> None:
    a = Applied()
    a.add(5, T0)
    assert (5, T0) in a and (5, T0 + 1) not in a and (6, T0) not in a
    assert a.has_seq(5) and not a.has_seq(6)
    a.add(5, T0 + 1)  # the same seq of another flight
    a.add(5, T0)  # and the first frame again: kept once
    assert (5, T0) in a and (5, T0 + 1) in a and len(a) == 2
    assert a.frames().tolist() == [[5, T0], [5, T0 + 1]]


def test_the_sorted_columns_and_the_latest_frames_answer_alike() -> None:
    a = Applied()
    n = 2 * MERGE_MIN + 10  # two merges into the columns and some latest frames
    for seq in reversed(range(n)):
        a.add(seq, T0 + seq)
        a.add(seq, T0 - 1 - seq)  # a second flight of the same seqs
    assert len(a) == 2 * n
    assert all((q, T0 + q) in a and (q, T0 - 1 - q) in a and (q, T0 + n) not in a for q in range(n))
    assert not a.has_seq(n) and (n, T0 + n) not in a
    got = a.frames()
    assert len(got) == 2 * n and np.array_equal(got, got[np.lexsort((got[:, 1], got[:, 0]))])
    again = Applied(got)  # as a snapshot hands it back
    assert all((q, T0 + q) in again and (q, T0 - 1 - q) in again and (q, T0 + n) not in again for q in range(n))


def test_seqs_of_an_old_snapshot_match_any_stamp_and_are_kept() -> None:
    a = Applied(np.array([[7, T0]], np.int64), any_stamp=np.array([3, 1, 2], np.int64))
    assert (1, 0) in a and (2, T0) in a and (3, T0 + 99) in a and a.has_seq(3)
    assert (7, T0) in a and (7, T0 + 1) not in a and (4, T0) not in a
    a.add(2, T0 + 5)  # already matched by the old seq: nothing new to hold
    assert a.any_stamp().tolist() == [1, 2, 3] and a.frames().tolist() == [[7, T0]]


@pytest.mark.parametrize(
    ("key", "value", "want"),
    [("frames/d1/crowd", np.array([1, 2, 3]), r"\(N, 2\) integers \(seq, stamp_ns\), got int64 \(3,\)"),
     ("seen/d1/crowd", np.array([[1.0, 2.0]]), r"\(N,\) integers \(seqs\), got float64 \(1, 2\)")],
)  # fmt: skip
def test_a_snapshot_whose_frames_are_not_seqs_and_stamps_is_refused_never_misread(
    tmp_path: Path, key: str, value: np.ndarray, want: str, caplog: pytest.LogCaptureFixture
) -> None:
    # refused as a snapshot failing its CRC is: reported, and an older one (here none) tried
    j = Journal(tmp_path / "state", fsync=False)
    j.recover()
    j.snapshot({"meta": np.array(json.dumps({"origin": None, "labels": {}})), key: value})
    j.close()
    mapper = Mapper(MapperSettings(out=str(tmp_path), fsync=False))
    with caplog.at_level(logging.WARNING, logger="services.mapper.service"):
        asyncio.run(mapper.warm_up())
    mapper.journal.close()
    assert mapper.seen == {} and mapper.maps == {}
    assert re.search(f"snapshot 1 unusable \\({key} must be {want}\\); kept as snapshot-000001.npz.unusable; "
                     "trying an older one", caplog.text)  # fmt: skip
