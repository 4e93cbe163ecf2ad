"""Errors of the model package."""

from __future__ import annotations


class ModelError(ValueError):
    """Bad model input, settings or weights (the message names the field and the value)."""


class CaffeFormatError(ModelError):
    """A Caffe prototxt/caffemodel that cannot be imported (names the file and what is wrong)."""


class FrameTooSmallError(ModelError):
    """A frame that is smaller than the network's input at the scale asked for (says both sizes)."""
