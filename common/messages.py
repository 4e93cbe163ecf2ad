"""Messages between the services: frozen dataclasses, msgpack on the wire, validated on the way in.

Every message is a msgpack map with ``v`` (the schema version, :data:`SCHEMA_VERSION`), ``kind``
(which message) and ``stamp_ns`` (int nanoseconds since the Unix epoch, set where the data was
captured). :func:`encode` writes one; :func:`decode` reads one and checks, before building the
dataclass, every field's type, range and consistency (``|lat| <= 90``, finite numbers, sizes that
match the data), refusing unknown versions; declared sizes beyond the limits are refused by the
msgpack reader before anything is allocated. Errors are :class:`MessageError` (a ``ValueError``)
naming the field and the value, with a short ``reason`` a service counts its drops by.

Geographic polygons (:class:`GeoPolygon`) travel as ``{"exterior": [[lat, lon, h], ...], "holes":
[[[lat, lon, h], ...], ...]}`` (degrees, metres above the WGS84 ellipsoid); arrays of numbers as
``bytes`` with their shape in sibling fields (a heatmap is ``map_h x map_w`` uint8, ``p * 255``).
Fields not listed for a kind are ignored, so a newer sender can add optional fields within a version.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np
from numpy.typing import NDArray

from .keys import Stream, check_name

__all__ = [
    "ALT_RANGE_M",
    "ENCODINGS",
    "HEADER_BYTES",
    "KINDS",
    "REFUSED",
    "REL_ALT_RANGE_M",
    "ROOM",
    "SCHEMA_VERSION",
    "STAGES",
    "TILT_RANGE_DEG",
    "YAW_RANGE_DEG",
    "CameraInfo",
    "Frame",
    "GeoPolygon",
    "Gimbal",
    "Gps",
    "Heatmap",
    "MapState",
    "Message",
    "MessageError",
    "Progress",
    "Regions",
    "ShareView",
    "Source",
    "decode",
    "decode_telemetry",
    "encode",
    "peek_seq",
]

SCHEMA_VERSION = 1
ENCODINGS = ("jpeg", "png", "bgr8")
ALT_REFS = ("ellipsoid", "amsl", "takeoff")
MAX_IMAGE_SIDE = 16384
MAX_BYTES = 64 * 1024 * 1024  # one message's binary field (a 4K bgr8 frame is 25 MB)
MAX_VERTICES = 200_000  # over all rings of one message
MAX_STREAMS = 4096  # streams (drone, or drone/label) one ShareView lists
# the values a Gps or Gimbal may carry (closed ranges); the telemetry readers refuse a sample outside
# them, naming its line (common.telemetry._values.check_range), so what they read can be sent
ALT_RANGE_M = (-1000.0, 100_000.0)  # alt, above its alt_ref
REL_ALT_RANGE_M = (-10_000.0, 100_000.0)  # rel_alt, above the take-off point
YAW_RANGE_DEG = (-360.0, 360.0)
TILT_RANGE_DEG = (-180.0, 180.0)  # pitch and roll
F64 = NDArray[np.float64]

# msgpack refuses larger declared sizes before allocating anything
_UNPACK_LIMITS = {
    "max_bin_len": MAX_BYTES,
    "max_str_len": 1 << 20,
    "max_array_len": MAX_VERTICES,
    "max_map_len": 4096,
    "max_ext_len": 0,
}


class MessageError(ValueError):
    """A message that cannot be decoded or is not valid. ``reason`` is a short code to count by
    (``not_msgpack``, ``missing``, ``type``, ``range``, ``size``, ``version``, ``kind``), ``field``
    the field it concerns (empty for the whole message)."""

    def __init__(self, msg: str, *, reason: str, field: str = "") -> None:
        super().__init__(msg)
        self.reason = reason
        self.field = field


def _fail(fname: str, value: Any, what: str, reason: str) -> MessageError:
    shown = repr(value)
    if len(shown) > 80:
        shown = shown[:77] + "..."
    return MessageError(f"field {fname!r}: {what}, got {shown}", reason=reason, field=fname)


# -- field checkers: (field name, wire value) -> Python value, or MessageError --------------------
Checker = Callable[[str, Any], Any]


def _int(lo: int, hi: int = 2**63 - 1) -> Checker:
    def check(fname: str, v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise _fail(fname, v, "must be an integer", "type")
        if not lo <= v <= hi:
            raise _fail(fname, v, f"must be within [{lo}, {hi}]", "range")
        return v

    return check


def _float(lo: float = -math.inf, hi: float = math.inf, *, positive: bool = False) -> Checker:
    def check(fname: str, v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise _fail(fname, v, "must be a number", "type")
        f = float(v)
        if not math.isfinite(f):
            raise _fail(fname, v, "must be finite", "range")
        if not lo <= f <= hi or (positive and f <= 0):
            bound = "> 0" if positive else f"within [{lo}, {hi}]"
            raise _fail(fname, v, f"must be {bound}", "range")
        return f

    return check


def _opt(inner: Checker) -> Checker:
    def check(fname: str, v: Any) -> Any:
        return None if v is None else inner(fname, v)

    return check


def _name(kind: str) -> Checker:
    def check(fname: str, v: Any) -> str:
        if not isinstance(v, str):
            raise _fail(fname, v, "must be a string", "type")
        try:
            return check_name(kind, v)
        except ValueError as err:
            raise _fail(fname, v, str(err), "range") from None

    return check


def _text(max_len: int = 200) -> Checker:
    def check(fname: str, v: Any) -> str:
        if not isinstance(v, str):
            raise _fail(fname, v, "must be a string", "type")
        if len(v) > max_len:
            raise _fail(fname, v, f"must be at most {max_len} characters", "range")
        return v

    return check


def _choice(values: Sequence[str]) -> Checker:
    def check(fname: str, v: Any) -> str:
        if v not in values:
            raise _fail(fname, v, f"must be one of {', '.join(values)}", "range")
        return str(v)

    return check


def _bytes(fname: str, v: Any) -> bytes | memoryview:
    """``v`` as bytes; a memoryview (a sender's, made flat by :func:`_wire`) stays a view of its
    buffer: a raw 1280x720 frame is 2.7 MB, and each copy of it cost 0.5-2 ms beside the detector."""
    if isinstance(v, bytes | memoryview):
        return v
    if isinstance(v, bytearray):
        return bytes(v)
    raise _fail(fname, v, "must be bytes", "type")


def _floats(max_n: int) -> Checker:
    def check(fname: str, v: Any) -> tuple[float, ...]:
        if not isinstance(v, list | tuple) or len(v) > max_n:
            raise _fail(fname, v, f"must be a list of at most {max_n} numbers", "type")
        num = _float()
        return tuple(num(fname, x) for x in v)

    return check


def _names(kind: str) -> Checker:
    def check(fname: str, v: Any) -> tuple[str, ...]:
        if not isinstance(v, list | tuple):
            raise _fail(fname, v, f"must be a list of {kind} names", "type")
        n = _name(kind)
        return tuple(n(fname, x) for x in v)

    return check


def _list_of(inner: Checker, what: str, max_n: int) -> Checker:
    def check(fname: str, v: Any) -> tuple[Any, ...]:
        if not isinstance(v, list | tuple) or len(v) > max_n:
            raise _fail(fname, v, f"must be a list of at most {max_n} {what}", "type")
        return tuple(inner(f"{fname}[{i}]", x) for i, x in enumerate(v))

    return check


@dataclass(frozen=True)
class GeoPolygon:
    """A polygon in WGS84: ``exterior`` (N, 3) and each of ``holes`` (M, 3) as rows of
    (lat, lon, h) in degrees and metres above the ellipsoid. Rings are not repeated-closed."""

    exterior: F64
    holes: tuple[F64, ...] = ()

    def to_wire(self) -> dict[str, Any]:
        return {"exterior": self.exterior.tolist(), "holes": [h.tolist() for h in self.holes]}

    @property
    def n_vertices(self) -> int:
        return len(self.exterior) + sum(len(h) for h in self.holes)


def _ring(fname: str, v: Any) -> F64:
    if not isinstance(v, list | tuple | np.ndarray) or len(v) < 3:  # an array: a sender's own polygon
        raise _fail(fname, v, "a ring must be a list of at least 3 [lat, lon, h] vertices", "type")
    # numpy checks the shape in C (a Python test per vertex was half the time of a Regions message)
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.ndim != 2 or arr.shape[1] != 3:
        if not all(isinstance(p, list | tuple) and len(p) == 3 for p in v):
            raise _fail(fname, v, "every vertex must be [lat, lon, h]", "type")
        raise _fail(fname, v, "vertices must be numbers", "type")
    if not np.all(np.isfinite(arr)):
        raise _fail(fname, v, "vertices must be finite", "range")
    if np.any(np.abs(arr[:, 0]) > 90.0):
        raise _fail(fname, float(arr[np.abs(arr[:, 0]) > 90.0][0, 0]), "lat must be within [-90, 90]", "range")
    if np.any(np.abs(arr[:, 1]) > 180.0):
        raise _fail(fname, float(arr[np.abs(arr[:, 1]) > 180.0][0, 1]), "lon must be within [-180, 180]", "range")
    return arr


def _polygons(fname: str, v: Any) -> tuple[GeoPolygon, ...]:
    if not isinstance(v, list | tuple):
        raise _fail(fname, v, "must be a list of polygons", "type")
    out = []
    total = 0
    for i, p in enumerate(v):
        where = f"{fname}[{i}]"
        if not isinstance(p, dict) or "exterior" not in p:
            raise _fail(where, p, "a polygon must be a map with 'exterior' (and 'holes')", "type")
        holes = p.get("holes", [])
        if not isinstance(holes, list | tuple):
            raise _fail(f"{where}.holes", holes, "must be a list of rings", "type")
        poly = GeoPolygon(_ring(f"{where}.exterior", p["exterior"]),
                          tuple(_ring(f"{where}.holes[{k}]", h) for k, h in enumerate(holes)))  # fmt: skip
        total += poly.n_vertices
        if total > MAX_VERTICES:
            raise _fail(fname, total, f"at most {MAX_VERTICES} vertices in all", "size")
        out.append(poly)
    return tuple(out)


@dataclass(frozen=True, kw_only=True)
class Source:
    """Who contributed to a map: a drone, how many of its frames, and the newest frame's time."""

    drone: str
    frames: int
    last_stamp_ns: int


def _sources(fname: str, v: Any) -> tuple[Source, ...]:
    if not isinstance(v, list | tuple):
        raise _fail(fname, v, "must be a list of {drone, frames, last_stamp_ns}", "type")
    out = []
    for i, s in enumerate(v):
        where = f"{fname}[{i}]"
        if not isinstance(s, dict):
            raise _fail(where, s, "must be a map {drone, frames, last_stamp_ns}", "type")
        out.append(
            Source(
                drone=_name("drone")(f"{where}.drone", s.get("drone")),
                frames=_int(0)(f"{where}.frames", s.get("frames")),
                last_stamp_ns=_int(-1)(f"{where}.last_stamp_ns", s.get("last_stamp_ns")),
            )
        )
    return tuple(out)


# -- the messages --------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class Message:
    """Base of every message: ``stamp_ns`` (capture time, ns since the Unix epoch) and ``v``."""

    KIND: ClassVar[str] = ""
    SPEC: ClassVar[dict[str, Checker]] = {}
    OPTIONAL: ClassVar[frozenset[str]] = frozenset()

    stamp_ns: int
    v: int = SCHEMA_VERSION

    def validate(self) -> None:
        """Extra consistency checks across fields (sizes against data)."""


_STAMP = _int(0)
_SEQ = _int(0)
_SIDE = _int(1, MAX_IMAGE_SIDE)


@dataclass(frozen=True, kw_only=True)
class Frame(Message):
    """A video frame: ``data`` is a JPEG or PNG file's bytes, or raw ``bgr8`` (height, width, 3);
    a sender may pass a memoryview of its pixels (packed without a copy); a receiver gets bytes."""

    KIND: ClassVar[str] = "frame"
    SPEC: ClassVar[dict[str, Checker]] = {
        "drone": _name("drone"), "seq": _SEQ, "stamp_ns": _STAMP, "width": _SIDE, "height": _SIDE,
        "encoding": _choice(ENCODINGS), "data": _bytes,
    }  # fmt: skip
    drone: str
    seq: int
    width: int
    height: int
    encoding: str
    data: bytes | memoryview

    def validate(self) -> None:
        if self.encoding == "bgr8" and len(self.data) != self.width * self.height * 3:
            msg = f"field 'data': bgr8 {self.width}x{self.height} needs {self.width * self.height * 3} bytes"
            raise MessageError(f"{msg}, got {len(self.data)}", reason="size", field="data")
        if self.encoding != "bgr8" and not self.data:
            raise MessageError(f"field 'data': empty {self.encoding} image", reason="size", field="data")


@dataclass(frozen=True, kw_only=True)
class Gps(Message):
    """A position fix: WGS84 degrees, ``alt`` metres above ``alt_ref``; ``rel_alt`` (optional)
    metres above the take-off point, as DJI drones report it."""

    KIND: ClassVar[str] = "gps"
    SPEC: ClassVar[dict[str, Checker]] = {
        "drone": _name("drone"), "stamp_ns": _STAMP, "lat": _float(-90.0, 90.0), "lon": _float(-180.0, 180.0),
        "alt": _float(*ALT_RANGE_M), "alt_ref": _choice(ALT_REFS), "rel_alt": _opt(_float(*REL_ALT_RANGE_M)),
    }  # fmt: skip
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"rel_alt"})
    drone: str
    lat: float
    lon: float
    alt: float
    alt_ref: str = "ellipsoid"
    rel_alt: float | None = None


