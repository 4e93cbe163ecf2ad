"""`semmap bundle check DIR`: what a flight bundle holds, and what is missing or suspicious.

Every part is opened the way the services open it (``load_bundle``, OpenCV, ``read_track``, the
terrain readers) and checked against the others: do the video's frames and fps match
``bundle.json``; how many frames have telemetry on both sides once placed on one clock (frames at
``video_start_ns + i / fps + clock.offset_s``, samples at their ``stamp_ns`` made UTC by
``clock.utc_offset_s``, or at ``video_start_ns + t_video``); does the camera fit the frames; is the
flight inside the terrain grid and above its ground; is the geoid undulation known for ``amsl``
heights. Findings are ``error`` (the bundle cannot be processed: ``semmap bundle check`` exits 1),
``warning`` (it can, but the map may be wrong) or ``info``.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from .bundle import Bundle, BundleError, load_bundle
from .telemetry import Clock, TelemetryError, Track, apply_utc_offset, read_track

__all__ = ["CheckReport", "Finding", "Pair", "Span", "check_bundle"]

_MAX_GAP_S = 1.0  # the projector's default max_gap_s


class Pair(NamedTuple):
    """Two numbers that go together (a size, a field of view, a count of a total), shown as
    ``a x b`` (``a/b`` with ``sep="/"``) in the text and as ``[a, b]`` in the JSON."""

    a: float
    b: float
    sep: str = " x "
    digits: str = "g"

    def __str__(self) -> str:
        return f"{self.a:{self.digits}}{self.sep}{self.b:{self.digits}}"

    def json(self) -> list[float]:
        return [self.a, self.b]


class Span(NamedTuple):
    """A range of values, ``lo..hi`` in the text and ``[lo, hi]`` in the JSON."""

    lo: float
    hi: float
    digits: str = ".1f"

    def __str__(self) -> str:
        return f"{self.lo:{self.digits}}..{self.hi:{self.digits}}"

    def json(self) -> list[float]:
        return [self.lo, self.hi]


def _json_value(v: Any) -> Any:
    return v.json() if isinstance(v, Pair | Span) else v


@dataclass(frozen=True)
class Finding:
    level: str  # error | warning | info
    part: str
    text: str


@dataclass
class CheckReport:
    path: Path
    parts: dict[str, dict[str, Any]] = field(default_factory=dict)
    findings: list[Finding] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not any(f.level == "error" for f in self.findings)

    def add(self, level: str, part: str, text: str) -> None:
        self.findings.append(Finding(level, part, text))

    def as_dict(self) -> dict[str, Any]:
        return {
            "bundle": str(self.path),
            "ok": self.ok,
            **{part: {k: _json_value(v) for k, v in values.items()} for part, values in self.parts.items()},
            "errors": [f"{f.part}: {f.text}" for f in self.findings if f.level == "error"],
            "warnings": [f"{f.part}: {f.text}" for f in self.findings if f.level == "warning"],
            "notes": [f"{f.part}: {f.text}" for f in self.findings if f.level == "info"],
        }

    def format(self) -> str:
        lines = [f"bundle {self.path}: {'can be processed' if self.ok else 'CANNOT be processed'}"]
        for part, values in self.parts.items():
            lines.append(f"{part}:")
            for k, v in values.items():
                shown = f"{v:.6g}" if isinstance(v, float) else str(v)
                lines.append(f"  {k:22s} {shown}")
        for level in ("error", "warning", "info"):
            for f in self.findings:
                if f.level == level:
                    lines.append(f"{level.upper():7s} {f.part}: {f.text}")
        return "\n".join(lines)


def _iso(ns: int) -> str:
    return dt.datetime.fromtimestamp(ns / 1e9, tz=dt.UTC).isoformat(timespec="milliseconds")


def _video(b: Bundle, rep: CheckReport) -> tuple[int, int] | None:
    part: dict[str, Any] = {
        "file": b.video.name,
        "frames": b.frames,
        "fps": b.fps,
        "duration_s": b.frames / b.fps,
        "start_utc": _iso(b.video_start_ns),
    }
    rep.parts["video"] = part
    if b.frames_dir:
        n = sum(1 for p in b.video.iterdir() if p.is_file())
        part["frames_found"] = n
        img = next((cv2.imread(str(p)) for p in sorted(b.video.iterdir()) if p.is_file()), None)
        size = None if img is None else (int(img.shape[1]), int(img.shape[0]))
    else:
        cap = cv2.VideoCapture(str(b.video))
        try:
            if not cap.isOpened():
                rep.add("error", "video", f"OpenCV cannot open {b.video.name}")
                return None
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            fps = float(cap.get(cv2.CAP_PROP_FPS))
            ok, img = cap.read()
            size = (int(img.shape[1]), int(img.shape[0])) if ok else None
        finally:
            cap.release()
        part["frames_found"] = n
        part["fps_found"] = fps
        if math.isfinite(fps) and fps > 0 and abs(fps - b.fps) > 0.01 * b.fps:
            rep.add(
                "warning", "video", f"the file plays at {fps:g} fps, bundle.json says {b.fps:g}: frame times are wrong"
            )
    if size is None:
        rep.add("error", "video", f"{b.video.name}: no frame decodes")
        return None
    part["size"] = Pair(size[0], size[1], "x")
    if n and n != b.frames:
        rep.add("warning", "video", f"{n} frames found, bundle.json says {b.frames}")
    return size


def _telemetry(b: Bundle, rep: CheckReport) -> Track | None:
    part: dict[str, Any] = {"file": b.telemetry.name}
    rep.parts["telemetry"] = part
    try:
        track = read_track(b.telemetry)
    except (TelemetryError, OSError) as err:
        rep.add("error", "telemetry", str(err))
        return None
    if track.clock is Clock.LOCAL and b.utc_offset_s is not None:
        track = apply_utc_offset(track, b.utc_offset_s)
    part.update(
        {
            "format": track.format.value,
            "rows": len(track),
            "fixes": int(track.has_fix.sum()),
            "alt_ref": track.alt_ref.value,
            "clock": track.clock.value,
            "utc_offset_s": b.utc_offset_s,
            "attitude_of": track.attitude_of,
        }
    )
    stamps = track.stamp_ns[track.stamp_ns >= 0]
    if stamps.size:
        part["first_utc" if track.clock is Clock.UTC else "first"] = _iso(int(stamps.min()))
        part["span_s"] = float(stamps.max() - stamps.min()) / 1e9
    f35 = track.focal_mm35[np.isfinite(track.focal_mm35)]
    if f35.size:
        part["focal_mm35"] = float(np.median(f35))  # what bundle make takes for the camera
        if f35.max() > f35.min():  # a zooming flight
            part["focal_mm35_min"], part["focal_mm35_max"] = float(f35.min()), float(f35.max())
    gimbal = np.isfinite(track.yaw) & np.isfinite(track.pitch)
    part["attitudes"] = int(gimbal.sum())
    for w in track.warnings:
        rep.add("warning", "telemetry", w)
    if track.clock is Clock.LOCAL:
        rep.add(
            "warning",
            "telemetry",
            "the telemetry clock is the aircraft's local time without a zone and the "
            "bundle has no clock.utc_offset_s: frames and telemetry agree, but their times are not UTC",
        )
    if not gimbal.any():
        rep.add("error", "telemetry", "no sample has a camera attitude (yaw and pitch)")
    if track.attitude_of == "body":
        rep.add(
            "warning",
            "telemetry",
            "the attitudes are the vehicle body's, not a gimbal's: right only for a "
            "camera fixed to the body looking forward",
        )
    return track


def _timing(b: Bundle, track: Track, rep: CheckReport) -> None:
    """How many frames the projector can place: telemetry on both sides within the max gap."""
    # the replay's placement (services/sources/replay.py::telemetry_messages): a sample at its
    # stamp_ns, or at video_start_ns + t_video where it has none
    when = np.where(
        track.stamp_ns >= 0,
        track.stamp_ns,
        b.video_start_ns + np.round(np.nan_to_num(track.t_video) * 1e9).astype(np.int64),
    )
    known = (track.stamp_ns >= 0) | np.isfinite(track.t_video)
    fix = known & track.has_fix & np.isfinite(track.alt)
    att = known & np.isfinite(track.yaw) & np.isfinite(track.pitch)
    gps, gim = np.sort(when[fix]), np.sort(when[att])
    frames = b.video_start_ns + np.round(np.arange(b.frames) / b.fps * 1e9).astype(np.int64)
    t = frames + round(b.clock_offset_s * 1e9)
    gap = round(_MAX_GAP_S * 1e9)

    def placed(series: NDArray[np.int64]) -> NDArray[np.bool_]:
        if series.size == 0:
            return np.zeros(t.shape, dtype=bool)
        k = np.searchsorted(series, t, side="left")
        exact = (k < series.size) & (series[np.minimum(k, series.size - 1)] == t)
        inside = (k > 0) & (k < series.size)
        span = np.where(inside, series[np.minimum(k, series.size - 1)] - series[np.maximum(k - 1, 0)], gap + 1)
        return np.asarray(exact | (inside & (span <= gap)), dtype=bool)

    ok = placed(gps) & placed(gim)
    part = {"clock_offset_s": b.clock_offset_s, "frames_placed": int(ok.sum()), "frames": b.frames}
    _srt_span(b, track, rep)
    if gps.size:
        part["telemetry_from_s"] = float(gps.min() - b.video_start_ns) / 1e9
        part["telemetry_to_s"] = float(gps.max() - b.video_start_ns) / 1e9
    rep.parts["timing"] = part
    if not ok.any():
        rep.add(
            "error",
            "timing",
            "no frame has telemetry on both sides within 1 s: the clocks do not meet "
            "(check video_start_ns, clock.offset_s and clock.utc_offset_s)",
        )
    elif not ok.all():
        bad = np.flatnonzero(~ok)
        rep.add(
            "warning",
            "timing",
            f"{bad.size} of {b.frames} frames have no telemetry around them (frames "
            f"{bad[0]}..{bad[-1]}); the projector drops them",
        )


def _srt_span(b: Bundle, track: Track, rep: CheckReport) -> None:
    """An SRT is written with its video, a block per frame (or per second, before 2018): the video
    time its blocks cover is the video's duration. Where they differ, the video was cut, retimed or
    is another clip's, and frames get the telemetry of other moments."""
    tel = b.meta.get("telemetry")
    original = tel.get("original_format") if isinstance(tel, dict) else None
    if "dji_srt" not in (track.format.value, original):  # or the CSV made from one (--gimbal-pitch)
        return
    t = np.sort(track.t_video[np.isfinite(track.t_video)])
    if t.size < 2:
        return
    step = float(t[-1] - t[0]) / (t.size - 1)  # the mean: timecodes are rounded to the millisecond
    srt_s, video_s = float(t[-1]) + step, b.frames / b.fps
    if abs(srt_s - video_s) > max(1.5 * step, 0.01 * srt_s):
        rate = f", {1.0 / step:.3g} a second" if step > 0 else ""
        rep.add(
            "warning",
            "timing",
            f"the SRT covers {srt_s:.3f} s of video ({t.size} blocks{rate}), the video lasts {video_s:.3f} s "
            f"({b.frames} frames at {b.fps:g} fps): is it this SRT's video, uncut and at its recorded frame rate?",
        )


