"""`semmap bench raycast --json` runs and reports the figures docs/benchmarks.md records."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.slow  # builds the full 400 m benchmark terrains; the kernels and the OctoMap agreement
# are covered fast by tests/unit/test_raycast.py
def test_bench_raycast_json_lines() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "bench", "raycast", "--json", "--rays", "3000", "--octomap-rays", "300"],
        check=True,
        capture_output=True,
        text=True,
    )
    rows = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    assert [r["terrain"] for r in rows] == ["flat", "hilly", "flat_known_free"]
    for r in rows:
        assert r["sparse_dense_identical"] is True
        assert r["ours_rays_per_s"] > 0 and r["dense_voxel_steps_per_s_per_core"] > 0
        if "identical_hit_fraction" in r:  # pyoctomap installed (the dev extra)
            assert r["identical_hit_fraction"] >= 0.999
    assert rows[0]["sparse_vs_dense_memory_ratio"] < 0.1
