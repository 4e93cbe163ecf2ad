"""The projector's heatmap intake holds the streams the projector keeps state for."""

from __future__ import annotations

import asyncio

from common.bus import Delivery
from common.keys import Keys
from common.limits import MAX_DRONES
from services.projector.service import Projector
from services.projector.settings import ProjectorSettings

KEYS = Keys()


def test_a_lossless_projector_refuses_no_heatmap_of_the_drones_and_labels_it_keeps() -> None:
    """While the heat loop waits for the geometry (back-pressure), every stream the projector keeps
    state for (256 drones, each with two labels here) may have a heatmap queued: none is refused for
    its group. With the intake's default of 256 groups, half of them were refused (counted
    ``heatmaps.dropped.groups``), lost for good in lossless mode: the replay never sends them again."""

    async def main() -> tuple[Projector, int]:
        projector = Projector(ProjectorSettings(share=False, lossless=True))
        heat = projector.heat_intake()
        for i in range(MAX_DRONES):
            for label in ("crowd", "vehicle"):
                heat.put(Delivery(KEYS.heatmap(f"d{i}", label), b"", 0))
        return projector, len(heat)

    projector, queued = asyncio.run(main())
    assert projector.counters.get("heatmaps.dropped.groups") == 0
    assert queued == 2 * MAX_DRONES