def _camera(b: Bundle, size: tuple[int, int] | None, rep: CheckReport) -> None:
    from .camera import CameraError, camera_for_frame

    c = b.camera
    part: dict[str, Any] = {
        "size": Pair(c.width, c.height, "x"),
        "focal_mm": c.focal_mm,
        "sensor_mm": Pair(c.sensor_w_mm, c.sensor_h_mm),
    }
    meta = b.meta.get("camera", {})
    if meta.get("model"):
        part["model"] = meta["model"]
    if meta.get("source"):
        part["source"] = meta["source"]
    rep.parts["camera"] = part
    try:
        cam = camera_for_frame(c, *(size or (c.width, c.height)))
    except (CameraError, ValueError) as err:
        rep.add("error", "camera", str(err))
        return
    part["fx_px"] = cam.fx
    hfov, vfov = cam.fov_deg()
    part["fov_deg"] = Pair(hfov, vfov, digits=".1f")
    part["focal_mm35"] = cam.focal35()
    if size is not None and abs(size[0] / size[1] - c.width / c.height) > 0.01:
        rep.add(
            "warning",
            "camera",
            f"the camera is {c.width}x{c.height}, the frames {size[0]}x{size[1]}: "
            "another aspect ratio (a crop the intrinsics do not know?)",
        )


