"""The mapper's fusion rules on hand-made squares (ENU metres): union and evidence."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given
from hypothesis import strategies as st
from shapely.geometry import Polygon, box

from services.mapper.fusion import EvidenceFusion, Fusion, UnionFusion, make_fusion

VIEW = box(0.0, 0.0, 100.0, 100.0)  # every frame's footprint unless said otherwise


def _area(f: Fusion) -> float:
    return sum(p.area for p in f.polygons())


def _map(f: Fusion) -> shapely.Geometry:
    return shapely.union_all(f.polygons())


# -- union ---------------------------------------------------------------------------------------
def test_union_is_every_region_any_frame_reported() -> None:
    f = UnionFusion()
    assert f.add([box(10, 10, 40, 40)], [VIEW]) is True
    assert _area(f) == pytest.approx(900.0)
    assert f.add([box(30, 10, 60, 40)], [VIEW]) is True  # overlaps the first by 10 x 30
    assert _area(f) == pytest.approx(900.0 + 900.0 - 300.0)
    assert f.add([box(20, 20, 30, 30)], [VIEW]) is False  # inside: nothing new
    assert f.add([], [VIEW]) is False
    assert _area(f) == pytest.approx(1500.0)
    assert _map(f).symmetric_difference(box(10, 10, 60, 40)).area == pytest.approx(0.0, abs=1e-6)
    # regions smaller than min_area_m2 are left off the map, not out of the union
    f.add([box(80, 80, 81.5, 81.5)], [VIEW])
    assert _area(f) == pytest.approx(1500.0)
    assert f.coverage.area == pytest.approx(VIEW.area)


boxes = st.builds(
    lambda x, y, w, h: box(x, y, x + w, y + h),
    st.floats(0, 90), st.floats(0, 90), st.floats(2.5, 30), st.floats(2.5, 30),
)  # fmt: skip


@given(st.lists(st.lists(boxes, max_size=3), min_size=1, max_size=8))
def test_union_grows_and_never_shrinks(frames: list[list[Polygon]]) -> None:
    f = UnionFusion(simplify_m=0.0, min_area_m2=0.0)
    before = 0.0
    for regions in frames:
        f.add(regions, [VIEW])
        now = _area(f)
        assert now >= before - 1e-6
        m = _map(f)
        for r in regions:
            assert r.difference(m).area < 1e-6
        before = now


# -- evidence ------------------------------------------------------------------------------------
def test_one_frame_against_three_is_outvoted_and_most_frames_win() -> None:
    f = EvidenceFusion()
    once = box(10, 10, 30, 30)  # crowd in frame 1 only
    mostly = box(50, 50, 80, 70)  # crowd in frames 1, 2 and 3 of 4
    f.add([once, mostly], [VIEW])
    f.add([mostly], [VIEW])
    f.add([mostly], [VIEW])
    f.add([], [VIEW])
    m = _map(f)
    assert m.intersection(once).area == 0.0
    assert m.symmetric_difference(mostly).area == pytest.approx(0.0, abs=1e-6)
    assert _area(f) == pytest.approx(600.0)


def test_each_frame_counts_once_and_the_evidence_is_clamped_at_3_5() -> None:
    # logit(0.65) = -logit(0.35) = 0.619: one frame that saw crowd and one that saw the place empty
    # cancel (log-odds 0 is not crowd); a second frame of crowd tips it
    crowd = box(10, 10, 30, 30)
    f = EvidenceFusion()
    f.add([crowd], [VIEW])
    f.add([], [VIEW])
    assert f.polygons() == []
    f.add([crowd], [VIEW])
    assert _map(f).symmetric_difference(crowd).area == pytest.approx(0.0, abs=1e-6)
    # crowded for 20 frames, the evidence stops at 3.5 (not 12.4): 5 empty frames leave 0.40, the
    # 6th takes it below 0 (3.5 / 0.619 = 5.65), so the place is off the map after 6, not after 20
    g = EvidenceFusion()
    for _ in range(20):
        g.add([crowd], [VIEW])
    for _ in range(5):
        g.add([], [VIEW])
    assert _area(g) == pytest.approx(400.0)
    g.add([], [VIEW])
    assert g.polygons() == []


def test_evidence_covers_exactly_the_hand_computed_squares() -> None:
    f = EvidenceFusion(cell_m=1.0)
    a, b = box(10, 20, 40, 50), box(30, 20, 60, 50)  # 30 m squares overlapping by 10 m x 30 m
    for _ in range(3):
        f.add([a, b], [VIEW])
    assert _area(f) == pytest.approx(900.0 + 900.0 - 300.0)
    assert _map(f).symmetric_difference(box(10, 20, 60, 50)).area == pytest.approx(0.0, abs=1e-6)
    # a square with a hole stays holed
    g = EvidenceFusion(cell_m=2.0)
    ring = box(10, 10, 70, 70).difference(box(30, 30, 50, 50))
    g.add([ring], [VIEW])
    (p,) = g.polygons()
    assert len(p.interiors) == 1 and Polygon(p.interiors[0]).area == pytest.approx(400.0)
    assert p.area == pytest.approx(3600.0 - 400.0)


def test_a_region_outside_the_frames_footprint_is_not_evidence() -> None:
    f = EvidenceFusion()
    f.add([box(80, 10, 120, 30)], [VIEW])  # half of it beyond the footprint's east edge
    assert _map(f).symmetric_difference(box(80, 10, 100, 30)).area == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("rule", ["union", "evidence"])
def test_footprint_only_frames_never_add_map_area(rule: str) -> None:
    f = make_fusion(rule, cell_m=1.0, p_hit=0.65, p_miss=0.35, clamp=3.5, simplify_m=0.5, min_area_m2=4.0)
    f.add([box(10, 10, 40, 40)], [VIEW])
    area = _area(f)
    for k in range(6):
        # footprints here, elsewhere, and overlapping the map: none adds anything
        f.add([], [box(20 * k, 0, 20 * k + 150, 60)])
        assert _area(f) <= area + 1e-9
        area = _area(f)
    if rule == "evidence":
        assert area < 900.0  # seen empty again and again, the place is no longer crowd
    assert f.coverage.area == pytest.approx(shapely.union_all([VIEW, box(0, 0, 250, 60)]).area)


def test_the_evidence_raster_grows_without_moving_what_it_holds() -> None:
    f = EvidenceFusion(cell_m=1.0)
    f.add([box(10, 10, 40, 40)], [VIEW])
    f.add([box(-310, 405, -290, 430)], [box(-400, 300, -200, 500)])  # far to the north-west
    f.add([box(900, -700, 930, -650)], [box(850, -800, 1000, -600)])  # and far to the south-east
    m = _map(f)
    want = shapely.union_all([box(10, 10, 40, 40), box(-310, 405, -290, 430), box(900, -700, 930, -650)])
    assert m.symmetric_difference(want).area == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("rule", ["union", "evidence"])
def test_state_round_trips_into_a_new_fusion(rule: str) -> None:
    kw = {"cell_m": 1.0, "p_hit": 0.65, "p_miss": 0.35, "clamp": 3.5, "simplify_m": 0.5, "min_area_m2": 4.0}
    f = make_fusion(rule, **kw)  # type: ignore[arg-type]
    f.add([box(10, 10, 40, 40), box(50, 60, 55, 90)], [VIEW])
    f.add([box(10, 10, 40, 40)], [box(0, 0, 60, 60)])
    g = make_fusion(rule, **kw)  # type: ignore[arg-type]
    st_ = f.state()
    assert st_["rule"] == rule
    g.load(st_)
    assert _map(g).symmetric_difference(_map(f)).area == 0.0
    assert g.coverage.equals(f.coverage)
    # and goes on fusing the same way
    for h in (f, g):
        h.add([box(70, 70, 90, 90)], [VIEW])
    assert _map(g).symmetric_difference(_map(f)).area == 0.0


def test_the_evidence_state_is_its_log_odds_and_one_with_the_old_frame_counts_still_loads() -> None:
    # until 2026-12-24 the raster also counted the frames over each cell ("seen", uint32, as large
    # as the log-odds): nothing read it; a snapshot that holds it loads, and it is not read
    f = EvidenceFusion(cell_m=1.0)
    f.add([box(10, 10, 40, 40)], [VIEW])
    st_ = f.state()
    assert set(st_) == {"rule", "coverage", "x0", "y0", "cell", "logodds"}
    g = EvidenceFusion(cell_m=1.0)
    g.load({**st_, "seen": np.ones(f.logodds.shape, np.uint32)})
    assert _map(g).symmetric_difference(_map(f)).area == 0.0
    np.testing.assert_array_equal(g.logodds, f.logodds)


def test_an_evidence_state_of_another_cell_size_is_refused() -> None:
    f = EvidenceFusion(cell_m=1.0)
    f.add([box(10, 10, 40, 40)], [VIEW])
    g = EvidenceFusion(cell_m=2.0)
    with pytest.raises(ValueError, match=r"cell_m 1\.0.*cell_m 2\.0"):
        g.load(f.state())
    assert g.polygons() == []
