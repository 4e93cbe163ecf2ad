"""`semmap bundle make`: a flight bundle (DESIGN.md) from a real flight's video and telemetry.

The bundle is what ``semmap simulate`` writes, without truth, so ``semmap process`` and ``semmap run
replay`` take it alike (``docs/formats.md``, *Flight bundle*):

- ``video<ext>``: the video, hard-linked when the bundle is on the same file system (instant, no
  space, and the bundle survives the original being moved or deleted), else copied; ``--video-mode
  copy|symlink`` forces either. ``fps``, ``frames`` and the frame size come from the file (OpenCV).
- ``telemetry<ext>``: the telemetry file, copied unchanged, read at replay time by ``read_track``.
- ``video_start_ns``: the UTC time of video time 0. For files carrying both clocks (an SRT: each
  block's date line and its timecode ``t_video``) it is the median over the samples of
  ``stamp_ns - t_video``, so the frames (``video_start_ns + i / fps``) and the telemetry (``stamp_ns``)
  are on one clock; DJI date lines are local time without a zone: ``utc_offset_s`` makes them UTC
  (without it both stay on the local clock, consistently, and the bundle says so). ``--video-start``
  gives it instead. ``clock.offset_s`` (telemetry clock minus video clock) is 0 unless given.
- ``origin``: the first fix's position with, as its height, the take-off ground: the first fix's
  ellipsoidal height (``amsl`` + the geoid undulation ``N``) minus its height above take-off
  (``rel_alt``). Ground and camera then differ by the drone's own ``rel_alt`` even where DJI's
  ``abs_alt`` is wrong. A terrain in a local frame (a semmap ``.npz`` grid or heightmap, an OctoMap
  ``.bt``) needs its frame's origin (``origin=``).
- ``terrain.npz``: flat ground at the take-off height (default), a GeoTIFF DEM resampled about the
  origin (:mod:`common.dem`), a heightmap ``.npz`` (``heights``, ``origin_xy``, ``cell_size``), or a
  copy of a given grid (``.npz``) or OctoMap tree (``terrain.bt``). Flat and DEM grids cover the
  flight's fixes plus a margin (5 x the highest ``rel_alt``, 200-1500 m) unless ``extent_m`` is given.
- ``camera``: the table model's sensor (:mod:`common.cameras`) or a given sensor, with the given
  focal length or one from the telemetry's 35 mm-equivalent ``focal_len``; without a sensor, the
  35 mm equivalent alone (square pixels: the equivalent full-frame sensor cut to the video's aspect).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import logging
import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray

from .bundle import BUNDLE_VERSION, BundleError, remove_bundle
from .camera import FULL_FRAME_DIAGONAL_MM, NOMINAL_SENSOR_ASPECT, Camera, sensor_px
from .cameras import find_camera
from .files import output_folder_problem, write_atomic
from .geodesy import GeoOrigin, HeightRef
from .keys import KeyExprError, check_name
from .telemetry import Clock, Track, read_track
from .telemetry.sync import clock_offset_ns
from .voxels import VoxelError, VoxelGrid, flat_ground, heightmap_ground, load_npz, read_bt, save_npz
from .voxels.io import NPZ_ERRORS, check_npz
from .voxels.terrain import check_columns

__all__ = ["BUNDLE_VERSION", "MakeOptions", "VideoInfo", "make_bundle", "probe_video"]

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]
T = TypeVar("T")
_TERRAIN_Z_TOP = 1500.0  # metres above the take-off ground: the grid box reaches above any flight
_MARGIN = (200.0, 1500.0)


@dataclass(frozen=True)
class MakeOptions:
    """Inputs of :func:`make_bundle` (the CLI flags of ``semmap bundle make``).

    ``camera``: a table model; ``sensor_mm`` (w, h) and ``focal_mm`` (true focal length): given
    intrinsics; ``focal35_mm``: overrides the telemetry's. ``terrain``: ``flat`` or a file (``.tif``
    DEM, ``.bt``, ``.npz``); ``origin``: (lat, lon, h ellipsoidal) of a local-frame terrain;
    ``geoid_n``: the geoid undulation N (m) for ``amsl`` heights (0 if not given, which ``bundle
    check`` warns about); ``ground_h``: the take-off ground's ellipsoidal height where the telemetry
    cannot tell (no ``rel_alt``); ``utc_offset_s``: the local clock's offset from UTC (UTC+3 ->
    10800); ``clock_offset_s``: telemetry clock minus video clock; ``video_start_ns``: overrides the
    video start from the telemetry; ``resolution_m``: voxel size of built terrains; ``extent_m``:
    margin about the fixes; ``dem_vertical``: ``amsl`` or ``ellipsoid``; ``gimbal_pitch`` (degrees)
    with ``gimbal_yaw`` (degrees, default: the course over ground): the camera's attitude for
    samples that have none (older SRTs carry no gimbal angles); ``video_mode``:
    ``hardlink`` (falls back to a copy), ``copy`` or ``symlink``."""

    video: Path
    telemetry: Path
    out: Path
    drone: str = "drone1"
    camera: str | None = None
    sensor_mm: tuple[float, float] | None = None
    focal_mm: float | None = None
    focal35_mm: float | None = None
    terrain: str = "flat"
    origin: tuple[float, float, float] | None = None
    geoid_n: float | None = None
    ground_h: float | None = None
    utc_offset_s: float | None = None
    clock_offset_s: float = 0.0
    video_start_ns: int | None = None
    resolution_m: float | None = None
    extent_m: float | None = None
    dem_vertical: str = "amsl"
    gimbal_pitch: float | None = None
    gimbal_yaw: float | None = None
    video_mode: str = "hardlink"
    force: bool = False


@dataclass(frozen=True)
class VideoInfo:
    width: int
    height: int
    fps: float
    frames: int


def probe_video(path: Path) -> VideoInfo:
    """Frame size, frame rate and frame count of a video file via OpenCV (a ``frames/`` folder has
    no frame rate: refused)."""
    if path.is_dir():
        msg = f"{path}: a frames folder has no frame rate; give a video file"
        raise BundleError(msg)
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            msg = f"{path}: OpenCV cannot open the video"
            raise BundleError(msg)
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if frames <= 0:  # containers without an index: count by reading
            frames = 0
            while cap.grab():
                frames += 1
    finally:
        cap.release()
    if width <= 0 or height <= 0 or frames <= 0:
        msg = f"{path}: no frames (size {width}x{height}, {frames} frames)"
        raise BundleError(msg)
    if not (math.isfinite(fps) and fps > 0):
        msg = f"{path}: the video has no frame rate ({fps!r})"
        raise BundleError(msg)
    return VideoInfo(width, height, fps, frames)


def _iso(ns: int) -> str:
    return dt.datetime.fromtimestamp(ns / 1e9, tz=dt.UTC).isoformat(timespec="milliseconds")


def _video_start(track: Track, opts: MakeOptions, notes: list[str]) -> tuple[int, str]:
    if opts.video_start_ns is not None:
        return int(opts.video_start_ns), "given"
    ok = (track.stamp_ns >= 0) & np.isfinite(track.t_video)
    if ok.any():
        return clock_offset_ns(track), "telemetry"
    if track.clock is not Clock.NONE:
        msg = (
            f"{track.source}: the telemetry has a clock but no video time ({track.format.value}); "
            "give --video-start (the video's first frame, UTC)"
        )
        raise BundleError(msg)
    mtime = int(opts.video.stat().st_mtime_ns)
    notes.append(
        f"the telemetry has no clock: video time 0 set to the video file's mtime {_iso(mtime)}; "
        "give --video-start for true capture times"
    )
    return mtime, "video_mtime"


def _camera(track: Track, video: VideoInfo, opts: MakeOptions, notes: list[str]) -> dict[str, Any]:
    f35s = track.focal_mm35[np.isfinite(track.focal_mm35)]
    f35 = opts.focal35_mm if opts.focal35_mm is not None else (float(np.median(f35s)) if f35s.size else None)
    if opts.focal35_mm is None and f35s.size and float(f35s.max() - f35s.min()) > 0.05 * float(np.median(f35s)):
        notes.append(
            f"focal_len varies from {f35s.min():g} to {f35s.max():g} mm (zoom): the bundle's camera keeps "
            f"the median {f35:g} mm"
        )
    w, h = video.width, video.height
    model, source = None, ""
    if opts.camera is not None:
        cam = find_camera(opts.camera)
        sensor: tuple[float, float] | None = (cam.sensor_w_mm, cam.sensor_h_mm)
        model, source = cam.name, cam.source
    elif opts.sensor_mm is not None:
        sensor, source = opts.sensor_mm, "given"
    else:
        sensor = None
    if sensor is not None:
        if opts.focal_mm is not None:
            focal = float(opts.focal_mm)
        elif f35 is not None:
            focal = f35 * math.hypot(*sensor) / FULL_FRAME_DIAGONAL_MM
            source += f"; focal length from the 35 mm equivalent {f35:g} mm"
        else:
            msg = "the camera needs a focal length: give --focal (mm), or --focal35, or telemetry with focal_len"
            raise BundleError(msg)
        spec = {"focal_mm": focal, "sensor_w_mm": float(sensor[0]), "sensor_h_mm": float(sensor[1])}
    elif opts.focal_mm is not None:
        msg = "--focal needs the sensor size: give --sensor W H or --camera MODEL"
        raise BundleError(msg)
    elif f35 is not None:
        # a drone's focal_len is its lens's nominal equivalent, of its 4:3 sensor (the same 24 mm in
        # every block whatever the video's aspect), as the table path reads it: the equivalent sensor
        # is 4:3 with the 36 x 24 mm diagonal, and a 16:9 frame a crop of it, rows cut
        sw, sh = sensor_px(w, h, NOMINAL_SENSOR_ASPECT)
        diag = math.hypot(sw, sh)
        spec = {
            "focal_mm": f35,
            "sensor_w_mm": FULL_FRAME_DIAGONAL_MM * sw / diag,
            "sensor_h_mm": FULL_FRAME_DIAGONAL_MM * sh / diag,
        }
        source = "35 mm equivalent focal length of a 4:3 sensor the frame is cut from (square pixels)"
    else:
        msg = (
            "no camera intrinsics: the telemetry has no focal_len; give --camera MODEL, "
            "--sensor W H --focal F, or --focal35 F"
        )
        raise BundleError(msg)
    if h > w:
        notes.append(_portrait_note(w, h, sensor))
    pinhole = Camera.from_sensor(spec["focal_mm"], spec["sensor_w_mm"], spec["sensor_h_mm"], w, h)
    out: dict[str, Any] = {"width": w, "height": h, **spec, "focal_mm35": pinhole.focal35()}
    out["model"] = model
    out["source"] = source
    return out


def _portrait_note(w: int, h: int, sensor: tuple[float, float] | None) -> str:
    """What a portrait frame was taken as. Two cameras make one: a camera turned on its gimbal (DJI
    Mini 3 Pro and Mini 4 Pro, "True Vertical Shooting": the whole sensor, its long side vertical)
    and a centred crop of a landscape sensor, whose field of view across is about a third narrower
    (for a 4:3 sensor). The sensor is taken as given (``--sensor W H`` in the frame's orientation;
    the table's cameras, which cannot turn, are landscape), and a 35 mm equivalent alone as the
    turned camera, the drones that shoot portrait video natively; the note names the other choice."""
    if sensor is None:
        return (f"portrait frames ({w}x{h}) from a 35 mm-equivalent focal length: taken as a 4:3 sensor turned "
                "for portrait video (True Vertical Shooting, DJI Mini 3/4 Pro); for a crop of a landscape "
                "sensor give --sensor W H (or --camera)")  # fmt: skip
    sw, sh = sensor
    if sw > sh:
        return (f"portrait frames ({w}x{h}) from a landscape sensor ({sw:g} x {sh:g} mm): taken as a centred crop "
                f"of its full height; for a camera turned for portrait video (True Vertical Shooting, DJI Mini "
                f"3/4 Pro) give the sensor turned, --sensor {sh:g} {sw:g}")  # fmt: skip
    return f"portrait frames ({w}x{h}) from a sensor given turned ({sw:g} x {sh:g} mm): a camera turned for portrait"


@dataclass(frozen=True)
class _Heights:
    origin: GeoOrigin
    takeoff_h: float  # ellipsoidal height of the take-off ground
    first_fix: int
    geoid_given: bool


def _heights(track: Track, opts: MakeOptions, notes: list[str]) -> _Heights:
    fixes = np.flatnonzero(track.has_fix)
    if fixes.size == 0:
        msg = f"{track.source}: no sample has a position"
        raise BundleError(msg)
    k = int(fixes[0])
    n = float(opts.geoid_n) if opts.geoid_n is not None else 0.0
    ref = track.alt_ref
    alt, rel = float(track.alt[k]), float(track.rel_alt[k])
    if opts.ground_h is not None:
        takeoff = float(opts.ground_h)
    elif ref is HeightRef.TAKEOFF:
        takeoff = 0.0
        notes.append(
            "the telemetry's heights are above take-off only: the take-off ground is put at 0 m "
            "(ellipsoidal); give --ground-h for true heights"
        )
    elif math.isfinite(alt) and math.isfinite(rel):
        takeoff = alt + (n if ref is HeightRef.AMSL else 0.0) - rel
    else:
        msg = (
            f"{track.source}: the first fix (sample {k}) has no height above take-off (rel_alt): "
            "give --ground-h (the take-off ground's ellipsoidal height)"
        )
        raise BundleError(msg)
    if opts.origin is not None:
        lat, lon, h = opts.origin
        origin = GeoOrigin(lat, lon, h, n)
    else:
        origin = GeoOrigin(float(track.lat[k]), float(track.lon[k]), takeoff, n)
    if ref is HeightRef.AMSL and opts.geoid_n is None:
        notes.append(
            "the telemetry's heights are above sea level and no geoid undulation was given: N = 0 m "
            "(ellipsoidal heights are off by N; give --geoid-n)"
        )
    return _Heights(origin, takeoff, k, opts.geoid_n is not None)


def _fixes_enu(track: Track, hts: _Heights) -> F64:
    ok = track.has_fix
    lat, lon = track.lat[ok], track.lon[ok]
    return hts.origin.to_enu(lat, lon, np.full(lat.shape, hts.origin.h))


def _extent(track: Track, hts: _Heights, opts: MakeOptions) -> tuple[tuple[float, float], tuple[float, float]]:
    xy = _fixes_enu(track, hts)[:, :2]
    if opts.extent_m is not None:
        margin = float(opts.extent_m)
    else:
        rel = track.rel_alt[np.isfinite(track.rel_alt)]
        top = float(rel.max()) if rel.size else 100.0
        margin = float(np.clip(5.0 * top, *_MARGIN))
    lo, hi = xy.min(axis=0) - margin, xy.max(axis=0) + margin
    return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))


def _built(build: Callable[[], T], res: float, opts: MakeOptions) -> T:
    """``build()``, or a :class:`BundleError` naming the flags that sized a grid it cannot make."""
    try:
        return build()
    except (VoxelError, MemoryError) as err:
        margin = f"--extent {opts.extent_m:g} m" if opts.extent_m is not None else "the default margin"
        msg = f"the terrain at --resolution {res:g} m about the flight ({margin}) cannot be made: {err}"
        raise BundleError(msg) from err


def _saver(grid: VoxelGrid) -> Callable[[Path], None]:
    return lambda out: save_npz(grid, out / "terrain.npz")


def _copier(src: Path, name: str) -> Callable[[Path], None]:
    def copy(out: Path) -> None:
        shutil.copy2(src, out / name)

    return copy


def _terrain(
    track: Track, hts: _Heights, opts: MakeOptions, notes: list[str]
) -> tuple[dict[str, Any], Callable[[Path], None]]:
    """The terrain's ``bundle.json`` entry and what writes it into a bundle folder: built or read
    before anything is written, so a terrain that cannot be made leaves ``--out`` as it was."""
    spec = opts.terrain
    ground_z = hts.takeoff_h - hts.origin.h
    z_top = ground_z + _TERRAIN_Z_TOP
    if spec == "flat":
        res = opts.resolution_m or 1.0
        xr, yr = _extent(track, hts, opts)
        grid = _built(lambda: flat_ground(ground_z, xr, yr, res, z_top=z_top), res, opts)
        meta = {"npz": "terrain.npz", "resolution": res, "frame": "enu", "kind": "flat", "ground_z": ground_z}
        return meta, _saver(grid)
    src = Path(spec)
    if not src.is_file():
        msg = f"--terrain {spec!r}: neither 'flat' nor an existing file"
        raise BundleError(msg)
    suffix = src.suffix.lower()
    if suffix in (".tif", ".tiff"):
        from .dem import dem_heightmap, read_geotiff

        res = opts.resolution_m or 1.0
        dem = read_geotiff(src, vertical=opts.dem_vertical)
        xr, yr = _extent(track, hts, opts)
        _built(lambda: check_columns(xr, yr, res), res, opts)  # the heights' arrays are as big
        z, xy0 = dem_heightmap(dem, hts.origin, xr, yr, res)
        grid = _built(lambda: heightmap_ground(z, xy0, res, res, z_top=float(z.max()) + _TERRAIN_Z_TOP), res, opts)
        k = hts.first_fix
        first = _fixes_enu(track, hts)[0]
        dem_z = float(z[int(round((first[1] - xy0[1]) / res)), int(round((first[0] - xy0[0]) / res))])
        if abs(dem_z - ground_z) > 10.0:
            notes.append(
                f"the DEM's ground under the first fix (sample {k}) is {dem_z - ground_z:+.1f} m from the "
                "take-off height the telemetry gives: check --geoid-n and the telemetry's heights "
                "(DJI abs_alt is often wrong)"
            )
        meta = {
            "npz": "terrain.npz",
            "resolution": res,
            "frame": "enu",
            "kind": "dem",
            "source": str(src),
            "crs": f"EPSG:{dem.crs}",
            "dem_vertical": dem.vertical,
            "dem_z_at_first_fix": dem_z,
        }
        return meta, _saver(grid)
    if opts.origin is None:
        notes.append(
            f"{src.name} is in a local frame and no --origin was given: assumed ENU about the first fix's "
            "take-off point, which misplaces the terrain by the distance from there to its true origin"
        )
    given = {"origin_given": opts.origin is not None}  # bundle check warns when not
    if suffix == ".bt":
        grid = read_bt(src, keep_free=False)
        return {"bt": "terrain.bt", "resolution": grid.resolution, "frame": "enu", "kind": "bt", "source": str(src),
                **given}, _copier(src, "terrain.bt")  # fmt: skip
    if suffix == ".npz":
        hm = _read_heightmap(src)
        if hm is not None:
            heights, (ox, oy), cell = hm
            res = opts.resolution_m or min(cell, 1.0)
            top = float(heights.max()) + _TERRAIN_Z_TOP
            grid = _built(lambda: heightmap_ground(heights, (ox, oy), cell, res, z_top=top), res, opts)
            return {"npz": "terrain.npz", "resolution": res, "frame": "enu", "kind": "heightmap", "source": str(src),
                    **given}, _saver(grid)  # fmt: skip
        grid = load_npz(src)
        return {"npz": "terrain.npz", "resolution": grid.resolution, "frame": "enu", "kind": "grid", "source": str(src),
                **given}, _copier(src, "terrain.npz")  # fmt: skip
    msg = f"--terrain {src.name}: unknown terrain type (flat, .tif DEM, .bt, .npz)"
    raise BundleError(msg)


def _read_heightmap(src: Path) -> tuple[F64, tuple[float, float], float] | None:
    """``heights``, ``origin_xy`` and ``cell_size`` of a heightmap ``.npz``; None for a semmap grid
    (``voxels``), which :func:`load_npz` reads; :class:`BundleError` naming the file and the field."""
    try:
        check_npz(src)
    except VoxelError as err:
        raise BundleError(str(err)) from err
    try:
        with np.load(src, allow_pickle=False) as z:
            keys = set(z.files)
            if "heights" not in keys:
                if "voxels" in keys:
                    return None
                msg = f"{src.name}: an .npz terrain holds a semmap grid (voxels, values) or a heightmap (heights, ...)"
                raise BundleError(msg)
            missing = [k for k in ("origin_xy", "cell_size") if k not in keys]
            if missing:
                msg = f"{src.name}: a heightmap (heights) needs {' and '.join(missing)} too (docs/formats.md)"
                raise BundleError(msg)
            heights = np.asarray(z["heights"], dtype=np.float64)
            origin_xy = np.asarray(z["origin_xy"], dtype=np.float64).reshape(-1)
            cell = np.asarray(z["cell_size"], dtype=np.float64).reshape(-1)
    except NPZ_ERRORS as err:
        if isinstance(err, BundleError):
            raise
        msg = f"{src.name}: cannot read the .npz terrain: {type(err).__name__}: {err}"
        raise BundleError(msg) from err
    if heights.ndim != 2 or heights.size == 0:
        msg = f"{src.name}: heights must be a (ny, nx) array of metres, got shape {heights.shape}"
        raise BundleError(msg)
    if not np.isfinite(heights).all():
        msg = f"{src.name}: heights has {int((~np.isfinite(heights)).sum())} values that are not finite (voids?)"
        raise BundleError(msg)
    if origin_xy.shape != (2,) or not np.isfinite(origin_xy).all():
        msg = f"{src.name}: origin_xy must be 2 finite numbers (x, y metres), got {origin_xy.tolist()!r}"
        raise BundleError(msg)
    if cell.shape != (1,) or not (math.isfinite(cell[0]) and cell[0] > 0):
        msg = f"{src.name}: cell_size must be one positive number of metres, got {cell.tolist()!r}"
        raise BundleError(msg)
    return heights, (float(origin_xy[0]), float(origin_xy[1])), float(cell[0])


def _course(track: Track, window_s: float = 1.0, min_move_m: float = 1.0) -> F64:
    """(N,) course over ground in degrees (clockwise from north) from the fixes ``window_s`` around
    each sample; samples where the drone moved less than ``min_move_m`` keep the last course."""
    t = np.where(np.isfinite(track.t_video), track.t_video, track.stamp_ns / 1e9)
    ok = np.flatnonzero(track.has_fix & np.isfinite(t))
    out = np.full(len(track), np.nan)
    if ok.size < 2:
        return out
    origin = GeoOrigin(float(track.lat[ok[0]]), float(track.lon[ok[0]]))
    xy = origin.to_enu(track.lat[ok], track.lon[ok], np.zeros(ok.size))[:, :2]
    tk = t[ok]
    lo = np.searchsorted(tk, tk - window_s, side="left")
    hi = np.minimum(np.searchsorted(tk, tk + window_s, side="right") - 1, ok.size - 1)
    d = xy[hi] - xy[lo]
    moving = np.hypot(d[:, 0], d[:, 1]) >= min_move_m
    course = np.where(moving, np.degrees(np.arctan2(d[:, 0], d[:, 1])), np.nan)
    valid = np.flatnonzero(np.isfinite(course))
    if valid.size == 0:
        return out
    idx = np.maximum.accumulate(np.where(np.isfinite(course), np.arange(course.size), -1))
    idx[idx < 0] = valid[0]  # before the first move: the first course
    out[ok] = course[idx]
    return out


def _fill_attitude(track: Track, opts: MakeOptions, notes: list[str]) -> Track | None:
    """``track`` with ``gimbal_pitch`` / ``gimbal_yaw`` (or the course) where it has no attitude;
    None when nothing is filled."""
    if opts.gimbal_pitch is None:
        if opts.gimbal_yaw is not None:
            msg = "--gimbal-yaw needs --gimbal-pitch"
            raise BundleError(msg)
        return None
    missing = ~(np.isfinite(track.yaw) & np.isfinite(track.pitch))
    if not missing.any():
        notes.append("--gimbal-pitch ignored: every sample has the gimbal's own angles")
        return None
    if opts.gimbal_yaw is not None:
        yaw = np.full(len(track), float(opts.gimbal_yaw))
        how = f"yaw {opts.gimbal_yaw:g}"
    else:
        yaw = _course(track)
        how = "yaw = the course over ground (the camera taken to look along the flight direction)"
        if not np.isfinite(yaw[missing]).any():
            msg = "the drone never moved: the course gives no yaw; give --gimbal-yaw"
            raise BundleError(msg)
    if track.clock is Clock.LOCAL:
        msg = "filling the attitude writes a generic CSV, whose stamps are UTC: give --utc-offset"
        raise BundleError(msg)
    notes.append(
        f"{int(missing.sum())} of {len(track)} samples had no gimbal angles: pitch {opts.gimbal_pitch:g}, roll 0, {how}"
    )
    return dataclasses.replace(
        track,
        yaw=np.where(missing, yaw, track.yaw),
        pitch=np.where(missing, float(opts.gimbal_pitch), track.pitch),
        roll=np.where(missing, 0.0, np.where(np.isfinite(track.roll), track.roll, 0.0)),
    )


def _place_video(src: Path, dst: Path, mode: str) -> str:
    if mode not in ("hardlink", "copy", "symlink"):
        msg = f"video_mode must be hardlink, copy or symlink, got {mode!r}"
        raise BundleError(msg)
    if mode == "symlink":
        dst.symlink_to(src.resolve())
        return "symlink"
    if mode == "hardlink":
        try:
            os.link(src, dst)
            return "hardlink"
        except OSError as err:
            log.info("cannot hard-link %s (%s): copying", src, err)
    shutil.copy2(src, dst)
    return "copy"


def _telemetry_key(track: Track) -> str:
    return {"dji_srt": "srt", "generic_csv": "csv"}.get(track.format.value, "log")


def _check_options(opts: MakeOptions) -> None:
    """:class:`BundleError` naming the flag and its value for an option no bundle can have, before
    any input is read or anything written (a NaN clock offset went into bundle.json, --resolution 0
    was taken as 1, --geoid-n nan was reported as "origin h", a NaN pitch was written as every
    sample's)."""
    try:
        check_name("drone", opts.drone)
    except KeyExprError as err:
        msg = f"--drone: {err}"
        raise BundleError(msg) from None

    def finite(flag: str, value: float | None, unit: str) -> None:
        if value is not None and not math.isfinite(value):
            msg = f"{flag} must be a finite number of {unit}, got {value!r}"
            raise BundleError(msg)

    for flag, value in (("--focal35", opts.focal35_mm), ("--resolution", opts.resolution_m),
                        ("--extent", opts.extent_m)):  # fmt: skip
        if value is not None and not (math.isfinite(value) and value > 0):
            unit = "millimetres" if flag == "--focal35" else "metres"
            msg = f"{flag} must be a positive number of {unit}, got {value!r}"
            raise BundleError(msg)
    finite("--geoid-n", opts.geoid_n, "metres")
    finite("--ground-h", opts.ground_h, "metres")
    finite("--clock-offset", opts.clock_offset_s, "seconds")
    finite("--gimbal-yaw", opts.gimbal_yaw, "degrees")
    if opts.gimbal_pitch is not None and not -90.0 <= opts.gimbal_pitch <= 90.0:
        msg = f"--gimbal-pitch must be within -90 (nadir) to 90 degrees, got {opts.gimbal_pitch!r}"
        raise BundleError(msg)
    if opts.video_start_ns is not None and not 0 <= opts.video_start_ns < 2**63:
        msg = f"--video-start must be within 1970 and 2262 (int64 ns since the epoch), got {opts.video_start_ns!r} ns"
        raise BundleError(msg)
    if why := output_folder_problem(opts.out):  # mkdir said "[Errno 17] File exists" after the terrain
        msg = f"--out {str(opts.out)!r}: {why}"
        raise BundleError(msg)
    for p, what in ((opts.video, "video"), (opts.telemetry, "telemetry")):
        if p.is_dir():
            msg = f"the {what} file {p} is a folder"
            raise BundleError(msg)
        if not p.is_file():
            msg = f"the {what} file {p} does not exist"
            raise BundleError(msg)
    if _still_image(opts.video):
        msg = f"--video {opts.video}: a still image, not a video (give the flight's video file)"
        raise BundleError(msg)


def _still_image(path: Path) -> bool:
    """Whether ``path`` holds a picture rather than a video: OpenCV decodes it as an image (by its
    content, whatever its name) and its video reader finds one frame in it, where FFmpeg's image2
    reader makes a one-frame video at 25 fps of any picture, a frame rate and a time no camera gave.
    A file of more frames (an MJPEG stream: JPEGs one after another) is left to the video reader; a
    real one-frame video file is no image, and is taken: its container gives its frame rate."""
    if not cv2.haveImageReader(str(path)):
        return False
    cap = cv2.VideoCapture(str(path))
    try:
        frames = 0
        while frames < 2 and cap.grab():
            frames += 1
    finally:
        cap.release()
    return frames < 2


def make_bundle(opts: MakeOptions) -> dict[str, Any]:
    """Write the bundle of ``opts`` into ``opts.out``; its ``bundle.json`` content. Nothing in
    ``opts.out`` is touched (a bundle there replaced with ``force``) unless every input was read and
    the terrain made."""
    out = opts.out
    _check_options(opts)
    if (out / "bundle.json").exists() and not opts.force:
        msg = f"{out} already holds a bundle (bundle.json); pass --force to replace it"
        raise BundleError(msg)
    notes: list[str] = []
    video = probe_video(opts.video)
    track = read_track(opts.telemetry, utc_offset_s=opts.utc_offset_s)
    notes += [f"{opts.telemetry.name}: {w}" for w in track.warnings]
    start_ns, start_from = _video_start(track, opts, notes)
    camera = _camera(track, video, opts, notes)
    hts = _heights(track, opts, notes)
    filled = _fill_attitude(track, opts, notes)
    video_name = "video" + opts.video.suffix
    tel_name = "telemetry" + opts.telemetry.suffix
    inputs = {opts.video.resolve(), opts.telemetry.resolve()}
    if opts.terrain != "flat":
        inputs.add(Path(opts.terrain).resolve())
    written = (video_name, tel_name, "telemetry.csv", "original" + opts.telemetry.suffix, "terrain.npz", "terrain.bt")
    if inputs & {(out / n).resolve() for n in written}:
        msg = f"an input file is one of the files the bundle in {out} would replace: give another --out"
        raise BundleError(msg)
    # files of those names with no bundle.json naming them (a run cut short, the user's own): until
    # 2026-12-24 a video.mp4 there was overwritten without a word (hardlink, copy) or a
    # FileExistsError traceback (symlink)
    in_way = [n for n in dict.fromkeys(written) if (out / n).exists() or (out / n).is_symlink()]
    if in_way and not opts.force:
        msg = f"--out {out} already holds {', '.join(in_way)} (no bundle names them): pass --force to replace them"
        raise BundleError(msg)
    terrain, write_terrain = _terrain(track, hts, opts, notes)  # before anything in --out is touched
    out.mkdir(parents=True, exist_ok=True)
    remove_bundle(out, written)  # the old bundle's bundle.json first, then the files it names, and ours
    write_terrain(out)
    placed = _place_video(opts.video, out / video_name, opts.video_mode)
    tel_meta: dict[str, Any] = {"format": track.format.value, "source": str(opts.telemetry)}
    if filled is None:
        shutil.copy2(opts.telemetry, out / tel_name)
        tel_meta[_telemetry_key(track)] = tel_name
    else:  # the replay reads the derived CSV; the original stays beside it
        from .telemetry import write_generic_csv

        write_generic_csv(filled, out / "telemetry.csv")
        original = "original" + opts.telemetry.suffix
        shutil.copy2(opts.telemetry, out / original)
        tel_meta.update(
            csv="telemetry.csv", format="generic_csv", original=original, original_format=track.format.value
        )
    first = _fixes_enu(track, hts)[0]
    o = hts.origin
    meta: dict[str, Any] = {
        "format": "semmap-bundle",
        "version": BUNDLE_VERSION,
        "drone": opts.drone,
        "origin": {
            "lat": o.lat,
            "lon": o.lon,
            "h": o.h,
            "geoid_undulation": o.geoid_undulation,
            "geoid_undulation_given": hts.geoid_given,
        },
        "camera": camera,
        "video": video_name,
        "video_source": {"path": str(opts.video), "placed": placed},
        "fps": video.fps,
        "frames": video.frames,
        "video_start_ns": start_ns,
        "video_start_utc": _iso(start_ns),
        "telemetry": tel_meta,
        "clock": {
            "offset_s": float(opts.clock_offset_s),
            "utc_offset_s": opts.utc_offset_s,
            "telemetry_clock": track.clock.value,
            "video_start_from": start_from,
        },
        "terrain": terrain,
        "takeoff": {"x": float(first[0]), "y": float(first[1]), "z": hts.takeoff_h - o.h, "h_ellipsoid": hts.takeoff_h},
        "made_by": "semmap bundle make",
        "warnings": notes,
    }
    write_atomic(out / "bundle.json", json.dumps(meta, indent=1))
    for n in notes:
        log.warning("%s", n)
    return meta


def grid_summary(grid: VoxelGrid) -> dict[str, Any]:
    """Resolution and metric box of a grid (for reports)."""
    lo, hi = grid.lower, grid.upper
    return {
        "resolution": grid.resolution,
        "x": [float(lo[0]), float(hi[0])],
        "y": [float(lo[1]), float(hi[1])],
        "z": [float(lo[2]), float(hi[2])],
        "occupied": grid.n_occupied,
    }
