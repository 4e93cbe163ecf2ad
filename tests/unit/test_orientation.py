"""The heatmap is centred on the people, whatever the image rotation (issue: detections sat ~4 m off).

One frame of the simulator's `square` scene with a single crowd in view, rendered from exact poses,
is turned by 0/90/180/270 degrees and mirrored both ways. For each version the centroid of the
cells called crowd (p > 0.5, placed by ``Heatmap.cell_to_pixel``) is compared with the centroid of
the crowd's true region in that image. A network that has learned an orientation (say, figures
upright with the head above the feet) shifts its detections the same way in image coordinates
whatever the content, so they leave the crowd in some of the versions.

The bound is one heatmap cell (stride 8 network pixels; the frames are analysed at scale 1, so 8 px,
about 1.8 m on the ground here): finer than a cell the heatmap cannot place anything, and thresholding
a blob of cells moves its centroid by a fraction of a cell at most. The issue-3 weights measured up
to 1.75 cells in the oblique view (flipped left-right) and fail; the first fine-tune (`ft1`) measured
0.86, the car-park fine-tunes 1.5-1.9 (they fail), `ed2` (turn-consistency loss on crowd-edge
windows) 0.50, and the weights shipped now (`so5`, `ed2` averaged with its edge-labelled twin) 0.69
(docs/benchmarks.md).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import shapely
from numpy.typing import NDArray

from common.camera import gimbal_to_cam2world
from common.model import Detector, load_detector
from common.sim.bundle import default_camera
from common.sim.render import Renderer, ground_points
from common.sim.scene import build_scene

W, H = 640, 360
TRANSFORMS: dict[str, Callable[[NDArray[np.generic]], NDArray[np.generic]]] = {
    "rot0": lambda a: a,
    "rot90": lambda a: np.rot90(a, 1),
    "rot180": lambda a: np.rot90(a, 2),
    "rot270": lambda a: np.rot90(a, 3),
    "flip_ud": lambda a: a[::-1],
    "flip_lr": lambda a: a[:, ::-1],
}


def one_crowd_views() -> dict[str, tuple[NDArray[np.uint8], NDArray[np.bool_]]]:
    """Frames (BGR) and the true crowd mask in them, for a nadir and an oblique view of one crowd."""
    scene = build_scene("square", 0)
    cam, _ = default_camera(W, H)
    renderer = Renderer(scene, cam)
    crowd, others = scene.crowds[0], scene.crowds[1:]
    cx, cy = crowd.polygon.centroid.x, crowd.polygon.centroid.y
    yaw, pitch, alt = 200.0, -60.0, 80.0  # looking south-south-west: the lawn's crowd is behind
    back = alt / np.tan(np.radians(-pitch))  # stand off so that the crowd is at the image centre
    poses = {
        "nadir": ((cx, cy, 55.0), (0.0, -90.0)),
        "oblique": ((cx - back * np.sin(np.radians(yaw)), cy - back * np.cos(np.radians(yaw)), alt), (yaw, pitch)),
    }
    v, u = np.mgrid[0:H, 0:W]
    uv = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
    out = {}
    for name, (pos, (yw, pt)) in poses.items():
        rot = gimbal_to_cam2world(yw, pt, 0.0)
        origin = np.asarray(pos, dtype=np.float64)
        xyz, hit = ground_points(scene, origin, cam.pixel_rays(uv, rot))
        mask = np.zeros(len(uv), bool)
        mask[hit] = shapely.contains_xy(crowd.polygon, xyz[hit, 0], xyz[hit, 1])
        for other in others:  # one isolated crowd in view, nothing else that is crowd
            assert not shapely.contains_xy(other.polygon, xyz[hit, 0], xyz[hit, 1]).any()
        out[name] = (renderer.render(origin, rot), mask.reshape(H, W))
    return out


def centroid_offsets(det: Detector, frame: NDArray[np.uint8], truth: NDArray[np.bool_]) -> dict[str, float]:
    """Per transform: distance (in heatmap cells) from the true region's centroid to the detections'."""
    res = {}
    for name, op in TRANSFORMS.items():
        img = np.ascontiguousarray(op(frame))
        t = op(truth)
        hm = det.infer(img, scale=1.0)
        ii, jj = np.nonzero(hm.prob > 0.5)
        assert len(ii) >= 4, f"{name}: the crowd is not detected at all ({len(ii)} cells)"
        found = hm.cell_to_pixel(np.column_stack([ii, jj]).astype(np.float64)).mean(axis=0)
        rows, cols = np.nonzero(t)
        res[name] = float(np.linalg.norm(found - [cols.mean(), rows.mean()]) / hm.stride[0])
    return res


@pytest.fixture(scope="module")
def detector() -> Detector:
    return load_detector(backend="eager", threads=2)  # the network itself, not a backend chosen by timing


@pytest.fixture(scope="module")
def views() -> dict[str, tuple[NDArray[np.uint8], NDArray[np.bool_]]]:
    return one_crowd_views()


@pytest.mark.parametrize("view", ["nadir", "oblique"])
def test_detections_are_centred_on_the_crowd_in_every_rotation(views, detector: Detector, view: str) -> None:  # type: ignore[no-untyped-def]
    frame, truth = views[view]
    offsets = centroid_offsets(detector, frame, truth)
    shown = ", ".join(f"{k} {v:.2f}" for k, v in offsets.items())
    assert max(offsets.values()) < 1.0, f"detections off the crowd by (cells): {shown}"
