"""DroneNet's layer names and the inference backends' names, without torch (the command line and the
settings offer them)."""

from __future__ import annotations

__all__ = ["BACKENDS", "CONV_LAYERS", "parse_layers"]

#: The convolutional layers, in order; the class-mean loss can attach to any of them.
CONV_LAYERS = ("conv1", "conv2", "conv3", "conv4", "conv5", "conv6")

#: The inference backends (common.model.backends); "auto" picks one of them at start.
BACKENDS = ("eager", "compile", "onnx", "int8")


def parse_layers(text: str) -> tuple[str, ...]:
    """The layers a ``--layers`` flag names (``semmap train``, ``semmap bench ablation``): names of
    :data:`CONV_LAYERS` separated by commas, spaces about them allowed; none (``""``, ``,``): the
    class-mean loss on no layer. ValueError naming the flag and the value for another name or one
    named twice (its loss would count twice)."""
    layers = tuple(x.strip() for x in text.split(",") if x.strip())
    if not set(layers) <= set(CONV_LAYERS) or len(set(layers)) < len(layers):
        among = ",".join(CONV_LAYERS)
        msg = f"--layers must be comma-separated layers among {among}, each once (none: ','), got {text!r}"
        raise ValueError(msg)
    return layers
