"""Weight-space averaging of two fine-tunes of the same start (a "model soup").

Two fine-tunes from one weights file stay in one basin of the loss, so the average of their
parameters is a network too, and often better than either: `semmap model average` made the shipped
weights from a fine-tune whose heatmap over-reaches crowd edges and one trained on the edges' truth,
which under-reaches them (docs/benchmarks.md).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from .detector import load_weights
from .dronenet import DroneNet
from .errors import ModelError

__all__ = ["average_weights", "require_same_mean"]


def require_same_mean(
    a: str | Path, mean_a: tuple[float, float, float], b: str | Path, mean_b: tuple[float, float, float], why: str
) -> None:
    """Refuses (naming both files, both means and ``why`` it matters) weights files whose input means differ."""
    if any(abs(x - y) > 1e-6 for x, y in zip(mean_a, mean_b, strict=True)):
        msg = f"{a} and {b} expect different input means ({mean_a} and {mean_b}): {why}"
        raise ModelError(msg)


def average_weights(
    a: str | Path, b: str | Path, share_b: float
) -> tuple[DroneNet, tuple[float, float, float], dict[str, Any]]:
    """The network whose every parameter is ``(1 - share_b) * A + share_b * B``, the input mean they
    share, and metadata naming both sources. Refuses files with different input means."""
    if not (math.isfinite(share_b) and 0.0 <= share_b <= 1.0):
        msg = f"the share of the second weights file must be within [0, 1], got {share_b!r}"
        raise ModelError(msg)
    net_a, mean_a, meta_a = load_weights(a)
    net_b, mean_b, meta_b = load_weights(b)
    require_same_mean(a, mean_a, b, mean_b, "they are not one network's fine-tunes")
    sa, sb = net_a.state_dict(), net_b.state_dict()
    out = DroneNet()
    out.load_state_dict({k: (1.0 - share_b) * sa[k].float() + share_b * sb[k].float() for k in sa})
    meta = {"average": {"a": str(a), "b": str(b), "share_b": share_b}, "a_meta": meta_a, "b_meta": meta_b}
    return out, mean_a, meta
