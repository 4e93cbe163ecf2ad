"""The generator's second look (common/model/look.py and data.real_patch)."""

from __future__ import annotations

import hashlib
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from common.model.data import Ground, draw_car_park, ground_texture, make_dataset, make_patch
from common.model.look import camera, canopy_shadows, crowd_layout, draw_look_alike, draw_people_real, top_view_cars
from tests.conftest import SHARED

TRAIN_PHOTOS = SHARED / "realdata" / "images" / "train"
PEOPLE_FRAME = "uvify_crossing_sparse_pedestrians.jpg"


def _flat(h: int = 240, w: int = 240) -> np.ndarray:
    return np.full((h, w, 3), 150.0, np.float32)


# sha256 of make_dataset(12, seed=7, car_parks=0.1) (patches, then labels) as drawn at 6f8e2ea, before
# the second look existed: the patches the shipped weights' fine-tunes were trained on
BEFORE_THE_SECOND_LOOK = "7d0081d50da8d36f844393170084dda0a0dba7858a585fa6cb8aa49a07ff346f"


def test_without_the_second_look_the_generator_draws_the_patches_it_drew_before() -> None:
    a, ya = make_dataset(12, seed=7, car_parks=0.1)
    assert hashlib.sha256(a.tobytes() + ya.tobytes()).hexdigest() == BEFORE_THE_SECOND_LOOK
    b, yb = make_dataset(12, seed=7, car_parks=0.1, real_look=0.0, photos=(np.zeros((300, 300, 3), np.uint8),))
    c, _ = make_dataset(12, seed=7, car_parks=0.1, real_look=0.5)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ya, yb)
    assert not np.array_equal(a, c)
    d, _ = make_dataset(12, seed=7, car_parks=0.1, real_look=0.5)
    np.testing.assert_array_equal(c, d)  # deterministic in the seed


def test_a_shadow_falls_away_from_the_sun_as_long_as_its_elevation_makes_it() -> None:
    gsd = 0.05
    lengths = {}
    for elev in (20.0, 60.0):
        img = _flat()
        rng = np.random.default_rng(2)
        draw_people_real(img, np.array([[120.0, 120.0]]), gsd, rng, sun_azimuth=0.0,
                         sun_elevation=math.radians(elev))  # fmt: skip
        dark = img.sum(axis=2) < 0.8 * 450  # darker than the ground, by the shadow (or a dark body)
        row = dark[118:123].any(axis=0)
        assert not row[135:].any()  # the sun is towards +x: nothing cast that way beyond the body
        cols = np.nonzero(row)[0]
        lengths[elev] = (120 - cols.min()) * gsd  # metres of shadow towards -x
    assert lengths[20.0] == pytest.approx(1.7 / math.tan(math.radians(20.0)), rel=0.2)
    assert lengths[60.0] == pytest.approx(1.7 / math.tan(math.radians(60.0)), rel=0.35)


def test_a_tilted_view_raises_people_along_the_image_up() -> None:
    def extent(tilt_deg: float) -> int:
        img = _flat()
        draw_people_real(img, np.array([[120.0, 160.0]]), 0.03, np.random.default_rng(4), sun_azimuth=0.0,
                         sun_elevation=math.radians(89.0), tilt=math.radians(tilt_deg))  # fmt: skip
        changed = np.abs(img - 150.0).sum(axis=2) > 30
        rows = np.nonzero(changed[:, 110:131].any(axis=1))[0]
        assert rows.max() <= 166  # nothing below the feet but the (overhead sun's) shadow
        return int(160 - rows.min())

    nadir, oblique = extent(0.0), extent(45.0)
    assert nadir < 0.35 / 0.03  # from above: a head and shoulders
    assert oblique == pytest.approx(1.7 * math.sin(math.radians(45.0)) / 0.03, rel=0.2)


def test_every_crowd_layout_holds_people_at_the_patch_centre() -> None:
    rng = np.random.default_rng(5)
    kinds: Counter[str] = Counter()
    for _ in range(300):
        gsd = float(rng.uniform(0.03, 0.25))
        pts, kind = crowd_layout(rng, 160, gsd)
        kinds[kind] += 1
        near = np.hypot(pts[:, 0] - 80, pts[:, 1] - 80) < 40
        assert near.sum() >= 1, (kind, gsd, len(pts))
    assert set(kinds) == {"fill", "street", "groups", "edge"}