@dataclass(frozen=True, kw_only=True)
class Gimbal(Message):
    """Gimbal attitude in degrees, drone convention (yaw clockwise from north, pitch -90 = nadir,
    roll positive = right side down)."""

    KIND: ClassVar[str] = "gimbal"
    SPEC: ClassVar[dict[str, Checker]] = {
        "drone": _name("drone"), "stamp_ns": _STAMP, "yaw": _float(*YAW_RANGE_DEG),
        "pitch": _float(*TILT_RANGE_DEG), "roll": _float(*TILT_RANGE_DEG),
    }  # fmt: skip
    drone: str
    yaw: float
    pitch: float
    roll: float


@dataclass(frozen=True, kw_only=True)
class CameraInfo(Message):
    """The camera: true focal length and sensor size (mm) for ``width`` x ``height`` frames;
    optional pinhole ``fx, fy, cx, cy`` (pixels, override the sensor model) and OpenCV ``dist``."""

    KIND: ClassVar[str] = "camera"
    SPEC: ClassVar[dict[str, Checker]] = {
        "drone": _name("drone"), "stamp_ns": _STAMP, "width": _SIDE, "height": _SIDE,
        "focal_mm": _float(positive=True), "sensor_w_mm": _float(positive=True), "sensor_h_mm": _float(positive=True),
        "fx": _opt(_float(positive=True)), "fy": _opt(_float(positive=True)), "cx": _opt(_float()),
        "cy": _opt(_float()), "dist": _floats(8),
    }  # fmt: skip
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"fx", "fy", "cx", "cy", "dist"})
    drone: str
    width: int
    height: int
    focal_mm: float
    sensor_w_mm: float
    sensor_h_mm: float
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    dist: tuple[float, ...] = ()

    def validate(self) -> None:
        pin = [self.fx, self.fy, self.cx, self.cy]
        if any(p is not None for p in pin) and any(p is None for p in pin):
            raise MessageError("fields 'fx, fy, cx, cy' must be given together", reason="missing", field="fx")
        if len(self.dist) not in (0, 4, 5, 8):
            raise MessageError(f"field 'dist': 0, 4, 5 or 8 coefficients, got {len(self.dist)}", reason="size",
                               field="dist")  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class Heatmap(Message):
    """A ``map_h`` x ``map_w`` probability map (uint8, ``p * 255``, row-major) of ``label`` for frame
    ``seq``; cell (i, j) is centred on frame pixel ``(offset_x + stride_x * j, offset_y + stride_y * i)``
    and judges a ``stride_x`` x ``stride_y`` pixel cell about it."""

    KIND: ClassVar[str] = "heatmap"
    SPEC: ClassVar[dict[str, Checker]] = {
        "drone": _name("drone"), "seq": _SEQ, "stamp_ns": _STAMP, "label": _name("label"),
        "frame_w": _SIDE, "frame_h": _SIDE, "map_w": _SIDE, "map_h": _SIDE, "data": _bytes,
        "stride_x": _float(positive=True), "stride_y": _float(positive=True),
        "offset_x": _float(-MAX_IMAGE_SIDE, MAX_IMAGE_SIDE), "offset_y": _float(-MAX_IMAGE_SIDE, MAX_IMAGE_SIDE),
    }  # fmt: skip
    drone: str
    seq: int
    label: str
    frame_w: int
    frame_h: int
    map_w: int
    map_h: int
    data: bytes
    stride_x: float
    stride_y: float
    offset_x: float
    offset_y: float

    def validate(self) -> None:
        if len(self.data) != self.map_w * self.map_h:
            msg = f"field 'data': a {self.map_w}x{self.map_h} map needs {self.map_w * self.map_h} bytes"
            raise MessageError(f"{msg}, got {len(self.data)}", reason="size", field="data")

    @property
    def prob(self) -> NDArray[np.float32]:
        """Probabilities (map_h, map_w) float32 in [0, 1]."""
        u8 = np.frombuffer(self.data, dtype=np.uint8).reshape(self.map_h, self.map_w)
        return np.asarray(u8, dtype=np.float32) / np.float32(255.0)


