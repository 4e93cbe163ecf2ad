"""int8 post-training quantisation of the exported network, calibrated on procedural frames.

ONNX Runtime's static QDQ quantisation: conv2..conv5 (96 % of the multiply-adds) get int8 weights
per output channel and uint8 activations per tensor, each range the 99.99th percentile of what
the activation takes on ``calibration_frames`` (mosaics of the synthetic training patches of
:mod:`common.model.data`, a fixed seed: the same weights always give the same int8 model). Clipping
the rarest 0.01 % gives the other values finer steps: against fp32 on the real frames, max |dp|
0.029 -> 0.019 (val) and 0.018 -> 0.013 (train), on rendered crowds 0.059 -> 0.036
(docs/benchmarks.md; 99.999 and 99.9, entropy and rendered-scene calibration measured worse).
conv1 (raw 0-255 input), the LRN's window sum and conv6 (the logits) stay fp32: they are cheap and
the most sensitive. ONNX Runtime runs the int8 convolutions with VNNI on x86 and dot-product instructions on ARM.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..files import atomic_path
from .errors import ModelError
from .export import INPUT_NAME

__all__ = ["CALIBRATION_PERCENTILE", "CALIBRATION_SEED", "QUANTIZED_CONVS", "calibration_frames", "quantize_onnx"]

CALIBRATION_SEED = 20_011
QUANTIZED_CONVS = ("conv2", "conv3", "conv4", "conv5")
PATCH = 128
CALIBRATION_PERCENTILE = 99.99


def calibration_frames(
    n: int = 12, rows: int = 3, cols: int = 5, seed: int = CALIBRATION_SEED
) -> list[NDArray[np.uint8]]:
    """``n`` BGR frames of ``rows`` x ``cols`` synthetic 128-px patches (half with crowds, shuffled
    by ``seed``): (rows * 128, cols * 128, 3) uint8 each."""
    from .data import make_dataset

    k = rows * cols
    images, _ = make_dataset(n * k, seed)
    tiles = images.reshape(n, rows, cols, PATCH, PATCH, 3).transpose(0, 1, 3, 2, 4, 5)
    return [np.ascontiguousarray(t.reshape(rows * PATCH, cols * PATCH, 3)) for t in tiles]


class _Frames:
    """ONNX Runtime's calibration data reader over a list of frames."""

    def __init__(self, frames: list[NDArray[np.uint8]]) -> None:
        self._it = iter(frames)

    def get_next(self) -> dict[str, NDArray[np.float32]] | None:
        f = next(self._it, None)
        return None if f is None else {INPUT_NAME: f.transpose(2, 0, 1)[None].astype(np.float32)}


def quantize_onnx(
    fp32_path: str | Path,
    out_path: str | Path,
    frames: list[NDArray[np.uint8]] | None = None,
    *,
    percentile: float = CALIBRATION_PERCENTILE,
) -> Path:
    """The int8 model of the fp32 ONNX file ``fp32_path`` at ``out_path``, calibrated on ``frames``
    (default: :func:`calibration_frames`); each activation's range the ``percentile``-th of its
    values there (100: the whole range they take there)."""
    if not 50.0 < percentile <= 100.0:
        msg = f"percentile must be in (50, 100]; got {percentile!r}"
        raise ModelError(msg)
    try:
        import onnx
        from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    except ImportError as err:
        msg = f"int8 quantisation needs the onnx extra (`pip install 'semmap[onnx]'`): {err}"
        raise ModelError(msg) from err
    src, out = Path(fp32_path), Path(out_path)
    graph = onnx.load(str(src)).graph
    quantized = {f"{c}.weight" for c in QUANTIZED_CONVS}
    convs = [node for node in graph.node if node.op_type == "Conv"]
    keep = [node.name for node in convs if not (len(node.input) > 1 and node.input[1] in quantized)]
    if len(convs) - len(keep) != len(QUANTIZED_CONVS):
        msg = f"{src}: expected the convolutions {', '.join(QUANTIZED_CONVS)} in the graph"
        raise ModelError(msg)
    opts: dict[str, Any] = {"ActivationSymmetric": False, "WeightSymmetric": True,
                            "CalibPercentile": percentile}  # fmt: skip
    with atomic_path(out) as tmp:  # removed if the quantisation fails
        quantize_static(
            str(src),
            str(tmp),
            _Frames(frames if frames is not None else calibration_frames()),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=["Conv"],
            nodes_to_exclude=keep,
            calibrate_method=CalibrationMethod.Percentile,
            extra_options=opts,
        )
    return out
