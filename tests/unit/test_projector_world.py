"""The projector's world: where the camera is above the ground, from the fix's height and its reference.

Hand-computed numbers: at latitude 40 degrees the WGS84 meridian radius of curvature is
a (1 - e2) / (1 - e2 sin2 40)^1.5 = 6 361 769 m and the prime vertical one a / (1 - e2 sin2 40)^0.5
= 6 386 976 m, so a millidegree of latitude is 111.034 m and one of longitude 6 386 976 cos 40
pi / 180e3 = 85.394 m (the ENU frame's curvature is a millimetre over that).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.camera import gimbal_to_cam2world
from common.geodesy import GeoOrigin
from common.messages import Gimbal, Gps
from common.voxels import flat_ground, raycast
from services.projector.settings import ProjectorSettings
from services.projector.sync import Pose, TelemetryBuffer
from services.projector.world import World, flat_grid, flat_ground_of

T0 = 1_700_000_000_000_000_000


def _pose(fix: Gps) -> Pose:
    """The pose at the fix's own time, from a buffer of it and a later sample (nadir gimbal)."""
    buf = TelemetryBuffer()
    for dt in (0, 100_000_000):
        buf.add(dataclasses.replace(fix, stamp_ns=fix.stamp_ns + dt))
        buf.add(Gimbal(drone=fix.drone, stamp_ns=fix.stamp_ns + dt, yaw=0.0, pitch=-90.0, roll=0.0))
    pose = buf.pose_at(fix.stamp_ns)
    assert isinstance(pose, Pose), pose
    return pose


def test_flat_ground_puts_an_amsl_camera_its_rel_alt_above_the_ground() -> None:
    # no terrain: the ground is the first fix's ellipsoidal height (150 m amsl + N 40 m) less its 100 m
    # above take-off, so the camera is 100 m up, and a fix a millidegree north-east and 20 m higher
    # amsl (and above take-off) is 111.03 m north, 85.39 m east and 120 m up
    s = ProjectorSettings(flat_extent_m=200.0, geoid_undulation=40.0)
    first = Gps(drone="d1", stamp_ns=T0, lat=40.0, lon=22.0, alt=150.0, alt_ref="amsl", rel_alt=100.0)
    origin, ground = flat_ground_of(first, s)
    assert ground == pytest.approx(90.0)
    assert (origin.lat, origin.lon, origin.h, origin.geoid_undulation) == (40.0, 22.0, pytest.approx(90.0), 40.0)
    world = World(origin, flat_grid(s), ground)
    cam = world.camera_in_world(_pose(first))
    np.testing.assert_allclose(cam, [0.0, 0.0, 100.0], atol=1e-6)
    # the nadir ray meets the flat ground 100 m below
    ray = gimbal_to_cam2world(0.0, -90.0, 0.0) @ [0.0, 0.0, 1.0]
    pts, hit = raycast(world.grid, cam[None], ray[None], 1000.0, entry=True)
    assert hit[0]
    np.testing.assert_allclose(pts[0], [0.0, 0.0, 0.0], atol=1e-6)
    later = Gps(drone="d1", stamp_ns=T0 + 10**9, lat=40.001, lon=22.001, alt=170.0, alt_ref="amsl", rel_alt=120.0)
    np.testing.assert_allclose(world.camera_in_world(_pose(later)), [85.394, 111.034, 120.0], atol=0.01)


def test_the_ground_under_an_ellipsoidal_fix_and_the_ground_h_setting() -> None:
    fix = Gps(drone="d1", stamp_ns=T0, lat=40.0, lon=22.0, alt=180.0, alt_ref="ellipsoid", rel_alt=75.0)
    # the geoid undulation is for amsl heights only: an ellipsoidal 180 m is 180 m whatever N
    origin, ground = flat_ground_of(fix, ProjectorSettings(geoid_undulation=40.0))
    assert ground == pytest.approx(105.0) and origin.h == pytest.approx(105.0)
    # a configured ground height wins over rel_alt
    _, given = flat_ground_of(fix, ProjectorSettings(ground_h=100.0))
    assert given == 100.0


@pytest.mark.parametrize(
    ("alt", "alt_ref", "z"),
    # the terrain's origin at 50 m ellipsoidal with N 38.5 m; take-off ground at 57 m ellipsoidal
    [(150.0, "ellipsoid", 100.0), (150.0, "amsl", 138.5), (150.0, "takeoff", 157.0)],
)
def test_a_terrain_world_places_the_camera_by_its_height_reference(alt: float, alt_ref: str, z: float) -> None:
    origin = GeoOrigin(40.0, 22.0, 50.0, geoid_undulation=38.5)
    world = World(origin, flat_ground(0.0, (-50.0, 50.0), (-50.0, 50.0), 1.0, z_top=200.0), 57.0)
    fix = Gps(drone="d1", stamp_ns=T0, lat=40.0, lon=22.0, alt=alt, alt_ref=alt_ref)
    np.testing.assert_allclose(world.camera_in_world(_pose(fix)), [0.0, 0.0, z], atol=1e-6)


@pytest.mark.parametrize(("extent", "resolution"), [(1e9, 1.0), (1000.0, 1e-4)])
def test_a_flat_ground_too_big_to_make_is_refused_naming_both_settings(extent: float, resolution: float) -> None:
    """`semmap run projector --flat-extent-m 1e9` said only numpy's "array is too big; `arr.size *
    arr.dtype.itemsize` is larger than the maximum possible size."."""
    from common.config import ConfigError

    s = ProjectorSettings(flat_extent_m=extent, flat_resolution_m=resolution)
    with pytest.raises(ConfigError, match=r"projector.flat_extent_m .* with projector.flat_resolution_m .*: cannot "
                       r"make the flat ground \(VoxelError: .* ground columns, more than 1e\+08"):  # fmt: skip
        flat_grid(s)
