"""The detector's heatmap cache (common/model/memo.py): a frame seen again on the same network and
backend is not run again and gives the same heatmap; anything that changes the network's input or
the network misses; a damaged record is computed again. Real weights, a real aerial photograph."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from numpy.typing import NDArray

from common.model.backends import build_backend
from common.model.detector import DEFAULT_WEIGHTS, Detector, load_weights
from common.model.dronenet import DroneNet
from common.model.memo import HeatmapMemo
from tests.conftest import SHARED

REAL_TRAIN = SHARED / "realdata" / "images" / "train"
pytestmark = pytest.mark.skipif(not REAL_TRAIN.is_dir(), reason=f"real aerial frames not found at {REAL_TRAIN}")
U8 = NDArray[np.uint8]
Weights = tuple[DroneNet, tuple[float, float, float]]


class Counting:
    """The eager backend, counting the frames it is given."""

    def __init__(self, net: DroneNet, mean: tuple[float, float, float]) -> None:
        self._inner = build_backend("eager", net, mean, bf16=False, threads=0)
        self.name, self.dtype, self.batching = self._inner.name, self._inner.dtype, self._inner.batching
        self.frames = 0

    def __call__(self, frames: U8) -> NDArray[np.float32]:
        self.frames += len(frames)
        return self._inner(frames)


@pytest.fixture(scope="module")
def weights() -> Weights:
    net, mean, _ = load_weights(DEFAULT_WEIGHTS)
    return net, mean


@pytest.fixture(scope="module")
def photo() -> U8:
    img = cv2.imread(str(sorted(REAL_TRAIN.glob("*.jpg"))[0]))
    assert img is not None
    return np.ascontiguousarray(cv2.resize(img, (400, 300), interpolation=cv2.INTER_AREA))


def _detector(weights: Weights, memo: Path) -> tuple[Detector, Counting]:
    backend = Counting(*weights)
    return Detector(weights[0], weights[1], backend=backend, memo_dir=memo), backend  # type: ignore[arg-type]


def test_a_frame_seen_again_is_not_run_again_and_gives_the_same_heatmap(
    weights: Weights, photo: U8, tmp_path: Path
) -> None:
    first, b1 = _detector(weights, tmp_path)
    hm1 = first.infer(photo, 0.8)
    assert b1.frames == 1 and first.memo is not None and first.memo.misses == 1
    again, b2 = _detector(weights, tmp_path)  # another process's detector, the same folder
    hm2 = again.infer(photo, 0.8)
    assert b2.frames == 0 and again.memo is not None and again.memo.hits == 1
    np.testing.assert_array_equal(hm1.prob, hm2.prob)
    assert (hm1.stride, hm1.offset, hm1.frame_w, hm1.frame_h) == (hm2.stride, hm2.offset, hm2.frame_w, hm2.frame_h)
    # a scale that resizes to the same working image is the same input
    again.infer(photo, 0.8 + 1e-6)
    assert b2.frames == 0
    # and what it returns is what the network computes
    plain = Detector(weights[0], weights[1], backend=Counting(*weights))  # type: ignore[arg-type]
    np.testing.assert_array_equal(plain.infer(photo, 0.8).prob, hm2.prob)


def test_what_changes_the_input_or_the_network_is_computed(weights: Weights, photo: U8, tmp_path: Path) -> None:
    det, b = _detector(weights, tmp_path)
    det.infer(photo, 0.8)
    det.infer(photo, 0.8)  # a hit on the first's record
    assert b.frames == 1
    det.infer(photo, 0.7)  # another working size
    changed = photo.copy()
    changed[150, 200, 1] ^= 1  # one pixel's green, by one level
    det.infer(changed, 0.8)
    assert b.frames == 3
    net, mean = weights
    other = DroneNet()
    other.load_state_dict(net.state_dict())
    with torch.no_grad():
        next(other.parameters()).mul_(1.01)
    det2, b2 = _detector((other, mean), tmp_path)
    det2.infer(photo, 0.8)
    det3, b3 = _detector((net, (mean[0] + 1.0, mean[1], mean[2])), tmp_path)
    det3.infer(photo, 0.8)
    assert b2.frames == 1 and b3.frames == 1


def test_a_new_int8_model_or_inference_graph_is_computed(
    weights: Weights, photo: U8, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The int8 model's calibration (INT8_VERSION) and InferenceNet's graph (GRAPH_VERSION) change
    what a backend computes from the same weights and pixels; a record of the old one is not reused
    (they were not in the key: a memo folder kept across the int8v1 -> int8v2 update would return int8v1's
    heatmaps)."""
    import common.model.detector as detector_module

    def int8(memo: Path) -> tuple[Detector, Counting]:
        det, b = _detector(weights, memo)
        b.name, b.dtype = "int8", "int8"  # stands in for the int8 backend: only its name and arithmetic count
        return det, b

    det, b = int8(tmp_path)
    det.infer(photo, 0.8)
    det, b = int8(tmp_path)
    det.infer(photo, 0.8)
    assert b.frames == 0  # the same model: a hit
    for name in ("INT8_VERSION", "GRAPH_VERSION"):
        with monkeypatch.context() as m:
            m.setattr(detector_module, name, getattr(detector_module, name) + 1)
            det, b = int8(tmp_path)
            det.infer(photo, 0.8)
            assert b.frames == 1, name


