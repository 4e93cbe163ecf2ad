"""Telemetry per drone, and the camera pose at a heatmap's time.

The buffer holds the newest ``keep_s`` seconds of Gps and Gimbal samples, ordered by ``stamp_ns``
(the telemetry's clock), and at most :data:`MAX_SAMPLES` of each (the newest by stamp): the seconds
alone bound nothing when stamps barely move (a source stamping in microseconds for nanoseconds, a
counter for a clock), and the buffer grew by 210 bytes a sample for as long as they came.

The pose at time ``t`` comes from the samples just before and just after ``t``: position linearly
(lat, height; lon on the circle, as it wraps at the antimeridian), yaw on the circle (it wraps at
+-180 degrees), pitch and roll linearly, and the camera orientation by spherical interpolation
(slerp) between the two samples' rotations. A time after the newest sample waits for the next one
(the caller bounds the wait); a time before the oldest sample, or between samples further apart than
``max_gap``, cannot be placed and is dropped with that reason.

A sample stamped more than ``keep_s`` after the newest, or more than ``keep_s`` before it (before
the window), is not taken at once: one such stamp ahead (a GPS time glitch, a corrupt field) became
the newest, every real sample was older than its window and was cut, and the projector placed
nothing of that drone until it was restarted; a clock that went back (a source rebooted onto 1970,
a replay restarted) had every sample cut as too old, for as long as the projector ran. It is held
until :data:`CONFIRM` samples in a row lie that far from the newest, each within ``keep_s`` of the
one before (the clock really moved: a source that booted at 1970 and then got GPS time, a restart
with another clock, a source rebooted onto its own clock), and then the series goes on from them,
the old samples dropped; a sample of the old clock before that (an old sample sent again between
current ones, a lone glitch), or one far from the held ones, drops them as glitches (counted by the
caller: ``telemetry.dropped.jump``).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.camera import gimbal_to_cam2world
from common.messages import Gimbal, Gps

__all__ = ["CONFIRM", "MAX_SAMPLES", "WAIT", "Pose", "TelemetryBuffer", "slerp_rotation"]

F64 = NDArray[np.float64]
WAIT = "wait"
CONFIRM = 3  # samples in a row, each more than keep_s after or before the newest, that move the series
MAX_SAMPLES = 8192  # per series and drone: keep_s = 60 s at 136 Hz (about 1.7 MB)


def _quat(r: F64) -> F64:
    """Rotation matrix (3, 3) -> unit quaternion (w, x, y, z)."""
    m = r
    t = m[0, 0] + m[1, 1] + m[2, 2]
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    a = np.asarray(q, dtype=np.float64)
    return np.asarray(a / np.linalg.norm(a), dtype=np.float64)


def _matrix(q: F64) -> F64:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def slerp_rotation(r0: F64, r1: F64, f: float) -> F64:
    """The rotation a fraction ``f`` of the way from ``r0`` to ``r1`` along the shortest arc."""
    q0, q1 = _quat(r0), _quat(r1)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + f * (q1 - q0)
    else:
        th = math.acos(min(d, 1.0))
        q = (math.sin((1 - f) * th) * q0 + math.sin(f * th) * q1) / math.sin(th)
    return _matrix(q / np.linalg.norm(q))


def _lerp_angle(a: float, b: float, f: float) -> float:
    d = (b - a + 180.0) % 360.0 - 180.0
    return (a + f * d + 180.0) % 360.0 - 180.0


@dataclass(frozen=True)
class Pose:
    """The camera at ``stamp_ns`` (telemetry clock): WGS84 position with its height reference,
    height above take-off if known, gimbal angles (degrees) and the interpolated cam2world."""

    stamp_ns: int
    lat: float
    lon: float
    alt: float
    alt_ref: str
    rel_alt: float | None
    yaw: float
    pitch: float
    roll: float
    cam2world: F64


class _Series:
    def __init__(self) -> None:
        self.t: list[int] = []
        self.v: list[Gps | Gimbal] = []
        self.held: list[tuple[int, Gps | Gimbal]] = []  # samples far after or before the newest

    def add(self, stamp: int, msg: Gps | Gimbal, keep_ns: int) -> int:
        """Take a sample; the number of held samples dropped as glitches (see the module's doc)."""
        if self.t and abs(stamp - self.t[-1]) > keep_ns:  # far ahead, or before the window
            dropped = 0
            if self.held and abs(stamp - self.held[-1][0]) > keep_ns:  # not the same new clock either
                dropped, self.held = len(self.held), []
            self.held.append((stamp, msg))
            if len(self.held) < CONFIRM:
                return dropped
            held, self.held = self.held, []
            self.t, self.v = [], []  # the clock moved: the old samples are all out of its window
            for t, m in held:
                self._insert(t, m, keep_ns)
            return dropped
        dropped, self.held = len(self.held), []
        self._insert(stamp, msg, keep_ns)
        return dropped

    def _insert(self, stamp: int, msg: Gps | Gimbal, keep_ns: int) -> None:
        if self.t and stamp <= self.t[-1]:
            k = bisect.bisect_left(self.t, stamp)
            if k < len(self.t) and self.t[k] == stamp:
                self.v[k] = msg
                return
            self.t.insert(k, stamp)
            self.v.insert(k, msg)
        else:
            self.t.append(stamp)
            self.v.append(msg)
        cut = max(bisect.bisect_left(self.t, self.t[-1] - keep_ns), len(self.t) - MAX_SAMPLES)
        if cut > 0:
            del self.t[:cut], self.v[:cut]

    def bracket(self, t: int, max_gap_ns: int) -> tuple[Gps | Gimbal, Gps | Gimbal, float] | str:
        if not self.t or t > self.t[-1]:
            return WAIT
        if t < self.t[0]:
            return "before_telemetry"
        k = bisect.bisect_left(self.t, t)
        if self.t[k] == t:
            return self.v[k], self.v[k], 0.0
        t0, t1 = self.t[k - 1], self.t[k]
        if t1 - t0 > max_gap_ns:
            return "telemetry_gap"
        return self.v[k - 1], self.v[k], (t - t0) / (t1 - t0)


class TelemetryBuffer:
    def __init__(self, keep_s: float = 60.0) -> None:
        self.keep_ns = round(keep_s * 1e9)
        self.gps = _Series()
        self.gimbal = _Series()

    def add(self, msg: Gps | Gimbal) -> int:
        """Take a sample; the number of samples dropped as glitches of the clock (far after or
        before the newest, and not followed by others as far: see the module's doc)."""
        return (self.gps if isinstance(msg, Gps) else self.gimbal).add(msg.stamp_ns, msg, self.keep_ns)

    @property
    def newest_ns(self) -> int:
        return min(self.gps.t[-1] if self.gps.t else -1, self.gimbal.t[-1] if self.gimbal.t else -1)

    def pose_at(self, t_ns: int, max_gap_s: float = 1.0) -> Pose | str:
        """The pose at ``t_ns``, :data:`WAIT` if a later sample is still to come, or the reason
        (``before_telemetry``, ``telemetry_gap``) it cannot be placed."""
        gap = round(max_gap_s * 1e9)
        g = self.gps.bracket(t_ns, gap)
        a = self.gimbal.bracket(t_ns, gap)
        if isinstance(g, str) or isinstance(a, str):
            for r in (g, a):
                if isinstance(r, str) and r != WAIT:
                    return r
            return WAIT
        g0, g1, fg = g
        a0, a1, fa = a
        assert isinstance(g0, Gps) and isinstance(g1, Gps) and isinstance(a0, Gimbal) and isinstance(a1, Gimbal)
        rel = None
        if g0.rel_alt is not None and g1.rel_alt is not None:
            rel = g0.rel_alt + fg * (g1.rel_alt - g0.rel_alt)
        r0 = gimbal_to_cam2world(a0.yaw, a0.pitch, a0.roll)
        r1 = r0 if a1 is a0 else gimbal_to_cam2world(a1.yaw, a1.pitch, a1.roll)
        return Pose(
            stamp_ns=t_ns,
            lat=g0.lat + fg * (g1.lat - g0.lat),
            # 179.9999 -> -179.9999 passes 180, not 0 (elsewhere the plain blend, the same numbers as before)
            lon=_lerp_angle(g0.lon, g1.lon, fg) if abs(g1.lon - g0.lon) > 180.0 else g0.lon + fg * (g1.lon - g0.lon),
            alt=g0.alt + fg * (g1.alt - g0.alt),
            alt_ref=g0.alt_ref,
            rel_alt=rel,
            yaw=_lerp_angle(a0.yaw, a1.yaw, fa),
            pitch=a0.pitch + fa * (a1.pitch - a0.pitch),
            roll=a0.roll + fa * (a1.roll - a0.roll),
            cam2world=r0 if fa == 0.0 else slerp_rotation(r0, r1, fa),
        )
