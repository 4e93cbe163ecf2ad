"""`semmap bench train`: the multiply-adds it counts, the steps it prices, the rows it prints.

The timings themselves are the benchmark's (docs/benchmarks.md), never asserted here; what is
asserted is the arithmetic that turns a few measured steps into a whole command's length.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path
from typing import Any

import pytest

from common.model.dronenet import DroneNet
from services.bench import train as bench
from services.cli import build_parser
from services.model_cli import prepare_training, run_training
from tests.conftest import SHARED


def _args(flags: str, out: Path) -> argparse.Namespace:
    return build_parser().parse_args(["train", *flags.split(), "--out", str(out)])


def test_window_macs_follow_the_layer_arithmetic() -> None:
    # by hand from the layers (module docstring of common/model/dronenet.py): output h x w x channels
    # x input channels per group x kernel area, for a 128 px window
    conv1 = 63 * 63 * 96 * (3 * 4 * 4)
    conv2 = 29 * 29 * 128 * (48 * 3 * 3)  # pool1: 31; groups 2
    conv3 = 27 * 27 * 256 * (128 * 3 * 3)
    conv4 = 25 * 25 * 256 * (128 * 3 * 3)  # groups 2
    conv5 = 23 * 23 * 128 * (128 * 3 * 3)  # groups 2
    conv6 = 1 * 1 * 2 * (128 * 11 * 11)  # pool5: 11
    assert bench.window_macs(DroneNet()) == conv1 + conv2 + conv3 + conv4 + conv5 + conv6
    # a larger input: conv6's output grows to 2 x 2 and every layer before it with it
    assert bench.window_macs(DroneNet(), size=136) > bench.window_macs(DroneNet())


def test_the_steps_and_evaluations_priced_are_those_train_runs(tmp_path: Path) -> None:
    args = _args("--synthetic 30 --seed 3 --epochs 2 --batch-size 4 --threads 2", tmp_path / "w.pt")
    job = prepare_training(args)
    result = run_training(job, tmp_path / "w.pt")
    plan = bench._plan(args)
    n_val = plan.held_out
    assert n_val == 3
    assert result.steps == len(result.step_seconds) == plan.total_steps == (30 - 3) // 4 * 2
    assert all(s > 0 for s in result.step_seconds)
    # every epoch's held-out evaluation and the final one: what extrapolate prices
    assert result.eval_patches == (args.epochs + 1) * n_val
    assert result.mine_seconds == 0.0 and set(job.seconds) == {"patches"}
    parts = bench.Parts(patch_s=0.01, edge_windows_s=0.0, real_window_s=0.0, library_s=0.0, step_s=0.5, mine_s=0.0,
                        eval_patch_s=0.002)  # fmt: skip
    est = bench.extrapolate(args, parts)
    assert est["steps_s"] == pytest.approx(result.steps * 0.5)
    assert est["held_out_s"] == pytest.approx(result.eval_patches * 0.002)
    assert est["patches_s"] == pytest.approx(30 * 0.01)
    assert est["total_s"] == pytest.approx(sum(v for k, v in est.items() if k != "total_s"))
    capped = _args("--synthetic 60 --epochs 2 --batch-size 8 --max-steps 5", tmp_path / "w.pt")
    assert bench._plan(capped).total_steps == 5


def test_a_fine_tune_prices_its_photos_windows_and_mining(tmp_path: Path) -> None:
    # no edge windows: setting up their scenes takes most of a minute (tests/unit/test_edge_windows.py
    # makes them); here the photo library, its windows and its mining pass
    real = SHARED / "realdata" / "images" / "train" / "deepforest_NY_tenniscourts_road.jpg"
    if not real.is_file():
        pytest.skip(f"no real photo at {real}")
    photos = tmp_path / "photos"  # one real photo: the mining pass over a library, in seconds
    photos.mkdir()
    shutil.copy(real, photos / real.name)
    args = _args(f"--synthetic 40 --epochs 1 --batch-size 8 --threads 2 --backgrounds {photos} --equivariance 5 "
                 "--real-windows 5 --real-look 0.5", tmp_path / "w.pt")  # fmt: skip
    job = prepare_training(args)
    assert set(job.seconds) == {"library", "real_windows", "patches"}
    assert job.real_windows is not None and len(job.real_windows) == 5
    result = run_training(job, tmp_path / "w.pt")
    assert result.mine_seconds > 0  # the epoch's mining pass over the photos, timed apart from the steps
    assert len(result.step_seconds) == result.steps == bench._plan(args).total_steps


def test_bench_train_prints_a_line_per_command_and_their_sum() -> None:
    rows = bench.run({"tiny": "--synthetic 20000 --epochs 4 --batch-size 8 --threads 2"}, patches=24, steps=2)
    assert [r["name"] for r in rows] == ["train.tiny", "train.total"]
    row, total = rows
    assert row["bench_steps"] == 2 and row["bench_patches"] >= 24
    assert row["steps"] == (20000 - 2000) // 8 * 4  # the whole command's, not the benchmark's
    assert row["steps_s"] == pytest.approx(row["steps"] * row["step_s"], rel=1e-3, abs=0.1)
    assert row["predicted_min"] == pytest.approx(row["total_s"] / 60, abs=0.06)
    assert row["step_gflop"] == pytest.approx(6 * bench.window_macs() * 8 / 1e9, abs=0.06)  # a plain step
    assert row["gflop_per_s"] > 0
    assert total["predicted_min"] == row["predicted_min"] and total["budget_min"] == bench.BUDGET_MIN


def test_the_command_line_reaches_it() -> None:
    args = build_parser().parse_args(["bench", "train", "--patches", "100", "--steps", "3", "--json"])
    assert (args.what, args.patches, args.steps) == ("train", 100, 3)
    assert set(bench.COMMANDS) == {"issue3", "fine_tune_e2"}
    for flags in bench.COMMANDS.values():  # each a command `semmap train` takes as it is
        assert _args(flags, Path("x.pt")).synthetic > 0


def test_bench_train_refuses_a_command_without_synthetic_patches(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="--synthetic"):
        bench.run({"folder": f"--data {tmp_path} --epochs 1"}, patches=8, steps=1)


def test_the_total_of_one_command_is_its_minutes_whatever_the_rounding(monkeypatch: pytest.MonkeyPatch) -> None:
    """The total summed the rows' seconds rounded to 0.1 s: 4,766.97 s is 79.4 minutes for the
    command and, as 4,767.0, 79.5 for the total (seen in a CI run)."""
    real = bench.extrapolate

    def extrapolate(*args: Any) -> dict[str, float]:
        est = real(*args)
        return {**est, "total_s": 4766.97}

    monkeypatch.setattr(bench, "extrapolate", extrapolate)
    row, total = bench.run({"tiny": "--synthetic 2000 --epochs 1 --batch-size 8 --threads 2"}, patches=24, steps=2)
    assert row["predicted_min"] == total["predicted_min"] == 79.4, (row, total)
