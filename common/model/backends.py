"""The detector's inference backends: one network, several ways to run it.

Every backend maps a batch of frames at the network's input size, BGR uint8 (N, H, W, 3), to crowd
probabilities (N, h, w) float32, and names itself (``name``) and its arithmetic (``dtype``):

- ``eager``: :class:`~common.model.fastnet.InferenceNet` in eager torch, bf16 where the CPU has it
  natively, else fp32; channels-last, ``inference_mode``.
- ``compile``: the same module through ``torch.compile`` (inductor, weights frozen into the graph so
  that oneDNN gets pre-packed weights and fused element-wise work) with dynamic height and width:
  one graph serves every frame size (InferenceNet has no branch on the size); kernels cached on
  disk under ``<cache>/inductor`` so a restart does not pay again (the first compile takes ~20 s on
  2 cores, a cached one ~5 s); its C++ kernels release the GIL while they run
  (:mod:`common.model.inductor`). A batch of several frames would be a second graph (dynamo
  specialises a batch of 1), so this backend takes frames one by one (``batching = False``).
- ``onnx``: the exported fp32 graph (:mod:`common.model.export`) in ONNX Runtime; dynamic shapes.
- ``int8``: the int8 graph of :mod:`common.model.quantize` in ONNX Runtime; dynamic shapes.

``onnx`` and ``int8`` need the ``onnx`` extra; :func:`build_backend` raises
:class:`BackendUnavailableError` (saying what is missing) where it is absent.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from numpy.typing import NDArray

from .cache import cache_root, net_digest
from .dronenet import DroneNet
from .errors import ModelError
from .fastnet import GRAPH_VERSION, InferenceNet
from .inductor import release_gil_in_kernels
from .layers import BACKENDS

__all__ = [
    "BACKENDS",
    "Backend",
    "BackendUnavailableError",
    "build_backend",
    "reference_backend",
]

log = logging.getLogger(__name__)

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
INT8_VERSION = 2  # bump when quantize.py changes what it makes: names the cached int8 files


class BackendUnavailableError(ModelError):
    """A backend that cannot run here (a missing package or compiler); the message says which."""


class Backend(Protocol):
    """``name`` (for logs), ``dtype`` of the heavy layers, ``batching``: whether a pass of several
    frames costs no extra compilation; ``backend(frames (N, H, W, 3) uint8) -> prob (N, h, w)``."""

    name: str
    dtype: str
    batching: bool

    def __call__(self, frames: U8) -> F32: ...


def _nchw(frames: U8) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> a (N, 3, H, W) view with channels-last strides (no copy)."""
    return torch.from_numpy(frames).permute(0, 3, 1, 2)


class TorchBackend:
    """``eager`` and ``compile``: an :class:`InferenceNet` called from torch."""

    def __init__(self, name: str, fn: Callable[[torch.Tensor], torch.Tensor], dtype: str, batching: bool) -> None:
        self.name, self.dtype, self.batching = name, dtype, batching
        self._fn = fn

    def __call__(self, frames: U8) -> F32:
        with torch.inference_mode():
            return np.asarray(self._fn(_nchw(frames)).numpy(), dtype=np.float32)


class OrtBackend:
    """``onnx`` and ``int8``: an ONNX file in ONNX Runtime's CPU provider."""

    def __init__(self, name: str, path: Path, dtype: str, threads: int) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        self.name, self.dtype, self.batching, self.path = name, dtype, True, path
        self._session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        self._input = self._session.get_inputs()[0].name

    def __call__(self, frames: U8) -> F32:
        x = np.ascontiguousarray(frames.transpose(0, 3, 1, 2), dtype=np.float32)
        out = self._session.run(None, {self._input: x})[0]
        return np.asarray(out, dtype=np.float32)


