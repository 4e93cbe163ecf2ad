"""The two fusion rules, in the map's local metric frame (ENU metres, x east, y north).

- ``union`` (the paper's): the map is the union of every region any frame reported.
- ``evidence``: per ground cell (``cell_m``), the log-odds of "crowd" summed over every frame
  whose footprint covered the cell: ``+logit(p_hit)`` where the frame saw crowd, ``+logit(p_miss)``
  where it saw the cell empty, clamped to ``+-clamp`` (OctoMap's rule, so the map can change its
  mind). A cell is crowd where its log-odds is above 0. One false frame does not stay forever, and a
  place seen empty by many frames counts against a few frames that called it crowd.

Both also keep the coverage (the union of the footprints): where the map has looked at all.
Their state is plain arrays and WKB, for snapshots; ``load`` raises
:class:`~services.mapper.journal.SnapshotError`, naming the item, for a state that is not the rule's.
"""

from __future__ import annotations

import abc
import math
from typing import Any

import numpy as np
import shapely
import shapely.affinity
import shapely.errors
from numpy.typing import NDArray
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from common.raster import cell_polygons, rasterize

from .journal import SnapshotError

__all__ = ["EvidenceFusion", "Fusion", "UnionFusion", "make_fusion"]

F32 = NDArray[np.float32]


def _wkb(state: dict[str, Any], key: str) -> BaseGeometry:
    """The geometry of ``state[key]``, WKB bytes."""
    try:
        geom = shapely.from_wkb(state[key])
    except (KeyError, TypeError, shapely.errors.GEOSException) as err:
        msg = f"{key} must be WKB bytes: {err!r}"
        raise SnapshotError(msg) from err
    assert isinstance(geom, BaseGeometry)
    return geom


def _number(state: dict[str, Any], key: str) -> float:
    """``state[key]``, a finite number (a float or a 0-d array of one)."""
    v = np.asarray(state.get(key))
    if v.ndim != 0 or v.dtype.kind not in "fiu" or not np.isfinite(v):
        msg = f"{key} must be a finite number, got {v.dtype} {v.shape}" + (f" {v!r}" if v.ndim == 0 else "")
        raise SnapshotError(msg)
    return float(v)


def _polys(geom: BaseGeometry) -> list[Polygon]:
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon) and not g.is_empty]


class Fusion(abc.ABC):
    """The common part: coverage, and the map's polygons from the rule's own state."""

    rule = ""

    def __init__(self, simplify_m: float = 0.5, min_area_m2: float = 4.0) -> None:
        self.simplify_m = simplify_m
        self.min_area_m2 = min_area_m2
        self.coverage: BaseGeometry = Polygon()

    def add(self, regions: list[Polygon], footprint: list[Polygon]) -> bool:
        """Fuse one frame's regions (ENU) seen within its footprint; whether the map may have changed."""
        if footprint:
            self.coverage = shapely.union_all([self.coverage, *footprint])
        return self._add(regions, footprint)

    @abc.abstractmethod
    def _add(self, regions: list[Polygon], footprint: list[Polygon]) -> bool:
        """The rule's own update."""

    @abc.abstractmethod
    def _raw(self) -> list[Polygon]:
        """The rule's map before simplification."""

    def polygons(self) -> list[Polygon]:
        """The map: polygons (ENU, holes allowed), simplified, small ones dropped."""
        out = []
        for p in self._raw():
            q = p.simplify(self.simplify_m, preserve_topology=True) if self.simplify_m > 0 else p
            out += [g for g in _polys(q.buffer(0)) if g.area >= self.min_area_m2]
        return out

    def state(self) -> dict[str, Any]:
        return {"rule": self.rule, "coverage": shapely.to_wkb(self.coverage)}

    def load(self, state: dict[str, Any]) -> None:
        self.coverage = _wkb(state, "coverage")


class UnionFusion(Fusion):
    rule = "union"

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.union: BaseGeometry = Polygon()

    def _add(self, regions: list[Polygon], footprint: list[Polygon]) -> bool:
        if not regions:
            return False
        before = self.union.area
        self.union = shapely.union_all([self.union, *[r.buffer(0) for r in regions]])
        return bool(self.union.area != before)

    def _raw(self) -> list[Polygon]:
        return _polys(self.union)

    def state(self) -> dict[str, Any]:
        return {**super().state(), "union": shapely.to_wkb(self.union)}

    def load(self, state: dict[str, Any]) -> None:
        union = _wkb(state, "union")
        super().load(state)
        self.union = union


