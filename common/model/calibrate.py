"""Calibration: one shift of the crowd logit, chosen on held-out synthetic negatives.

A fine-tune can rank crowds better than the weights it started from and still be biased towards
calling crowd: at the heatmap's threshold (p > 0.5) it raises more false alarms everywhere. Comparing
or shipping such weights at one threshold compares their biases as much as their detectors. This
module moves every crowd probability by one logit shift ``b`` (``p' = sigmoid(logit(p) - b)``, the
crowd class's bias of conv6 lowered by ``b``), chosen so that the network raises a given share of
false alarms on generated negatives: a target share (``fpr``) or the share another weights file
(``match``, e.g. the shipped one) raises on the same patches. Nothing about the frames it will see is
used: only patches of the generator, drawn with a seed the evaluations do not use
(docs/benchmarks.md).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from .average import require_same_mean
from .detector import load_weights
from .dronenet import DroneNet
from .errors import ModelError
from .metrics import logit
from .train import predict_patches

__all__ = ["bias_for_fpr", "calibrate_weights", "false_alarm_rate", "shift_crowd_logit"]

U8 = NDArray[np.uint8]
_THRESHOLD = 0.5


def false_alarm_rate(p_negatives: NDArray[np.float64], threshold: float = _THRESHOLD) -> float:
    """Share of negatives' crowd probabilities above ``threshold``."""
    return float(np.mean(p_negatives > threshold))


def bias_for_fpr(p_negatives: NDArray[np.float64], fpr: float) -> float:
    """The logit shift ``b`` after which ``floor(fpr * n)`` of these ``n`` negatives stay above 0.5
    (fewer only where two of them tie there): halfway, in logits, between the k-th and the (k+1)-th
    highest crowd probability, so that rounding cannot move one across."""
    if not (math.isfinite(fpr) and 0.0 < fpr < 1.0):
        msg = f"the false alarm rate to calibrate to must be within (0, 1), got {fpr!r}"
        raise ModelError(msg)
    z = logit(np.sort(np.asarray(p_negatives, dtype=np.float64))[::-1], 1e-9)
    if z.size == 0:
        msg = "no negatives to calibrate on"
        raise ModelError(msg)
    k = int(math.floor(fpr * z.size))  # < n, since fpr < 1
    if k == 0:
        return float(z[0] + 1e-3)
    return float((z[k - 1] + z[k]) / 2.0)


def shift_crowd_logit(net: DroneNet, b: float) -> DroneNet:
    """A copy of ``net`` whose crowd probability is ``sigmoid(logit(p) - b)`` everywhere: with two
    classes under a softmax, logit(p) is the difference of conv6's two outputs, so the crowd
    channel's bias is lowered by ``b``."""
    if not math.isfinite(b):
        msg = f"the logit shift must be finite, got {b!r}"
        raise ModelError(msg)
    out = DroneNet()
    out.load_state_dict(net.state_dict())
    bias = out.conv6.bias
    assert bias is not None  # conv6 has one: DroneNet builds it so
    with torch.no_grad():
        bias[1] -= b
    return out


def calibrate_weights(
    weights: str | Path,
    negatives: U8,
    *,
    fpr: float | None = None,
    match: str | Path | None = None,
) -> tuple[DroneNet, tuple[float, float, float], dict[str, Any]]:
    """``weights`` shifted (:func:`shift_crowd_logit`) so that on ``negatives`` (patches without crowd,
    (N, 128, 128, 3) BGR) they raise ``fpr`` false alarms, or as many as ``match`` raises there at
    0.5; with the input mean and metadata naming the source, the target and the shift."""
    if (fpr is None) == (match is None):
        msg = "calibrate to either a false alarm rate (fpr) or another weights file's (match), not both or neither"
        raise ModelError(msg)
    if negatives.ndim != 4 or negatives.shape[1:] != (128, 128, 3) or len(negatives) == 0:
        msg = f"negatives must have shape (N > 0, 128, 128, 3), got {negatives.shape}"
        raise ModelError(msg)
    net, mean, meta = load_weights(weights)
    if match is not None:
        ref, ref_mean, _ = load_weights(match)
        require_same_mean(weights, mean, match, ref_mean, "their false alarms are not comparable")
        fpr = false_alarm_rate(predict_patches(ref, negatives, 256, bf16=False))
        if fpr <= 0.0:
            msg = f"{match} raises no false alarm on these {len(negatives)} negatives: nothing to match, draw more"
            raise ModelError(msg)
    assert fpr is not None
    p = predict_patches(net, negatives, 256, bf16=False)
    b = bias_for_fpr(p, fpr)
    out = shift_crowd_logit(net, b)
    after = false_alarm_rate(predict_patches(out, negatives, 256, bf16=False))
    info = {
        "source": str(weights),
        "target_fpr": fpr,
        "match": str(match) if match is not None else None,
        "logit_shift": b,
        "fpr_before": false_alarm_rate(p),
        "fpr_after": after,
        "negatives": len(negatives),
    }
    return out, mean, {"calibration": info, "source_meta": meta}
