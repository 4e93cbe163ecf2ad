"""The analyzer's frame decoding: a JPEG or PNG cut short is refused as ``image``, never read as a
partly grey frame (whose grey the map would take for ground seen without a crowd)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.messages import Frame, MessageError
from services.analyzer.service import decode_image
from tests.conftest import SHARED

PHOTO = SHARED / "realdata" / "images" / "val" / "deepforest_eucalypt_canopy.jpg"


def _frame(data: bytes, encoding: str, width: int, height: int) -> Frame:
    return Frame(drone="d1", seq=0, stamp_ns=1, width=width, height=height, encoding=encoding, data=data)


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    img = cv2.imread(str(PHOTO), cv2.IMREAD_COLOR)
    assert img is not None
    return cv2.resize(img, (1280, 720), interpolation=cv2.INTER_AREA)


@pytest.mark.parametrize("encoding", ["jpeg", "png"])
def test_a_real_frame_cut_short_anywhere_is_refused_as_image(photo: np.ndarray, encoding: str) -> None:
    ok, buf = cv2.imencode(".jpg" if encoding == "jpeg" else ".png", photo)
    assert ok
    data = buf.tobytes()
    whole = decode_image(_frame(data, encoding, 1280, 720))
    assert whole.shape == (720, 1280, 3)
    for cut in np.linspace(64, len(data) - 64, 12).astype(int):  # the last 64 bytes are pixels too
        with pytest.raises(MessageError) as err:
            decode_image(_frame(data[:cut], encoding, 1280, 720))
        assert err.value.reason == "image", (cut, len(data))
        assert str(err.value) == f"field 'data': not a decodable {encoding} image"
    if encoding == "jpeg":  # without only its end-of-image marker, every pixel is there: read whole
        np.testing.assert_array_equal(decode_image(_frame(data[:-2], encoding, 1280, 720)), whole)


def test_a_frame_of_another_size_than_its_message_says_is_refused_as_size(photo: np.ndarray) -> None:
    ok, buf = cv2.imencode(".jpg", photo)
    assert ok
    with pytest.raises(MessageError) as err:
        decode_image(_frame(buf.tobytes(), "jpeg", 1920, 1080))
    assert err.value.reason == "size"
    assert str(err.value) == "field 'data': image is 1280x720, the message says 1920x1080"