def test_second_look_patches_are_labelled_crowds_and_look_alikes_that_are_not() -> None:
    rng = np.random.default_rng(6)
    photo = np.asarray(ground_texture(Ground.GRASS, 400, 500, rng, 0.1).clip(0, 255), np.uint8)
    pos = [make_patch(rng, True, real_look=1.0, photos=(photo,))[1] for _ in range(40)]
    neg = [make_patch(rng, False, real_look=1.0, photos=(photo,), car_parks=0.1)[1] for _ in range(120)]
    assert all(s.look == "real" and s.crowd and s.people >= 8 and s.layout for s in pos)
    assert all(s.look == "real" and not s.crowd and not s.layout for s in neg)
    grounds = Counter(s.ground for s in pos + neg)
    assert 0.2 < grounds[Ground.PHOTO] / len(pos + neg) < 0.55  # 40 % on the photos (none under car parks)
    looks = Counter(d for s in neg for d in s.distractors)
    kinds = {"walkers", "birds", "flowers", "stalls", "branches", "clutter", "city", "roofs", "market", "car_park"}
    assert kinds <= set(looks)
    for s in neg:  # sparse walkers only: at most a dozen, at most 0.04 per m2 of the drawn area
        assert s.people <= min(12, max(1, math.floor(0.04 * (160 * s.gsd) ** 2)))
    no_photos = [make_patch(rng, False, real_look=1.0)[1] for _ in range(30)]
    assert Ground.PHOTO not in {s.ground for s in no_photos}


def test_second_look_crowds_are_drawn_fine_and_its_look_alikes_also_from_afar() -> None:
    rng = np.random.default_rng(8)
    pos = [make_patch(rng, True, real_look=1.0)[1].gsd for _ in range(60)]
    assert max(pos) <= 0.12 and min(pos) < 0.04 and max(pos) > 0.09  # people 14 px long and more
    neg = [make_patch(rng, False, real_look=1.0, car_parks=0.3)[1] for _ in range(400)]
    scenery = {"car", "tree", "bush", "marking"}  # drawn into any patch at its scale
    far = {d for s in neg if s.gsd > 0.5 for d in s.distractors} - scenery
    assert far == {"car_park", "city", "roofs", "market"}  # only these are drawn beyond the people's range
    assert max(s.gsd for s in neg) <= 0.8


def test_a_car_seen_from_above_shows_its_roof_in_its_paint_between_dark_windows() -> None:
    paint = np.array([40.0, 40.0, 170.0], np.float32)  # red
    car = top_view_cars(0.0)  # the sun towards +x: shadows fall towards -x
    for seed in range(20):  # cars and vans
        img = _flat()
        car(img, 120.0, 120.0, 90.0, 0.05, np.random.default_rng(seed), paint)  # its front towards +y
        axis = img[:, 120]
        body = np.flatnonzero(np.abs(axis - 150.0).max(axis=1) > 1)
        length = body[-1] - body[0] + 1
        assert 3.8 / 0.05 - 2 <= length <= 5.5 / 0.05 + 2
        t = (np.arange(240) - 120.0) / length  # along the car, -0.5 (rear) to 0.5 (front)
        roof = axis[int(round(120 - 0.15 * length))]
        np.testing.assert_allclose(roof, np.minimum(paint * 1.06 + 6, 255), atol=1.0)  # the roof in its paint
        glass = (axis.max(axis=1) < 80) & (np.abs(t) < 0.5)
        assert glass[(t > 0.0) & (t < 0.4)].any() and glass[(t > -0.45) & (t < -0.25)].any()  # both windows
        red = (axis[:, 2] > 120) & (axis[:, 0] < 80)
        assert red.sum() > 2 * glass.sum()  # mostly paint, not a dark blob
        left, right = img[120, : 120 - 25], img[120, 120 + 25 :]
        assert left.min() < 0.7 * 150 and right.min() == 150.0  # its shadow on the side away from the sun


def test_a_car_park_draws_its_lines_only_when_asked_and_each_car_with_the_painter_given() -> None:
    calls: list[float] = []

    def note(img: np.ndarray, x: float, y: float, angle: float, gsd: float, rng: object, colour: object) -> None:
        calls.append(angle)

    bare = _flat()
    assert draw_car_park(bare, 0.1, np.random.default_rng(3), car=note, lines=False, skew_deg=10.0) == len(calls)
    np.testing.assert_array_equal(bare, _flat())  # no lines, and the painter drew nothing
    assert len(calls) > 20 and 5.0 < np.std(calls) < 20.0  # every car through it, turned off its stall
    lined = _flat()
    draw_car_park(lined, 0.1, np.random.default_rng(3), car=note, lines=True)
    assert (lined.min(axis=2) > 180).mean() > 0.005  # the stall lines