@dataclass(frozen=True, kw_only=True)
class Regions(Message):
    """Where ``label`` is, as seen in frame ``seq``: ``polygons``, and ``footprint``: the ground the
    frame truly judged (its valid heatmap cells), so that the rest of the footprint counts as seen
    empty. ``confidence``: the mean probability inside the polygons (0 if none)."""

    KIND: ClassVar[str] = "regions"
    SPEC: ClassVar[dict[str, Checker]] = {
        "drone": _name("drone"), "seq": _SEQ, "stamp_ns": _STAMP, "label": _name("label"),
        "polygons": _polygons, "footprint": _polygons, "confidence": _float(0.0, 1.0),
    }  # fmt: skip
    drone: str
    seq: int
    label: str
    polygons: tuple[GeoPolygon, ...]
    footprint: tuple[GeoPolygon, ...]
    confidence: float


@dataclass(frozen=True, kw_only=True)
class MapState(Message):
    """The fused map of ``label`` (``version`` counts its changes): polygons, their area in square
    metres, the fusion rule, and the drones and frames that contributed."""

    KIND: ClassVar[str] = "map"
    SPEC: ClassVar[dict[str, Checker]] = {
        "label": _name("label"), "version": _int(0), "stamp_ns": _STAMP, "polygons": _polygons,
        "area_m2": _float(0.0), "sources": _sources, "fusion": _text(32),
    }  # fmt: skip
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"fusion"})
    label: str
    version: int
    polygons: tuple[GeoPolygon, ...]
    area_m2: float
    sources: tuple[Source, ...]
    fusion: str = ""


