"""`semmap bench model`: heatmap throughput on 1920x1080 frames, per backend and dtype, one run.

Rows (``name``):
- ``paper_pad_square_fp32``: the paper's path: the frame padded to 1920x1920, full resolution, fp32.
- ``baseline_default`` / ``baseline_fp32``: the detector before issue 11 (the plain DroneNet module,
  mean subtracted in fp32, torch's LRN, bf16 autocast where native / fp32), at the working scale.
- ``<backend>_<dtype>``: each backend of :mod:`common.model.backends` (``eager``, ``compile``,
  ``onnx``, ``int8``), bf16 and fp32 where the backend has both.
- ``default`` / ``default_fp32``: what ``load_detector(backend="auto")`` chooses here, with bf16 where
  native / with the bf16 switch off (what an ARM board runs); ``default_batch3``: three drones'
  frames of the same size in one ``infer_batch`` call.
Every row has ``fps``, ``ms_per_frame``, ``fraction_of_peak`` (achieved GFLOP/s of the layer
arithmetic over the matrix-multiply peak of its dtype, measured in the same run: torch.matmul for
fp32/bf16, ONNX Runtime's MatMulInteger for int8), ``max_abs_dp_vs_fp32`` and ``flipped_fraction``
(cells whose p > 0.5 flips) against the fp32 reference on the real frames of
``../shared/realdata/images`` cut to the working size, and the same on the rendered frames
(``*_sim``: the simulator's `square` scene from four poses, crowds in view).
"""

from __future__ import annotations

import logging
import os
import platform
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from common.model.backends import BACKENDS, BackendUnavailableError
from common.model.detector import DEFAULT_WEIGHTS, Detector, load_weights
from common.model.dronenet import MEAN_BGR, DroneNet, output_size
from common.model.selection import check_backend, default_check_dir, load_check_frames, reference_probs
from common.model.train import bf16_supported

from .timing import best_time

W, H = 1920, 1080
U8 = NDArray[np.uint8]
log = logging.getLogger(__name__)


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


def _best_of(fn: Callable[[], Any], reps: int) -> float:
    fn()  # warm-up
    return best_time(fn, reps)


def matmul_peak_gflops(dtype: torch.dtype, n: int = 2048, reps: int = 5) -> float:
    a = torch.randn(n, n, dtype=dtype)
    b = torch.randn(n, n, dtype=dtype)
    return 2 * n**3 / _best_of(lambda: torch.matmul(a, b), reps) / 1e9


def int8_matmul_peak_gops(n: int = 2048, reps: int = 5) -> float:
    """uint8 x int8 -> int32 matrix multiply in ONNX Runtime (what the int8 backend's convolutions
    run on); NaN without the onnx extra."""
    try:
        import onnxruntime as ort
        from onnx import TensorProto, helper
    except ImportError:
        return float("nan")
    g = helper.make_graph(
        [helper.make_node("MatMulInteger", ["a", "b"], ["c"])], "mm",
        [helper.make_tensor_value_info("a", TensorProto.UINT8, [n, n]),
         helper.make_tensor_value_info("b", TensorProto.INT8, [n, n])],
        [helper.make_tensor_value_info("c", TensorProto.INT32, [n, n])],
    )  # fmt: skip
    so = ort.SessionOptions()
    so.intra_op_num_threads = torch.get_num_threads()
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    s = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feed = {"a": rng.integers(0, 255, (n, n), dtype=np.uint8), "b": rng.integers(-128, 127, (n, n), dtype=np.int8)}
    return 2 * n**3 / _best_of(lambda: s.run(None, feed), reps) / 1e9


def _frames(n: int, seed: int = 0) -> list[U8]:
    """1920x1080 frames of the simulator's `square` scene with its crowds in view (nadir and oblique)."""
    from common.camera import Camera, gimbal_to_cam2world
    from common.sim.render import Renderer
    from common.sim.scene import build_scene

    scene = build_scene("square", seed)
    renderer = Renderer(scene, Camera.from_sensor(6.72, 9.6, 5.4, W, H))
    poses = [((-12.0, 12.0, 100.0), (0.0, -90.0)), ((-12.0, -40.0, 90.0), (0.0, -60.0)),
             ((30.0, 40.0, 120.0), (-90.0, -75.0)), ((-40.0, 60.0, 70.0), (45.0, -85.0))]  # fmt: skip
    return [renderer.render(np.array(pos), gimbal_to_cam2world(yaw, pitch, 0.0)) for pos, (yaw, pitch) in poses[:n]]