class EvidenceFusion(Fusion):
    """Log-odds per cell on a raster that grows to whatever the footprints cover. Cell (i, j) is
    centred on ``x = x0 + (j + 0.5) * cell``, ``y = y0 + (i + 0.5) * cell`` (row i grows north)."""

    rule = "evidence"

    def __init__(self, cell_m: float = 1.0, p_hit: float = 0.65, p_miss: float = 0.35, clamp: float = 3.5,
                 **kw: Any) -> None:  # fmt: skip
        super().__init__(**kw)
        self.cell = float(cell_m)
        self.l_hit = math.log(p_hit / (1 - p_hit))
        self.l_miss = math.log(p_miss / (1 - p_miss))
        self.clamp = float(clamp)
        self.x0 = self.y0 = 0.0
        self.logodds: F32 = np.zeros((0, 0), np.float32)

    def _ensure(self, bounds: tuple[float, float, float, float]) -> None:
        minx, miny, maxx, maxy = bounds
        h, w = self.logodds.shape
        if (
            h
            and minx >= self.x0
            and miny >= self.y0
            and maxx <= self.x0 + w * self.cell
            and maxy <= self.y0 + h * self.cell
        ):
            return
        margin = 64 * self.cell
        if h == 0:
            nx0 = math.floor((minx - margin) / self.cell) * self.cell
            ny0 = math.floor((miny - margin) / self.cell) * self.cell
            nx1, ny1 = maxx + margin, maxy + margin
        else:
            nx0 = min(self.x0, math.floor((minx - margin) / self.cell) * self.cell)
            ny0 = min(self.y0, math.floor((miny - margin) / self.cell) * self.cell)
            nx1 = max(self.x0 + w * self.cell, maxx + margin)
            ny1 = max(self.y0 + h * self.cell, maxy + margin)
        nw, nh = math.ceil((nx1 - nx0) / self.cell), math.ceil((ny1 - ny0) / self.cell)
        lo = np.zeros((nh, nw), np.float32)
        if h:
            di, dj = round((self.y0 - ny0) / self.cell), round((self.x0 - nx0) / self.cell)
            lo[di : di + h, dj : dj + w] = self.logodds
        self.x0, self.y0, self.logodds = nx0, ny0, lo

    def _to_cells(self, p: Polygon) -> Polygon:
        """ENU metres -> this raster's cell coordinates (x = column, y = row)."""
        a = shapely.affinity.affine_transform(
            p, [1 / self.cell, 0.0, 0.0, 1 / self.cell, -self.x0 / self.cell - 0.5, -self.y0 / self.cell - 0.5]
        )
        assert isinstance(a, Polygon)
        return a

    def _add(self, regions: list[Polygon], footprint: list[Polygon]) -> bool:
        if not footprint:
            return False
        geom = shapely.union_all(footprint)
        self._ensure(geom.bounds)
        seen = rasterize([self._to_cells(p) for p in footprint], self.logodds.shape)
        hit = rasterize([self._to_cells(p) for p in regions], self.logodds.shape) & seen
        before = self.logodds > 0
        self.logodds[seen & ~hit] += self.l_miss
        self.logodds[hit] += self.l_hit
        np.clip(self.logodds, -self.clamp, self.clamp, out=self.logodds)
        return bool(np.any((self.logodds > 0) != before))

    def _raw(self) -> list[Polygon]:
        mask = self.logodds > 0
        if not mask.any():
            return []
        # cell coordinates -> metres: column j spans x0 + [j, j + 1] * cell
        m = [self.cell, 0.0, 0.0, self.cell, self.x0 + 0.5 * self.cell, self.y0 + 0.5 * self.cell]
        out = []
        for p in cell_polygons(mask):
            q = shapely.affinity.affine_transform(p, m)
            if isinstance(q, Polygon):
                out.append(q)
        return out

    def state(self) -> dict[str, Any]:
        return {**super().state(), "x0": self.x0, "y0": self.y0, "cell": self.cell, "logodds": self.logodds}

    def load(self, state: dict[str, Any]) -> None:
        cell = _number(state, "cell")
        if cell != self.cell:  # another mapper's: an older snapshot would be too (not a SnapshotError)
            msg = f"the saved evidence raster has cell_m {cell}; this mapper has cell_m {self.cell}"
            raise ValueError(msg)
        x0, y0, lo = _number(state, "x0"), _number(state, "y0"), state.get("logodds")
        if not isinstance(lo, np.ndarray) or lo.dtype.kind != "f" or lo.ndim != 2:
            got = f"{lo.dtype} {lo.shape}" if isinstance(lo, np.ndarray) else type(lo).__name__
            msg = f"logodds must be a (rows, columns) float array, got {got}"
            raise SnapshotError(msg)
        super().load(state)
        self.x0, self.y0, self.logodds = x0, y0, lo.astype(np.float32)
        # (the snapshots until 2026-12-24 also hold "seen", frames per cell, that nothing read: ignored)


def make_fusion(rule: str, *, cell_m: float, p_hit: float, p_miss: float, clamp: float, simplify_m: float,
                min_area_m2: float) -> Fusion:  # fmt: skip
    if rule == "union":
        return UnionFusion(simplify_m=simplify_m, min_area_m2=min_area_m2)
    return EvidenceFusion(cell_m=cell_m, p_hit=p_hit, p_miss=p_miss, clamp=clamp, simplify_m=simplify_m,
                          min_area_m2=min_area_m2)  # fmt: skip