STAGES = ("analyzer", "projector", "mapper")
# the status of a stage's notice that its full intake refused an input (lossless): not finished, to
# be sent again (the lossless replay resends the frame once the stage reports another input finished)
REFUSED = "refused"
# the status of a lossless stage's notice that it has room again for a drone whose input it refused
# while it held none of it (so no record of that drone's own was to come): not final either; the
# lossless replay sends what that instance refused of the drone again
ROOM = "room"


@dataclass(frozen=True, kw_only=True)
class Progress(Message):
    """A stage has finished with one input of frame ``seq`` (for ``label``; empty at the analyzer,
    which lists the labels it published in ``labels``): ``status`` is ``ok`` or why it was dropped.
    Or, with status :data:`REFUSED` (``refused``), a lossless stage's full intake refused the input
    (its ``queue`` or its bytes bound): nothing was done with it, it is not finished (:attr:`final`
    is False) and its sender is to send it again; ``done_ns`` is then the refusal's time and the
    stage's own times are 0. Or, with status :data:`ROOM` (``room``), the stage that refused that
    input while it held nothing of its drone has room again (one input taken since): it is not
    finished either (:attr:`final` is False), and its sender sends again what that instance refused
    of the drone; ``done_ns`` is then the notice's time. Wall-clock times (ns) of the input's arrival and the output's
    publication, and the time spent decoding, working and encoding (ms), for flow control,
    completion and latency figures."""

    KIND: ClassVar[str] = "progress"
    SPEC: ClassVar[dict[str, Checker]] = {
        "drone": _name("drone"), "seq": _SEQ, "stamp_ns": _STAMP, "stage": _choice(STAGES),
        "label": _text(64), "labels": _names("label"), "status": _text(64), "instance": _text(64),
        "arrive_ns": _int(0), "done_ns": _int(0), "decode_ms": _float(0.0), "work_ms": _float(0.0),
        "encode_ms": _float(0.0),
    }  # fmt: skip
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"labels", "instance", "decode_ms", "work_ms", "encode_ms"})
    drone: str
    seq: int
    stage: str
    label: str
    status: str
    arrive_ns: int
    done_ns: int
    labels: tuple[str, ...] = ()
    instance: str = ""
    decode_ms: float = 0.0
    work_ms: float = 0.0
    encode_ms: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def final(self) -> bool:
        """Whether the stage is done with the input (``ok`` or dropped), not a refusal or room notice."""
        return self.status not in (REFUSED, ROOM)


