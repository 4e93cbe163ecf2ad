"""Pinhole camera with OpenCV distortion, gimbal rotations, and pixel -> world rays.

Frames (DESIGN.md):

- camera: OpenCV, x right, y down, z forward; pixel (u, v) with (0, 0) the centre of the top-left
  pixel, so the principal point of an ideal sensor is ((width - 1) / 2, (height - 1) / 2);
- world: local ENU (x east, y north, z up), metres.

Gimbal angles follow the drone convention, in degrees as drones report them: yaw clockwise from
north, pitch 0 = horizon and -90 = straight down, roll positive = right side down. They are applied
yaw, then pitch, then roll (intrinsic Z-X'-Z'' of the level camera), the order of a 3-axis gimbal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "FULL_FRAME_DIAGONAL_MM",
    "NOMINAL_SENSOR_ASPECT",
    "Camera",
    "CameraError",
    "CameraModel",
    "cam2world_from_gimbal",
    "camera_for_frame",
    "gimbal_to_cam2world",
    "sensor_px",
]

F64 = NDArray[np.float64]

#: Diagonal of a 36 x 24 mm ("35 mm") frame, the reference of 35 mm-equivalent focal lengths.
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)

#: The aspect of the sensor a drone's nominal 35 mm equivalent refers to (DJI's ``focal_len``: the
#: lens's 24 or 28 mm, the same in every block whatever the video's aspect; their sensors are 4:3
#: and a 16:9 frame is a crop of one, rows cut).
NOMINAL_SENSOR_ASPECT = 4.0 / 3.0

#: Level camera looking north: columns are the camera's x (east), y (down), z (north) in ENU.
_LEVEL_NORTH = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class CameraError(ValueError):
    """Invalid camera parameters or inputs."""


def sensor_px(width: int, height: int, sensor_aspect: float | None) -> tuple[float, float]:
    """The sensor, in the frame's pixels, that a ``width`` x ``height`` frame is a centred crop of:
    the frame itself without ``sensor_aspect`` (width / height of a landscape sensor, turned for a
    portrait frame); else full width with rows cut (a frame wider than the sensor) or full height
    with columns cut."""
    if sensor_aspect is None:
        return float(width), float(height)
    aspect = sensor_aspect if width >= height else 1.0 / sensor_aspect
    if width / height >= aspect:
        return float(width), width / aspect
    return height * aspect, float(height)


def _rot_x(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def cam2world_from_gimbal(yaw: float, pitch: float, roll: float) -> F64:
    """Gimbal yaw, pitch, roll in **radians** (drone convention) -> cam2world rotation (3, 3).

    ``p_in_world = cam2world @ p_in_cam``.
    """
    for name, value in (("yaw", yaw), ("pitch", pitch), ("roll", roll)):
        if not math.isfinite(value):
            msg = f"gimbal {name} must be finite, got {value!r}"
            raise CameraError(msg)
    # Yaw is clockwise seen from above, i.e. a negative rotation about world up. Pitch turns the
    # forward axis towards up (-y of the camera) about the camera's x; roll turns the camera's right
    # axis towards down (+y) about its forward axis.
    return np.asarray(_rot_z(-yaw) @ _LEVEL_NORTH @ _rot_x(pitch) @ _rot_z(roll), dtype=np.float64)


def gimbal_to_cam2world(yaw: float, pitch: float, roll: float) -> F64:
    """Gimbal yaw, pitch, roll in **degrees**, as drones report them -> cam2world (3, 3)."""
    return cam2world_from_gimbal(math.radians(yaw), math.radians(pitch), math.radians(roll))


@dataclass(frozen=True)
class Camera:
    """Intrinsics of a pinhole camera, with optional OpenCV distortion coefficients.

    ``fx, fy, cx, cy`` in pixels; ``width, height`` in pixels; ``dist`` is OpenCV's
    ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])`` or empty for an ideal lens.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                msg = f"camera {name} must be a positive number of pixels, got {value!r}"
                raise CameraError(msg)
        for name in ("cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                msg = f"camera {name} must be finite, got {getattr(self, name)!r}"
                raise CameraError(msg)
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value <= 0:
                msg = f"camera {name} must be a positive integer, got {value!r}"
                raise CameraError(msg)
        if len(self.dist) not in (0, 4, 5, 8) or not all(math.isfinite(d) for d in self.dist):
            msg = f"camera dist must hold 0, 4, 5 or 8 finite coefficients, got {self.dist!r}"
            raise CameraError(msg)

    # -- constructors ----------------------------------------------------------------------------
    @classmethod
    def from_pinhole(
        cls,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        width: int,
        height: int,
        dist: ArrayLike | None = None,
    ) -> Camera:
        """Intrinsics given directly in pixels."""
        coeffs = () if dist is None else tuple(float(d) for d in np.asarray(dist, dtype=np.float64).ravel())
        return cls(float(fx), float(fy), float(cx), float(cy), int(width), int(height), coeffs)

    @classmethod
    def from_sensor(
        cls,
        focal_mm: float,
        sensor_w_mm: float,
        sensor_h_mm: float,
        width: int,
        height: int,
        dist: ArrayLike | None = None,
    ) -> Camera:
        """Intrinsics from the true focal length and the sensor's active area, all in millimetres.

        Pixels are square. Where the image has the sensor's aspect ratio it spans the whole sensor
        (``fx = focal * width / sensor_w``). Where it does not (16:9 video from a 4:3 sensor, as DJI
        cameras record it), the image is the centred crop of the sensor of its own aspect ratio: full
        sensor width for an image wider than the sensor (top and bottom cut), full height for a
        taller one; so ``fx = fy`` always and the crop's field of view is the sensor's along the
        uncut side.
        """
        for name, value in (("focal_mm", focal_mm), ("sensor_w_mm", sensor_w_mm), ("sensor_h_mm", sensor_h_mm)):
            if not (math.isfinite(value) and value > 0):
                msg = f"{name} must be a positive number of millimetres, got {value!r}"
                raise CameraError(msg)
        if int(width) != width or int(height) != height or width <= 0 or height <= 0:
            msg = f"image size must be positive integers, got {width!r} x {height!r}"
            raise CameraError(msg)
        if width / height >= sensor_w_mm / sensor_h_mm:
            fx = fy = focal_mm * width / sensor_w_mm  # full width, rows cropped (or exactly the sensor)
        else:
            fx = fy = focal_mm * height / sensor_h_mm  # full height, columns cropped
        return cls.from_pinhole(fx, fy, (width - 1) / 2.0, (height - 1) / 2.0, width, height, dist)

    @classmethod
    def from_focal35(
        cls,
        focal35_mm: float,
        width: int,
        height: int,
        dist: ArrayLike | None = None,
        *,
        sensor_aspect: float | None = None,
    ) -> Camera:
        """Intrinsics from a 35 mm-equivalent focal length, square pixels.

        The equivalent focal length keeps the *diagonal* field of view of a 36 x 24 mm frame, so
        ``f_px = focal35 * diagonal_px / 43.27``: the diagonal of the frame itself, or with
        ``sensor_aspect`` (e.g. :data:`NOMINAL_SENSOR_ASPECT` for DJI's ``focal_len``) that of the
        sensor the frame is a centred crop of (:func:`sensor_px`). DJI's value includes digital zoom.
        """
        if not (math.isfinite(focal35_mm) and focal35_mm > 0):
            msg = f"focal_mm35 must be a positive number of millimetres, got {focal35_mm!r}"
            raise CameraError(msg)
        f_px = focal35_mm * math.hypot(*sensor_px(width, height, sensor_aspect)) / FULL_FRAME_DIAGONAL_MM
        return cls.from_pinhole(f_px, f_px, (width - 1) / 2.0, (height - 1) / 2.0, width, height, dist)

    # -- derived ---------------------------------------------------------------------------------
    @property
    def matrix(self) -> F64:
        """The 3x3 intrinsic matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> F64:
        """Distortion coefficients as OpenCV wants them (zeros for an ideal lens)."""
        return np.asarray(self.dist if self.dist else (0.0, 0.0, 0.0, 0.0), dtype=np.float64)

    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view (degrees) of the ideal pinhole."""
        return (
            math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx))),
            math.degrees(2.0 * math.atan(self.height / (2.0 * self.fy))),
        )

    def focal35(self, sensor_aspect: float | None = None) -> float:
        """The 35 mm-equivalent focal length (mm) of this camera's diagonal field of view, or with
        ``sensor_aspect`` of the sensor its frame is cut from (the inverse of :meth:`from_focal35`)."""
        f_px = math.sqrt(self.fx * self.fy)
        return f_px * FULL_FRAME_DIAGONAL_MM / math.hypot(*sensor_px(self.width, self.height, sensor_aspect))

    def with_zoom(self, ratio: float) -> Camera:
        """Digital zoom by ``ratio`` (>= 1): a crop about the principal point rescaled to full size."""
        if not (math.isfinite(ratio) and ratio > 0):
            msg = f"zoom ratio must be positive, got {ratio!r}"
            raise CameraError(msg)
        return replace(self, fx=self.fx * ratio, fy=self.fy * ratio)

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera for an image resized to ``width`` x ``height`` pixels."""
        sx, sy = width / self.width, height / self.height
        # Pixel centres: u' + 0.5 = (u + 0.5) * s.
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )

    # -- rays --------------------------------------------------------------------------------------
    def normalized(self, uv: ArrayLike) -> F64:
        """Pixels (N, 2) -> undistorted normalised image coordinates (N, 2) (x/z, y/z in camera)."""
        pts = np.asarray(uv, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            msg = f"uv must have shape (N, 2), got {pts.shape}"
            raise CameraError(msg)
        if not np.all(np.isfinite(pts)):
            msg = "uv must be finite"
            raise CameraError(msg)
        if len(pts) == 0:
            return np.zeros((0, 2))
        if self.dist and any(self.dist):
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
            und = cv2.undistortPoints(pts.reshape(-1, 1, 2), self.matrix, self.dist_coeffs, None, None, None, crit)
            return np.asarray(und, dtype=np.float64).reshape(-1, 2)
        return np.stack([(pts[:, 0] - self.cx) / self.fx, (pts[:, 1] - self.cy) / self.fy], axis=1)

    def pixel_rays_cam(self, uv: ArrayLike) -> F64:
        """Pixels (N, 2) -> unit ray directions (N, 3) in the camera frame."""
        xy = self.normalized(uv)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        return np.asarray(rays / np.linalg.norm(rays, axis=1, keepdims=True), dtype=np.float64)

    def pixel_rays(self, uv: ArrayLike, cam2world: ArrayLike) -> F64:
        """Pixels (N, 2) and a cam2world rotation (3, 3) -> unit ray directions (N, 3) in world."""
        rot = np.asarray(cam2world, dtype=np.float64)
        if rot.shape != (3, 3):
            msg = f"cam2world must have shape (3, 3), got {rot.shape}"
            raise CameraError(msg)
        return np.asarray(self.pixel_rays_cam(uv) @ rot.T, dtype=np.float64)

    def project(self, p_in_world: ArrayLike, cam2world: ArrayLike, cam_in_world: ArrayLike) -> F64:
        """World points (N, 3) -> pixels (N, 2), with distortion; NaN for points behind the camera."""
        pts = np.asarray(p_in_world, dtype=np.float64).reshape(-1, 3)
        rot = np.asarray(cam2world, dtype=np.float64)
        p_cam = (pts - np.asarray(cam_in_world, dtype=np.float64)) @ rot
        out = np.full((len(pts), 2), np.nan)
        front = p_cam[:, 2] > 1e-9
        if np.any(front):
            uv, _ = cv2.projectPoints(p_cam[front], np.zeros(3), np.zeros(3), self.matrix, self.dist_coeffs)
            out[front] = uv.reshape(-1, 2)
        return out


class CameraModel(Protocol):
    """What a camera description carries (a CameraInfo message, a bundle's camera)."""

    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def focal_mm(self) -> float: ...
    @property
    def sensor_w_mm(self) -> float: ...
    @property
    def sensor_h_mm(self) -> float: ...
    @property
    def fx(self) -> float | None: ...
    @property
    def fy(self) -> float | None: ...
    @property
    def cx(self) -> float | None: ...
    @property
    def cy(self) -> float | None: ...
    @property
    def dist(self) -> tuple[float, ...]: ...


def camera_for_frame(model: CameraModel, width: int, height: int) -> Camera:
    """The :class:`Camera` of ``model`` for frames of ``width`` x ``height`` pixels: its pinhole
    intrinsics where given, else its sensor model; rescaled when the frames were resized."""
    dist = model.dist or None
    if model.fx is not None and model.fy is not None and model.cx is not None and model.cy is not None:
        cam = Camera.from_pinhole(model.fx, model.fy, model.cx, model.cy, model.width, model.height, dist)
    else:
        cam = Camera.from_sensor(model.focal_mm, model.sensor_w_mm, model.sensor_h_mm, model.width, model.height, dist)
    return cam if (cam.width, cam.height) == (width, height) else cam.scaled(width, height)
