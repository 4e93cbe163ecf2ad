"""GeoTIFF digital elevation models (DEM) -> our heightmap in ENU about a map origin.

Read with ``tifffile`` (pure Python; no GDAL). What is understood of a GeoTIFF:

- the raster: the first page, one band, any numeric type; ``GDAL_NODATA`` (tag 42113) and
  non-finite values are voids;
- the geotransform: ``ModelPixelScale`` + ``ModelTiepoint`` (north-up), or ``ModelTransformation``
  (any affine, rotated rasters included); ``GTRasterTypeGeoKey`` ``PixelIsArea`` (default: the
  tiepoint is the corner of a pixel) or ``PixelIsPoint`` (the tiepoint is a pixel's centre);
- the CRS: geographic (``GTModelTypeGeoKey`` 2) with ``GeographicTypeGeoKey`` EPSG:4326 (WGS84,
  read without pyproj), or any other EPSG geographic or projected CRS (``ProjectedCSTypeGeoKey``,
  e.g. UTM EPSG:32634) through pyproj; projected CRSs must have metre units. User-defined CRSs
  (key value 32767) are refused.
- heights: metres, above the geoid (``amsl``, what SRTM, Copernicus and national DEMs hold) unless
  the caller says they are ellipsoidal; ``VerticalUnitsGeoKey`` other than metres is refused.

:func:`dem_heightmap` samples the DEM (bilinear, in the DEM's own pixel grid) at the nodes of a
regular grid in the local ENU frame of a :class:`~common.geodesy.GeoOrigin`, converts each height to
ellipsoidal (plus the origin's geoid undulation) and then to ENU ``z``; the result goes to
:func:`common.voxels.heightmap_ground`. Small voids are filled by inpainting; a grid that leaves
the DEM is an error that says how much of it is covered.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from .geodesy import GeoOrigin

__all__ = ["Dem", "DemError", "dem_heightmap", "read_geotiff"]

F64 = NDArray[np.float64]

_TAG_NODATA = 42113
_USER_DEFINED = 32767
_METRE = 9001
_MAX_VOID_FRACTION = 0.2
#: The most cells a DEM's raster may have (4 GiB of float32; a 1 m DEM 32 km square): a larger size
#: is taken as damaged rather than allocated (tifffile allocates the size the tags say before reading)
MAX_DEM_CELLS = 2**30


class DemError(ValueError):
    """A DEM that cannot be read or used (names the file and the problem)."""


@dataclass(frozen=True)
class Dem:
    """A DEM raster: ``heights[row, col]`` (metres; NaN in voids) whose pixel centre (col, row) lies
    at model coordinates ``x = a*col + b*row + c``, ``y = d*col + e*row + f`` (``affine`` =
    (a, b, c, d, e, f)) in ``crs`` (an EPSG code; geographic CRSs have x = longitude, y = latitude in
    degrees); ``vertical``: ``amsl`` or ``ellipsoid``."""

    heights: F64
    affine: tuple[float, float, float, float, float, float]
    crs: int
    geographic: bool
    vertical: str
    source: Path

    def model_to_pixel(self, x: F64, y: F64) -> tuple[F64, F64]:
        """Model coordinates -> fractional (col, row) of pixel centres."""
        a, b, c, d, e, f = self.affine
        det = a * e - b * d
        dx, dy = x - c, y - f
        return (e * dx - b * dy) / det, (a * dy - d * dx) / det

    def lonlat_to_model(self, lat: F64, lon: F64) -> tuple[F64, F64]:
        """WGS84 degrees -> the DEM's model coordinates."""
        if self.crs == 4326:
            return lon, lat
        try:
            from pyproj import Transformer
        except ImportError as err:  # pragma: no cover - pyproj is a dependency
            msg = f"{self.source.name}: EPSG:{self.crs} needs pyproj (pip install pyproj)"
            raise DemError(msg) from err
        tr = Transformer.from_crs("EPSG:4326", f"EPSG:{self.crs}", always_xy=True)
        x, y = tr.transform(lon, lat)
        return np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)

    def sample(self, lat: F64, lon: F64) -> F64:
        """Heights (m, the DEM's vertical reference) at WGS84 points, bilinear; NaN outside or in voids."""
        x, y = self.lonlat_to_model(np.asarray(lat, np.float64), np.asarray(lon, np.float64))
        col, row = self.model_to_pixel(x, y)
        rows, cols = self.heights.shape
        out = np.full(col.shape, np.nan)
        ok = (col >= 0) & (col <= cols - 1) & (row >= 0) & (row <= rows - 1)
        c, r = col[ok], row[ok]
        c0 = np.minimum(np.floor(c).astype(np.int64), max(cols - 2, 0))
        r0 = np.minimum(np.floor(r).astype(np.int64), max(rows - 2, 0))
        c1, r1 = np.minimum(c0 + 1, cols - 1), np.minimum(r0 + 1, rows - 1)
        fc, fr = c - c0, r - r0
        h = self.heights
        out[ok] = (1 - fr) * ((1 - fc) * h[r0, c0] + fc * h[r0, c1]) + fr * ((1 - fc) * h[r1, c0] + fc * h[r1, c1])
        return out