def _origin(b: Bundle, track: Track | None, rep: CheckReport) -> None:
    o = b.origin
    meta = b.meta.get("origin", {})
    rep.parts["origin"] = {"lat": o.lat, "lon": o.lon, "h_ellipsoid": o.h, "geoid_undulation": o.geoid_undulation}
    if track is not None and track.alt_ref.value == "amsl" and meta.get("geoid_undulation_given") is False:
        rep.add(
            "warning",
            "origin",
            "heights are above sea level and the geoid undulation was not given (N = 0): "
            "ellipsoidal heights are off by N (remake with --geoid-n)",
        )


def _terrain(b: Bundle, track: Track | None, rep: CheckReport) -> None:
    from .voxels import load_npz, raycast, read_bt

    if b.terrain is None:
        rep.parts["terrain"] = {
            "kind": "none: flat ground at the first fix's take-off height (the projector's default)"
        }
        return
    try:
        grid = read_bt(b.terrain, keep_free=False) if b.terrain.suffix.lower() == ".bt" else load_npz(b.terrain)
    except (ValueError, OSError) as err:
        rep.add("error", "terrain", f"{b.terrain.name}: {err}")
        return
    lo, hi = grid.lower, grid.upper
    tmeta = b.meta.get("terrain", {}) if isinstance(b.meta.get("terrain"), dict) else {}
    part: dict[str, Any] = {
        "file": b.terrain.name,
        "kind": tmeta.get("kind", "grid"),
        "resolution_m": grid.resolution,
        "x_m": Span(float(lo[0]), float(hi[0]), ".0f"),
        "y_m": Span(float(lo[1]), float(hi[1]), ".0f"),
        "z_m": Span(float(lo[2]), float(hi[2])),
        "occupied_voxels": grid.n_occupied,
    }
    rep.parts["terrain"] = part
    if tmeta.get("origin_given") is False:
        rep.add(
            "warning",
            "terrain",
            f"{b.terrain.name} is in a local frame and no --origin was given: it is placed about the first "
            "fix's take-off point, off by the distance from there to its true origin (remake with --origin)",
        )
    if track is None or not track.has_fix.any():
        return
    ok = track.has_fix & np.isfinite(track.alt)
    takeoff = b.meta.get("takeoff", {}).get("h_ellipsoid")
    try:
        h = b.origin.height_to_ellipsoid(track.alt[ok], track.alt_ref, takeoff_h=takeoff)
    except ValueError as err:
        rep.add("error", "terrain", f"camera heights: {err}")
        return
    pos = b.origin.to_enu(track.lat[ok], track.lon[ok], h)
    inside = np.all((pos[:, :2] >= lo[:2]) & (pos[:, :2] <= hi[:2]), axis=1)
    part["fixes_over_terrain"] = Pair(int(inside.sum()), len(pos), "/")
    if not inside.any():
        rep.add("error", "terrain", "no fix of the flight lies over the terrain grid (wrong origin?)")
        return
    if not inside.all():
        rep.add("warning", "terrain", f"{int((~inside).sum())} fixes lie outside the terrain grid")
    sel = pos[inside][:: max(1, int(inside.sum()) // 200)]
    start = sel.copy()
    start[:, 2] = np.minimum(hi[2] - 1e-3, np.maximum(sel[:, 2], lo[2] + 1e-3))
    pts, hit = raycast(grid, start, np.tile([0.0, 0.0, -1.0], (len(sel), 1)), float(hi[2] - lo[2]) + 1.0)
    above = sel[hit, 2] - pts[hit, 2]
    if hit.any():
        part["height_above_ground_m"] = Span(float(above.min()), float(above.max()))
        below = int((above < 0.5 * grid.resolution).sum())
        inside_ground = int((sel[hit, 2] <= lo[2]).sum())
        if below or inside_ground:
            rep.add(
                "warning",
                "terrain",
                f"the camera is at or below the terrain at {below} of {len(sel)} sampled "
                "fixes: the heights disagree (geoid undulation? DJI abs_alt?)",
            )
    if (~hit).any():
        rep.add("warning", "terrain", f"no ground under {int((~hit).sum())} of {len(sel)} sampled fixes")


def _overview(b: Bundle, rep: CheckReport) -> None:
    """The overview picture the previews are drawn over, decoded as they decode it: one that does not
    decode, or comes without the extent that places it, is a warning (the previews go on without it)."""
    if b.overview is None:
        return
    name, ext = b.overview.name, b.overview_extent
    img = cv2.imread(str(b.overview), cv2.IMREAD_COLOR)
    if img is None:
        rep.add("warning", "overview", f"{name} does not decode as an image (damaged?): previews go without it")
        return
    rep.parts["overview"] = {"file": name, "size": Pair(img.shape[1], img.shape[0], "x")}
    if ext is not None:
        rep.parts["overview"].update(x_m=Span(ext[0], ext[1]), y_m=Span(ext[2], ext[3]))
    else:
        rep.add("warning", "overview", f"{name} without an overview_extent to place it: previews go without it")


_MAX_TIMED_FRAMES = 2**31


def check_bundle(path: str | Path) -> CheckReport:
    """Open every part of the bundle in ``path`` and report what it holds and what is wrong."""
    rep = CheckReport(Path(path))
    try:
        b = load_bundle(path)
    except (BundleError, ValueError) as err:
        rep.add("error", "bundle", str(err))
        return rep
    rep.parts["bundle"] = {
        "drone": b.drone,
        "version": b.meta.get("version"),
        "made_by": b.meta.get("made_by", "semmap simulate" if "scene" in b.meta else "?"),
    }
    size = _video(b, rep)
    track = _telemetry(b, rep)
    if track is not None and b.frames > _MAX_TIMED_FRAMES:  # np.arange of their times: a ValueError traceback
        rep.add("error", "timing", f"{b.frames} frames is more than 2**31 (100 days at 240 fps): not timed")
    elif track is not None:
        _timing(b, track, rep)
    _camera(b, size, rep)
    _origin(b, track, rep)
    _terrain(b, track, rep)
    if b.truth is not None:
        from common.sim.score import ScoreError, read_regions

        try:  # read as `semmap process` scores it: a file it cannot read fails that after the whole run
            rep.parts["truth"] = {"file": b.truth.name, "regions": len(read_regions(b.truth))}
        except ScoreError as err:
            rep.add("error", "truth", str(err))
    else:
        rep.parts["truth"] = {"file": "none (a real flight: no score)"}
    _overview(b, rep)
    for w in b.meta.get("warnings", []) or []:
        rep.add("info", "made", str(w))
    return rep
