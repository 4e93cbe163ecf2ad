"""A check the training tests share: a gradient step on a loss makes it smaller."""

from __future__ import annotations

from collections.abc import Callable

import torch


def assert_one_step_reduces(net: torch.nn.Module, loss: Callable[[], torch.Tensor], lr: float = 0.5,
                            tries: int = 6) -> None:  # fmt: skip
    """``loss()`` is positive, and one SGD step along its gradient lowers it: a step of ``lr``, or,
    where that overshoots (how far depends on the weights' curvature, not on the loss's wiring), of
    ``lr / 4``, ``lr / 16``, ... (``tries`` in all, from the same start). A loss cut off from the
    parameters (no gradient reaches them) fails at every step size."""
    start = {k: v.detach().clone() for k, v in net.state_dict().items()}
    before = float(loss().detach())
    assert before > 0.0
    after = []
    for k in range(tries):
        net.load_state_dict(start)
        opt = torch.optim.SGD(net.parameters(), lr=lr / 4**k)
        opt.zero_grad()
        loss().backward()
        opt.step()
        with torch.no_grad():
            after.append(float(loss()))
        if after[-1] < before:
            return
    raise AssertionError(f"no step of {lr} / 4^k (k < {tries}) lowered the loss {before}: {after}")
