from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from common.camera import NOMINAL_SENSOR_ASPECT, Camera, CameraError, camera_for_frame, gimbal_to_cam2world, sensor_px
from common.messages import CameraInfo

CAM = Camera.from_sensor(8.8, 13.2, 8.8, 1920, 1280)  # a 1" sensor (Phantom 4 Pro class), 3:2 crop
TOP = np.array([[CAM.cx, 0.0]])  # top-centre pixel
CENTRE = np.array([[CAM.cx, CAM.cy]])


def test_nadir_yaw0_image_top_points_north() -> None:
    rot = gimbal_to_cam2world(0.0, -90.0, 0.0)
    np.testing.assert_allclose(CAM.pixel_rays(CENTRE, rot)[0], [0, 0, -1], atol=1e-12)
    top = CAM.pixel_rays(TOP, rot)[0]
    assert top[1] > 0.3 and abs(top[0]) < 1e-12 and top[2] < 0  # tilted north, still downwards
    right = CAM.pixel_rays(np.array([[CAM.width - 1.0, CAM.cy]]), rot)[0]
    assert right[0] > 0.3 and abs(right[1]) < 1e-12  # image right is east


def test_yaw90_turns_image_top_east() -> None:
    rot = gimbal_to_cam2world(90.0, -90.0, 0.0)
    top = CAM.pixel_rays(TOP, rot)[0]
    assert top[0] > 0.3 and abs(top[1]) < 1e-12
    right = CAM.pixel_rays(np.array([[CAM.width - 1.0, CAM.cy]]), rot)[0]
    assert right[1] < -0.3  # image right is south


def test_level_camera_and_roll() -> None:
    np.testing.assert_allclose(gimbal_to_cam2world(0, 0, 0) @ [0, 0, 1], [0, 1, 0], atol=1e-12)  # forward north
    np.testing.assert_allclose(
        gimbal_to_cam2world(0, 30, 0) @ [0, 0, 1], [0, math.cos(math.radians(30)), 0.5], atol=1e-12
    )
    # Roll positive = right side down: the camera's right axis gains a downward component.
    right = gimbal_to_cam2world(0, 0, 20) @ [1, 0, 0]
    assert right[2] == pytest.approx(-math.sin(math.radians(20)))
    rot = gimbal_to_cam2world(37.0, -61.0, 4.0)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)


@given(
    yaw=st.floats(-180, 180),
    pitch=st.floats(-90, 0),
    roll=st.floats(-20, 20),
    k1=st.floats(-0.2, 0.2),
    k2=st.floats(-0.05, 0.05),
)
@example(yaw=180.0, pitch=0.0, roll=1e-05, k1=0.0, k2=0.0)  # a turn of near 180 degrees (see below)
def test_project_and_cast_back_round_trip(yaw: float, pitch: float, roll: float, k1: float, k2: float) -> None:
    cam = Camera.from_pinhole(1400.0, 1400.0, 959.5, 539.5, 1920, 1080, dist=[k1, k2, 0.001, -0.0005, 0.0])
    rot = gimbal_to_cam2world(yaw, pitch, roll)
    c_world = np.array([10.0, -20.0, 100.0])
    rng = np.random.default_rng(abs(int(yaw * 1000)) % 2**32)
    # points in front of the camera, within the central field of view
    xy = rng.uniform(-0.4, 0.4, (50, 2))
    depth = rng.uniform(20, 300, 50)
    p_cam = np.column_stack([xy * depth[:, None], depth])
    p_world = p_cam @ rot.T + c_world
    # OpenCV's projection of the points in the camera's frame, where they were made: given as the
    # world points with rvec = cv2.Rodrigues(rot.T), a turn of near 180 degrees (yaw 180, pitch 0,
    # roll 1e-5) came back from Rodrigues 1.5e-3 px off (its axis is ill-conditioned there)
    uv, _ = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), cam.matrix, cam.dist_coeffs)
    uv = uv.reshape(-1, 2)
    rays = cam.pixel_rays(uv, rot)
    back = c_world + rays * (np.linalg.norm(p_world - c_world, axis=1))[:, None]
    np.testing.assert_allclose(back, p_world, rtol=1e-6, atol=1e-6 * 300)
    np.testing.assert_allclose(cam.project(p_world, rot, c_world), uv, atol=1e-6)


