"""Synthetic flights: a path (lawn-mower or orbit), the gimbal, the clocks, and noisy telemetry.

Video frames are rendered from the *true* poses at the frame times; the telemetry a drone records
(10 Hz by default) is sampled from the same trajectory, then given GPS and angle noise and a clock
offset between the telemetry clock and the video clock, as real logs have.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from .scene import Scene

__all__ = ["FlightPlan", "Telemetry", "Trajectory", "cover_frames", "fly", "frame_times", "sample_telemetry"]

F64 = NDArray[np.float64]
#: The telemetry clock's offset from the video clock a plan may have, s: a day (1e300 s overflowed
#: the int64 ns stamps into garbage; real offsets are fractions of a second to seconds).
MAX_CLOCK_OFFSET_S = 86_400.0


@dataclass(frozen=True)
class FlightPlan:
    """``altitude``: metres above the take-off ground; ``pitch``: gimbal degrees (-90 nadir);
    ``yaw``: ``follow`` (camera along the flight direction) or ``fixed`` (``fixed_yaw`` degrees);
    noise: GPS sigma (m, horizontal / vertical), angle sigma (degrees); ``clock_offset_s``: telemetry
    clock minus video clock."""

    pattern: str = "lawnmower"
    heading: str = "ns"  # cover: lines north-south ("ns") or east-west ("ew")
    altitude: float = 100.0
    speed: float = 6.0
    pitch: float = -75.0
    yaw: str = "follow"
    fixed_yaw: float = 0.0
    fps: float = 10.0
    telemetry_hz: float = 10.0
    gps_sigma_h: float = 0.5
    gps_sigma_v: float = 0.3
    angle_sigma: float = 0.3
    clock_offset_s: float = 0.12
    start_ns: int = 1_781_000_000_000_000_000  # 2026-06-09, the clock of the synthetic flight

    def __post_init__(self) -> None:
        if self.pattern not in ("lawnmower", "orbit", "cover"):
            msg = f"pattern must be 'lawnmower', 'orbit' or 'cover', got {self.pattern!r}"
            raise ValueError(msg)
        if self.heading not in ("ns", "ew"):
            msg = f"heading must be 'ns' or 'ew', got {self.heading!r}"
            raise ValueError(msg)
        if self.yaw not in ("follow", "fixed"):
            msg = f"yaw must be 'follow' or 'fixed', got {self.yaw!r}"
            raise ValueError(msg)
        if not 30.0 <= self.altitude <= 300.0:
            msg = f"altitude must be within 30-300 m, got {self.altitude!r}"
            raise ValueError(msg)
        if not -90.0 <= self.pitch <= -30.0:
            msg = f"pitch must be within -90..-30 degrees, got {self.pitch!r}"
            raise ValueError(msg)
        # positive and finite: 0 fps divided by zero, inf fps hung, a negative speed flew backwards
        for name in ("speed", "fps", "telemetry_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                msg = f"{name} must be a positive number, got {v!r}"
                raise ValueError(msg)
        # inf and NaN wrote NaN telemetry; (the flag of `semmap simulate` where its name differs)
        for name, flag in (("gps_sigma_h", " (--gps-noise)"), ("gps_sigma_v", ""), ("angle_sigma", " (--angle-noise)")):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                msg = f"{name}{flag} must be a number >= 0, got {v!r}"
                raise ValueError(msg)
        if not math.isfinite(self.fixed_yaw):
            msg = f"fixed_yaw must be a finite number of degrees, got {self.fixed_yaw!r}"
            raise ValueError(msg)
        off = self.clock_offset_s
        if not (math.isfinite(off) and abs(off) <= MAX_CLOCK_OFFSET_S):
            bound = f"+-{MAX_CLOCK_OFFSET_S:g}"
            msg = f"clock_offset_s (--clock-offset) must be a number of seconds within {bound}, got {off!r}"
            raise ValueError(msg)

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class Trajectory:
    """True poses: times (s, video clock), positions (N, 3) ENU, gimbal yaw/pitch/roll (degrees)."""

    t: F64
    pos: F64
    yaw: F64
    pitch: F64
    roll: F64

    def at(self, t: F64) -> Trajectory:
        """Poses interpolated at times ``t`` (s); yaw interpolated on the circle."""
        t = np.asarray(t, dtype=np.float64)
        pos = np.column_stack([np.interp(t, self.t, self.pos[:, k]) for k in range(3)])
        yr = np.radians(self.yaw)
        yaw = np.degrees(np.arctan2(np.interp(t, self.t, np.sin(yr)), np.interp(t, self.t, np.cos(yr))))
        return Trajectory(t, pos, yaw, np.interp(t, self.t, self.pitch), np.interp(t, self.t, self.roll))


@dataclass(frozen=True)
class Telemetry:
    """What the drone logs, per sample: ``stamp_ns`` on the telemetry clock, ``t_video`` the video
    time it belongs to, WGS84 position with ellipsoidal height and take-off relative height,
    gimbal angles (degrees)."""

    stamp_ns: NDArray[np.int64]
    t_video: F64
    lat: F64
    lon: F64
    alt: F64
    rel_alt: F64
    yaw: F64
    pitch: F64
    roll: F64


def _lawnmower(scene: Scene, plan: FlightPlan) -> F64:
    """Waypoints (M, 2) of a lawn-mower over the scene, line spacing from the camera footprint."""
    half = scene.half * 0.75
    spacing = max(plan.altitude * 0.6, 30.0)
    xs = np.arange(-half, half + 1e-6, spacing)
    pts = []
    for k, x in enumerate(xs):
        ys = (-half, half) if k % 2 == 0 else (half, -half)
        pts += [(x, ys[0]), (x, ys[1])]
    return np.asarray(pts, dtype=np.float64)


def _cover(scene: Scene, plan: FlightPlan) -> F64:
    """Waypoints (M, 2) of passes over every crowd: lines along ``plan.heading``, 0.5 x altitude
    apart across the crowds' bounding box, each starting and ending 0.9 x altitude beyond it (the
    camera looks ahead), flown in alternate directions so every crowd is seen coming and going."""
    import shapely

    minx, miny, maxx, maxy = shapely.union_all([c.polygon for c in scene.crowds]).bounds
    if plan.heading == "ew":  # swap axes, fly, swap back
        minx, miny, maxx, maxy = miny, minx, maxy, maxx
    spacing = 0.5 * plan.altitude
    n = max(2, int(np.ceil((maxx - minx) / spacing)) + 1)
    xs = (minx + maxx) / 2 + (np.arange(n) - (n - 1) / 2) * spacing
    lead = 0.9 * plan.altitude
    pts = []
    for k, x in enumerate(xs):
        ys = (miny - lead, maxy + lead) if k % 2 == 0 else (maxy + lead, miny - lead)
        pts += [(x, ys[0]), (x, ys[1])]
    wp = np.asarray(pts, dtype=np.float64)
    return wp[:, ::-1].copy() if plan.heading == "ew" else wp


def cover_frames(scene: Scene, plan: FlightPlan) -> int:
    """Frames of video a ``cover`` flight takes from its first waypoint to its last."""
    wp = _cover(scene, plan)
    length = float(np.linalg.norm(np.diff(wp, axis=0), axis=1).sum())
    return int(np.ceil(length / plan.speed * plan.fps))


def fly(scene: Scene, plan: FlightPlan, n_frames: int) -> Trajectory:
    """The true trajectory sampled at 100 Hz over the flight's duration."""
    duration = n_frames / plan.fps
    t = np.arange(0.0, duration + 1.0, 0.01)
    takeoff_h = float(scene.height_at(np.array([0.0]), np.array([0.0]))[0])
    z = takeoff_h + plan.altitude
    if plan.pattern == "orbit":
        radius = scene.half * 0.35
        omega = plan.speed / radius
        ang = omega * t
        xy = np.column_stack([radius * np.sin(ang), radius * np.cos(ang)])
        heading = np.degrees(ang) + 90.0  # clockwise orbit: moving tangentially
    else:
        wp = _lawnmower(scene, plan) if plan.pattern == "lawnmower" else _cover(scene, plan)
        seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
        s_wp = np.concatenate([[0.0], np.cumsum(seg)])
        s = np.mod(plan.speed * t, s_wp[-1]) if plan.pattern == "lawnmower" else np.minimum(plan.speed * t, s_wp[-1])
        xy = np.column_stack([np.interp(s, s_wp, wp[:, 0]), np.interp(s, s_wp, wp[:, 1])])
        d = np.gradient(xy, axis=0)
        heading = np.degrees(np.arctan2(d[:, 0], d[:, 1]))  # clockwise from north
        still = np.hypot(d[:, 0], d[:, 1]) < 1e-9  # hovering at the end of a cover flight: keep the heading
        if still.any() and not still.all():
            idx = np.where(~still, np.arange(len(t)), 0)
            heading = heading[np.maximum.accumulate(idx)]
    yaw = heading if plan.yaw == "follow" else np.full_like(t, plan.fixed_yaw)
    yaw = (yaw + 180.0) % 360.0 - 180.0
    pos = np.column_stack([xy, np.full(len(t), z)])
    return Trajectory(t, pos, yaw, np.full(len(t), plan.pitch), np.zeros(len(t)))


