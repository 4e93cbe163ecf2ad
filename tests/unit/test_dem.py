"""GeoTIFF DEM reader: nodata in the raster's own type, several tiepoints, damaged compressed files."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
import tifffile

from common.dem import DemError, read_geotiff

GEOGRAPHIC_KEYS = [1, 1, 0, 3, 1024, 0, 1, 2, 1025, 0, 1, 1, 2048, 0, 1, 4326]  # geographic, PixelIsArea, WGS84
STEP = 1e-4
WEST, NORTH = 22.95, 40.63


def _write(path: Path, heights: np.ndarray, *, nodata: str | None = None, tie: tuple[float, ...] | None = None,
           **kwargs: object) -> None:  # fmt: skip
    tie = tie or (0.0, 0.0, 0.0, WEST, NORTH, 0.0)
    tags = [
        (33550, "d", 3, (STEP, STEP, 0.0), False),
        (33922, "d", len(tie), tie, False),
        (34735, "H", len(GEOGRAPHIC_KEYS), GEOGRAPHIC_KEYS, False),
    ]
    if nodata is not None:
        tags.append((42113, "s", 0, nodata, False))
    tifffile.imwrite(path, heights, extratags=tags, **kwargs)


@pytest.mark.parametrize("nodata", ["-3.4028235e+38", "-9999.9", "1e20"])
def test_float32_nodata_is_matched_as_float32(tmp_path: Path, nodata: str) -> None:
    # GDAL_NODATA is text; a float32 raster holds the float32 nearest to it, never the double itself
    heights = np.full((10, 12), 100.0, dtype=np.float32)
    heights[2, 3] = heights[7, 8] = np.float32(float(nodata))
    _write(tmp_path / "dem.tif", heights, nodata=nodata)
    dem = read_geotiff(tmp_path / "dem.tif")
    assert np.isnan(dem.heights).sum() == 2
    assert np.isnan(dem.heights[2, 3]) and np.isnan(dem.heights[7, 8])
    assert np.nanmin(dem.heights) == 100.0


def test_int16_nodata_and_a_bad_nodata_tag(tmp_path: Path) -> None:
    heights = np.full((10, 12), 250, dtype=np.int16)
    heights[0, 0] = -32768
    _write(tmp_path / "srtm.tif", heights, nodata="-32768")
    assert np.isnan(read_geotiff(tmp_path / "srtm.tif").heights).sum() == 1
    _write(tmp_path / "bad.tif", heights, nodata="none")
    with pytest.raises(DemError, match=r"GDAL_NODATA \(tag 42113\) 'none' is not a number"):
        read_geotiff(tmp_path / "bad.tif")


def test_the_first_of_several_tiepoints_places_the_raster(tmp_path: Path) -> None:
    heights = np.arange(120, dtype=np.float32).reshape(10, 12)
    second = (5.0, 4.0, 0.0, WEST + 5 * STEP, NORTH - 4 * STEP, 0.0)
    _write(tmp_path / "dem.tif", heights, tie=(0.0, 0.0, 0.0, WEST, NORTH, 0.0, *second))
    dem = read_geotiff(tmp_path / "dem.tif")
    # PixelIsArea: the centre of pixel (row 3, col 7) is 3.5 / 7.5 pixels from the north-west corner
    lat, lon = np.array([NORTH - 3.5 * STEP]), np.array([WEST + 7.5 * STEP])
    assert dem.sample(lat, lon)[0] == pytest.approx(heights[3, 7])


def test_a_cut_deflate_geotiff_is_a_dem_error(tmp_path: Path) -> None:
    heights = np.random.default_rng(0).normal(100.0, 5.0, (200, 300)).astype(np.float32)
    _write(tmp_path / "dem.tif", heights, compression="zlib", rowsperstrip=40)
    raw = (tmp_path / "dem.tif").read_bytes()
    (tmp_path / "cut.tif").write_bytes(raw[: len(raw) * 9 // 10])
    with pytest.raises(DemError, match="cut.tif: not a readable TIFF"):
        read_geotiff(tmp_path / "cut.tif")


def _set_tag(raw: bytearray, tag: int, value: int) -> None:
    """Set ``tag`` of the first IFD of a little-endian TIFF to one LONG ``value``."""
    ifd = struct.unpack_from("<I", raw, 4)[0]
    for k in range(struct.unpack_from("<H", raw, ifd)[0]):
        at = ifd + 2 + 12 * k
        if struct.unpack_from("<H", raw, at)[0] == tag:
            struct.pack_into("<HHII", raw, at, tag, 4, 1, value)


@pytest.mark.parametrize(
    ("damage", "says"),
    [
        ("cut at 5", r"damaged header or tags \(error: unpack requires a buffer of 4 bytes\)"),
        ("byte 14", r"damaged header or tags \(TypeError: "),
        # refused before the allocation, on any machine's memory
        ("huge", r"a \(8, 4294967295\) raster is over the 1073741824 cells a DEM may have \(a damaged size\?\)"),
        # 1 strip for 8 rows, 8 per strip: tifffile allocated the damaged height's raster (here 1 GiB)
        ("tall", r"1 strips or tiles for a \(33554432, 8\) raster that needs 4194304"),
    ],
)
def test_a_damaged_tiff_header_is_a_dem_error(tmp_path: Path, damage: str, says: str) -> None:
    """tifffile raised struct.error, TypeError (and IndexError, KeyError) on damaged tags and
    MemoryError for a damaged size: tracebacks, through `semmap bundle make --dem`."""
    _write(tmp_path / "dem.tif", np.arange(64, dtype=np.float32).reshape(8, 8))
    raw = bytearray((tmp_path / "dem.tif").read_bytes())
    if damage == "cut at 5":
        raw = raw[:5]
    elif damage == "byte 14":
        raw[14] = 17  # the first tag's count: a value that no longer fits its place
    elif damage == "tall":
        _set_tag(raw, 257, 33554432)
    else:
        _set_tag(raw, 256, 0xFFFFFFFF)  # ImageWidth: 8 rows of 2**32 - 1 pixels, 128 GiB
    (tmp_path / "bad.tif").write_bytes(bytes(raw))
    with pytest.raises(DemError, match=f"bad.tif: not a readable TIFF: {says}"):
        read_geotiff(tmp_path / "bad.tif")


@pytest.mark.parametrize(
    ("compression", "predictor", "dtype"),
    [("lzw", None, np.float32), ("lzw", 2, np.int16), ("lzw", 3, np.float32), ("zlib", 3, np.float32)],
)
def test_compressed_dems_as_published_are_read(tmp_path: Path, compression: str, predictor: int | None,
                                               dtype: type) -> None:  # fmt: skip
    """Most published DEMs (USGS 3DEP, Copernicus GLO-30, GDAL's COG defaults, SRTM's int16) are LZW
    or deflate with a horizontal (2) or floating-point (3) predictor: tifffile decodes them only with
    imagecodecs."""
    heights = np.random.default_rng(1).normal(300.0, 20.0, (64, 80)).astype(dtype)
    _write(tmp_path / "dem.tif", heights, compression=compression, predictor=predictor, rowsperstrip=16)
    dem = read_geotiff(tmp_path / "dem.tif")
    assert np.array_equal(dem.heights, heights.astype(np.float64))
