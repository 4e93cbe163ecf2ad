"""Render drone camera frames of a :class:`Scene`: per-pixel rays against the terrain, texture lookup.

Flat terrain: the analytic plane intersection (the homography of the ground plane); hills: ray
marching with bisection on the heightmap (``_kernels.march_heightfield``). Either way the view is a
true perspective: at pitch -45 the distant ground is smaller. Rays that miss the ground see the sky.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from common.camera import Camera

from . import _kernels as K
from .scene import Scene

__all__ = ["Renderer", "ground_points"]

F64 = NDArray[np.float64]
SKY_BGR = (235, 206, 170)
FAR_GROUND_BGR = (70, 110, 85)


def ground_points(scene: Scene, origin: F64, dirs: F64, step: float = 2.0) -> tuple[F64, NDArray[np.bool_]]:
    """Where rays from ``origin`` (3,) along ``dirs`` (N, 3) meet the terrain: (xyz (N, 3), hit (N,))."""
    dirs = np.ascontiguousarray(dirs, dtype=np.float64)
    h = scene.heights
    if float(h.max() - h.min()) == 0.0:
        z = float(h.flat[0])
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t = (z - origin[2]) / dirs[:, 2]
            hit = (dirs[:, 2] < 0) & (t > 0)
            # every ray, then the misses blanked: the hits' numbers as from the hits alone, without
            # gathering them (a frame's 921,600 rays)
            xyz = origin + t[:, None] * dirs
        xyz[~hit] = np.nan
        return xyz, hit
    xyz = np.full((len(dirs), 3), np.nan)
    hit = np.zeros(len(dirs), dtype=np.bool_)
    K.march_heightfield(
        np.asarray(origin, dtype=np.float64), dirs, h, scene.hx0, scene.hy0, scene.cell,
        float(h.min()) - 0.01, float(h.max()) + 0.01, step, xyz, hit,
    )  # fmt: skip
    xyz[~hit] = np.nan
    return xyz, hit


class Renderer:
    """Frames of ``scene`` seen by ``camera`` (BGR uint8, camera.height x camera.width)."""

    def __init__(self, scene: Scene, camera: Camera) -> None:
        self.scene = scene
        self.camera = camera
        v, u = np.mgrid[0 : camera.height, 0 : camera.width]
        self._uv = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
        self._rays_cam = camera.pixel_rays_cam(self._uv)
        # the ortho is blurred to the camera's footprint scale at render time by mip levels
        self._mips = [scene.ortho]
        for _ in range(3):
            self._mips.append(np.asarray(cv2.pyrDown(self._mips[-1]), dtype=np.uint8))

    def render(self, cam_in_world: F64, cam2world: F64) -> NDArray[np.uint8]:
        """One frame from camera position (3,) ENU and rotation cam2world (3, 3)."""
        return self.render_with_ground(cam_in_world, cam2world)[0]

    def render_with_ground(self, cam_in_world: F64, cam2world: F64) -> tuple[NDArray[np.uint8], F64, NDArray[np.bool_]]:
        """The frame of :meth:`render`, and the ground point (N, 3) ENU each pixel sees (row-major)
        with whether it sees ground at all (N,), for truth in image space without a second march."""
        cam = self.camera
        dirs = self._rays_cam @ np.asarray(cam2world).T
        xyz, hit = ground_points(self.scene, np.asarray(cam_in_world, dtype=np.float64), dirs)
        # choose a mip level from the ground distance per pixel (footprint of a pixel in ortho pixels)
        dist = np.linalg.norm(xyz[hit] - cam_in_world, axis=1)  # the hits' distances only
        footprint = np.nanmedian(dist) / cam.fx if len(dist) else self.scene.gsd
        level = int(np.clip(np.floor(np.log2(max(footprint / self.scene.gsd, 1.0))), 0, len(self._mips) - 1))
        src = self._mips[level]
        g = self.scene.gsd * (2**level)
        half = self.scene.half
        mx = ((xyz[:, 0] + half) / g - 0.5).astype(np.float32)
        my = ((half - xyz[:, 1]) / g - 0.5).astype(np.float32)
        mx[~hit] = -1e6
        my[~hit] = -1e6
        img = cv2.remap(
            src,
            mx.reshape(cam.height, cam.width),
            my.reshape(cam.height, cam.width),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=FAR_GROUND_BGR,
        )
        sky = ~hit.reshape(cam.height, cam.width)
        img[sky] = SKY_BGR
        return np.asarray(img, dtype=np.uint8), xyz, hit
