"""Reading a flight bundle (DESIGN.md): ``bundle.json`` and the files it names.

``semmap simulate`` and ``semmap bundle make`` write bundles; the replay source, ``semmap process``
and the projector read them through :func:`load_bundle`, which checks what is there and names what
is missing or wrong. The video is ``video.mp4`` (any container OpenCV reads) or a ``frames/``
folder of images in name order; frame ``i`` was captured at ``video_start_ns + i / fps``.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from .documents import json_loads
from .geodesy import GeoOrigin
from .keys import KeyExprError, check_name

__all__ = [
    "BUNDLE_VERSION",
    "BUNDLE_VERSIONS",
    "Bundle",
    "BundleError",
    "CameraSpec",
    "load_bundle",
    "read_frames",
    "remove_bundle",
]

#: ``bundle.json``'s ``version`` as ``semmap simulate`` and ``semmap bundle make`` write it (1 in every
#: bundle since the first), and the versions :func:`load_bundle` reads
BUNDLE_VERSION = 1
BUNDLE_VERSIONS = (1,)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


class BundleError(ValueError):
    """A bundle that cannot be used (names the bundle, the field or file, and the problem)."""


@dataclass(frozen=True)
class CameraSpec:
    """The bundle's camera: frame size (px), true focal length and sensor size (mm); optional
    pinhole intrinsics (px) and OpenCV distortion that override the sensor model."""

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


@dataclass(frozen=True)
class Bundle:
    path: Path
    meta: dict[str, Any]
    drone: str
    origin: GeoOrigin
    camera: CameraSpec
    fps: float
    frames: int
    video_start_ns: int
    video: Path
    telemetry: Path
    terrain: Path | None
    truth: Path | None
    overview: Path | None
    clock_offset_s: float
    utc_offset_s: float | None
    #: the ground ``overview`` covers, metres east (x0, x1) and north (y0, y1) of the origin
    overview_extent: tuple[float, float, float, float] | None = None

    @property
    def frames_dir(self) -> bool:
        return self.video.is_dir()

    def frame_stamp_ns(self, i: int) -> int:
        return self.video_start_ns + round(i / self.fps * 1e9)


def _need(meta: dict[str, Any], key: str, where: Path) -> Any:
    if key not in meta:
        msg = f"bundle {where}: bundle.json has no {key!r}"
        raise BundleError(msg)
    return meta[key]


def _finite(value: Any, name: str, where: Path) -> float:
    """``value`` (bundle.json's ``name``) as a float, if it is a finite JSON number."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        msg = f"bundle {where}: {name} must be a number, got {value!r}"
        raise BundleError(msg)
    try:
        number = float(value)
    except OverflowError:  # a JSON integer past a double's range (np.isfinite's TypeError until 2026-12-24)
        msg = f"bundle {where}: {name} must be a number, got an integer of {len(str(abs(value)))} digits"
        raise BundleError(msg) from None
    if not math.isfinite(number):
        msg = f"bundle {where}: {name} must be a number, got {value!r}"
        raise BundleError(msg)
    return number


def _number(meta: dict[str, Any], key: str, where: Path, *, positive: bool = False) -> float:
    value = _finite(_need(meta, key, where), key, where)
    if positive and value <= 0:
        msg = f"bundle {where}: {key} must be positive, got {meta[key]!r}"
        raise BundleError(msg)
    return value


#: The largest whole number a JSON float (an IEEE double) holds exactly together with every one below
#: it: 2**53 ns is 104 days after the epoch, so a float stamp of any real flight has lost ns
_EXACT_FLOAT_MAX = 2**53


_MAX_CLOCK_OFFSET_S = 2**62 / 1e9


def _stamp_ns(meta: dict[str, Any], key: str, where: Path) -> int:
    """``meta[key]``, int64 ns since the epoch, read exactly: a JSON integer, or a JSON float that is
    a whole number no larger than ``_EXACT_FLOAT_MAX`` (where a double holds it exactly); another
    float is refused naming the field, as it has lost ns already (through a float, a 2026 stamp was
    read up to 128 ns off: a double's step there is 256 ns)."""
    value = _need(meta, key, where)
    _finite(value, key, where)
    if not 0 <= value < 2**63:  # int64 ns since the epoch, as every message stamps time
        msg = f"bundle {where}: {key} must be ns since the epoch (0 to 2**63 - 1), got {value!r}"
        raise BundleError(msg)
    if isinstance(value, float) and not (value.is_integer() and value <= _EXACT_FLOAT_MAX):
        msg = (
            f"bundle {where}: {key} must be a whole number of ns written as a JSON integer (a float is exact "
            f"only up to 2**53 ns, 1970-04-15), got {value!r}"
        )
        raise BundleError(msg)
    return int(value)


def _table(meta: dict[str, Any], key: str, where: Path) -> dict[str, Any]:
    """``meta[key]``, a JSON object, or ``{}`` where it is absent or null."""
    value = meta.get(key)
    if value is None:
        return {}
    if not isinstance(value, dict):
        msg = f"bundle {where}: bundle.json's {key!r} must be an object, got {value!r:.60}"
        raise BundleError(msg)
    return value


def _optional_number(value: Any, name: str, where: Path) -> float | None:
    """``value`` (bundle.json's ``name``) as a finite float, None where it is null."""
    return None if value is None else _finite(value, name, where)


def _file(path: Path, name: Any, what: str, *, required: bool) -> Path | None:
    if not name:
        if required:
            msg = f"bundle {path}: bundle.json names no {what}"
            raise BundleError(msg)
        return None
    p = path / str(name)
    try:
        exists = p.exists()
    except OSError as err:  # a name too long for the file system
        shown = repr(name) if len(repr(name)) <= 60 else repr(name)[:57] + "..."
        msg = f"bundle {path}: the {what} {shown} is not a file name this system takes: {err}"
        raise BundleError(msg) from None
    if not exists:
        if required:
            msg = f"bundle {path}: the {what} {name!r} is missing"
            raise BundleError(msg)
        return None
    return p


def _extent(meta: dict[str, Any], where: Path) -> tuple[float, float, float, float] | None:
    """``overview_extent`` (``{"x": [x0, x1], "y": [y0, y1]}``, metres east and north of the origin,
    ``x0 < x1``, ``y0 < y1``) as ``(x0, x1, y0, y1)``; None where absent or null. Until 2026-12-24 it
    was read where the preview was drawn: a malformed one was a KeyError or TypeError traceback at
    the end of ``semmap process`` and at the ground station's start."""
    ext = meta.get("overview_extent")
    if ext is None:
        return None
    shown = repr(ext) if len(repr(ext)) <= 120 else repr(ext)[:117] + "..."
    msg = (f"bundle {where}: overview_extent must be {{\"x\": [x0, x1], \"y\": [y0, y1]}} in metres with "
           f"x0 < x1 and y0 < y1, got {shown}")  # fmt: skip
    if not isinstance(ext, dict) or set(ext) != {"x", "y"}:
        raise BundleError(msg)
    spans = []
    for axis in ("x", "y"):
        pair = ext[axis]
        if not isinstance(pair, list) or len(pair) != 2:
            raise BundleError(msg)
        lo, hi = (_finite(v, f"overview_extent.{axis}", where) for v in pair)
        if not lo < hi:
            raise BundleError(msg)
        spans += [lo, hi]
    return spans[0], spans[1], spans[2], spans[3]


def _check_version(meta: dict[str, Any], where: Path) -> None:
    """:class:`BundleError` naming ``version`` and its value unless it is one this reader knows: a
    later layout read as this one would be misread without a word. Every writer has written it
    since the first bundle, so a bundle.json without it is not one of ours."""
    known = ", ".join(str(v) for v in BUNDLE_VERSIONS)
    if "version" not in meta:
        msg = f"bundle {where}: bundle.json has no 'version' (semmap writes {BUNDLE_VERSION} into every bundle)"
        raise BundleError(msg)
    version = meta["version"]
    if type(version) is not int or version not in BUNDLE_VERSIONS:  # not True, 1.0 or "1" either
        msg = f"bundle {where}: bundle.json's version {version!r} is not one this semmap reads ({known})"
        raise BundleError(msg)


def load_bundle(path: str | Path) -> Bundle:
    """The bundle in folder ``path``; :class:`BundleError` naming what is missing or wrong."""
    root = Path(path)
    meta_path = root / "bundle.json"
    if not root.is_dir():
        msg = f"bundle folder {root} does not exist" if not root.exists() else f"{root} is a file, not a bundle folder"
        raise BundleError(msg)
    try:
        meta = json_loads(meta_path.read_text())
    except FileNotFoundError:
        msg = f"{root} is not a flight bundle: no bundle.json"
        raise BundleError(msg) from None
    except (OSError, ValueError) as err:  # ValueError: all json_loads refuses, UTF-8's among it
        msg = f"bundle {root}: cannot read bundle.json: {err}"
        raise BundleError(msg) from err
    if not isinstance(meta, dict) or meta.get("format") != "semmap-bundle":
        fmt = meta.get("format") if isinstance(meta, dict) else None
        msg = f"bundle {root}: bundle.json is not a semmap bundle (format {fmt!r})"
        raise BundleError(msg)
    _check_version(meta, root)
    o = _need(meta, "origin", root)
    try:
        origin = GeoOrigin(float(o["lat"]), float(o["lon"]), float(o.get("h", 0.0)),
                           float(o.get("geoid_undulation", 0.0)))  # fmt: skip
    except (KeyError, TypeError, ValueError, OverflowError) as err:  # OverflowError: an integer past a double
        msg = f"bundle {root}: bad origin {o!r}: {err}"
        raise BundleError(msg) from err
    c = _need(meta, "camera", root)
    try:
        camera = CameraSpec(
            width=int(c["width"]), height=int(c["height"]), focal_mm=float(c["focal_mm"]),
            sensor_w_mm=float(c["sensor_w_mm"]), sensor_h_mm=float(c["sensor_h_mm"]),
            fx=c.get("fx"), fy=c.get("fy"), cx=c.get("cx"), cy=c.get("cy"), dist=tuple(c.get("dist", ())),
        )  # fmt: skip
    except (KeyError, TypeError, ValueError, OverflowError) as err:  # OverflowError: int() of inf, float() of 1e400
        msg = f"bundle {root}: bad camera {c!r}: {err}"
        raise BundleError(msg) from err
    tel = meta.get("telemetry") or {}
    if not isinstance(tel, str | dict):
        msg = f"bundle {root}: bundle.json's 'telemetry' must be a file name or an object, got {tel!r:.60}"
        raise BundleError(msg)
    names = [tel] if isinstance(tel, str) else [tel.get(k) for k in ("csv", "srt", "log", "file") if tel.get(k)]
    telemetry = next((p for n in names if (p := _file(root, n, "telemetry", required=False)) is not None), None)
    if telemetry is None:
        msg = f"bundle {root}: no telemetry file (bundle.json names {names or 'none'})"
        raise BundleError(msg)
    terrain_meta = _table(meta, "terrain", root)
    terrain = None
    for k in ("npz", "bt"):
        if terrain_meta.get(k) and (p := _file(root, terrain_meta[k], "terrain", required=False)) is not None:
            terrain = p
            break
    clock = _table(meta, "clock", root)
    flight = _table(meta, "flight", root)
    if "offset_s" in clock:
        offset = _optional_number(clock["offset_s"], "clock.offset_s", root)
    else:
        offset = _optional_number(flight.get("clock_offset_s"), "flight.clock_offset_s", root)
    if offset is not None and abs(offset) > _MAX_CLOCK_OFFSET_S:  # its ns overflowed int64 where frames are timed
        msg = (
            f"bundle {root}: the clock offset must be within +-{_MAX_CLOCK_OFFSET_S:.0f} s (146 years), got {offset!r}"
        )
        raise BundleError(msg)
    utc_offset = _optional_number(clock.get("utc_offset_s"), "clock.utc_offset_s", root)
    # the take-off point's height, read where heights are placed (the projector, bundle check)
    _optional_number(_table(meta, "takeoff", root).get("h_ellipsoid"), "takeoff.h_ellipsoid", root)
    drone = _need(meta, "drone", root)
    try:
        check_name("drone", drone)
    except KeyExprError as err:
        msg = f"bundle {root}: bundle.json's {err}"
        raise BundleError(msg) from None
    start_ns = _stamp_ns(meta, "video_start_ns", root)
    frames = _number(meta, "frames", root)
    if frames < 0 or not frames.is_integer():
        msg = f"bundle {root}: frames must be a whole number >= 0, got {meta['frames']!r}"
        raise BundleError(msg)
    # exact: through the float, a count past 2**53 was rounded
    count = meta["frames"] if isinstance(meta["frames"], int) else int(frames)
    video = _file(root, _need(meta, "video", root), "video", required=True)
    assert video is not None
    return Bundle(
        path=root,
        meta=meta,
        drone=drone,
        origin=origin,
        camera=camera,
        fps=_number(meta, "fps", root, positive=True),
        frames=count,
        video_start_ns=start_ns,
        video=video,
        telemetry=telemetry,
        terrain=terrain,
        truth=_file(root, meta.get("truth"), "truth", required=False),
        overview=_file(root, meta.get("overview"), "overview", required=False),
        clock_offset_s=offset or 0.0,
        utc_offset_s=utc_offset,
        overview_extent=_extent(meta, root),
    )


def _named(meta: object) -> list[str]:
    """The file names an older ``bundle.json`` (``meta``) gives: video, telemetry, terrain, truth,
    overview (whatever its writer: ``semmap simulate``, ``bundle make``, an earlier version)."""
    if not isinstance(meta, dict):
        return []
    names = [meta.get("video"), meta.get("truth"), meta.get("overview")]
    tel, ter = meta.get("telemetry"), meta.get("terrain")
    if isinstance(tel, str):
        names.append(tel)
    elif isinstance(tel, dict):
        names += [tel.get(k) for k in ("csv", "srt", "log", "file", "original")]
    if isinstance(ter, dict):
        names += [ter.get(k) for k in ("npz", "bt")]
    return [n for n in names if isinstance(n, str)]


def _remove_file(folder: Path, name: str, *, frames: bool = False) -> None:
    """``folder / name`` removed where it is a file (or a link) right in ``folder``; with ``frames``,
    where it is a folder, the images in it and then the folder if that left it empty. A name with a
    path in it and a folder where a file is named are left (a writer's own error names the latter)."""
    base = name.removesuffix("/")
    if base in ("", ".", "..") or "/" in base:
        return
    p = folder / base
    if p.is_symlink() or p.is_file():
        p.unlink()
    elif frames and p.is_dir():
        for f in p.iterdir():
            if f.suffix.lower() in IMAGE_SUFFIXES and (f.is_symlink() or f.is_file()):
                f.unlink()
        with contextlib.suppress(OSError):  # not empty: something else is in it
            p.rmdir()


def remove_bundle(folder: Path, also: Iterable[str] = ()) -> None:
    """Remove the bundle in ``folder`` for a writer replacing it (``--force``): its ``bundle.json``
    first (a run cut short then leaves no bundle), then the files it names, the images of a
    ``frames/`` video among them, and the names in ``also`` (what the writer itself writes, which a
    run of it cut short left without a ``bundle.json``; a name ending in ``/`` is a frames folder).
    Nothing else in ``folder`` is touched."""
    meta_path = folder / "bundle.json"
    try:
        old = json_loads(meta_path.read_text())
    except (OSError, ValueError):
        old = None
    _remove_file(folder, "bundle.json")
    video = old.get("video") if isinstance(old, dict) else None
    for name in (*_named(old), *also):
        _remove_file(folder, name, frames=name == video or name.endswith("/"))


def read_frames(bundle: Bundle) -> Iterator[tuple[int, NDArray[np.uint8]]]:
    """The bundle's frames in order as (index, BGR uint8 image)."""
    if bundle.frames_dir:
        files = sorted(p for p in bundle.video.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        for i, f in enumerate(files):
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                msg = f"bundle {bundle.path}: frame {f.name} does not decode"
                raise BundleError(msg)
            yield i, np.asarray(img, dtype=np.uint8)
        return
    cap = cv2.VideoCapture(str(bundle.video))
    if not cap.isOpened():
        msg = f"bundle {bundle.path}: cannot open the video {bundle.video.name}"
        raise BundleError(msg)
    try:
        i = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            yield i, np.asarray(img, dtype=np.uint8)
            i += 1
    finally:
        cap.release()