def sample_telemetry(scene: Scene, traj: Trajectory, plan: FlightPlan, duration: float, seed: int) -> Telemetry:
    """Telemetry at ``plan.telemetry_hz`` with noise and the clock offset applied."""
    rng = np.random.default_rng([seed, 77])
    t = np.arange(0.0, duration, 1.0 / plan.telemetry_hz)
    true = traj.at(t)
    # GPS noise is correlated over seconds (a random walk filtered), angles are white
    walk = np.cumsum(rng.normal(0, 1, (len(t), 3)), axis=0)
    walk -= np.linspace(0, 1, len(t))[:, None] * walk[-1]
    walk /= max(float(np.std(walk)), 1e-9)
    noise = walk * np.array([plan.gps_sigma_h, plan.gps_sigma_h, plan.gps_sigma_v])
    pos = true.pos + noise
    lat, lon, h = scene.origin.to_geodetic(pos)
    takeoff_h = float(scene.height_at(np.array([0.0]), np.array([0.0]))[0])
    stamp = plan.start_ns + np.round((t + plan.clock_offset_s) * 1e9).astype(np.int64)
    return Telemetry(
        stamp_ns=stamp,
        t_video=t,
        lat=lat,
        lon=lon,
        alt=h,
        rel_alt=pos[:, 2] - takeoff_h,
        yaw=(true.yaw + rng.normal(0, plan.angle_sigma, len(t)) + 180.0) % 360.0 - 180.0,
        pitch=np.clip(true.pitch + rng.normal(0, plan.angle_sigma, len(t)), -90.0, 30.0),
        roll=true.roll + rng.normal(0, plan.angle_sigma, len(t)),
    )


def frame_times(n_frames: int, fps: float) -> F64:
    return np.arange(n_frames, dtype=np.float64) / fps
