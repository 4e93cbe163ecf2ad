"""`semmap simulate`: render a flight over a scene and write a flight bundle (DESIGN.md).

The bundle: ``bundle.json``; ``video.mp4`` (or ``frames/NNNNNN.jpg``); telemetry as a generic CSV
(``telemetry.csv``) and as a DJI subtitle file of the 2021+ generation (``video.SRT``, one block per
frame with ``FrameCnt``, the aircraft's local clock, ``focal_len``, ``latitude``/``longitude``,
``rel_alt``/``abs_alt`` and ``gb_yaw``/``gb_pitch``/``gb_roll``); the terrain as ``terrain.npz`` and
OctoMap ``terrain.bt``; ``truth.geojson`` (crowd polygons, WGS84); ``overview.png``. A folder that
is not empty is refused unless ``force``: then the older bundle goes first, its ``bundle.json`` before
the files it names, and the new ``bundle.json`` comes last: a run cut short leaves no bundle, and the
new bundle holds no file of the old one (a ``frames/`` of more frames, a video of another name).
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from shapely.geometry import mapping
from tqdm import tqdm

from common.bundle import BUNDLE_VERSION, remove_bundle
from common.camera import NOMINAL_SENSOR_ASPECT, Camera, gimbal_to_cam2world
from common.files import atomic_path, output_folder_problem, write_atomic
from common.geopolygons import enu_to_lonlat
from common.keys import check_name
from common.telemetry.csv import GENERIC_COLUMNS
from common.voxels import heightmap_ground, save_npz, write_bt

from .flight import FlightPlan, Telemetry, cover_frames, fly, frame_times, sample_telemetry
from .overview import camera_footprint, draw_overview
from .render import Renderer
from .scene import Scene, build_scene

__all__ = ["BUNDLE_VERSION", "SimResult", "simulate", "write_srt", "write_telemetry_csv"]

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]
#: What :func:`simulate` writes into its folder besides ``bundle.json`` (``frames/``: the frames folder)
WRITTEN = ("video.mp4", "frames/", "telemetry.csv", "video.SRT", "terrain.npz", "terrain.bt", "truth.geojson",
           "overview.png")  # fmt: skip
LOCAL_UTC_OFFSET_H = 3  # the aircraft clock of the synthetic flights (Greek summer time, no zone written)


@dataclass(frozen=True)
class SimResult:
    out: Path
    frames: int
    seconds: float
    scene: Scene


def default_camera(width: int = 1280, height: int = 720) -> tuple[Camera, dict[str, float]]:
    """A 1/1.3" 16:9 camera, 6.72 mm lens (about 26 mm equivalent), like current DJI drones."""
    spec = {"focal_mm": 6.72, "sensor_w_mm": 9.6, "sensor_h_mm": 5.4}
    cam = Camera.from_sensor(spec["focal_mm"], spec["sensor_w_mm"], spec["sensor_h_mm"], width, height)
    return cam, spec


def _write_image(path: Path, img: NDArray[np.uint8], params: tuple[int, ...] = ()) -> None:
    """``img`` encoded as ``path``'s suffix says, written whole to ``path`` (:func:`write_atomic`,
    not fsynced: a run cut short leaves no ``bundle.json`` in any case); an error naming ``path``
    when it cannot be. (Until 2026-12-24 ``cv2.imwrite``, whose False on a full disk or a bad path
    nobody read: the run went on to a bundle naming frames that were not there.)"""
    ok, buf = cv2.imencode(path.suffix, img, list(params))
    if not ok:
        msg = f"could not encode {path} as {path.suffix}"
        raise RuntimeError(msg)
    try:
        write_atomic(path, buf.tobytes(), fsync=False)
    except OSError as err:
        raise OSError(err.errno, err.strerror or str(err), str(path)) from err  # the path, not the temporary


def _check_video(path: Path, frames: int) -> None:
    """An error naming ``path`` unless it reads back as a video of ``frames`` frames: OpenCV's
    ``VideoWriter.write`` says nothing of a frame it could not write (a full disk), so until
    2026-12-24 a run went on to a bundle naming a video cut short."""
    cap = cv2.VideoCapture(str(path))
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else -1
    finally:
        cap.release()
    if n != frames:
        got = "does not open as a video" if n < 0 else f"holds {n} frames"
        msg = f"{path} {got}, not the {frames} rendered (a full disk?)"
        raise RuntimeError(msg)


def write_truth(scene: Scene, path: Path) -> None:
    features = []
    for c in scene.crowds:
        geo = enu_to_lonlat(c.polygon, scene.origin, scene.height_at)
        features.append(
            {
                "type": "Feature",
                "properties": {
                    "label": "crowd",
                    "name": c.name,
                    "density_per_m2": c.density,
                    "area_m2": c.polygon.area,
                },
                "geometry": mapping(geo),
            }
        )
    write_atomic(path, json.dumps({"type": "FeatureCollection", "features": features}, indent=1))


