"""`semmap bench model`: heatmap throughput on 1920x1080 frames, ours vs the paper's path, one run.

- ``paper_pad_square_fp32``: the paper's path: the frame padded to 1920x1920, full resolution, fp32.
- ``default``: ours: no padding, the working scale (longest side 700 px), bf16 where native, channels-last.
- ``default_fp32``: ours at the same scale in fp32 (the bf16 accuracy reference).
- ``default_batch3``: three drones' frames in one forward pass (frames per second counts all three).
Frames: the simulator's `square` scene seen from four poses, crowds in view, so that the bf16 vs
fp32 comparison covers probabilities across the whole range.
Also: achieved GFLOP/s (layer arithmetic) against this machine's measured matrix-multiply peak.
"""

from __future__ import annotations

import os
import platform
import time
from typing import Any

import numpy as np
import torch

from common.model.detector import DEFAULT_WEIGHTS, Detector, load_weights
from common.model.dronenet import DroneNet, output_size

W, H = 1920, 1080


def dronenet_gflop(height: int, width: int) -> float:
    """Multiply-adds x 2 of one forward pass at an input of height x width (convolutions only)."""
    total = 0.0
    h, w = (height - 4) // 2 + 1, (width - 4) // 2 + 1
    total += h * w * 96 * 3 * 16
    h, w = int(np.ceil((h - 3) / 2)) + 1, int(np.ceil((w - 3) / 2)) + 1
    for c_out, c_in_per_group in ((128, 48), (256, 128), (256, 128), (128, 128)):
        h, w = h - 2, w - 2
        total += h * w * c_out * c_in_per_group * 9
    h, w = int(np.ceil((h - 3) / 2)) + 1, int(np.ceil((w - 3) / 2)) + 1
    oh, ow = output_size(height, width)
    total += oh * ow * 2 * 128 * 121
    return 2 * total / 1e9


def matmul_peak_gflops(dtype: torch.dtype, n: int = 2048, reps: int = 5) -> float:
    a = torch.randn(n, n, dtype=dtype)
    b = torch.randn(n, n, dtype=dtype)
    torch.matmul(a, b)
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        torch.matmul(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def _frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """1920x1080 frames of the simulator's `square` scene with its crowds in view (nadir and oblique)."""
    from common.camera import Camera, gimbal_to_cam2world
    from common.sim.render import Renderer
    from common.sim.scene import build_scene

    scene = build_scene("square", seed)
    renderer = Renderer(scene, Camera.from_sensor(6.72, 9.6, 5.4, W, H))
    poses = [((-12.0, 12.0, 100.0), (0.0, -90.0)), ((-12.0, -40.0, 90.0), (0.0, -60.0)),
             ((30.0, 40.0, 120.0), (-90.0, -75.0)), ((-40.0, 60.0, 70.0), (45.0, -85.0))]  # fmt: skip
    return [renderer.render(np.array(pos), gimbal_to_cam2world(yaw, pitch, 0.0)) for pos, (yaw, pitch) in poses[:n]]


def _time(fn: Any, frames: list[np.ndarray], reps: int) -> float:
    fn(frames[0])  # warm-up
    t0 = time.perf_counter()
    for i in range(reps):
        fn(frames[i % len(frames)])
    return (time.perf_counter() - t0) / reps


def run(reps: int = 20, paper_reps: int = 3) -> list[dict[str, Any]]:
    weights = "shipped" if DEFAULT_WEIGHTS.is_file() else "random-init"
    if DEFAULT_WEIGHTS.is_file():
        net, mean, _ = load_weights(DEFAULT_WEIGHTS)
    else:
        net, mean = DroneNet(), (104.0, 116.7, 122.7)
    frames = _frames(4)
    machine = (
        f"{platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
    fast = Detector(net, mean)
    fp32 = Detector(net, mean, bf16=False)
    scale = fast.scale_for(W, H)
    sw, sh = round(W * scale), round(H * scale)
    peak32 = matmul_peak_gflops(torch.float32)
    peak16 = matmul_peak_gflops(torch.bfloat16) if fast.bf16 else float("nan")

    def paper(frame: np.ndarray) -> None:
        sq = np.zeros((W, W, 3), np.uint8)
        sq[:H] = frame
        fp32.infer(sq, scale=1.0)

    results: list[dict[str, Any]] = []

    def add(name: str, sec: float, width: int, height: int, dtype: str, frames_per_call: int = 1) -> dict[str, Any]:
        gflop = dronenet_gflop(height, width) * frames_per_call
        r: dict[str, Any] = {
            "name": name,
            "fps": frames_per_call / sec,
            "ms_per_frame": 1000 * sec / frames_per_call,
            "width": width,
            "height": height,
            "dtype": dtype,
            "gflop_per_frame": gflop / frames_per_call,
            "gflops_achieved": gflop / sec,
            "matmul_peak_gflops": peak16 if dtype == "bf16" else peak32,
            "weights": weights,
            "machine": machine,
        }
        r["fraction_of_peak"] = r["gflops_achieved"] / r["matmul_peak_gflops"]
        results.append(r)
        return r

    t_paper = _time(paper, frames, paper_reps)
    add("paper_pad_square_fp32", t_paper, W, W, "fp32")
    t_fast = _time(lambda f: fast.infer(f), frames, reps)
    ours = add("default", t_fast, sw, sh, fast.dtype)
    t_32 = _time(lambda f: fp32.infer(f), frames, reps)
    add("default_fp32", t_32, sw, sh, "fp32")
    t_b3 = _time(lambda f: fast.infer_batch([f, frames[1], frames[2]]), frames, max(reps // 3, 2))
    add("default_batch3", t_b3, sw, sh, fast.dtype, frames_per_call=3)
    diffs = [float(np.abs(fast.infer(f).prob - fp32.infer(f).prob).max()) for f in frames]
    ours["speedup_vs_paper"] = t_paper / t_fast
    ours["bf16_vs_fp32_max_abs_diff"] = max(diffs)
    return results
