"""Key expressions: built in one place, parsed back, names checked."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.keys import KeyExprError, Keys, Stream, intersects

NAME = st.from_regex(r"[A-Za-z0-9_-]{1,12}", fullmatch=True).filter(lambda s: s != "map")


@given(drone=NAME, label=NAME, root=st.sampled_from(["semmap", "fleet/semmap", "a-b/c_d"]))
def test_every_key_parses_back_to_its_stream_and_names(drone: str, label: str, root: str) -> None:
    k = Keys(root)
    assert k.parse(k.frame(drone)).stream is Stream.FRAME
    assert k.parse(k.gps(drone)).drone == drone
    assert k.parse(k.gimbal(drone)).stream is Stream.GIMBAL
    assert k.parse(k.camera_info(drone)).stream is Stream.CAMERA
    hm = k.parse(k.heatmap(drone, label))
    assert (hm.stream, hm.drone, hm.label) == (Stream.HEATMAP, drone, label)
    rg = k.parse(k.regions(drone, label))
    assert (rg.stream, rg.drone, rg.label) == (Stream.REGIONS, drone, label)
    assert k.parse(k.map(label)).label == label
    al = k.parse(k.alive("analyzer", drone))
    assert (al.stream, al.service, al.instance) == (Stream.ALIVE, "analyzer", drone)
    pr = k.parse(k.progress(drone, "mapper"))
    assert (pr.stream, pr.drone, pr.stage) == (Stream.PROGRESS, drone, "mapper")
    sh = k.parse(k.share("projector", drone))
    assert (sh.stream, sh.service, sh.instance) == (Stream.SHARE, "projector", drone)
    assert intersects(k.shares_of("projector"), k.share("projector", drone))
    assert not intersects(k.all_frames, k.share("projector", drone))
    sy = k.parse(k.sync("5cd1236c67eb480242eb1591b93562a2"))
    assert (sy.stream, sy.instance) == (Stream.SYNC, "5cd1236c67eb480242eb1591b93562a2")
    assert intersects(k.all_sync, k.sync("5cd1236c67eb480242eb1591b93562a2"))
    assert not intersects(k.all_stats, k.all_sync) and not intersects(k.all_frames, k.all_sync)


def test_design_md_key_strings() -> None:
    k = Keys()
    assert k.frame("d1") == "semmap/d1/camera/frame"
    assert k.gps("d1") == "semmap/d1/telemetry/gps"
    assert k.gimbal("d1") == "semmap/d1/telemetry/gimbal"
    assert k.camera_info("d1") == "semmap/d1/telemetry/camera"
    assert k.heatmap("d1", "crowd") == "semmap/d1/semantic/crowd/heatmap"
    assert k.regions("d1", "crowd") == "semmap/d1/semantic/crowd/regions"
    assert k.map("crowd") == "semmap/map/crowd"
    assert k.alive("mapper", "m1") == "semmap/@alive/mapper/m1"
    assert k.all_frames == "semmap/*/camera/frame"


@pytest.mark.parametrize("bad", ["", "a/b", "a b", "dr*ne", "@x", "map", "ü"])
def test_bad_drone_names_are_refused_with_the_name(bad: str) -> None:
    with pytest.raises(KeyExprError, match="drone"):
        Keys().frame(bad)


def test_keys_outside_the_root_or_of_no_stream_are_refused() -> None:
    k = Keys("semmap")
    with pytest.raises(KeyExprError, match="not under the root"):
        k.parse("other/d1/camera/frame")
    with pytest.raises(KeyExprError, match="not a semmap key"):
        k.parse("semmap/d1/camera/thermal")
    with pytest.raises(KeyExprError, match="root"):
        Keys("semmap/")


def test_drone_of_names_the_drone_of_a_drones_key_and_nothing_for_the_others() -> None:
    k = Keys()
    assert k.drone_of(k.frame("d1")) == k.drone_of(k.heatmap("d1", "crowd")) == k.drone_of(k.gps("d1")) == "d1"
    assert k.drone_of(k.progress("d1", "mapper")) == "d1"
    assert k.drone_of(k.map("crowd")) == "" and k.drone_of("other/d1/camera/frame") == ""
