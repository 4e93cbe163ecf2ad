"""The overview picture: the terrain from above with regions, the drone's path and camera footprints.

Used by `semmap simulate` (truth, path, footprints) and later by the demo (predicted vs true regions).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray
from shapely.geometry import Polygon

from common.camera import Camera

from .render import ground_points
from .scene import Scene

__all__ = ["camera_footprint", "draw_overview"]

F64 = NDArray[np.float64]


def camera_footprint(
    scene: Scene, cam: Camera, cam_in_world: F64, cam2world: F64, per_side: int = 12
) -> Polygon | None:
    """The ground area the camera sees (ENU polygon), from rays through the image border."""
    w, h = cam.width - 1.0, cam.height - 1.0
    s = np.linspace(0, 1, per_side, endpoint=False)
    uv = np.concatenate(
        [np.column_stack([s * w, 0 * s]), np.column_stack([w + 0 * s, s * h]),
         np.column_stack([w - s * w, h + 0 * s]), np.column_stack([0 * s, h - s * h])]
    )  # fmt: skip
    xyz, hit = ground_points(scene, np.asarray(cam_in_world, float), cam.pixel_rays(uv, cam2world))
    if hit.sum() < 3:
        return None
    poly = Polygon(xyz[hit][:, :2]).buffer(0)
    return poly if isinstance(poly, Polygon) and not poly.is_empty else None


def draw_overview(
    scene: Scene,
    *,
    path_xy: F64 | None = None,
    footprints: Sequence[Polygon] = (),
    layers: Sequence[tuple[Sequence[Polygon], tuple[int, int, int], str]] = (),
    size: int = 1000,
) -> NDArray[np.uint8]:
    """A BGR image (size x size) of the scene, north up, with polygons outlined per layer."""
    img = cv2.resize(scene.ortho, (size, size), interpolation=cv2.INTER_AREA)
    k = size / (2 * scene.half)

    def px(xy: F64) -> NDArray[np.int32]:
        xy = np.asarray(xy, dtype=np.float64)[:, :2]
        return np.round(np.column_stack([(xy[:, 0] + scene.half) * k, (scene.half - xy[:, 1]) * k]) * 16).astype(
            np.int32
        )

    for fp in footprints:
        cv2.polylines(img, [px(np.asarray(fp.exterior.coords))], True, (255, 255, 0), 1, cv2.LINE_AA, 4)
    if path_xy is not None and len(path_xy) > 1:
        cv2.polylines(img, [px(path_xy[::10])], False, (0, 255, 255), 2, cv2.LINE_AA, 4)
    for row, (polys, colour, label) in enumerate(layers):
        for p in polys:
            for g in getattr(p, "geoms", [p]):
                cv2.polylines(img, [px(np.asarray(g.exterior.coords))], True, colour, 2, cv2.LINE_AA, 4)
                for hole in g.interiors:
                    cv2.polylines(img, [px(np.asarray(hole.coords))], True, colour, 1, cv2.LINE_AA, 4)
        cv2.putText(img, label, (10, 25 + 22 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.7, colour, 2, cv2.LINE_AA)
    cv2.putText(
        img, f"{scene.name} seed {scene.seed}", (10, size - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1
    )
    return np.asarray(img, dtype=np.uint8)