def _key(tags: dict[str, Any], name: str) -> int | None:
    v = tags.get(name)
    return None if v is None else int(v)


def read_geotiff(path: str | Path, *, vertical: str = "amsl") -> Dem:
    """The DEM in GeoTIFF ``path``; :class:`DemError` naming what is missing or unsupported."""
    import tifffile

    p = Path(path)
    if vertical not in ("amsl", "ellipsoid"):
        msg = f"vertical must be 'amsl' or 'ellipsoid', got {vertical!r}"
        raise DemError(msg)
    try:
        with tifffile.TiffFile(p) as tif:
            page = tif.pages.first
            tags = dict(page.geotiff_tags or {})
            nodata_tag = page.tags.get(_TAG_NODATA)
            if math.prod(page.shape) > MAX_DEM_CELLS:
                msg = f"a {page.shape} raster is over the {MAX_DEM_CELLS} cells a DEM may have (a damaged size?)"
                raise DemError(msg)  # (named with the file below, as a ValueError)
            need, have = math.prod(page.chunked), len(page.dataoffsets)
            if need != have:  # a damaged width, height or strip count: tifffile would allocate the size said
                msg = f"{have} strips or tiles for a {page.shape} raster that needs {need}"
                raise DemError(msg)  # (named with the file below, as a ValueError)
            data = np.asarray(page.asarray())
    except (OSError, ValueError, RuntimeError, ImportError, zlib.error, tifffile.TiffFileError) as err:
        # a cut or damaged strip: imagecodecs' errors (RuntimeError) or zlib.error; ImportError: a
        # compression that nothing installed decodes
        msg = f"{p}: not a readable TIFF: {err}"
        raise DemError(msg) from err
    except MemoryError as err:  # a damaged width or height: a raster of many GiB
        msg = f"{p}: not a readable TIFF: its raster does not fit in memory (a damaged size?): {err}"
        raise DemError(msg) from None
    except Exception as err:  # tifffile raises assorted errors on damaged tags or a header cut short
        # (struct.error, IndexError, KeyError, TypeError, ZeroDivisionError met so far)
        msg = f"{p}: not a readable TIFF: damaged header or tags ({type(err).__name__}: {err})"
        raise DemError(msg) from err
    if not tags:
        msg = f"{p.name}: a TIFF without GeoTIFF tags (no ModelTiepoint / ModelTransformation)"
        raise DemError(msg)
    if data.ndim == 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim != 2 or min(data.shape) < 2:
        msg = f"{p.name}: a DEM is one band of at least 2x2 pixels, got shape {data.shape}"
        raise DemError(msg)
    heights = data.astype(np.float64)
    if nodata_tag is not None:
        heights[_nodata_mask(data, nodata_tag.value, p)] = np.nan
    heights[~np.isfinite(heights)] = np.nan
    affine = _affine(tags, p)
    model = _key(tags, "GTModelTypeGeoKey")
    if model == 2:
        crs = _key(tags, "GeographicTypeGeoKey") or 4326
        geographic = True
    elif model == 1:
        crs = _key(tags, "ProjectedCSTypeGeoKey") or 0
        geographic = False
        units = _key(tags, "ProjLinearUnitsGeoKey")
        if units is not None and units != _METRE:
            msg = f"{p.name}: projected units (ProjLinearUnitsGeoKey {units}) are not metres"
            raise DemError(msg)
    else:
        msg = f"{p.name}: GTModelTypeGeoKey {model!r} is neither geographic (2) nor projected (1)"
        raise DemError(msg)
    if crs in (0, _USER_DEFINED):
        msg = f"{p.name}: a user-defined CRS is not supported; reproject the DEM to EPSG:4326 or a UTM zone"
        raise DemError(msg)
    vunits = _key(tags, "VerticalUnitsGeoKey")
    if vunits is not None and vunits != _METRE:
        msg = f"{p.name}: vertical units (VerticalUnitsGeoKey {vunits}) are not metres"
        raise DemError(msg)
    if np.isnan(heights).all():
        msg = f"{p.name}: every pixel is a void (nodata)"
        raise DemError(msg)
    return Dem(heights, affine, int(crs), geographic, vertical, p)


