"""Messages: msgpack round trips, and every kind of bad input refused with the field named."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.keys import Stream
from common.messages import (
    HEADER_BYTES,
    REFUSED,
    SCHEMA_VERSION,
    CameraInfo,
    Frame,
    GeoPolygon,
    Gimbal,
    Gps,
    Heatmap,
    MapState,
    MessageError,
    Progress,
    Regions,
    Source,
    decode,
    decode_telemetry,
    encode,
    peek_seq,
)

FINITE = st.floats(allow_nan=False, allow_infinity=False, width=64)


@given(lat=st.floats(-90, 90), lon=st.floats(-180, 180), alt=st.floats(-100, 9000), stamp=st.integers(0, 2**62),
       rel=st.none() | st.floats(-100, 1000))  # fmt: skip
def test_gps_round_trip(lat: float, lon: float, alt: float, stamp: int, rel: float | None) -> None:
    g = Gps(drone="d-1", stamp_ns=stamp, lat=lat, lon=lon, alt=alt, alt_ref="amsl", rel_alt=rel)
    assert decode(encode(g), Gps) == g


@given(data=st.binary(max_size=64), w=st.integers(1, 8), h=st.integers(1, 8), seq=st.integers(0, 2**40))
def test_heatmap_round_trip_and_size_check(data: bytes, w: int, h: int, seq: int) -> None:
    kw = dict(drone="d", seq=seq, stamp_ns=1, label="crowd", frame_w=640, frame_h=360, map_w=w, map_h=h,
              stride_x=8.0, stride_y=8.0, offset_x=63.5, offset_y=63.5)  # fmt: skip
    if len(data) == w * h:
        hm = Heatmap(data=data, **kw)  # type: ignore[arg-type]
        back = decode(encode(hm), Heatmap)
        assert back == hm and back.prob.shape == (h, w)
    else:
        with pytest.raises(MessageError, match="'data'") as err:
            encode(Heatmap(data=data, **kw))  # type: ignore[arg-type]
        assert err.value.reason == "size"


def _regions(lat: float = 40.0) -> Regions:
    ring = np.array([[lat, 22.0, 30.0], [lat + 1e-4, 22.0, 30.0], [lat, 22.0001, 30.0]])
    hole = np.array([[lat + 1e-5, 22.00001, 30.0], [lat + 2e-5, 22.00001, 30.0], [lat + 1e-5, 22.00002, 30.0]])
    return Regions(drone="d1", seq=3, stamp_ns=5, label="crowd", polygons=(GeoPolygon(ring, (hole,)),),
                   footprint=(GeoPolygon(ring),), confidence=0.8)  # fmt: skip


def test_regions_and_map_state_round_trip_with_holes() -> None:
    r = _regions()
    back = decode(encode(r), Regions)
    np.testing.assert_array_equal(back.polygons[0].holes[0], r.polygons[0].holes[0])
    m = MapState(label="crowd", version=2, stamp_ns=9, polygons=r.polygons, area_m2=12.5,
                 sources=(Source(drone="d1", frames=4, last_stamp_ns=8),), fusion="evidence")  # fmt: skip
    mb = decode(encode(m), MapState)
    assert mb.sources == m.sources and mb.area_m2 == 12.5 and mb.fusion == "evidence"


def _wire(**over: object) -> bytes:
    base: dict[str, object] = {"v": SCHEMA_VERSION, "kind": "gps", "drone": "d1", "stamp_ns": 1, "lat": 40.0,
                               "lon": 22.0, "alt": 10.0, "alt_ref": "ellipsoid"}  # fmt: skip
    base.update(over)
    return bytes(msgpack.packb({k: v for k, v in base.items() if v is not ...}))


@pytest.mark.parametrize(
    ("over", "field", "reason"),
    [
        ({"lat": 91.0}, "lat", "range"),
        ({"lat": math.nan}, "lat", "range"),
        ({"lon": math.inf}, "lon", "range"),
        ({"lat": "40"}, "lat", "type"),
        ({"alt": True}, "alt", "type"),
        ({"alt_ref": "sea"}, "alt_ref", "range"),
        ({"drone": "a/b"}, "drone", "range"),
        ({"stamp_ns": -5}, "stamp_ns", "range"),
        ({"lat": ...}, "lat", "missing"),
        ({"v": 99}, "v", "version"),
        ({"kind": "frame"}, "kind", "kind"),
    ],
)
def test_bad_fields_are_refused_naming_the_field(over: dict[str, object], field: str, reason: str) -> None:
    with pytest.raises(MessageError) as err:
        decode(_wire(**over), Gps)
    assert err.value.field == field and err.value.reason == reason
    assert field in str(err.value)


def test_garbage_truncation_and_huge_declared_sizes_are_refused_before_allocating() -> None:
    for junk in (b"", b"\xc1", b"\x92\x01", _wire()[:-4], b"not msgpack at all"):
        with pytest.raises(MessageError):
            decode(junk, Gps)
    # a bin32 header declaring 4 GiB with 3 bytes behind it: refused by the reader's limits
    huge = b"\x81\xa4data\xc6\xff\xff\xff\xff" + b"abc"
    with pytest.raises(MessageError) as err:
        decode(huge, Frame)
    assert err.value.reason == "not_msgpack"


def test_frame_bgr8_size_and_polygon_ranges_are_checked() -> None:
    with pytest.raises(MessageError, match="bgr8"):
        encode(Frame(drone="d", seq=0, stamp_ns=0, width=4, height=2, encoding="bgr8", data=b"\x00" * 5))
    bad = encode(_regions()).replace(b"\xcb" + np.float64(40.0).byteswap().tobytes(),
                                     b"\xcb" + np.float64(95.0).byteswap().tobytes())  # fmt: skip
    with pytest.raises(MessageError, match="lat must be within") as err:
        decode(bad, Regions)
    assert err.value.field.startswith("polygons[0].exterior") or err.value.field.startswith("footprint")


@pytest.mark.parametrize(
    ("ring", "what"),
    [
        ([[40.0, 22.0], [40.0, 22.1], [40.1, 22.0]], "every vertex must be"),  # two numbers
        ([[40.0, 22.0, 1.0], [40.0, 22.1], [40.1, 22.0, 1.0]], "every vertex must be"),  # ragged
        ([40.0, 22.0, 1.0], "every vertex must be"),  # flat numbers
        ([[40.0, 22.0, 1.0], [40.0, "x", 1.0], [40.1, 22.0, 1.0]], "vertices must be numbers"),
        ([[40.0, 22.0, 1.0], [40.0, {}, 1.0], [40.1, 22.0, 1.0]], "vertices must be numbers"),
        ([[40.0, 22.0, 1.0], [40.0, 22.1, 1.0]], "at least 3"),
    ],
)
def test_a_bad_ring_on_the_wire_is_refused_naming_the_ring(ring: list[object], what: str) -> None:
    wire = msgpack.unpackb(encode(_regions()))
    wire["footprint"][0]["exterior"] = ring
    with pytest.raises(MessageError, match=what) as err:
        decode(msgpack.packb(wire), Regions)
    assert err.value.field == "footprint[0].exterior" and err.value.reason == "type"


def test_a_sender_cannot_encode_a_polygon_the_receiver_would_refuse() -> None:
    r = _regions()
    for bad, what in ((np.array([[40.0, 22.0, np.nan]] * 3), "finite"), (np.array([[40.0, 181.0, 0.0]] * 3), "lon"),
                      (np.zeros((3, 2)), "every vertex"), (np.zeros((2, 3)), "at least 3")):  # fmt: skip
        with pytest.raises(MessageError, match=what) as err:
            encode(Regions(**{**r.__dict__, "polygons": (GeoPolygon(r.polygons[0].exterior, (bad,)),)}))
        assert err.value.field == "polygons[0].holes[0]"


def test_a_frame_of_a_memoryview_packs_the_pixels_without_a_copy_and_arrives_as_bytes() -> None:
    img = np.random.default_rng(4).integers(0, 255, (6, 8, 3), dtype=np.uint8)
    view = img.reshape(-1).data

    def frame(data: object) -> Frame:
        return Frame(drone="d", seq=1, stamp_ns=5, width=8, height=6, encoding="bgr8", data=data)  # type: ignore[arg-type]

    wire = encode(frame(view))
    assert wire == encode(frame(img.tobytes()))
    got = decode(wire, Frame)
    assert isinstance(got.data, bytes) and got.data == img.tobytes()
    # the checked value is a view of the sender's buffer, not a copy of it
    built = decode.__globals__["_build"](Frame, msgpack.unpackb(wire) | {"data": view})
    assert isinstance(built.data, memoryview) and built.data.obj is view.obj
    # a 3-D view is flattened byte-wise, a strided one copied: both give the same bytes
    assert encode(frame(memoryview(img))) == wire
    assert decode(encode(frame(memoryview(np.asfortranarray(img)))), Frame).data == np.asfortranarray(img).tobytes()
    with pytest.raises(MessageError, match="field 'data'") as err:
        encode(frame(img[:5].reshape(-1).data))  # one row short
    assert err.value.field == "data"


@pytest.mark.parametrize(("width", "height"), [(1280, 720), (148, 148), (147, 148), (16, 9)])
def test_a_large_frame_is_packed_as_msgpack_packs_it(width: int, height: int) -> None:
    """Sizes around the 64 KiB bin 16 / bin 32 boundary (148 x 148 x 3 = 65,712 bytes, 147 x 148 x 3
    = 65,268), a full raw frame and a small one: byte for byte what msgpack writes, views or bytes."""
    img = np.random.default_rng(width).integers(0, 255, (height, width, 3), dtype=np.uint8)
    meta = {"drone": "d7", "seq": 3, "stamp_ns": 11, "width": width, "height": height, "encoding": "bgr8"}
    for data in (img.reshape(-1).data, img.tobytes()):
        wire = encode(Frame(data=data, **meta))  # type: ignore[arg-type]
        expected = {"v": SCHEMA_VERSION, "kind": "frame", **meta, "data": img.tobytes()}
        assert msgpack.unpackb(wire) == expected
        assert wire == msgpack.packb(msgpack.unpackb(wire), use_bin_type=True)  # its own order
        assert decode(wire, Frame) == Frame(data=img.tobytes(), **meta)  # type: ignore[arg-type]


def test_camera_info_needs_the_pinhole_together_and_a_valid_distortion() -> None:
    kw = dict(drone="d", stamp_ns=0, width=1280, height=720, focal_mm=6.7, sensor_w_mm=9.6, sensor_h_mm=5.4)
    assert decode(encode(CameraInfo(**kw)), CameraInfo).fx is None  # type: ignore[arg-type]
    with pytest.raises(MessageError, match="together"):
        encode(CameraInfo(fx=900.0, **kw))  # type: ignore[arg-type]
    with pytest.raises(MessageError, match="dist"):
        encode(CameraInfo(dist=(0.1, 0.2), **kw))  # type: ignore[arg-type]


def test_progress_and_gimbal_round_trip() -> None:
    p = Progress(drone="d", seq=1, stamp_ns=2, stage="analyzer", label="", labels=("crowd",), status="ok",
                 arrive_ns=3, done_ns=4, work_ms=1.5)  # fmt: skip
    assert decode(encode(p), Progress) == p and p.ok
    g = Gimbal(drone="d", stamp_ns=2, yaw=-179.5, pitch=-90.0, roll=0.3)
    assert decode(encode(g), Gimbal) == g


def test_decode_telemetry_takes_the_message_its_key_stream_carries_and_no_other() -> None:
    gps = Gps(drone="d", stamp_ns=1, lat=45.0, lon=7.0, alt=300.0, alt_ref="amsl", rel_alt=80.0)
    gimbal = Gimbal(drone="d", stamp_ns=2, yaw=10.0, pitch=-90.0, roll=0.0)
    camera = CameraInfo(drone="d", stamp_ns=0, width=1280, height=720, focal_mm=6.7, sensor_w_mm=9.6, sensor_h_mm=5.4)
    assert decode_telemetry(Stream.GPS, encode(gps)) == gps
    assert decode_telemetry(Stream.GIMBAL, encode(gimbal)) == gimbal
    assert decode_telemetry(Stream.CAMERA, encode(camera)) == camera
    with pytest.raises(MessageError) as err:
        decode_telemetry(Stream.GIMBAL, encode(gps))  # a gps message on the gimbal key
    assert err.value.reason == "kind"
    with pytest.raises(MessageError, match="carries no telemetry") as err:
        decode_telemetry(Stream.FRAME, encode(gps))
    assert err.value.reason == "key"


@given(seq=st.integers(0, 2**63 - 1), stamp=st.integers(0, 2**63 - 1),
       drone=st.text("abc_-9", min_size=1, max_size=64))  # fmt: skip
def test_the_seq_and_stamp_of_a_frame_or_heatmap_are_read_from_its_first_bytes(seq: int, stamp: int,
                                                                              drone: str) -> None:  # fmt: skip
    """A refusal notice of a lossless stage carries the seq and stamp of what it refused, read from the
    first HEADER_BYTES of the payload (a frame's pixels are neither decoded nor handed over), the
    longest drone name and the largest numbers included."""
    frame = Frame(drone=drone, seq=seq, stamp_ns=stamp, width=64, height=48, encoding="bgr8",
                  data=bytes(64 * 48 * 3))  # fmt: skip
    heat = Heatmap(drone=drone, seq=seq, stamp_ns=stamp, label="l" * 64, frame_w=8, frame_h=8, map_w=2, map_h=2,
                   data=bytes(4), stride_x=4.0, stride_y=4.0, offset_x=1.5, offset_y=1.5)  # fmt: skip
    for msg in (frame, heat):
        payload = encode(msg)
        assert peek_seq(payload[:HEADER_BYTES]) == (seq, stamp) == peek_seq(payload)


def test_peeking_says_none_where_the_seq_and_stamp_are_not_in_the_first_bytes_or_not_valid() -> None:
    first = {"v": 1, "kind": "frame", "seq": 3, "stamp_ns": 5}
    assert peek_seq(msgpack.packb(first)) == (3, 5)
    assert peek_seq(msgpack.packb({"data": bytes(HEADER_BYTES), **first})) is None  # the pixels in the way
    assert peek_seq(msgpack.packb({"seq": 3})) is None
    for bad in (True, -1, 2**63, 1.0, "3"):
        assert peek_seq(msgpack.packb({"seq": bad, "stamp_ns": 5})) is None, bad
    for junk in (b"", b"\xc1", b"\x93\x01\x02\x03", b"garbage", msgpack.packb([1, 2])):
        assert peek_seq(junk) is None


def test_a_refusal_notice_is_a_progress_record_that_finishes_nothing() -> None:
    p = Progress(drone="d1", seq=1, stamp_ns=2, stage="analyzer", label="", status=REFUSED, arrive_ns=3, done_ns=4)
    back = decode(encode(p), Progress)
    assert back == p and not back.ok and not back.final
    assert decode(encode(Progress(drone="d1", seq=1, stamp_ns=2, stage="projector", label="crowd",
                                  status="telemetry_gap", arrive_ns=3, done_ns=4)), Progress).final  # fmt: skip
