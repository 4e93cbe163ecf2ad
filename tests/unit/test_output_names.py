"""Output files are written only under the configured folder: every name that becomes part of a file
name (drone, label) comes from a message, and the decoder refuses one that could leave the folder;
the ground station refuses a label whose files would be its own (live.kml, live-maps.kml)."""

from __future__ import annotations

from pathlib import Path

import msgpack
import numpy as np
import pytest

from common.messages import GeoPolygon, MapState, MessageError, decode, encode
from services.groundstation.service import GroundStation
from services.groundstation.settings import GroundStationSettings

HOSTILE = ["../crowd", "a/b", "/etc/passwd", ".hidden", "crowd.kml", "..", "x" * 65, "", "nul\x00", "sp ace"]


def _state(label: str, version: int = 1) -> MapState:
    ring = np.array([[40.6, 22.9, 0.0], [40.6001, 22.9, 0.0], [40.6001, 22.9001, 0.0], [40.6, 22.9001, 0.0]])
    return MapState(label=label, version=version, stamp_ns=1_000 + version, polygons=(GeoPolygon(ring),),
                    area_m2=100.0, sources=())  # fmt: skip


def _with_label(label: str) -> bytes:
    fields = msgpack.unpackb(encode(_state("crowd")), raw=False)
    fields["label"] = label
    return msgpack.packb(fields, use_bin_type=True)


@pytest.mark.parametrize("label", HOSTILE)
def test_a_label_that_could_leave_the_output_folder_is_refused_by_the_decoder(label: str) -> None:
    with pytest.raises(MessageError, match="label"):
        decode(_with_label(label), MapState)


def test_the_ground_station_writes_only_under_its_folder_and_not_over_its_own_files(tmp_path: Path) -> None:
    out = tmp_path / "gs"
    gs = GroundStation(GroundStationSettings(out=str(out), preview=False))
    out.mkdir()
    for label in HOSTILE:
        gs._on_state(_with_label(label))
    gs._on_state(encode(_state("live")))
    gs._on_state(encode(_state("live-maps")))
    assert gs.counters.get("maps.dropped.reserved_label") == 2
    assert not list(out.iterdir()) and [p.name for p in tmp_path.iterdir()] == ["gs"]
    gs._on_state(encode(_state("crowd")))
    links = (out / "live-maps.kml").read_text()
    assert sorted(p.name for p in out.iterdir()) == ["crowd.geojson", "crowd.kml", "live-maps.kml"]
    assert "crowd.kml" in links


def test_live_kml_is_there_before_any_map_and_the_labels_asked_for_resolve(tmp_path: Path) -> None:
    """live.kml was written with the first MapState only: a user opening it before (the flight not yet
    up) found no file, and one opened before a label's first map never showed that label."""
    import asyncio
    import xml.etree.ElementTree as ET

    kml = "{http://www.opengis.net/kml/2.2}"
    out = tmp_path / "gs"
    gs = GroundStation(GroundStationSettings(out=str(out), labels=("crowd", "smoke"), preview=False, refresh_s=3.0))
    asyncio.run(gs.warm_up())
    assert sorted(p.name for p in out.iterdir()) == ["crowd.kml", "live-maps.kml", "live.kml", "smoke.kml"]
    hrefs = [el.text for el in ET.parse(out / "live.kml").iter(f"{kml}href")]
    assert hrefs == ["live-maps.kml"]
    hrefs = [el.text for el in ET.parse(out / "live-maps.kml").iter(f"{kml}href")]
    assert hrefs == ["crowd.kml", "smoke.kml"]
    assert not list(ET.parse(out / "crowd.kml").iter(f"{kml}Placemark"))  # an empty map until its first
    gs._on_state(encode(_state("crowd")))
    assert len(list(ET.parse(out / "crowd.kml").iter(f"{kml}Placemark"))) == 1
    # a restart keeps the last map shown, it does not empty it
    asyncio.run(GroundStation(GroundStationSettings(out=str(out), labels=("crowd",), preview=False)).warm_up())
    assert len(list(ET.parse(out / "crowd.kml").iter(f"{kml}Placemark"))) == 1


@pytest.mark.parametrize("label", HOSTILE)
def test_a_label_asked_for_that_no_map_can_have_is_refused_before_a_file_is_written(label: str, tmp_path: Path) -> None:
    """The labels asked for (``labels``) become file names at start (an empty ``<label>.kml`` and
    its link). One that no MapState can carry (the decoder refuses it) was written as given, under
    or outside the folder (``../crowd``), or failed as an OSError at warm-up; it is a settings
    error naming the field and the value now."""
    from common.config import ConfigError

    with pytest.raises(ConfigError, match=r"groundstation\.labels") as err:
        GroundStationSettings(out=str(tmp_path / "gs"), labels=("crowd", label), preview=False)
    assert repr(label[:20]).strip("'\"")[:10] in str(err.value)


@pytest.mark.parametrize("label", ["live", "live-maps"])
def test_a_label_asked_for_that_is_the_ground_station_s_own_file_is_refused(label: str, tmp_path: Path) -> None:
    """``labels = ["live"]`` was skipped without a word: the map asked for never showed."""
    from common.config import ConfigError

    with pytest.raises(ConfigError, match=rf"groundstation\.labels: '{label}' is the name of the ground station's own"):
        GroundStationSettings(out=str(tmp_path / "gs"), labels=("crowd", label), preview=False)


def test_the_ground_station_keeps_files_of_at_most_16_labels_and_counts_the_others(tmp_path: Path) -> None:
    """Labels come from the messages: each one got its state, two files and a layer of the preview,
    for good, however many a publisher invented. The first 16 are followed (and every one asked for)."""
    out = tmp_path / "gs"
    out.mkdir()
    gs = GroundStation(GroundStationSettings(out=str(out), preview=False))
    for k in range(100):
        gs._on_state(encode(_state(f"l{k}")))
    assert len(gs.states) == 16 and len(gs._links) == 16
    assert len(list(out.glob("*.kml"))) == 16 + 1  # and live-maps.kml
    assert gs.counters.get("maps.dropped.too_many_labels") == 100 - 16
    gs._on_state(encode(_state("l3", version=2)))  # the labels it follows go on
    assert gs.states["l3"].version == 2
    asked = GroundStation(GroundStationSettings(out=str(out), labels=tuple(f"a{k}" for k in range(20)), preview=False))
    for k in range(20):
        asked._on_state(encode(_state(f"a{k}")))
    assert len(asked.states) == 20 and asked.counters.get("maps.dropped.too_many_labels") == 0