def _time(fn: Callable[[U8], Any], frames: list[U8], reps: int) -> float:
    fn(frames[0])  # warm-up
    t0 = time.perf_counter()
    for i in range(reps):
        fn(frames[i % len(frames)])
    return (time.perf_counter() - t0) / reps


class _AtScale1:
    """A detector as a backend for :func:`check_backend`: frames already at the working size."""

    name, dtype, batching = "detector", "", True

    def __init__(self, det: Detector) -> None:
        self.det = det

    def __call__(self, frames: U8) -> np.ndarray:
        return np.stack([hm.prob for hm in self.det.infer_batch(list(frames), 1.0)])


class _Baseline:
    """The detector's network call before issue 11: plain DroneNet, fp32 mean subtraction,
    channels-last, bf16 autocast where native (``Detector`` then did exactly this)."""

    name, batching = "baseline", True

    def __init__(self, net: DroneNet, mean: tuple[float, float, float], bf16: bool) -> None:
        self.net = net.eval().to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.mean = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
        self.bf16, self.dtype = bf16, "bf16" if bf16 else "fp32"

    @torch.inference_mode()
    def __call__(self, frames: U8) -> np.ndarray:
        x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() - self.mean
        x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            logits = self.net(x)
        return torch.softmax(logits.float(), dim=1)[:, 1].numpy().astype(np.float32)