def test_canopy_shadows_only_darken_part_of_the_ground() -> None:
    img = _flat()
    canopy_shadows(img, 0.1, np.random.default_rng(4), 1.0)
    assert img.max() <= 150.0
    shaded = (img[..., 0] < 140).mean()
    assert 0.02 < shaded < 0.8


def test_walkers_are_few_and_spread() -> None:
    img = _flat(160, 160)
    rng = np.random.default_rng(7)
    k = draw_look_alike(img, 0.05, rng, "walkers", 0.0, math.radians(40.0))
    assert 1 <= k <= 2  # 8 x 8 m: 0.04 per m2 allows two people
    k = draw_look_alike(_flat(160, 160), 0.3, rng, "walkers", 0.0, math.radians(40.0))
    assert 1 <= k <= 12


def test_camera_is_deterministic_and_keeps_the_scene() -> None:
    img = np.asarray(ground_texture(Ground.PAVING, 128, 128, np.random.default_rng(8), 0.05), np.float32)
    a = camera(img.copy(), np.random.default_rng(9), tilt=0.3)
    b = camera(img.copy(), np.random.default_rng(9), tilt=0.3)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (128, 128, 3) and a.dtype == np.uint8
    # white balance, haze, exposure and noise change the pixels, not the picture
    corr = np.corrcoef(a.astype(np.float64).mean(axis=2).ravel(), img.mean(axis=2).ravel())[0, 1]
    assert corr > 0.5


def test_real_people_are_cut_out_of_the_training_frame_and_pasted_at_scale() -> None:
    from common.model.backgrounds import BackgroundLibrary
    from common.model.cutouts import PEOPLE, cutouts, paste_people

    people = cutouts(BackgroundLibrary.from_folder(TRAIN_PHOTOS))
    assert len(PEOPLE[0].centres) == 17 and len(people) >= 15  # one on dark asphalt is dropped
    for p in people:  # a body in the middle, the pavement around it left out
        assert p.alpha[20:36, 16:28].mean() > 0.6
        assert p.alpha[:, :4].max() < 0.05 and p.alpha.mean() < 0.4
    img = _flat(100, 100)
    paste_people(img, np.array([[50.0, 60.0]]), 0.105, people, np.random.default_rng(3))  # a fifth of the size
    changed = np.abs(img - 150.0).sum(axis=2) > 30
    ys, xs = np.nonzero(changed)
    assert ys.max() <= 62 and ys.min() >= 60 - 0.8 * 56 / 5 * 1.15 - 1  # the feet at the point, the body above
    assert xs.max() - xs.min() <= 44 / 5 * 1.15 + 1
    assert not changed[:, :40].any() and not changed[:, 61:].any()
    empty = cutouts(BackgroundLibrary.from_folder(TRAIN_PHOTOS.parent / "val"))
    assert empty == ()  # the frame is named by its hash: another folder gives none


def test_train_draws_the_second_look_on_the_background_photos(tmp_path: Path) -> None:
    import subprocess
    import sys

    from common.model.detector import load_weights

    args = ["train", "--synthetic", "24", "--real-look", "1", "--backgrounds", str(TRAIN_PHOTOS), "--mine", "0",
            "--epochs", "1", "--max-steps", "1", "--threads", "1", "--out", str(tmp_path / "w.pt")]  # fmt: skip
    out = subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    _, _, meta = load_weights(tmp_path / "w.pt")
    assert meta["real_look"] == 1.0 and {b["file"] for b in meta["backgrounds"]} >= {PEOPLE_FRAME}


def test_the_contact_sheet_shows_both_classes_beside_real_windows(tmp_path: Path) -> None:
    import subprocess
    import sys

    import cv2

    out = tmp_path / "sheet.png"
    args = ["model", "sheet", "--out", str(out), "--rows", "1", "--cols", "4", "--real-look", "1",
            "--backgrounds", str(TRAIN_PHOTOS), "--cutouts", "--real", str(TRAIN_PHOTOS)]  # fmt: skip
    run = subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    sheet = cv2.imread(str(out))
    assert sheet.shape == (3 * (18 + 128), 4 * 128, 3)  # crowds, negatives, real windows: a label strip each
    real_row = sheet[2 * 146 + 18 :, :128]
    photos = [cv2.imread(str(p)) for p in sorted(TRAIN_PHOTOS.glob("*.jpg"))]
    first = photos[0]  # the first window is a crop of the first photo at zoom 1
    res = cv2.matchTemplate(first, real_row, cv2.TM_SQDIFF_NORMED)
    assert float(res.min()) < 1e-3