def write_telemetry_csv(tel: Telemetry, focal35: float, path: Path) -> None:
    """The generic CSV: one row per sample, heights in metres above the WGS84 ellipsoid."""
    with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(GENERIC_COLUMNS)
        for i in range(len(tel.t_video)):
            w.writerow(
                [
                    int(tel.stamp_ns[i]),
                    f"{tel.t_video[i]:.3f}",
                    f"{tel.lat[i]:.8f}",
                    f"{tel.lon[i]:.8f}",
                    f"{tel.alt[i]:.3f}",
                    "ellipsoid",
                    f"{tel.rel_alt[i]:.3f}",
                    f"{tel.yaw[i]:.2f}",
                    f"{tel.pitch[i]:.2f}",
                    f"{tel.roll[i]:.2f}",
                    f"{focal35:.2f}",
                ]
            )


def _timecode(t: float) -> str:
    ms = round(t * 1000)
    h, rem = divmod(ms, 3_600_000)
    m, rem = divmod(rem, 60_000)
    s, ms = divmod(rem, 1000)
    return f"{h:02d}:{m:02d}:{s:02d},{ms:03d}"


def write_srt(tel: Telemetry, fps: float, n_frames: int, focal35: float, geoid_n: float, path: Path) -> None:
    """A DJI-style SRT (2021+ generation) with one block per video frame, values from the telemetry."""
    t = frame_times(n_frames, fps)
    yr = np.radians(tel.yaw)
    yaw = np.degrees(np.arctan2(np.interp(t, tel.t_video, np.sin(yr)), np.interp(t, tel.t_video, np.cos(yr))))
    vals = {k: np.interp(t, tel.t_video, getattr(tel, k)) for k in ("lat", "lon", "alt", "rel_alt", "pitch", "roll")}
    stamp = np.interp(t, tel.t_video, tel.stamp_ns.astype(np.float64))
    diff_ms = round(1000 / fps)
    lines = []
    for i in range(n_frames):
        local = dt.datetime.fromtimestamp(stamp[i] / 1e9, tz=dt.UTC) + dt.timedelta(hours=LOCAL_UTC_OFFSET_H)
        clock = local.strftime("%Y-%m-%d %H:%M:%S.") + f"{local.microsecond // 1000:03d}"
        lines += [
            str(i + 1),
            f"{_timecode(t[i])} --> {_timecode(t[i] + 1 / fps)}",
            f'<font size="28">FrameCnt: {i + 1}, DiffTime: {diff_ms}ms',
            clock,
            f"[iso: 100] [shutter: 1/1000.0] [fnum: 1.7] [ev: 0] [color_md: default] [focal_len: {focal35:.2f}] "
            f"[dzoom_ratio: 1.00], [latitude: {vals['lat'][i]:.6f}] [longitude: {vals['lon'][i]:.6f}] "
            f"[rel_alt: {vals['rel_alt'][i]:.3f} abs_alt: {vals['alt'][i] - geoid_n:.3f}] "
            f"[gb_yaw: {yaw[i]:.1f} gb_pitch: {vals['pitch'][i]:.1f} gb_roll: {vals['roll'][i]:.1f}] </font>",
            "",
        ]
    write_atomic(path, "\n".join(lines))


#: The longest side of a simulated frame, px (8K is 7680): the renderer holds a few int64 planes of
#: the frame (a height of 1e8 px asked 238 GiB of one)
MAX_SIDE_PX = 8192


def _check_request(out: Path, frames: int, width: int, height: int, seed: int, drone: str, force: bool) -> None:
    """ValueError naming the argument and its value for a request :func:`simulate` cannot render,
    and an ``out`` that is not empty without ``force``, before anything is written."""
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0:
        msg = f"frames must be a whole number >= 0, got {frames!r}"
        raise ValueError(msg)
    for name, side in (("width", width), ("height", height)):
        if isinstance(side, bool) or not isinstance(side, int) or not 1 <= side <= MAX_SIDE_PX:
            msg = f"{name} must be a whole number of pixels within 1-{MAX_SIDE_PX}, got {side!r}"
            raise ValueError(msg)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        msg = f"seed must be a whole number >= 0, got {seed!r}"
        raise ValueError(msg)
    check_name("drone", drone)
    if why := output_folder_problem(out):  # mkdir said "[Errno 17] File exists"
        msg = f"out (--out) {str(out)!r}: {why}"
        raise ValueError(msg)
    if not force and out.is_dir() and any(out.iterdir()):  # its old files stayed beside the new ones
        held = "a bundle" if (out / "bundle.json").exists() else "files"
        msg = f"out (--out) {str(out)!r} is not empty (it holds {held}): give a new folder, or --force to replace it"
        raise ValueError(msg)