@dataclass(frozen=True, kw_only=True)
class ShareView(Message):
    """What one instance of a service that shares the drones (analyzer, projector) sees: the live
    instances (its own name among them), published whenever that changes. ``streams[i]``:
    ``taken[i]`` (seq) stamped ``taken_ns[i]`` is the newest input of that stream it took to
    process (it finishes those up to it itself); inputs are ordered by stamp, then seq, so that a
    numbering that starts again from 0 after a drone's restart comes after the first. An instance
    that wins a drone starts on it once every other live instance's view names it, after the
    newest input they took. ``retaken_streams[i]``: input ``retaken[i]`` stamped ``retaken_ns[i]``
    is one this instance refused (its full intake), then took when it came again, and has not
    finished: the instance taking its stream over does not take it as unclaimed (nobody's)."""

    KIND: ClassVar[str] = "share"
    SPEC: ClassVar[dict[str, Checker]] = {
        "stamp_ns": _STAMP, "instance": _name("instance"), "live": _names("instance"),
        "streams": _list_of(_text(200), "stream names", MAX_STREAMS),
        "taken": _list_of(_SEQ, "input numbers", MAX_STREAMS),
        "taken_ns": _list_of(_STAMP, "input stamps", MAX_STREAMS),
        "retaken_streams": _list_of(_text(200), "stream names", MAX_STREAMS),
        "retaken": _list_of(_SEQ, "input numbers", MAX_STREAMS),
        "retaken_ns": _list_of(_STAMP, "input stamps", MAX_STREAMS),
    }  # fmt: skip
    # before 2026-12-24 a view had no stamps: ``taken_ns`` empty, whatever ``streams`` names; nor
    # the inputs taken again (``retaken*``: empty)
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"taken_ns", "retaken_streams", "retaken", "retaken_ns"})
    instance: str
    live: tuple[str, ...]
    streams: tuple[str, ...] = ()
    taken: tuple[int, ...] = ()
    taken_ns: tuple[int, ...] = ()
    retaken_streams: tuple[str, ...] = ()
    retaken: tuple[int, ...] = ()
    retaken_ns: tuple[int, ...] = ()

    def validate(self) -> None:
        if len(self.streams) != len(self.taken):
            raise _fail("taken", len(self.taken), f"needs one number per stream ({len(self.streams)})", "size")
        if self.taken_ns and len(self.streams) != len(self.taken_ns):
            raise _fail("taken_ns", len(self.taken_ns), f"needs one stamp per stream ({len(self.streams)})", "size")
        if self.instance not in self.live:
            raise _fail("live", list(self.live), f"must name the instance itself ({self.instance!r})", "range")
        for name in ("retaken", "retaken_ns"):
            if len(getattr(self, name)) != len(self.retaken_streams):
                n = len(self.retaken_streams)
                raise _fail(name, len(getattr(self, name)), f"needs one per retaken stream ({n})", "size")


