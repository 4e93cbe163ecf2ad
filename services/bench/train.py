"""`semmap bench train`: what the training commands cost on this machine, from a few steps of each.

Issue 9 asks the default training to fit in about 30 minutes on 2 cores, and the same command costs
what the machine makes of it: the issue-3 training took 0.9 s a step on issue 3's Intel Xeon (AMX,
bf16), 1.85 on a 2-core AMD EPYC with AVX512-BF16, 2.5-2.9 on one with AVX2 only (docs/benchmarks.md).
Rather than time a 40-minute run to learn that, each command here goes through ``semmap train``'s own
path (:func:`services.model_cli.prepare_training`, then ``train``) on ``patches`` patches (and as many
real windows at most; the edge windows all, since most of their cost is setting up the simulated
scenes they are cut from) for ``steps`` steps, and the whole command is extrapolated from the parts'
rates: patches and real windows at their measured seconds each, the photo library and the edge
windows as measured, the command's steps at the median step (the first, which allocates, left
out), one mining pass per epoch and the held-out evaluation of every epoch and of the end at their
seconds per patch. Early stopping is not modelled: the figure is the command's length when it runs
every epoch.

The arithmetic beside it: DroneNet's multiply-adds for one 128 px window, counted from its
convolutions (:func:`window_macs`), and the rate a plain step (the issue-3 command's: the batch
through the network once, no extra windows) achieves, at 3 x 2 FLOP per multiply-add (the forward
pass, the input's gradient and the weights' gradient).
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import statistics
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from common.model.train import StepPlan, bf16_supported, plan_steps

__all__ = ["COMMANDS", "Parts", "extrapolate", "run", "window_macs"]

# The commands priced (`semmap train` flags; --out is the benchmark's). The issue-3 training, the
# first step of every recipe shipped, and the shipped recipe's last fine-tune (`e2`) without its
# start (--init does not change a step's cost, so the benchmark needs no weights file).
COMMANDS: dict[str, str] = {
    "issue3": "--synthetic 20000 --seed 1 --epochs 4 --threads 2",
    "fine_tune_e2": (
        "--synthetic 8000 --seed 6 --epochs 3 --lr 1e-4 --threads 2 --backgrounds ../shared/realdata/images/train "
        "--car-parks 0.8 --equivariance 5 --edge-windows 3000 --edge-labels 0.5 --real-look 0.35"
    ),
}
BUDGET_MIN = 30.0  # issue 9: "it must fit in about 30 minutes on 2 cores"


def window_macs(net: nn.Module | None = None, size: int = 128) -> int:
    """Multiply-adds of one forward pass of ``net`` (DroneNet) on a ``size`` x ``size`` input: for
    each convolution, its output's elements x its input channels per group x its kernel's area."""
    from common.model.dronenet import DroneNet

    model = net if net is not None else DroneNet()
    total = 0

    def count(m: nn.Module, _: Any, out: torch.Tensor) -> None:
        nonlocal total
        assert isinstance(m, nn.Conv2d)
        kh, kw = m.kernel_size
        total += out.numel() * (m.in_channels // m.groups) * kh * kw

    hooks = [m.register_forward_hook(count) for m in model.modules() if isinstance(m, nn.Conv2d)]
    try:
        with torch.no_grad():
            model(torch.zeros(1, 3, size, size))
    finally:
        for h in hooks:
            h.remove()
    return total


@dataclass(frozen=True)
class Parts:
    """The measured rates of one command's parts (seconds)."""

    patch_s: float  # a patch of the command's mix
    edge_windows_s: float  # all the command's edge windows (0 when it has none)
    real_window_s: float  # a real window (0 when the command has none)
    library_s: float  # loading the photo library, once (0 without --backgrounds)
    step_s: float  # one training step (the median, the first left out)
    mine_s: float  # one mining pass over the library (0 without --backgrounds)
    eval_patch_s: float  # one held-out patch scored


def _plan(args: argparse.Namespace) -> StepPlan:
    """How ``train`` splits the command's patches and the steps it runs when it runs every epoch."""
    from services.model_cli import train_config

    return plan_steps(int(args.synthetic), train_config(args))