def simulate(
    out: Path,
    *,
    scene_name: str = "square",
    seed: int = 0,
    frames: int = 200,
    width: int = 1280,
    height: int = 720,
    plan: FlightPlan | None = None,
    frames_dir: bool = False,
    drone: str = "sim1",
    progress: bool = True,
    force: bool = False,
) -> SimResult:
    """Render ``frames`` frames of a flight over a preset scene and write the bundle into ``out``;
    ``frames=0``: as many as a ``cover`` flight takes over the scene (:func:`cover_frames`).
    ``out`` must be new or empty unless ``force``, which replaces the bundle there
    (:func:`~common.bundle.remove_bundle`: its files and :data:`WRITTEN`; nothing else)."""
    import time

    t0 = time.perf_counter()
    plan = plan or FlightPlan(pattern="orbit" if scene_name == "festival" else "lawnmower")
    _check_request(out, frames, width, height, seed, drone, force)
    if frames == 0 and plan.pattern != "cover":
        msg = f"frames=0 (as many as the flight takes) needs the cover pattern, got pattern={plan.pattern!r}"
        raise ValueError(msg)
    out.mkdir(parents=True, exist_ok=True)
    remove_bundle(out, also=WRITTEN)  # with force: bundle.json first, it would name files being rewritten
    scene = build_scene(scene_name, seed)
    frames = frames or cover_frames(scene, plan)
    cam, spec = default_camera(width, height)
    traj = fly(scene, plan, frames)
    duration = frames / plan.fps
    tel = sample_telemetry(scene, traj, plan, duration + 1.0, seed)
    renderer = Renderer(scene, cam)
    ft = frame_times(frames, plan.fps)
    poses = traj.at(ft)
    writer = None
    if frames_dir:
        (out / "frames").mkdir(exist_ok=True)
    else:
        writer = cv2.VideoWriter(str(out / "video.mp4"), cv2.VideoWriter.fourcc(*"mp4v"), plan.fps, (width, height))
        if not writer.isOpened():
            msg = f"could not open a video writer for {out / 'video.mp4'} (no mp4v encoder?)"
            raise RuntimeError(msg)
    footprints = []
    for i in tqdm(range(frames), desc="render", unit="frame", disable=not progress):
        rot = gimbal_to_cam2world(float(poses.yaw[i]), float(poses.pitch[i]), float(poses.roll[i]))
        img = renderer.render(poses.pos[i], rot)
        if writer is not None:
            writer.write(img)
        else:
            _write_image(out / "frames" / f"{i:06d}.jpg", img, (cv2.IMWRITE_JPEG_QUALITY, 92))
        if i % max(frames // 12, 1) == 0:
            fp = camera_footprint(scene, cam, poses.pos[i], rot)
            if fp is not None:
                footprints.append(fp)
    if writer is not None:
        writer.release()
        _check_video(out / "video.mp4", frames)
    focal35 = cam.focal35()  # of the frame
    # the telemetry's focal_len as a drone writes it: its lens's nominal equivalent, of a 4:3 sensor
    nominal35 = cam.focal35(NOMINAL_SENSOR_ASPECT)
    write_telemetry_csv(tel, nominal35, out / "telemetry.csv")
    write_srt(tel, plan.fps, frames, nominal35, scene.origin.geoid_undulation, out / "video.SRT")
    z_top = float(scene.heights.max()) + plan.altitude + 20.0
    grid = heightmap_ground(scene.heights, (scene.hx0, scene.hy0), scene.cell, 0.5, z_top=z_top)
    save_npz(grid, out / "terrain.npz")
    write_bt(grid, out / "terrain.bt")
    write_truth(scene, out / "truth.geojson")
    overview = draw_overview(
        scene,
        path_xy=traj.pos[:, :2],
        footprints=footprints,
        layers=[([c.polygon for c in scene.crowds], (0, 0, 255), "truth")],
    )
    _write_image(out / "overview.png", overview)
    takeoff_h = float(scene.height_at(np.array([0.0]), np.array([0.0]))[0])
    meta = {
        "format": "semmap-bundle",
        "version": BUNDLE_VERSION,
        "drone": drone,
        "origin": {
            "lat": scene.origin.lat,
            "lon": scene.origin.lon,
            "h": scene.origin.h,
            "geoid_undulation": scene.origin.geoid_undulation,
        },
        "camera": {"width": width, "height": height, **spec, "focal_mm35": focal35},
        "video": "frames/" if frames_dir else "video.mp4",
        "fps": plan.fps,
        "frames": frames,
        "video_start_ns": plan.start_ns,
        "telemetry": {"csv": "telemetry.csv", "srt": "video.SRT"},
        "terrain": {"npz": "terrain.npz", "bt": "terrain.bt", "resolution": grid.resolution, "frame": "enu"},
        "truth": "truth.geojson",
        "overview": "overview.png",
        "overview_extent": {"x": [-scene.half, scene.half], "y": [-scene.half, scene.half]},
        "clock": {"offset_s": plan.clock_offset_s, "utc_offset_s": LOCAL_UTC_OFFSET_H * 3600.0},
        "takeoff": {"x": 0.0, "y": 0.0, "z": takeoff_h, "h_ellipsoid": scene.origin.h + takeoff_h},
        "scene": {"name": scene.name, "seed": seed, "people": scene.people, "isolated_people": len(scene.isolated)},
        "flight": plan.as_dict(),
    }
    write_atomic(out / "bundle.json", json.dumps(meta, indent=1))
    return SimResult(out, frames, time.perf_counter() - t0, scene)
