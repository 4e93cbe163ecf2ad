"""What the end-to-end modules share: one heatmap cache for the session."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session")
def heatmap_memo(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A heatmap cache (``--heatmap-cache``) for every flight mapped in this session. A record is keyed
    by the weights, the backend, the machine and the network's exact input (common/model/memo.py),
    so a flight of the same frames at the same scale is analysed once: the cover flight's first 10
    frames (one every 2 s), which test_bundle_make's and test_process's flights share, and each of test_process's
    runs after its first. Under pytest-xdist (``make test`` runs two workers) the workers share one
    folder, beside their own temporary folders: a record is written whole or not at all
    (``common.files.write_atomic``), and two workers writing one key write the same bytes."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = tmp_path_factory.getbasetemp().parent / "heatmaps"
        shared.mkdir(exist_ok=True)
        return str(shared)
    return str(tmp_path_factory.mktemp("heatmaps"))