def _nodata_mask(data: NDArray[Any], value: object, p: Path) -> NDArray[np.bool_]:
    """Pixels equal to the ``GDAL_NODATA`` value, compared in the raster's own type as GDAL does: a
    float32 DEM's ``-3.4028235e+38`` or ``-9999.9`` is the float32 nearest to it, not the double."""
    text = str(value).strip().strip("\x00").strip()
    try:
        nodata = float(text)
    except ValueError:
        msg = f"{p.name}: GDAL_NODATA (tag {_TAG_NODATA}) {text!r} is not a number"
        raise DemError(msg) from None
    if not math.isfinite(nodata):
        return np.zeros(data.shape, dtype=bool)  # NaN voids are found as non-finite values
    if np.issubdtype(data.dtype, np.floating):
        with np.errstate(over="ignore"):
            return np.asarray(data == data.dtype.type(nodata))
    return np.asarray(data.astype(np.float64) == nodata)


def _affine(tags: dict[str, Any], p: Path) -> tuple[float, float, float, float, float, float]:
    """Pixel centre (col, row) -> model (x, y) as (a, b, c, d, e, f)."""
    point = _key(tags, "GTRasterTypeGeoKey") == 2  # PixelIsPoint: integer raster coords are centres
    half = 0.0 if point else 0.5
    if "ModelTransformation" in tags:
        m = np.asarray(tags["ModelTransformation"], dtype=np.float64).reshape(-1)
        if m.size != 16:
            msg = f"{p.name}: ModelTransformation must hold 16 values, got {m.size}"
            raise DemError(msg)
        a, b, c, d, e, f = m[0], m[1], m[3], m[4], m[5], m[7]
        return (float(a), float(b), float(c + half * (a + b)), float(d), float(e), float(f + half * (d + e)))
    if "ModelPixelScale" not in tags or "ModelTiepoint" not in tags:
        msg = f"{p.name}: GeoTIFF without ModelPixelScale + ModelTiepoint or ModelTransformation"
        raise DemError(msg)
    sx, sy = (float(v) for v in list(tags["ModelPixelScale"])[:2])
    # the first tiepoint (as GDAL does when ModelPixelScale is given; tifffile gives several as rows)
    tie = [float(v) for v in np.asarray(tags["ModelTiepoint"], dtype=np.float64).reshape(-1)[:6]]
    if len(tie) < 6 or not (sx > 0 and sy > 0):
        msg = f"{p.name}: bad ModelTiepoint {tie} / ModelPixelScale {(sx, sy)}"
        raise DemError(msg)
    i, j, x, y = tie[0], tie[1], tie[3], tie[4]
    # raster (i, j) is at model (x, y); pixel centre (col, row) is raster (col + half, row + half)
    return (sx, 0.0, x + (half - i) * sx, 0.0, -sy, y - (half - j) * sy)


def _fill_voids(z: F64, where: str) -> F64:
    bad = ~np.isfinite(z)
    if not bad.any():
        return z
    frac = float(bad.mean())
    if frac > _MAX_VOID_FRACTION:
        msg = f"{where}: {frac:.0%} of the terrain grid has no DEM height (outside the DEM or voids)"
        raise DemError(msg)
    lo, hi = float(np.nanmin(z)), float(np.nanmax(z))
    scale = max(hi - lo, 1e-6)
    norm = np.where(bad, 0.0, (z - lo) / scale).astype(np.float32)
    filled = cv2.inpaint(norm, bad.astype(np.uint8), 3, cv2.INPAINT_TELEA).astype(np.float64)
    return np.where(bad, lo + filled * scale, z)


def dem_heightmap(
    dem: Dem,
    origin: GeoOrigin,
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    cell: float,
) -> tuple[F64, tuple[float, float]]:
    """Heights ``z[j, i]`` (metres, ENU about ``origin``) at ``x = x0 + i*cell``, ``y = y0 + j*cell``
    over the ranges, and ``(x0, y0)``: the arguments :func:`common.voxels.heightmap_ground` takes.

    ``amsl`` DEM heights become ellipsoidal with ``origin.geoid_undulation``. Voids and points off
    the DEM are filled from their surroundings when they are at most 20 % of the grid, else
    :class:`DemError`.
    """
    if not (math.isfinite(cell) and cell > 0):
        msg = f"cell must be a positive number of metres, got {cell!r}"
        raise DemError(msg)
    xs = np.arange(x_range[0], x_range[1] + 0.5 * cell, cell)
    ys = np.arange(y_range[0], y_range[1] + 0.5 * cell, cell)
    X, Y = np.meshgrid(xs, ys)  # (ny, nx)
    flat = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    lat, lon, _ = origin.to_geodetic(flat)
    h = dem.sample(lat, lon)
    if dem.vertical == "amsl":
        h = h + origin.geoid_undulation
    z = np.full(h.shape, np.nan)
    ok = np.isfinite(h)
    if ok.any():
        z[ok] = origin.to_enu(lat[ok], lon[ok], h[ok])[:, 2]
    z = _fill_voids(z.reshape(X.shape), dem.source.name)
    return z, (float(xs[0]), float(ys[0]))