def extrapolate(args: argparse.Namespace, parts: Parts) -> dict[str, float]:
    """Seconds of each part of the whole command ``args`` at the rates ``parts``, and their sum."""
    plan = _plan(args)
    est = {
        "patches_s": args.synthetic * parts.patch_s,
        "edge_windows_s": parts.edge_windows_s,
        "real_windows_s": args.real_windows * parts.real_window_s,
        "library_s": parts.library_s,
        "steps_s": plan.total_steps * parts.step_s,
        "mining_s": args.epochs * parts.mine_s,
        "held_out_s": (args.epochs + 1) * plan.held_out * parts.eval_patch_s,
    }
    est["total_s"] = sum(est.values())
    return est


def _parse(flags: str, out: Path) -> argparse.Namespace:
    from services.cli import build_parser

    args = build_parser().parse_args(["train", *shlex.split(flags), "--out", str(out)])
    if args.synthetic is None:
        msg = f"semmap bench train prices --synthetic commands only, got {flags!r}"
        raise ValueError(msg)
    return args


def _measure(full: argparse.Namespace, patches: int, steps: int, tmp: Path) -> tuple[Parts, dict[str, Any]]:
    from services.model_cli import prepare_training, run_training

    small = argparse.Namespace(**vars(full))
    small.synthetic = patches
    while _plan(small).steps_per_epoch <= steps:
        small.synthetic += full.batch_size  # every step timed inside the first epoch (one mining pass)
    small.real_windows = min(full.real_windows, patches)
    small.max_steps = steps + 1
    job = prepare_training(small)
    result = run_training(job, tmp / "bench.pt")
    if len(result.step_seconds) != steps + 1:
        msg = f"the benchmark ran {len(result.step_seconds)} steps, not {steps + 1}"
        raise RuntimeError(msg)
    sec = job.seconds
    parts = Parts(
        patch_s=sec["patches"] / small.synthetic,
        edge_windows_s=sec.get("edge_windows", 0.0),
        real_window_s=sec.get("real_windows", 0.0) / max(small.real_windows, 1),
        library_s=sec.get("library", 0.0),
        step_s=statistics.median(result.step_seconds[1:]),
        mine_s=result.mine_seconds,  # one epoch ran: one pass, where the command mines
        eval_patch_s=result.eval_seconds / max(result.eval_patches, 1),
    )
    return parts, {"bench_patches": small.synthetic, "bench_steps": steps, "first_step_s": result.step_seconds[0]}


def run(commands: dict[str, str] | None = None, patches: int = 640, steps: int = 8) -> list[dict[str, Any]]:
    """One line per command (its parts' rates and the whole command's minutes), then their sum
    against the budget."""
    chosen = COMMANDS if commands is None else commands
    macs = window_macs()
    rows: list[dict[str, Any]] = []
    total = 0.0  # the commands' seconds as estimated, not their rows' rounded figures
    with tempfile.TemporaryDirectory(prefix="semmap-bench-train-") as tmp:
        for label, flags in chosen.items():
            full = _parse(flags, Path(tmp) / "out.pt")
            parts, info = _measure(full, patches, steps, Path(tmp))
            est = extrapolate(full, parts)
            total += est["total_s"]
            row: dict[str, Any] = {"name": f"train.{label}", "command": f"semmap train {flags}", **info,
                                   **{k: round(v, 5) for k, v in vars(parts).items()},
                                   "steps": _plan(full).total_steps, **{k: round(v, 1) for k, v in est.items()},
                                   "predicted_min": round(est["total_s"] / 60.0, 1)}  # fmt: skip
            if not (full.equivariance or full.edge_windows or full.real_windows):  # a plain step: the batch once
                row["step_gflop"] = round(3 * 2 * macs * full.batch_size / 1e9, 1)
                row["gflop_per_s"] = round(row["step_gflop"] / parts.step_s, 1)
            rows.append(row)
    rows.append({
        "name": "train.total", "commands": list(chosen), "predicted_min": round(total / 60.0, 1),
        "budget_min": BUDGET_MIN, "over_budget": round(total / 60.0 / BUDGET_MIN, 2), "window_macs": macs,
        "threads": torch.get_num_threads(), "bf16": bf16_supported(),
        "machine": f"{platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}",
    })  # fmt: skip
    return rows
