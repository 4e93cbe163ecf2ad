"""The preview picture's own texts stay clear of the caption a simulated bundle's overview carries."""

from __future__ import annotations

import numpy as np
from shapely.geometry import box

from common.geodesy import GeoOrigin
from common.geopolygons import enu_to_lonlat
from services.groundstation.preview import Background, draw_preview


def test_the_title_is_drawn_clear_of_the_overview_s_caption_at_the_bottom_left() -> None:
    """The demo's preview.png wrote 'semmap process sim1' over the overview's 'square seed 0'
    (common/sim/overview.py puts it at the bottom left, 12 px up): unreadable, both."""
    size = 1000
    grey = np.full((size, size, 3), 90, np.uint8)
    origin = GeoOrigin(40.6, 22.9, 0.0)
    bg = Background(grey, origin, (-100.0, 100.0, -100.0, 100.0))
    crowd = enu_to_lonlat(box(-10, -10, 10, 10), origin)
    img = draw_preview([([crowd], (0, 220, 0), "semmap")], background=bg, size=size, title="semmap process sim1")
    caption = img[size - 26 :, : size // 2]  # where the overview's caption is (below the scale bar)
    assert np.array_equal(caption, grey[size - 26 :, : size // 2])
    title = img[size - 26 :, size // 2 :]
    assert (title > 200).all(axis=-1).sum() > 50  # the title is there, white, at the bottom right
