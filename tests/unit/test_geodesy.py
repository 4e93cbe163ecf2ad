from __future__ import annotations

import numpy as np
import pyproj
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.geodesy import GeoError, GeoOrigin, HeightRef

ORIGIN = GeoOrigin(40.6301, 22.9563, 35.0)  # Thessaloniki, the paper's home


def _pyproj_enu(origin: GeoOrigin, lat: np.ndarray, lon: np.ndarray, h: np.ndarray) -> np.ndarray:
    pipe = pyproj.Transformer.from_pipeline(
        "+proj=pipeline +step +proj=axisswap +order=2,1 +step +proj=unitconvert +xy_in=deg +xy_out=rad "
        "+step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={origin.lat} +lon_0={origin.lon} +h_0={origin.h}"
    )
    e, n, u = pipe.transform(lat, lon, h)
    return np.stack([e, n, u], axis=1)


def test_origin_maps_to_zero() -> None:
    enu = ORIGIN.to_enu(ORIGIN.lat, ORIGIN.lon, ORIGIN.h)
    assert enu.shape == (1, 3)
    np.testing.assert_allclose(enu, 0.0, atol=1e-9)


def test_north_and_east_axes() -> None:
    enu = ORIGIN.to_enu([ORIGIN.lat + 0.001, ORIGIN.lat], [ORIGIN.lon, ORIGIN.lon + 0.001], [ORIGIN.h, ORIGIN.h])
    assert enu[0, 1] == pytest.approx(111.0, rel=0.01)  # ~111 m per millidegree of latitude
    assert abs(enu[0, 0]) < 1e-6
    assert enu[1, 0] == pytest.approx(111.0 * np.cos(np.radians(ORIGIN.lat)), rel=0.01)
    assert abs(enu[1, 1]) < 0.01


def test_agrees_with_pyproj_within_20_km() -> None:
    rng = np.random.default_rng(7)
    enu = np.column_stack([rng.uniform(-20e3, 20e3, 500), rng.uniform(-20e3, 20e3, 500), rng.uniform(-50, 500, 500)])
    keep = np.hypot(enu[:, 0], enu[:, 1]) <= 20e3
    lat, lon, h = ORIGIN.to_geodetic(enu[keep])
    ref = _pyproj_enu(ORIGIN, lat, lon, h)
    np.testing.assert_allclose(ref, enu[keep], atol=1e-3)
    np.testing.assert_allclose(ORIGIN.to_enu(lat, lon, h), ref, atol=1e-3)


@given(
    e=st.floats(-20e3, 20e3),
    n=st.floats(-20e3, 20e3),
    u=st.floats(-500, 3000),
)
def test_round_trip(e: float, n: float, u: float) -> None:
    lat, lon, h = ORIGIN.to_geodetic([e, n, u])
    back = ORIGIN.to_enu(lat, lon, h)
    np.testing.assert_allclose(back[0], [e, n, u], atol=1e-6)


def test_height_references() -> None:
    o = GeoOrigin(40.0, 23.0, 50.0, geoid_undulation=38.5)
    np.testing.assert_allclose(o.height_to_ellipsoid(10.0, "ellipsoid"), [10.0])
    np.testing.assert_allclose(o.height_to_ellipsoid([10.0, 20.0], HeightRef.AMSL), [48.5, 58.5])
    np.testing.assert_allclose(o.height_to_ellipsoid(100.0, "takeoff", takeoff_h=80.0), [180.0])
    with pytest.raises(GeoError, match="take-off"):
        o.height_to_ellipsoid(100.0, "takeoff")
    with pytest.raises(GeoError, match="alt_ref.*'msl'"):
        o.height_to_ellipsoid(1.0, "msl")


def test_bad_inputs_are_named() -> None:
    with pytest.raises(GeoError, match="lat must be within"):
        ORIGIN.to_enu(91.0, 0.0, 0.0)
    with pytest.raises(GeoError, match="origin lat"):
        GeoOrigin(120.0, 0.0)
    with pytest.raises(GeoError, match=r"shape \(N, 3\)"):
        ORIGIN.to_geodetic(np.zeros((4, 2)))
    with pytest.raises(GeoError, match="finite"):
        ORIGIN.to_enu(np.nan, 0.0, 0.0)