KINDS: dict[str, type[Message]] = {
    c.KIND: c for c in (Frame, Gps, Gimbal, CameraInfo, Heatmap, Regions, MapState, Progress, ShareView)
}
M = TypeVar("M", bound=Message)


def _wire(value: Any, *, arrays: bool = False) -> Any:
    """``value`` as msgpack packs it; with ``arrays``, polygons' rings stay arrays (for the checks
    :func:`encode` runs on what it sends, without a second conversion of every vertex)."""
    if isinstance(value, GeoPolygon):
        return {"exterior": value.exterior, "holes": list(value.holes)} if arrays else value.to_wire()
    if isinstance(value, Source):
        return {"drone": value.drone, "frames": int(value.frames), "last_stamp_ns": int(value.last_stamp_ns)}
    if isinstance(value, tuple | list):
        return [_wire(x, arrays=arrays) for x in value]
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, memoryview):  # packed byte-wise from the sender's buffer, not copied
        return value.cast("B") if value.c_contiguous else value.tobytes()
    return value


def encode(msg: Message) -> bytes:
    """The msgpack bytes of ``msg`` (validated first, so nothing invalid leaves a service)."""
    wire: dict[str, Any] = {"v": msg.v, "kind": msg.KIND}
    checked = dict(wire)
    for f in fields(msg):
        if f.name != "v":
            value = getattr(msg, f.name)
            wire[f.name] = _wire(value)
            checked[f.name] = _wire(value, arrays=True)
    _build(type(msg), checked)  # the same checks as the receiver's
    return _pack(wire)


