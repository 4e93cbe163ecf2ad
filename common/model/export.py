"""ONNX export of the inference network (``semmap model export --onnx OUT``).

The exported graph is :class:`~common.model.fastnet.InferenceNet` in fp32: input ``image``
(N, 3, H, W) float32 BGR 0-255 (no mean subtraction: it is folded into conv1), output ``prob``
(N, h, w) float32 crowd probability. Batch, height and width are dynamic (128 to 4096 pixels), so
one file serves every frame size. Exported with torch's ``torch.export``-based exporter (needs the
``onnx`` extra: onnx and onnxscript).
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import torch

from ..files import atomic_path
from .dronenet import RECEPTIVE_FIELD, DroneNet
from .errors import ModelError
from .fastnet import InferenceNet

__all__ = ["INPUT_NAME", "OUTPUT_NAME", "export_onnx"]

log = logging.getLogger(__name__)

INPUT_NAME = "image"
OUTPUT_NAME = "prob"
MAX_SIDE = 4096


def export_onnx(net: DroneNet, mean_bgr: tuple[float, float, float], path: str | Path) -> Path:
    """Write the network as an ONNX file at ``path`` (written to a temporary name, then renamed)."""
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as err:
        msg = f"ONNX export needs the onnx extra (`pip install 'semmap[onnx]'`): {err}"
        raise ModelError(msg) from err
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    model = InferenceNet(net, mean_bgr, torch.float32)
    x = torch.zeros(2, 3, 394, 700)  # a typical frame; a 1 in the batch would be specialised away
    dim = torch.export.Dim
    shapes = ({0: dim("batch", min=1, max=256), 2: dim("height", min=RECEPTIVE_FIELD, max=MAX_SIDE),
               3: dim("width", min=RECEPTIVE_FIELD, max=MAX_SIDE)},)  # fmt: skip
    chatty = [logging.getLogger(n) for n in ("torch.onnx", "onnxscript", "onnx_ir")]
    levels = [lg.level for lg in chatty]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's notes on unrelated torchvision ops
        for lg in chatty:  # the exporter's per-pass INFO lines
            lg.setLevel(logging.WARNING)
        try:
            with atomic_path(out) as tmp:  # removed if the export fails
                torch.onnx.export(model, (x,), str(tmp), input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                                  dynamic_shapes=shapes, dynamo=True, external_data=False, verbose=False)  # fmt: skip
        except Exception as err:  # the exporter raises many kinds
            msg = f"could not export DroneNet to ONNX at {out}: {err}"
            raise ModelError(msg) from err
        finally:
            for lg, level in zip(chatty, levels, strict=True):
                lg.setLevel(level)
    log.info("exported DroneNet to %s", out)
    return out
