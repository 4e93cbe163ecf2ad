"""Inductor's C++ kernels without the GIL.

``torch.compile`` on the CPU calls each fused element-wise kernel (PReLU, padding, max-pooling,
the input's cast, the normalisation) through a small generated Python extension whose entry point
runs the kernel while holding the GIL (torch 2.13's ``CppPythonBindingsCodeCache``: ``kernel(...);
Py_RETURN_NONE;``). The convolutions (oneDNN through aten) release it; those kernels do not, and
they are about a fifth of a frame: for up to tens of milliseconds at a time, no other thread of the
analyzer (Zenoh's callbacks, the event loop) could run Python. Measured in `semmap bench pipeline`
(five alternating pairs): a frame's arrival in the analyzer's callback waited 1.7-2.4 ms on average
behind inference, 1.1-1.7 ms with the kernels releasing it (docs/benchmarks.md).

:func:`release_gil_in_kernels` makes the generated entry point parse its arguments with the GIL (they
are Python objects), then release it for the kernel and take it back, also on an exception. The
kernels themselves touch no Python object: they read and write tensor memory that the caller's
arguments keep alive. The entry point is part of the compiled source, so the kernels' disk cache
keeps patched and unpatched builds apart. Only the one template this torch version has is replaced;
another torch keeps its own (logged), and inference is the same either way, only less concurrent.
"""

from __future__ import annotations

import logging

__all__ = ["release_gil_in_kernels"]

log = logging.getLogger(__name__)

_HOLDING = "kernel({}); Py_RETURN_NONE;"
# The arguments are parsed (with the GIL) as the lambda's arguments; the kernel runs without it.
_RELEASING = (
    "[](auto... a) {{ struct NoGil {{ PyThreadState* s = PyEval_SaveThread(); "
    "~NoGil() {{ PyEval_RestoreThread(s); }} }} released; kernel(a...); }}({}); Py_RETURN_NONE;"
)


def release_gil_in_kernels() -> bool:
    """Make inductor's C++ kernels compiled from now on release the GIL while they run. True when
    they do (now or already), False where this torch's bindings are not the ones known here."""
    try:
        from torch._inductor.codecache import CppPythonBindingsCodeCache as Bindings
    except ImportError as err:
        log.info("inductor's kernels keep the GIL: %s", err)
        return False
    current = getattr(Bindings, "call_entry_function", None)
    if current == _RELEASING:
        return True
    if current != _HOLDING:
        log.info("inductor's kernels keep the GIL: unknown entry point %r in this torch", current)
        return False
    Bindings.call_entry_function = _RELEASING
    return True
