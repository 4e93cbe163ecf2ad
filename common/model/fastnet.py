"""DroneNet rewritten for inference: the same function, fewer passes over memory.

Four exact rewrites of :class:`~common.model.dronenet.DroneNet` (equal up to rounding):

- the input mean is folded into conv1's bias (``conv(x - m) = conv(x) - sum(W * m)``; exact because
  conv1 has no padding), so the network takes BGR 0-255 as it comes; in bf16 the integers 0-255 are
  exact, where ``x - mean`` was rounded to 8 significant bits;
- LRN(5, alpha, beta, k) as a 1x1 convolution of ``x^2`` with a banded 0/1 matrix (the 5-channel
  window sum) followed by ``x * (k + alpha/5 * s)^-beta``, instead of torch's pad + ``avg_pool3d``
  over a 5-D view, which is slow in channels-last and not implemented in bf16;
- Caffe's ceil-mode max-pooling as one row and column of ``-inf`` at the bottom and right, then
  floor-mode pooling: the same output for every input size (the extra element only enters the
  windows that ceil mode left partial, and never wins the max), without a branch on the size's
  parity, so a graph compiled with dynamic shapes holds for every frame size;
- the softmax's crowd channel as ``sigmoid(l1 - l0)``, computed in fp32 inside the graph, so every
  backend returns probabilities (N, h, w) directly.

The module holds copies of the weights (fp32, or bf16 for the bf16 backends): the caller's
``DroneNet`` is not changed.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from .dronenet import DroneNet

__all__ = ["GRAPH_VERSION", "InferenceNet"]

GRAPH_VERSION = 2  # bump when forward() changes: names the exported files derived from it


class InferenceNet(nn.Module):
    """``forward(x)``: x (N, 3, H, W) BGR 0-255 (any float dtype, any memory format) -> crowd
    probability (N, h, w) float32."""

    lrn_band: torch.Tensor

    def __init__(self, net: DroneNet, mean_bgr: tuple[float, float, float], dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        src = copy.deepcopy(net).float().eval()
        with torch.no_grad():
            w1 = src.conv1.weight.double()
            mean = torch.tensor(mean_bgr, dtype=torch.float64).view(1, 3, 1, 1)
            b1 = (
                src.conv1.bias.double() if src.conv1.bias is not None else torch.zeros(w1.shape[0], dtype=torch.float64)
            )
            src.conv1.bias = nn.Parameter((b1 - (w1 * mean).sum((1, 2, 3))).float())
        self.conv1, self.prelu1 = src.conv1, src.prelu1
        self.conv2, self.prelu2 = src.conv2, src.prelu2
        self.conv3, self.prelu3 = src.conv3, src.prelu3
        self.conv4, self.prelu4 = src.conv4, src.prelu4
        self.conv5, self.prelu5 = src.conv5, src.prelu5
        self.conv6 = src.conv6
        lrn = src.norm1
        c = src.conv1.out_channels
        i = torch.arange(c)
        band = ((i[:, None] - i[None, :]).abs() <= lrn.size // 2).float() * (lrn.alpha / lrn.size)
        self.register_buffer("lrn_band", band.view(c, c, 1, 1))
        self.lrn_k, self.lrn_beta = float(lrn.k), float(lrn.beta)
        self.compute_dtype = dtype
        self.to(dtype).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.eval()

    @staticmethod
    def _pool(x: torch.Tensor) -> torch.Tensor:
        """``max_pool2d(x, 3, 2, ceil_mode=True)`` without padding, for any size (see above)."""
        return F.max_pool2d(F.pad(x, (0, 1, 0, 1), value=float("-inf")), 3, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(self.compute_dtype)
        x = self._pool(self.prelu1(self.conv1(x)))
        s = F.conv2d(x * x, self.lrn_band).float()  # the window sums; the scale in fp32, as in torch's LRN
        x = (x.float() * (s + self.lrn_k).pow(-self.lrn_beta)).to(self.compute_dtype)
        x = self.prelu2(self.conv2(x))
        x = self.prelu3(self.conv3(x))
        x = self.prelu4(self.conv4(x))
        x = self.prelu5(self.conv5(x))
        logits = self.conv6(self._pool(x)).float()
        return torch.sigmoid(logits[:, 1] - logits[:, 0])
