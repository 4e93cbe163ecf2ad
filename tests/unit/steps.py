"""A check the training tests share: one gradient step on a loss makes it smaller."""

from __future__ import annotations

from collections.abc import Callable

import torch


def assert_one_step_reduces(net: torch.nn.Module, loss: Callable[[], torch.Tensor], lr: float = 0.5) -> None:
    """``loss()`` is positive, and one SGD step of ``lr`` on it lowers it."""
    before = loss()
    assert float(before.detach()) > 0.0
    opt = torch.optim.SGD(net.parameters(), lr=lr)
    opt.zero_grad()
    before.backward()
    opt.step()
    with torch.no_grad():
        assert float(loss()) < float(before.detach())