def test_focal_length_matches_sensor_field_of_view() -> None:
    hfov, vfov = CAM.fov_deg()
    assert hfov == pytest.approx(math.degrees(2 * math.atan(13.2 / 2 / 8.8)), rel=1e-9)
    assert vfov == pytest.approx(math.degrees(2 * math.atan(8.8 / 2 / 8.8)), rel=1e-9)
    assert CAM.fx == pytest.approx(8.8 * 1920 / 13.2)


def test_focal35_equivalent() -> None:
    # Phantom 4 Pro: 8.8 mm on a 13.2 x 8.8 mm sensor is 24 mm equivalent (3:2, same as the 35 mm frame).
    assert CAM.focal35() == pytest.approx(8.8 * 43.2666 / math.hypot(13.2, 8.8), rel=1e-4)
    assert CAM.focal35() == pytest.approx(24.0, abs=0.1)
    # DJI's focal_len is 35 mm-equivalent on the diagonal: a 24 mm lens sees 84 degrees diagonally.
    c = Camera.from_focal35(24.0, 4000, 3000)
    diag_fov = 2 * math.degrees(math.atan(math.hypot(4000, 3000) / 2 / c.fx))
    assert diag_fov == pytest.approx(2 * math.degrees(math.atan(43.2666 / 2 / 24.0)), rel=1e-4)
    assert c.focal35() == pytest.approx(24.0)


def test_a_nominal_focal35_is_of_the_sensor_the_frame_is_cut_from() -> None:
    # a 4:3 sensor recording 16:9 keeps its width and cuts rows: 3840 x 2160 of a 3840 x 2880 sensor
    assert sensor_px(3840, 2160, NOMINAL_SENSOR_ASPECT) == (3840.0, 2880.0)
    assert sensor_px(2160, 3840, NOMINAL_SENSOR_ASPECT) == (2880.0, 3840.0)  # a turned camera (portrait)
    assert sensor_px(1000, 1000, NOMINAL_SENSOR_ASPECT) == pytest.approx((4000 / 3, 1000.0))  # square: columns cut
    assert sensor_px(3840, 2160, None) == (3840.0, 2160.0)
    c = Camera.from_focal35(24.0, 3840, 2160, sensor_aspect=NOMINAL_SENSOR_ASPECT)
    assert c.fx == pytest.approx(24.0 * 4800.0 / 43.2666, rel=1e-4)  # the 3840 x 2880 sensor's 4800 px diagonal
    # the same horizontal field of view as the 4:3 frame of that sensor
    assert c.fov_deg()[0] == pytest.approx(Camera.from_focal35(24.0, 3840, 2880).fov_deg()[0])
    assert c.focal35(NOMINAL_SENSOR_ASPECT) == pytest.approx(24.0)
    assert c.focal35() == pytest.approx(24.0 * 4800.0 / math.hypot(3840, 2160))  # of the 16:9 frame itself


def test_digital_zoom_and_resize() -> None:
    z = CAM.with_zoom(2.0)
    assert z.fov_deg()[0] < CAM.fov_deg()[0]
    assert z.fx == pytest.approx(2 * CAM.fx) and z.cx == CAM.cx
    half = CAM.scaled(960, 640)
    assert half.fx == pytest.approx(CAM.fx / 2)
    assert half.cx == pytest.approx(479.5)
    np.testing.assert_allclose(half.fov_deg(), CAM.fov_deg())


def test_bad_parameters_are_named() -> None:
    with pytest.raises(CameraError, match="focal_mm"):
        Camera.from_sensor(0.0, 13.2, 8.8, 100, 100)
    with pytest.raises(CameraError, match="width"):
        Camera.from_pinhole(100, 100, 50, 50, 0, 100)
    with pytest.raises(CameraError, match=r"uv must have shape"):
        CAM.pixel_rays(np.zeros((3, 3)), np.eye(3))
    with pytest.raises(CameraError, match="gimbal pitch"):
        gimbal_to_cam2world(0.0, float("nan"), 0.0)