_BIG = 1 << 16  # msgpack writes a bin of this length or more as bin 32: a 5-byte header, then the bytes


def _big(value: Any) -> bool:
    return isinstance(value, bytes | memoryview) and len(value) >= _BIG


def _pack(wire: dict[str, Any]) -> bytes:
    """``msgpack.packb(wire)``, byte for byte, with each large bytes value copied once (straight
    into the result) instead of three times (msgpack's growing buffer, then its ``bytes``)."""
    if not any(_big(v) for v in wire.values()):
        out: bytes = msgpack.packb(wire, use_bin_type=True)
        return out
    packer = msgpack.Packer(use_bin_type=True)
    parts: list[bytes | memoryview] = [packer.pack_map_header(len(wire))]
    for key, value in wire.items():
        parts.append(packer.pack(key))
        if _big(value):
            parts += [b"\xc6" + len(value).to_bytes(4, "big"), value]
        else:
            parts.append(packer.pack(value))
    return b"".join(parts)


def _build(cls: type[M], wire: Mapping[str, Any]) -> M:
    kwargs: dict[str, Any] = {}
    for name, check in cls.SPEC.items():
        if name not in wire:
            if name in cls.OPTIONAL:
                continue
            raise MessageError(f"{cls.KIND} message without field {name!r}", reason="missing", field=name)
        kwargs[name] = check(name, wire[name])
    msg = cls(**kwargs)
    msg.validate()
    return msg


