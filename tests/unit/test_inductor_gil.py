"""Compiled kernels let the process's other threads run Python while they compute."""

from __future__ import annotations

import shutil
import threading
import time

import pytest
import torch

from common.model.inductor import release_gil_in_kernels

pytestmark = pytest.mark.skipif(shutil.which("g++") is None and shutil.which("c++") is None,
                                reason="torch.compile needs a C++ compiler")  # fmt: skip


def _one_long_kernel(x: torch.Tensor) -> torch.Tensor:
    for _ in range(24):  # element-wise only: inductor fuses it into one C++ kernel
        x = torch.sin(x) * 1.0001 + 0.25
    return x


def test_another_thread_runs_python_while_a_compiled_kernel_computes() -> None:
    assert release_gil_in_kernels()
    assert release_gil_in_kernels()  # idempotent
    fn = torch.compile(_one_long_kernel, dynamic=False)
    x = torch.rand(6_000_000)
    expected = _one_long_kernel(x)
    torch.testing.assert_close(fn(x), expected)  # compiled with the patched entry point, and right

    window: list[float] = []

    def work() -> None:
        window.append(time.perf_counter())
        fn(x)
        window.append(time.perf_counter())

    ticks: list[float] = []
    th = threading.Thread(target=work)
    th.start()
    while th.is_alive():
        ticks.append(time.perf_counter())  # needs the GIL: only runs while the kernel has let it go
        time.sleep(0.0005)
    th.join()
    t0, t1 = window
    assert t1 - t0 > 0.02, "the kernel should take long enough for the check to mean something"
    inside = [t for t in ticks if t0 + 0.25 * (t1 - t0) < t < t1 - 0.25 * (t1 - t0)]
    assert len(inside) >= 3, f"no Python ran during the middle half of a {1e3 * (t1 - t0):.0f} ms kernel"