def test_a_damaged_record_is_computed_again_and_rewritten(weights: Weights, photo: U8, tmp_path: Path) -> None:
    det, _ = _detector(weights, tmp_path)
    good = det.infer(photo, 0.8).prob
    (record,) = list(tmp_path.rglob("*.npy"))
    record.write_bytes(record.read_bytes()[:40])  # cut short, as by a full disk
    det2, b2 = _detector(weights, tmp_path)
    np.testing.assert_array_equal(det2.infer(photo, 0.8).prob, good)
    assert b2.frames == 1
    det3, b3 = _detector(weights, tmp_path)
    det3.infer(photo, 0.8)
    assert b3.frames == 0  # the record was written again
    assert not list(tmp_path.rglob("*.tmp"))


def test_a_cache_that_cannot_be_written_loses_no_heatmap(weights: Weights, photo: U8, tmp_path: Path) -> None:
    blocked = tmp_path / "not_a_folder"
    blocked.write_text("a file where the cache folder should be")
    det, b = _detector(weights, blocked)
    hm = det.infer(photo, 0.8)
    det.infer(photo, 0.8)
    assert det.memo is not None and det.memo.write_errors == 2 and b.frames == 2  # computed both times
    plain = Detector(weights[0], weights[1], backend=Counting(*weights))  # type: ignore[arg-type]
    np.testing.assert_array_equal(plain.infer(photo, 0.8).prob, hm.prob)


def test_records_are_named_by_context_and_pixels(tmp_path: Path) -> None:
    memo = HeatmapMemo(tmp_path)
    img = np.zeros((4, 5, 3), np.uint8)
    k = memo.key("eager|fp32", img)
    assert k != memo.key("eager|bf16", img)
    assert k != memo.key("eager|fp32", np.zeros((5, 4, 3), np.uint8))  # same bytes, other shape
    assert memo.get(k) is None and memo.misses == 1
    memo.put(k, np.full((2, 3), 0.25, np.float32))
    got = memo.get(k)
    assert got is not None and got.dtype == np.float32 and memo.hits == 1
    np.testing.assert_array_equal(got, np.full((2, 3), 0.25, np.float32))


def test_an_empty_record_is_a_miss(tmp_path: Path) -> None:
    """Records are not fsynced: after a power cut a record's name can be on disk with none of its
    bytes. np.load raises EOFError on an empty file (neither OSError nor ValueError)."""
    memo = HeatmapMemo(tmp_path)
    k = memo.key("eager|fp32", np.zeros((4, 5, 3), np.uint8))
    memo.put(k, np.full((2, 3), 0.25, np.float32))
    (record,) = list(tmp_path.rglob("*.npy"))
    record.write_bytes(b"")
    assert memo.get(k) is None and memo.misses == 1 and memo.hits == 0
    memo.put(k, np.full((2, 3), 0.5, np.float32))  # computed again, written again
    got = memo.get(k)
    assert got is not None and float(got[0, 0]) == 0.5
