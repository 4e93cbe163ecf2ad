"""Turned and mirrored views of a frame, and their heatmaps brought back onto the frame's grid.

A network's verdict on an ambiguous texture can change with the image's orientation (the training
holds it to a turn-consistency loss, but only on the patches it sees). :func:`combine_views`
averages, per heatmap cell, the crowd probability of the frame seen in ``n`` of the eight turns and
mirrorings (``Detector(views=n)``, ``semmap model eval --real --views N``, the analyzer's
``--views``): 1 the frame as it is; 2 with its left-right mirror; 4 with the half turn and the
up-down mirror as well; 8 every quarter turn, each also mirrored. The cost is ``n`` network passes
per frame (``semmap bench model``).

A view is ``(k, mirror)``: ``np.rot90(frame, k)`` (k quarter turns counter-clockwise), then mirrored
left-right with ``mirror``. Pixel coordinates follow :class:`~common.model.detector.Heatmap`: pixel
(0, 0) is the centre of the top-left pixel.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray

from .errors import ModelError

__all__ = ["VIEWS", "apply_view", "cell_centres", "combine_views", "sample_at", "view_points", "views_of"]

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
View = tuple[int, bool]

# the views of each count: the identity first; 2 adds the left-right mirror (the usual one), 4 the
# half turn and its mirror (the up-down mirror), 8 the quarter turns and their mirrors
VIEWS: dict[int, tuple[View, ...]] = {
    1: ((0, False),),
    2: ((0, False), (0, True)),
    4: ((0, False), (0, True), (2, False), (2, True)),
    8: ((0, False), (0, True), (2, False), (2, True), (1, False), (1, True), (3, False), (3, True)),
}


def views_of(n: int) -> tuple[View, ...]:
    """The views of count ``n`` (1, 2, 4 or 8)."""
    if n not in VIEWS:
        msg = f"views must be one of {sorted(VIEWS)}, got {n!r}"
        raise ModelError(msg)
    return VIEWS[n]


def apply_view(frame: U8, view: View) -> U8:
    """``frame`` (H, W, ...) seen in ``view``, contiguous."""
    k, mirror = view
    out = np.rot90(frame, k)
    return np.ascontiguousarray(out[:, ::-1] if mirror else out)


def view_points(uv: NDArray[np.float64], width: int, height: int, view: View) -> NDArray[np.float64]:
    """Pixels ``uv`` (N, 2) as (u, v) of a ``width`` x ``height`` frame -> the same points in the
    frame seen in ``view``."""
    u, v = uv[:, 0].astype(np.float64), uv[:, 1].astype(np.float64)
    w, h = width, height
    for _ in range(view[0] % 4):  # a quarter turn counter-clockwise: (u, v) -> (v, W - 1 - u)
        u, v = v, (w - 1) - u
        w, h = h, w
    if view[1]:
        u = (w - 1) - u
    return np.column_stack([u, v])


class _Grid(Protocol):  # what combine_views needs of a Heatmap (the detector imports this module)
    @property
    def prob(self) -> F32: ...
    @property
    def stride(self) -> tuple[float, float]: ...
    @property
    def offset(self) -> tuple[float, float]: ...
    def cell_to_pixel(self, ij: NDArray[np.float64]) -> NDArray[np.float64]: ...


G = TypeVar("G", bound=_Grid)


def cell_centres(ref: _Grid) -> NDArray[np.float64]:
    """The frame pixels (rows x cols, 2) as (u, v) at the centres of ``ref``'s cells, row by row."""
    rows, cols = ref.prob.shape
    ii, jj = np.mgrid[0:rows, 0:cols]
    return ref.cell_to_pixel(np.column_stack([ii.ravel(), jj.ravel()]).astype(np.float64))


def sample_at(hm: _Grid, uv: NDArray[np.float64], shape: tuple[int, int]) -> F32:
    """``hm``'s probabilities sampled (bilinear, edges held) at its frame's pixels ``uv`` (N, 2),
    as an array of ``shape`` (N cells)."""
    mx = ((uv[:, 0] - hm.offset[0]) / hm.stride[0]).reshape(shape).astype(np.float32)
    my = ((uv[:, 1] - hm.offset[1]) / hm.stride[1]).reshape(shape).astype(np.float32)
    return np.asarray(cv2.remap(hm.prob, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), np.float32)


def combine_views(frame: U8, views: tuple[View, ...], infer: Callable[[list[U8]], Sequence[G]]) -> tuple[G, F32]:
    """The identity view's heatmap (``views[0]`` must be the identity) and the mean, on its grid, of
    the crowd probabilities of ``frame`` seen in every one of ``views``: ``infer`` takes the views'
    frames and returns their heatmaps; each is sampled (bilinear, edges held) where the identity's
    cell centres fall in its view."""
    if not views or views[0] != (0, False):
        msg = f"the first view must be the identity (0, False), got {views!r}"
        raise ModelError(msg)
    h, w = frame.shape[:2]
    maps = infer([apply_view(frame, v) for v in views])
    ref = maps[0]
    uv = cell_centres(ref)
    total = ref.prob.astype(np.float32).copy()
    for view, hm in zip(views[1:], maps[1:], strict=True):
        total += sample_at(hm, view_points(uv, w, h, view), ref.prob.shape)
    return ref, np.asarray(total / len(views), dtype=np.float32)
