"""Windows across crowd edges, cut from rendered frames: unlabelled input for the turn-consistency loss.

A heatmap's cells on a crowd's edge are where a network that is not symmetric under turns shows it:
their windows hold part crowd, part ground, and the training patches (a crowd or none) rarely do. The
consistency loss needs no label, so these windows come from the simulator's own frames: scenes of
``seeds`` (not seed 0, which the mapping benchmark and the orientation test fly), seen nadir and
oblique from 40-110 m at the analyzer's scales, each window centred within a few pixels of where a
crowd's true edge crosses the frame.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray
from tqdm import tqdm

from common.camera import gimbal_to_cam2world

from .bundle import default_camera
from .render import Renderer
from .scene import SCENES, Scene, build_scene

__all__ = ["PATCH", "edge_windows"]

PATCH = 128  # the training patches' side
WIDTHS = (640, 960, 1280)  # frame widths (16:9): people from about 4 to 30 px long
PER_FRAME = 8  # windows cut from one frame


@functools.lru_cache(maxsize=8)
def _scene(name: str, seed: int) -> Scene:
    return build_scene(name, seed)  # seconds each: kept for the next call (the six of the default, 170 MB)


def _pose(rng: np.random.Generator, cx: float, cy: float) -> tuple[NDArray[np.float64], float, float]:
    """Camera position looking at about (cx, cy), and its yaw and pitch (degrees)."""
    yaw, pitch, alt = rng.uniform(-180, 180), rng.uniform(-90, -40), rng.uniform(40, 110)
    back = alt / np.tan(np.radians(-pitch)) if pitch > -89.5 else 0.0
    jitter = rng.uniform(-15, 15, 2)
    x = cx + jitter[0] - back * np.sin(np.radians(yaw))
    y = cy + jitter[1] - back * np.cos(np.radians(yaw))
    return np.array([x, y, alt]), float(yaw), float(pitch)


def edge_windows(
    n: int, seed: int = 0, seeds: tuple[int, ...] = (1, 2), names: tuple[str, ...] = SCENES, progress: bool = True
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """``n`` BGR windows (n, 128, 128, 3) centred within 6 px of a crowd edge in frames rendered of
    the scenes ``names`` x ``seeds``, and their truth: which pixels show ground inside a crowd."""
    if n <= 0:
        msg = f"the number of edge windows must be > 0, got {n}"
        raise ValueError(msg)
    rng = np.random.default_rng(seed)
    scenes = [_scene(name, s) for s in seeds for name in names]
    out: list[NDArray[np.uint8]] = []
    truth: list[NDArray[np.bool_]] = []
    bar = tqdm(total=n, desc="edge windows", unit="win", disable=not progress)
    kernel = np.ones((3, 3), np.uint8)
    renderers: dict[tuple[int, int], Renderer] = {}  # per scene and frame width
    frames, budget = 0, 20 + 4 * n
    while len(out) < n:
        frames += 1
        if frames > budget:
            msg = f"{budget} frames rendered and only {len(out)} of {n} edge windows found in scenes {names} x {seeds}"
            raise RuntimeError(msg)
        scene = scenes[int(rng.integers(len(scenes)))]
        crowd = scene.crowds[int(rng.integers(len(scene.crowds)))]
        width = int(WIDTHS[int(rng.integers(len(WIDTHS)))])
        cam, _ = default_camera(width, width * 9 // 16)
        origin, yaw, pitch = _pose(rng, crowd.polygon.centroid.x, crowd.polygon.centroid.y)
        rot = gimbal_to_cam2world(yaw, pitch, 0.0)
        key = (id(scene), width)
        if key not in renderers:
            renderers[key] = Renderer(scene, cam)
        frame, xyz, hit = renderers[key].render_with_ground(origin, rot)
        inside = np.zeros(len(hit), bool)
        for other in scene.crowds:
            inside[hit] |= shapely.contains_xy(other.polygon, xyz[hit, 0], xyz[hit, 1])
        mask = inside.reshape(cam.height, cam.width).astype(np.uint8)
        edge = mask ^ np.asarray(cv2.erode(mask, kernel), np.uint8)
        half = PATCH // 2
        edge[:half], edge[-half:], edge[:, :half], edge[:, -half:] = 0, 0, 0, 0
        rows, cols = np.nonzero(edge)
        if len(rows) == 0:
            continue
        sky = ~hit.reshape(cam.height, cam.width)
        for k in rng.choice(len(rows), min(PER_FRAME, len(rows)), replace=False):
            r, c = rows[k] + int(rng.integers(-6, 7)), cols[k] + int(rng.integers(-6, 7))
            r, c = int(np.clip(r, half, cam.height - half)), int(np.clip(c, half, cam.width - half))
            if sky[r - half : r + half, c - half : c + half].any():
                continue
            out.append(frame[r - half : r + half, c - half : c + half].copy())
            truth.append(mask[r - half : r + half, c - half : c + half].astype(bool))
            bar.update(1)
            if len(out) == n:
                break
    bar.close()
    return np.stack(out), np.stack(truth)