def test_16_9_video_from_a_4_3_sensor_is_a_crop_with_square_pixels() -> None:
    # DJI Mavic 2 Pro class: 13.2 x 8.8 mm is 3:2; a 4:3 sensor 6.17 x 4.55 mm (1/2.3") filming 1920x1080
    cam = Camera.from_sensor(4.5, 6.17, 4.55, 1920, 1080)
    assert cam.fx == pytest.approx(cam.fy)
    assert cam.fx == pytest.approx(4.5 * 1920 / 6.17)  # the full sensor width is used
    hfov, vfov = cam.fov_deg()
    assert hfov == pytest.approx(2 * math.degrees(math.atan(6.17 / 2 / 4.5)))
    # the vertical field of view is that of the cropped sensor height 6.17 * 9 / 16, not all 4.55 mm
    assert vfov == pytest.approx(2 * math.degrees(math.atan(6.17 * 9 / 16 / 2 / 4.5)), rel=1e-3)
    tall = Camera.from_sensor(4.5, 6.17, 4.55, 1080, 1920)  # portrait video: full height, columns cut
    assert tall.fy == pytest.approx(4.5 * 1920 / 4.55) and tall.fx == pytest.approx(tall.fy)


def test_roll_turns_a_pitched_camera_about_its_own_optical_axis() -> None:
    # DESIGN.md: yaw, then pitch about the camera's right axis, then roll about its forward axis. By
    # hand, pitched by p (yaw 0): forward = (0, cos p, sin p), right = east, image down = (0, sin p,
    # -cos p); a roll r leaves forward where it is and turns right to cos r * right + sin r * down.
    p, r = math.radians(-60.0), math.radians(20.0)
    rot = gimbal_to_cam2world(0.0, -60.0, 20.0)
    np.testing.assert_allclose(rot @ [0, 0, 1], [0.0, math.cos(p), math.sin(p)], atol=1e-12)
    right = [math.cos(r), math.sin(r) * math.sin(p), -math.sin(r) * math.cos(p)]
    np.testing.assert_allclose(rot @ [1, 0, 0], right, atol=1e-12)
    # at nadir the forward axis is world down, so a roll turns the picture about it clockwise seen
    # from above (right side down = image right towards image down = south): a yaw of the same angle
    np.testing.assert_allclose(gimbal_to_cam2world(0.0, -90.0, 20.0), gimbal_to_cam2world(20.0, -90.0, 0.0), atol=1e-12)


def test_focal35_intrinsics_put_the_principal_point_at_the_image_centre() -> None:
    # pixel (0, 0) is the centre of the top-left pixel: a 4000 x 3000 frame's centre is (1999.5, 1499.5)
    for c in (Camera.from_focal35(24.0, 4000, 3000), Camera.from_focal35(24.0, 3840, 2160, sensor_aspect=4 / 3)):
        assert (c.cx, c.cy) == ((c.width - 1) / 2, (c.height - 1) / 2)
    nadir = Camera.from_focal35(24.0, 4000, 3000).pixel_rays(
        np.array([[1999.5, 1499.5]]), gimbal_to_cam2world(0, -90, 0)
    )
    np.testing.assert_allclose(nadir[0], [0.0, 0.0, -1.0], atol=1e-12)


def test_frames_resized_from_the_described_size_keep_the_rays_of_their_corners() -> None:
    # A 1/2.3" 4:3 sensor (6.17 x 4.55 mm, 4.5 mm lens) described at 1920 x 1080 (full width, rows cut
    # to 6.17 * 9 / 16 mm); frames delivered at 1280 x 960 (not even the same aspect). By hand, the
    # outer corner of the top-left pixel looks along (-w/2, -h/2, f) of the used sensor area whatever
    # the frame's pixel count, and the frame's centre along the optical axis.
    model = CameraInfo(drone="d1", stamp_ns=0, width=1920, height=1080, focal_mm=4.5, sensor_w_mm=6.17,
                       sensor_h_mm=4.55)  # fmt: skip
    half_w, half_h = 6.17 / 2, 6.17 * 9 / 16 / 2
    for w, h in ((1920, 1080), (960, 540), (1280, 960)):
        cam = camera_for_frame(model, w, h)
        assert (cam.width, cam.height) == (w, h)
        uv = np.array([[-0.5, -0.5], [w - 0.5, h - 0.5], [(w - 1) / 2, (h - 1) / 2]])
        want = np.array([[-half_w, -half_h, 4.5], [half_w, half_h, 4.5], [0.0, 0.0, 1.0]])
        want /= np.linalg.norm(want, axis=1, keepdims=True)
        np.testing.assert_allclose(cam.pixel_rays_cam(uv), want, atol=1e-12)