def decode(payload: bytes | bytearray | memoryview, expected: type[M]) -> M:
    """Read a ``expected`` message from msgpack bytes; :class:`MessageError` if it is not one."""
    try:
        wire = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True, **_UNPACK_LIMITS)
    except ValueError as err:  # msgpack's size limits raise ValueError
        raise MessageError(f"not a valid msgpack message: {err}", reason="not_msgpack") from None
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, TypeError) as err:
        raise MessageError(f"not a valid msgpack message: {err}", reason="not_msgpack") from None
    if not isinstance(wire, dict):
        raise MessageError(f"a message must be a msgpack map, got {type(wire).__name__}", reason="type")
    version = wire.get("v")
    if version != SCHEMA_VERSION:
        msg = f"unknown schema version {version!r} (this semmap reads version {SCHEMA_VERSION})"
        raise MessageError(msg, reason="version", field="v")
    kind = wire.get("kind", expected.KIND)
    if kind != expected.KIND:
        raise MessageError(f"expected a {expected.KIND} message, got kind {kind!r}", reason="kind", field="kind")
    return _build(expected, wire)


_TELEMETRY: dict[Stream, type[CameraInfo] | type[Gps] | type[Gimbal]] = {
    Stream.GPS: Gps, Stream.GIMBAL: Gimbal, Stream.CAMERA: CameraInfo,
}  # fmt: skip


def decode_telemetry(stream: Stream, payload: bytes | bytearray | memoryview) -> CameraInfo | Gps | Gimbal:
    """The message on a telemetry key (``Keys.all_telemetry``) of ``stream``: gps, gimbal or camera;
    :class:`MessageError` as :func:`decode` raises it, or for a stream that carries no telemetry."""
    cls = _TELEMETRY.get(stream)
    if cls is None:
        raise MessageError(f"stream {stream.value!r} carries no telemetry", reason="key")
    return decode(payload, cls)


# the first bytes of a message in which :func:`peek_seq` looks for its seq and stamp: this encoder
# writes ``v``, ``kind``, ``stamp_ns``, ``drone``, ``seq`` (and ``label``) first, in about 150 bytes
# (a drone name is at most 64 characters), a frame's or a heatmap's data after them
HEADER_BYTES = 256
_PEEKED = ("seq", "stamp_ns")


def peek_seq(head: bytes | bytearray | memoryview) -> tuple[int, int] | None:
    """``(seq, stamp_ns)`` of a message from the first bytes of its payload (``head``, at most
    :data:`HEADER_BYTES` are read), without decoding the rest (a frame's data): for a refusal notice,
    of a message that is not otherwise decoded. ``None`` where they are not there: not a msgpack
    map, a field in the way that does not fit in ``head``, not integers within ``[0, 2**63 - 1]``."""
    unpacker = msgpack.Unpacker(raw=False, strict_map_key=True, max_buffer_size=HEADER_BYTES, **_UNPACK_LIMITS)
    found: dict[str, int] = {}
    try:
        unpacker.feed(bytes(head[:HEADER_BYTES]))
        for _ in range(unpacker.read_map_header()):
            key = unpacker.unpack()
            if key not in _PEEKED:
                unpacker.skip()
                continue
            value = unpacker.unpack()
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**63:
                return None
            found[key] = value
            if len(found) == len(_PEEKED):
                return found["seq"], found["stamp_ns"]
    except (msgpack.OutOfData, ValueError, TypeError, msgpack.FormatError, msgpack.StackError):
        return None  # (ValueError: msgpack's limits, or ExtraData; read_map_header of a non-map)
    return None