def reference_backend(net: DroneNet, mean_bgr: tuple[float, float, float]) -> TorchBackend:
    """The fp32 reference every backend is checked against: the plain :class:`DroneNet` as trained
    (mean subtracted, torch's LRN, softmax), no rewrites."""
    mean = torch.tensor(mean_bgr, dtype=torch.float32).view(1, 3, 1, 1)
    model = net.eval()

    def fn(x: torch.Tensor) -> torch.Tensor:
        return model.probabilities((x.float() - mean).contiguous(memory_format=torch.channels_last))

    return TorchBackend("reference", fn, "fp32", True)


_compile_lock = threading.Lock()


def _compile_backend(net: DroneNet, mean: tuple[float, float, float], bf16: bool, cache: Path) -> TorchBackend:
    import shutil

    if shutil.which(os.environ.get("CXX", "g++")) is None and shutil.which("c++") is None:
        msg = "torch.compile needs a C++ compiler (g++ or c++ on PATH) and found none"
        raise BackendUnavailableError(msg)
    # Inductor reads its cache folder from the environment when it first compiles.
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(cache / "inductor"))
    import torch._dynamo.config as dynamo_config

    # Sizes are symbolic (one graph for all); the limit only matters for other input dtypes/batches.
    dynamo_config.recompile_limit = max(int(dynamo_config.recompile_limit), 16)
    release_gil_in_kernels()  # other threads (Zenoh's callbacks, the event loop) run meanwhile
    model = InferenceNet(net, mean, torch.bfloat16 if bf16 else torch.float32)
    compiled = torch.compile(model, dynamic=True, options={"freezing": True})

    def fn(x: torch.Tensor) -> torch.Tensor:
        with _compile_lock:  # one call at a time: the graph compiles once, and a call uses every core
            return torch.as_tensor(compiled(x))

    return TorchBackend("compile", fn, "bf16" if bf16 else "fp32", False)


def _onnx_file(net: DroneNet, mean: tuple[float, float, float], cache: Path, int8: bool) -> Path:
    from .export import export_onnx

    digest = f"{net_digest(net, mean)}-g{GRAPH_VERSION}"
    fp32 = cache / "onnx" / f"dronenet-{digest}.onnx"
    if not fp32.is_file():
        export_onnx(net, mean, fp32)
    if not int8:
        return fp32
    from .quantize import quantize_onnx

    q = cache / "onnx" / f"dronenet-{digest}-int8v{INT8_VERSION}.onnx"
    if not q.is_file():
        log.info("calibrating the int8 model on procedural frames -> %s", q)
        quantize_onnx(fp32, q)
    return q


def build_backend(
    name: str,
    net: DroneNet,
    mean_bgr: tuple[float, float, float],
    *,
    bf16: bool,
    threads: int = 0,
    cache_dir: str | Path | None = None,
) -> Backend:
    """The backend ``name`` (one of :data:`BACKENDS`) for these weights. ``bf16`` applies to the
    torch backends; ``threads`` (0: torch's current count) to ONNX Runtime's sessions."""
    cache = cache_root(cache_dir)
    n_threads = threads if threads > 0 else torch.get_num_threads()
    if name == "eager":
        model = InferenceNet(net, mean_bgr, torch.bfloat16 if bf16 else torch.float32)
        return TorchBackend("eager", model, "bf16" if bf16 else "fp32", True)
    if name == "compile":
        return _compile_backend(net, mean_bgr, bf16, cache)
    if name in ("onnx", "int8"):
        try:
            import onnxruntime  # noqa: F401
        except ImportError as err:
            msg = f"backend {name!r} needs the onnx extra (`pip install 'semmap[onnx]'`): {err}"
            raise BackendUnavailableError(msg) from err
        try:
            path = _onnx_file(net, mean_bgr, cache, name == "int8")
        except ImportError as err:
            msg = f"backend {name!r} needs the onnx extra (`pip install 'semmap[onnx]'`): {err}"
            raise BackendUnavailableError(msg) from err
        return OrtBackend(name, path, "int8" if name == "int8" else "fp32", n_threads)
    msg = f"backend must be one of auto, {', '.join(BACKENDS)}; got {name!r}"
    raise ModelError(msg)
