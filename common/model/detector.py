"""Fast crowd heatmaps from whole frames: ``load_detector(weights) -> Detector``.

No padding to a square (the network is fully convolutional); frames are resized to the working
scale (longest side ``max_side`` pixels by default, the authors' ~700 px), or to a scale chosen from
telemetry so that people appear at the size seen in training. The network runs on a backend
(:mod:`common.model.backends`: eager torch, ``torch.compile``, ONNX Runtime fp32 or int8), chosen by
configuration or, with ``backend="auto"``, the fastest one measured correct against fp32 on this
machine (:mod:`common.model.selection`). bf16 where the CPU runs it natively, unless switched off.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from .backends import BACKENDS, INT8_VERSION, Backend, build_backend
from .cache import machine_key, net_digest
from .dronenet import MEAN_BGR, RECEPTIVE_FIELD, STRIDE, DroneNet
from .errors import FrameTooSmallError, ModelError
from .fastnet import GRAPH_VERSION
from .memo import HeatmapMemo
from .selection import Bounds, select_backend
from .train import bf16_supported
from .views import cell_centres, combine_views, sample_at, views_of

__all__ = ["DEFAULT_WEIGHTS", "Detector", "Heatmap", "load_detector", "load_weights"]

log = logging.getLogger(__name__)

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "dronenet_synth.pt"
U8 = NDArray[np.uint8]


@dataclass(frozen=True)
class Heatmap:
    """Crowd probability per heatmap cell and the affine map from cells to frame pixels.

    ``prob`` (h, w) float32 in [0, 1]. Cell (i, j) is centred on frame pixel
    ``(u, v) = (offset[0] + stride[0] * j, offset[1] + stride[1] * i)`` (pixel (0, 0) = centre of the
    top-left pixel); it sees a square of ``RECEPTIVE_FIELD / scale`` frame pixels around it.
    """

    prob: NDArray[np.float32]
    frame_w: int
    frame_h: int
    stride: tuple[float, float]
    offset: tuple[float, float]
    scale: tuple[float, float]

    def cell_to_pixel(self, ij: NDArray[np.float64]) -> NDArray[np.float64]:
        """Cells (N, 2) as (row i, column j), fractional allowed -> frame pixels (N, 2) as (u, v)."""
        ij = np.asarray(ij, dtype=np.float64).reshape(-1, 2)
        return np.column_stack([self.offset[0] + self.stride[0] * ij[:, 1], self.offset[1] + self.stride[1] * ij[:, 0]])

    def to_uint8(self) -> U8:
        """The probabilities as on the wire: uint8, p * 255 rounded."""
        return np.asarray(np.clip(np.rint(self.prob * 255.0), 0, 255), dtype=np.uint8)


def load_weights(path: str | Path) -> tuple[DroneNet, tuple[float, float, float], dict[str, Any]]:
    """A DroneNet and its input mean from a weights file written by ``semmap train`` or
    ``semmap model import-caffe``."""
    p = Path(path)
    if p.is_dir():
        msg = f"weights file {p} is a folder, not a weights file"
        raise ModelError(msg)
    if not p.is_file():
        msg = f"weights file {p} not found (train one with `semmap train --synthetic N --out {p}`)"
        raise ModelError(msg)
    try:
        blob = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many kinds for a broken file, in paragraphs of advice
        log.debug("torch.load(%s): %s", p, err)
        msg = f"could not read weights file {p} (not a semmap/torch weights file)"
        raise ModelError(msg) from err
    if not isinstance(blob, dict) or blob.get("format") != "semmap-dronenet":
        what = f"format {blob.get('format')!r}" if isinstance(blob, dict) else f"a {type(blob).__name__}"
        msg = f"could not read weights file {p} (a torch file, but not semmap's: {what}, not a 'semmap-dronenet' dict)"
        raise ModelError(msg)
    state, mean_bgr = blob.get("state_dict"), blob.get("mean_bgr", MEAN_BGR)
    if not isinstance(state, dict) or not isinstance(mean_bgr, list | tuple) or len(mean_bgr) != 3:
        msg = f"{p}: a semmap weights file without a state_dict or a 3-value mean_bgr (got mean_bgr {mean_bgr!r:.60})"
        raise ModelError(msg)
    net = DroneNet()
    try:
        net.load_state_dict(state)
    except RuntimeError as err:
        lines = [line.strip() for line in str(err).splitlines()[1:] if line.strip()]  # under torch's heading
        detail = "; ".join(lines) or str(err)
        msg = f"{p}: weights do not fit DroneNet: {detail if len(detail) <= 200 else detail[:200] + '...'}"
        raise ModelError(msg) from err
    mean = tuple(float(x) for x in mean_bgr)
    return net, (mean[0], mean[1], mean[2]), dict(blob.get("meta", {}))


class Detector:
    """Crowd heatmaps for frames of any size (BGR uint8, (H, W, 3)).

    ``backend``: ``"auto"``, one of :data:`~common.model.backends.BACKENDS`, or a
    :class:`~common.model.backends.Backend` object to run as it is. ``"auto"`` resolves at
    :meth:`warm_up` (or the first frame): the fastest backend that passes the check against fp32 at
    that working size (``bounds``, real frames from ``check_dir``); later sizes keep the choice.
    ``threads`` (0: torch's default, the physical cores) sets torch's and ONNX Runtime's intra-op
    threads. ``max_batch``: most frames of one size in one pass (backends that batch).
    ``candidates``: the backends auto-selection may choose from. ``memo_dir``: keep every heatmap
    there by its network input (:mod:`common.model.memo`) and reuse it when the same input comes
    again on the same backend (a recorded flight mapped again); None (default): always compute.
    ``views`` (1, 2, 4 or 8; default 1): every heatmap the mean of the frame's heatmaps in that many
    turns and mirrorings (:mod:`common.model.views`), at that many network passes a frame.
    """

    def __init__(
        self,
        net: DroneNet,
        mean_bgr: tuple[float, float, float] = MEAN_BGR,
        *,
        max_side: int = 700,
        bf16: bool | None = None,
        threads: int = 0,
        backend: str | Backend = "eager",
        bounds: Bounds | None = None,
        check_dir: str | Path | None = None,
        cache_dir: str | Path | None = None,
        max_batch: int = 8,
        candidates: Sequence[str] = BACKENDS,
        memo_dir: str | Path | None = None,
        views: int = 1,
    ) -> None:
        self.views = views_of(views)
        if isinstance(backend, str) and backend != "auto" and backend not in BACKENDS:
            msg = f"backend must be one of auto, {', '.join(BACKENDS)}; got {backend!r}"
            raise ModelError(msg)
        if threads > 0:
            torch.set_num_threads(threads)
        self.threads = torch.get_num_threads()  # torch's default: the physical cores
        self.max_batch = max(int(max_batch), 1)
        self.net = net.eval()
        self.mean = mean_bgr
        self.max_side = int(max_side)
        self.bf16 = bf16_supported() if bf16 is None else bool(bf16)
        if self.bf16 and not bf16_supported():
            log.warning("bf16 asked for, but this CPU has no native bf16: running fp32")
            self.bf16 = False
        self.requested_backend = backend if isinstance(backend, str) else backend.name
        self.bounds = bounds or Bounds()
        self.check_dir = check_dir
        self.cache_dir = cache_dir
        self.candidates = tuple(candidates)
        self.selection: list[dict[str, Any]] = []  # what auto-selection measured, one record per candidate
        self._backend: Backend | None = None
        self._resolving = threading.Lock()
        self.memo = HeatmapMemo(memo_dir) if memo_dir is not None else None
        self._memo_context = ""
        if not isinstance(backend, str):
            self._backend = backend
        elif backend != "auto":
            self._backend = build_backend(
                backend, self.net, mean_bgr, bf16=self.bf16, threads=self.threads, cache_dir=cache_dir
            )

    @property
    def backend(self) -> str:
        """The backend's name (``"auto"`` until auto-selection has run)."""
        return self._backend.name if self._backend is not None else "auto"

    def _resolve(self, width: int, height: int) -> Backend:
        """The backend, choosing it now (at network input size width x height) if it is ``auto``."""
        with self._resolving:  # two first frames in two threads choose once
            if self._backend is None:
                self._backend, self.selection = select_backend(
                    self.net, self.mean, width, height, bf16=self.bf16, threads=self.threads, bounds=self.bounds,
                    check_dir=self.check_dir, cache_dir=self.cache_dir, candidates=self.candidates,
                )  # fmt: skip
            return self._backend

    def warm_up(self, width: int, height: int, scale: float | None = None) -> str:
        """Get ready for frames of width x height at ``scale`` (default: :meth:`scale_for`): choose the
        backend if auto, and run one frame so compilation and first-call costs are paid now, not on
        the first real frame. Returns the backend's name. Await it (in a thread) before going live."""
        self.infer(np.zeros((height, width, 3), np.uint8), scale)
        return self.backend

    @property
    def dtype(self) -> str:
        """The arithmetic of the network's heavy layers: ``bf16``, ``fp32`` or ``int8``."""
        if self._backend is not None:
            return self._backend.dtype
        return "bf16" if self.bf16 else "fp32"

    def scale_for(self, width: int, height: int) -> float:
        """The default working scale: the longest side becomes ``max_side`` (never upsampled)."""
        return min(1.0, self.max_side / max(width, height))

    @staticmethod
    def scale_from_gsd(frame_gsd_m: float, target_gsd_m: float = 0.12) -> float:
        """Scale that brings a frame of ``frame_gsd_m`` metres per pixel (from altitude above ground,
        focal length and sensor size: ``height / fx`` at nadir) to the training data's typical GSD."""
        if not (math.isfinite(frame_gsd_m) and frame_gsd_m > 0):
            msg = f"frame_gsd_m must be positive, got {frame_gsd_m!r}"
            raise ModelError(msg)
        return float(np.clip(frame_gsd_m / target_gsd_m, 0.05, 2.0))

    @staticmethod
    def frame_gsd(height_above_ground_m: float, pitch_deg: float, fx_px: float) -> float:
        """Ground sampling distance (m/px) at the image centre of a camera ``height_above_ground_m``
        up, gimbal pitch ``pitch_deg`` (-90 = nadir), focal length ``fx_px`` pixels (flat ground)."""
        down = math.sin(math.radians(-pitch_deg))
        if not (height_above_ground_m > 0 and down > 0.05 and fx_px > 0):
            msg = (
                f"need a camera above ground looking down: height {height_above_ground_m!r} m, "
                f"pitch {pitch_deg!r} deg, fx {fx_px!r} px"
            )
            raise ModelError(msg)
        return height_above_ground_m / down / fx_px

    def scale_from_telemetry(self, height_above_ground_m: float, pitch_deg: float, fx_px: float) -> float:
        """The inference scale that shows people at the training data's size, from telemetry."""
        return self.scale_from_gsd(self.frame_gsd(height_above_ground_m, pitch_deg, fx_px))

    def _prepare(self, frame: U8, scale: float) -> tuple[U8, tuple[float, float]]:
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            msg = f"frame must be BGR uint8 of shape (H, W, 3), got {frame.dtype} {frame.shape}"
            raise ModelError(msg)
        h, w = frame.shape[:2]
        nw, nh = max(round(w * scale), 1), max(round(h * scale), 1)
        if min(nw, nh) < RECEPTIVE_FIELD:
            msg = f"frame {w}x{h} at scale {scale:.3f} is {nw}x{nh}, smaller than the network's {RECEPTIVE_FIELD} px"
            raise FrameTooSmallError(msg)
        img = frame if (nw, nh) == (w, h) else cv2.resize(frame, (nw, nh), interpolation=cv2.INTER_AREA)
        # contiguous: a view with negative strides (rgb[..., ::-1]) is not something torch can wrap
        return np.ascontiguousarray(img, dtype=np.uint8), (nw / w, nh / h)

    def _heatmap(self, prob: NDArray[np.float32], w: int, h: int, s: tuple[float, float]) -> Heatmap:
        centre = (RECEPTIVE_FIELD - 1) / 2.0  # 63.5: centre of a cell's receptive field, network pixels
        stride = (STRIDE / s[0], STRIDE / s[1])
        offset = ((centre + 0.5) / s[0] - 0.5, (centre + 0.5) / s[1] - 0.5)
        return Heatmap(prob=prob, frame_w=w, frame_h=h, stride=stride, offset=offset, scale=s)

    def infer_batch(self, frames: list[U8], scale: float | None = None) -> list[Heatmap]:
        """Heatmaps of several frames (e.g. one per drone, as queued). Frames of the same size go
        through the network together, up to ``max_batch`` a pass, where the backend batches without
        recompiling; ``compile`` runs them one by one (a batch would be a second graph to compile).
        With ``views`` > 1, each frame's views go through together and their heatmaps are averaged."""
        if len(self.views) == 1:
            return self._infer_plain(frames, scale)
        out = []
        for f in frames:
            ref, prob = combine_views(f, self.views, lambda fs: self._infer_plain(fs, scale))
            out.append(replace(ref, prob=prob))
        return out

    def _infer_plain(self, frames: list[U8], scale: float | None) -> list[Heatmap]:
        out: list[Heatmap | None] = [None] * len(frames)
        groups: dict[tuple[int, int], list[int]] = {}
        for i, f in enumerate(frames):
            groups.setdefault((f.shape[1], f.shape[0]), []).append(i)
        for (w, h), idx in groups.items():
            s = self.scale_for(w, h) if scale is None else float(scale)
            prepared = [self._prepare(frames[i], s) for i in idx]
            nh, nw = prepared[0][0].shape[:2]
            backend = self._resolve(nw, nh)
            probs: list[NDArray[np.float32] | None] = [None] * len(idx)
            keys = self._memo_keys(backend, [p[0] for p in prepared])
            if self.memo is not None:
                probs = [self.memo.get(k) for k in keys]
            todo = [k for k, p in enumerate(probs) if p is None]
            step = self.max_batch if backend.batching else 1
            for k0 in range(0, len(todo), step):
                chunk = todo[k0 : k0 + step]
                x = prepared[chunk[0]][0][None] if len(chunk) == 1 else np.stack([prepared[k][0] for k in chunk])
                prob = backend(x)
                for j, k in enumerate(chunk):
                    probs[k] = prob[j]
                    if self.memo is not None:
                        self.memo.put(keys[k], prob[j])
            for k, i in enumerate(idx):
                p = probs[k]
                assert p is not None
                out[i] = self._heatmap(p, w, h, prepared[k][1])
        return [hm for hm in out if hm is not None]

    def _memo_keys(self, backend: Backend, images: list[U8]) -> list[str]:
        """The memo's record names of network inputs on ``backend`` (none without a memo)."""
        if self.memo is None:
            return []
        if not self._memo_context.startswith(f"{backend.name}|{backend.dtype}|"):
            # the versions of the inference graph and of the int8 model (its calibration): what the
            # backends compute changes with them, as the names of their cached model files do
            version = f"g{GRAPH_VERSION}-int8v{INT8_VERSION}"
            self._memo_context = "|".join(
                (backend.name, backend.dtype, version, str(self.threads), net_digest(self.net, self.mean),
                 machine_key())
            )  # fmt: skip
        return [self.memo.key(self._memo_context, img) for img in images]

    def infer(self, frame_bgr: U8, scale: float | None = None) -> Heatmap:
        """The crowd heatmap of one frame (BGR uint8 (H, W, 3)); ``scale`` overrides the default."""
        return self.infer_batch([frame_bgr], scale)[0]

    def infer_pyramid(self, frame_bgr: U8, scales: tuple[float, ...] = (1.0, 0.5), combine: str = "mean") -> Heatmap:
        """A small pyramid for frames without telemetry: the heatmaps at ``scales`` times the working
        scale, each sampled (bilinear, edges held) at the cell centres of the first scale's heatmap and
        combined per cell (``mean`` or ``max``). Scales at which the frame would be smaller than the
        network's input are left out. The result has the first scale's grid."""
        if not scales or any(not (math.isfinite(s) and s > 0) for s in scales) or combine not in ("mean", "max"):
            msg = f"pyramid needs positive scales and combine 'mean' or 'max', got {scales!r}, {combine!r}"
            raise ModelError(msg)
        h, w = frame_bgr.shape[:2]
        base = self.scale_for(w, h)
        usable = [s for s in scales if min(round(w * base * s), round(h * base * s)) >= RECEPTIVE_FIELD]
        maps = [self.infer_batch([frame_bgr], base * s)[0] for s in (usable or [scales[0]])]
        ref = maps[0]
        uv = cell_centres(ref)
        stack = np.stack([ref.prob] + [sample_at(hm, uv, ref.prob.shape) for hm in maps[1:]])
        prob = stack.mean(axis=0) if combine == "mean" else stack.max(axis=0)
        return Heatmap(
            prob=np.asarray(prob, dtype=np.float32),
            frame_w=ref.frame_w,
            frame_h=ref.frame_h,
            stride=ref.stride,
            offset=ref.offset,
            scale=ref.scale,
        )


def load_detector(
    weights: str | Path | None = None,
    *,
    backend: str = "auto",
    bf16: bool | None = None,
    threads: int = 0,
    **kwargs: Any,
) -> Detector:
    """A :class:`Detector` with ``weights`` (default: the shipped synthetic-data weights).

    ``backend``: ``"auto"`` (default: the fastest correct one here, chosen at :meth:`Detector.warm_up`)
    or ``"eager"``, ``"compile"``, ``"onnx"``, ``"int8"``; ``bf16``: None = where native, False = fp32
    only (what a board without bf16 runs); ``threads``: 0 = torch's default (the physical cores).
    Other keyword arguments go to :class:`Detector` (``max_side``, ``max_batch``, ``bounds``,
    ``check_dir``, ``cache_dir``, ``candidates``, ``memo_dir``, ``views``)."""
    net, mean, _meta = load_weights(weights or DEFAULT_WEIGHTS)
    return Detector(net, mean, backend=backend, bf16=bf16, threads=threads, **kwargs)
