"""Turned and mirrored views of a frame averaged into one heatmap (common/model/views.py, Detector(views=n))."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.config import ConfigError
from common.model import load_detector
from common.model.data import make_patch
from common.model.errors import ModelError
from common.model.views import VIEWS, apply_view, view_points
from services.analyzer.settings import AnalyzerSettings
from tests.conftest import SHARED

PHOTO = SHARED / "realdata" / "images" / "train" / "uvify_crossing_sparse_pedestrians.jpg"


def _frame(size: int = 256) -> np.ndarray:
    """A crop of a real photo with a generated crowd patch and a look-alike in it: cells of every p."""
    img = cv2.imread(str(PHOTO))
    assert img is not None
    out = np.ascontiguousarray(img[200 : 200 + size, 300 : 300 + size])
    rng = np.random.default_rng(11)
    out[20:148, 40:168] = make_patch(rng, True, 128)[0]
    out[size - 128 :, size - 128 :] = make_patch(rng, False, 128, car_parks=1.0)[0]
    return out


def _back(prob: np.ndarray, view: tuple[int, bool]) -> np.ndarray:
    """A square heatmap of a view, turned back onto the frame's grid (exact where grids align)."""
    k, mirror = view
    return np.rot90(prob[:, ::-1] if mirror else prob, -k)


@pytest.mark.parametrize("view", VIEWS[8])
def test_a_point_lands_where_its_pixel_goes_in_every_view(view: tuple[int, bool]) -> None:
    h, w = 5, 7
    for u, v in ((2, 1), (0, 0), (6, 4), (3, 2)):
        img = np.zeros((h, w), np.uint8)
        img[v, u] = 1
        seen = apply_view(img, view)
        (vv,), (uu,) = np.nonzero(seen)
        np.testing.assert_array_equal(view_points(np.array([[u, v]], float), w, h, view), [[uu, vv]])


def test_views_average_the_heatmaps_of_the_turned_and_mirrored_frame() -> None:
    frame = _frame()  # 256 px at scale 1: a 17 x 17 grid that every turn maps onto itself
    plain = load_detector(backend="eager", threads=1)
    maps = {v: _back(plain.infer(apply_view(frame, v), scale=1.0).prob, v) for v in VIEWS[8]}
    for n in (2, 4, 8):
        det = load_detector(backend="eager", threads=1, views=n)
        hm = det.infer(frame, scale=1.0)
        want = np.mean([maps[v] for v in VIEWS[n]], axis=0)
        assert hm.prob.shape == (17, 17)
        np.testing.assert_allclose(hm.prob, want, atol=1e-5)
    assert max(np.abs(maps[v] - maps[(0, False)]).max() for v in VIEWS[8]) > 0.01  # the views do differ


def test_with_every_view_the_heatmap_turns_with_the_frame() -> None:
    frame = _frame()
    det = load_detector(backend="eager", threads=1, views=8)
    base = det.infer(frame, scale=1.0).prob
    for view in VIEWS[8][1:]:
        turned = det.infer(apply_view(frame, view), scale=1.0).prob
        np.testing.assert_allclose(_back(turned, view), base, atol=1e-5)
    plain = load_detector(backend="eager", threads=1)
    p0 = plain.infer(frame, scale=1.0).prob
    assert np.abs(_back(plain.infer(apply_view(frame, (1, True)), scale=1.0).prob, (1, True)) - p0).max() > 0.01


def test_views_keep_the_grid_of_a_frame_that_is_not_square() -> None:
    frame = np.ascontiguousarray(_frame(400)[:, :304])  # 304 wide, 400 high: both grids align with their mirror
    one = load_detector(backend="eager", threads=1).infer(frame)
    eight = load_detector(backend="eager", threads=1, views=8).infer(frame)
    assert eight.prob.shape == one.prob.shape and eight.stride == one.stride and eight.offset == one.offset
    assert float(eight.prob.min()) >= 0.0 and float(eight.prob.max()) <= 1.0
    batch = load_detector(backend="eager", threads=1, views=2).infer_batch([frame, frame[:, ::-1].copy()])
    np.testing.assert_allclose(batch[1].prob, batch[0].prob[:, ::-1], atol=1e-5)  # mirror-symmetric by construction
    turned = load_detector(backend="eager", threads=1, views=8).infer(np.ascontiguousarray(np.rot90(frame)))
    assert turned.prob.shape == one.prob.shape[::-1]
    np.testing.assert_allclose(np.rot90(turned.prob, -1), eight.prob, atol=1e-5)  # a quarter turn, too


def test_a_view_count_other_than_1_2_4_8_is_refused_naming_it() -> None:
    with pytest.raises(ModelError, match="views must be one of .* got 3"):
        load_detector(backend="eager", views=3)
    with pytest.raises(ConfigError, match="analyzer.views must be 1, 2, 4 or 8, got 5"):
        AnalyzerSettings(views=5)


def test_eval_real_averages_the_views_asked_for_and_refuses_others(tmp_path: Path) -> None:
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    cv2.imwrite(str(imgs / "x.png"), _frame())
    run = [sys.executable, "-m", "services.cli", "model", "eval", "--real", str(imgs), "--json", "--threads", "1"]
    got = {}
    for n in (1, 8):
        out = subprocess.run([*run, "--views", str(n)], check=True, capture_output=True, text=True)
        s = json.loads(out.stdout.strip().splitlines()[-1])
        assert s["views"] == n
        got[n] = s["files"][0]["max_p"]
    det = load_detector(backend="eager", threads=1, views=8)
    assert got[8] == pytest.approx(float(det.infer(_frame()).prob.max()), abs=1e-6) and got[8] != got[1]
    bad = subprocess.run([*run, "--views", "3"], capture_output=True, text=True, check=False)
    assert bad.returncode == 2 and "--views" in bad.stderr and "Traceback" not in bad.stderr