def run(reps: int = 40, paper_reps: int = 3) -> list[dict[str, Any]]:
    weights = "shipped" if DEFAULT_WEIGHTS.is_file() else "random-init"
    if DEFAULT_WEIGHTS.is_file():
        net, mean, _ = load_weights(DEFAULT_WEIGHTS)
    else:
        net, mean = DroneNet(), MEAN_BGR
    frames = _frames(4)
    machine = (
        f"{platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
    native_bf16 = bf16_supported()
    fp32_ref = Detector(net, mean, bf16=False)
    scale = fp32_ref.scale_for(W, H)
    sw, sh = round(W * scale), round(H * scale)
    real = load_check_frames(sw, sh, limit=0)
    sim = [np.asarray(cv2.resize(f, (sw, sh), interpolation=cv2.INTER_AREA), np.uint8) for f in frames]
    real_ref, sim_ref = reference_probs(net, mean, real), reference_probs(net, mean, sim)
    peaks = {"fp32": matmul_peak_gflops(torch.float32), "int8": int8_matmul_peak_gops()}
    peaks["bf16"] = matmul_peak_gflops(torch.bfloat16) if native_bf16 else float("nan")
    check_dir = default_check_dir()
    results: list[dict[str, Any]] = []

    def add(name: str, sec: float, width: int, height: int, dtype: str, frames_per_call: int = 1,
            det: Detector | None = None, extra: dict[str, Any] | None = None,
            passes: int = 1) -> dict[str, Any]:  # fmt: skip
        gflop = dronenet_gflop(height, width) * frames_per_call * passes  # passes: network passes a frame (views)
        r: dict[str, Any] = {"name": name, "fps": frames_per_call / sec, "ms_per_frame": 1000 * sec / frames_per_call,
                             "width": width, "height": height, "dtype": dtype,
                             "gflop_per_frame": gflop / frames_per_call, "gflops_achieved": gflop / sec,
                             "matmul_peak_gflops": peaks[dtype]}  # fmt: skip
        if det is not None:
            at_scale_1 = _AtScale1(det)
            c_real, c_sim = check_backend(at_scale_1, real, real_ref), check_backend(at_scale_1, sim, sim_ref)
            r.update(backend=det.backend, max_abs_dp_vs_fp32=c_real.max_abs_dp,
                     flipped_fraction=c_real.flipped_fraction, real_frames=c_real.frames,
                     max_abs_dp_vs_fp32_sim=c_sim.max_abs_dp, flipped_fraction_sim=c_sim.flipped_fraction)  # fmt: skip
        r.update(extra or {}, weights=weights, machine=machine, check_frames=str(check_dir))
        results.append(r)
        # peaks are final only after the timing rounds: fractions are filled in at the end
        log.info("%s: %.1f ms/frame", name, r["ms_per_frame"])
        return r

    def paper(frame: U8) -> None:
        sq = np.zeros((W, W, 3), np.uint8)
        sq[:H] = frame
        fp32_ref.infer(sq, scale=1.0)

    t_paper = _time(paper, frames, paper_reps)
    add("paper_pad_square_fp32", t_paper, W, W, "fp32")
    # Build every configuration first, then time them in interleaved rounds (median of rounds), so
    # that other work on a shared machine slows all of them alike rather than one of them.
    runs: list[tuple[str, Detector, int, dict[str, Any]]] = []
    for name, bf16 in (("baseline_default", native_bf16), ("baseline_fp32", False)):
        if name == "baseline_default" and not native_bf16:
            continue  # without native bf16 the old default was the fp32 path
        runs.append((name, Detector(net, mean, backend=_Baseline(net, mean, bf16), bf16=bf16), 1, {}))
    for backend in BACKENDS:
        for bf16 in ([True] if native_bf16 and backend in ("eager", "compile") else []) + [False]:
            try:
                det = Detector(net, mean, backend=backend, bf16=bf16)
            except BackendUnavailableError as err:
                log.warning("bench: %s", err)
                continue
            runs.append((f"{backend}_{det.dtype}", det, 1, {}))
    for name, native in (("default", True), ("default_fp32", False)):
        t0 = time.perf_counter()
        auto = Detector(net, mean, backend="auto", bf16=None if native else False)
        auto.warm_up(W, H)
        extra = {"warm_up_s": time.perf_counter() - t0, "selection": auto.selection}
        runs.append((name, auto, 1, extra))
        if name == "default":
            runs.append(("default_batch3", auto, 3, {}))
            for n in (2, 8):  # the frame's turns and mirrorings averaged: n passes a frame, on the same backend
                views = Detector(net, mean, backend=auto.backend, bf16=auto.bf16, views=n)
                runs.append((f"default_views{n}", views, 1, {"views": n}))
    times: dict[str, list[float]] = {name: [] for name, *_ in runs}
    for det in {id(r[1]): r[1] for r in runs}.values():
        det.infer_batch(frames[:3])  # warm-up: first calls, and compile's batch shapes
    for _ in range(max(reps // len(frames), 1)):
        for name, det, per_call, _extra in runs:
            t0 = time.perf_counter()
            for i in range(len(frames)):
                det.infer_batch([frames[(i + k) % len(frames)] for k in range(per_call)])
            times[name].append((time.perf_counter() - t0) / len(frames) / per_call)
        peaks["fp32"] = max(peaks["fp32"], matmul_peak_gflops(torch.float32, reps=2))
        if native_bf16:
            peaks["bf16"] = max(peaks["bf16"], matmul_peak_gflops(torch.bfloat16, reps=2))
        peaks["int8"] = max(peaks["int8"], int8_matmul_peak_gops(reps=2))
    sec = {name: float(np.median(ts)) for name, ts in times.items()}
    for name, det, per_call, extra in runs:
        if name.startswith("default"):
            base = sec.get("baseline_default", sec["baseline_fp32"]) if name != "default_fp32" else sec["baseline_fp32"]
            extra = {**extra, "speedup_vs_baseline": base / sec[name], "speedup_vs_paper": t_paper / sec[name]}
        passes = len(det.views)  # network passes a frame
        add(name, sec[name] * per_call, sw, sh, det.dtype, per_call, det=det if per_call == 1 and passes == 1 else None,
            extra={"backend": det.backend, **extra}, passes=passes)  # fmt: skip
    for r in results:
        r["matmul_peak_gflops"] = peaks[r["dtype"]]
        r["fraction_of_peak"] = r["gflops_achieved"] / r["matmul_peak_gflops"]
    return results
