"""Import the authors' published Caffe model (deploy.prototxt + .caffemodel) into DroneNet.

The .caffemodel is a protobuf ``NetParameter``, decoded here from the wire format directly (no
generated code): ``layer`` = field 100 (LayerParameter: name 1, type 2, blobs 7) or, in very old
files, ``layers`` = field 2 (V1LayerParameter: name 4, blobs 6). BlobProto: ``shape`` 7 (BlobShape:
``dim`` 1, packed int64), ``data`` 5 (packed float32), legacy ``num/channels/height/width`` 1-4,
``double_data`` 8. Convolution blobs are (out, in/groups, kh, kw) weights then (out,) biases; PReLU
has one blob of per-channel slopes. The prototxt is read to check that the network is DroneNet.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from .dronenet import MEAN_BGR, DroneNet
from .errors import CaffeFormatError

__all__ = ["CaffeBlob", "CaffeLayer", "import_caffe", "parse_caffemodel", "parse_prototxt"]

F32 = NDArray[np.float32]

# DroneNet's convolutions as (caffe name = module name, num_output, kernel, stride, group)
_CONVS = (
    ("conv1", 96, 4, 2, 1),
    ("conv2", 128, 3, 1, 2),
    ("conv3", 256, 3, 1, 1),
    ("conv4", 256, 3, 1, 2),
    ("conv5", 128, 3, 1, 2),
    ("conv6", 2, 11, 1, 1),
)


@dataclass
class CaffeBlob:
    shape: tuple[int, ...]
    data: F32


@dataclass
class CaffeLayer:
    name: str
    type: str
    blobs: list[CaffeBlob] = field(default_factory=list)


# -- protobuf wire format -----------------------------------------------------------------------------
def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            msg = "truncated varint"
            raise CaffeFormatError(msg)
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 70:
            msg = "varint too long"
            raise CaffeFormatError(msg)


def _fields(buf: bytes) -> list[tuple[int, int, Any]]:
    """Top-level fields of one message: (number, wire type, value: int or bytes)."""
    out: list[tuple[int, int, Any]] = []
    pos = 0
    val: Any
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        num, wt = key >> 3, key & 7
        if wt == 0:
            val, pos = _varint(buf, pos)
        elif wt == 1:
            val, pos = buf[pos : pos + 8], pos + 8
        elif wt == 2:
            n, pos = _varint(buf, pos)
            if pos + n > len(buf):
                msg = f"field {num}: length {n} runs past the end of the message"
                raise CaffeFormatError(msg)
            val, pos = buf[pos : pos + n], pos + n
        elif wt == 5:
            val, pos = buf[pos : pos + 4], pos + 4
        else:
            msg = f"field {num}: unsupported wire type {wt}"
            raise CaffeFormatError(msg)
        out.append((num, wt, val))
    return out


def _floats(entries: list[tuple[int, Any]]) -> F32:
    parts = []
    for wt, val in entries:
        if wt == 2 or wt == 5:
            if len(val) % 4:
                msg = f"blob data (field 5) of {len(val)} bytes is not a whole number of float32 values"
                raise CaffeFormatError(msg)
            parts.append(np.frombuffer(val, dtype="<f4"))
    return np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32)


def _parse_blob(buf: bytes) -> CaffeBlob:
    data: list[tuple[int, Any]] = []
    ddata: list[bytes] = []
    dims: list[int] = []
    legacy = {1: 0, 2: 0, 3: 0, 4: 0}
    for num, wt, val in _fields(buf):
        if num == 5:
            data.append((wt, val))
        elif num == 8:
            ddata.append(val)
        elif num == 7:
            for snum, swt, sval in _fields(val):
                if snum == 1 and swt == 2:
                    p = 0
                    while p < len(sval):
                        d, p = _varint(sval, p)
                        dims.append(d)
                elif snum == 1 and swt == 0:
                    dims.append(sval)
        elif num in legacy and wt == 0:
            legacy[num] = val
    arr = _floats(data)
    if not len(arr) and ddata:
        if any(len(d) % 8 for d in ddata):
            msg = "blob double_data (field 8) is not a whole number of float64 values"
            raise CaffeFormatError(msg)
        arr = np.concatenate([np.frombuffer(d, dtype="<f8") for d in ddata]).astype(np.float32)
    shape = tuple(dims) if dims else tuple(v for v in (legacy[1], legacy[2], legacy[3], legacy[4]) if v) or (len(arr),)
    if int(np.prod(shape)) != len(arr):
        msg = f"blob of shape {shape} holds {len(arr)} values"
        raise CaffeFormatError(msg)
    return CaffeBlob(shape, arr.reshape(shape))


def parse_caffemodel(path: str | Path) -> list[CaffeLayer]:
    """The layers of a binary .caffemodel with their blobs."""
    try:
        buf = Path(path).read_bytes()
    except OSError as err:
        msg = f"could not read {path}: {err}"
        raise CaffeFormatError(msg) from err
    layers: list[CaffeLayer] = []
    try:
        for num, wt, val in _fields(buf):
            if wt != 2 or num not in (100, 2):
                continue
            name_f, type_f, blob_f = (1, 2, 7) if num == 100 else (4, 5, 6)
            layer = CaffeLayer(name="", type="")
            for lnum, lwt, lval in _fields(val):
                if lnum == name_f and lwt == 2:
                    layer.name = lval.decode("utf-8", errors="replace")
                elif lnum == type_f:
                    layer.type = lval.decode("utf-8", errors="replace") if lwt == 2 else f"V1:{lval}"
                elif lnum == blob_f and lwt == 2:
                    layer.blobs.append(_parse_blob(lval))
            layers.append(layer)
    except CaffeFormatError as err:
        msg = f"{path}: not a readable Caffe NetParameter: {err}"
        raise CaffeFormatError(msg) from err
    if not layers:
        msg = f"{path}: no layers found (is this a .caffemodel?)"
        raise CaffeFormatError(msg)
    return layers


# -- prototxt (protobuf text format, the subset Caffe definitions use) -------------------------------------
_TOKEN = re.compile(r'\s*(?:#[^\n]*\n?|(\{|\}|:)|"((?:[^"\\]|\\.)*)"|([^\s{}:"#]+))')


def parse_prototxt(text: str) -> dict[str, list[Any]]:
    """Protobuf text format -> nested dicts of lists (every field may repeat)."""
    tokens: list[tuple[str, str]] = []
    pos = 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if not m or m.end() == pos:
            if text[pos:].strip() == "":
                break
            line = text.count("\n", 0, pos) + 1
            msg = f"prototxt line {line}: cannot parse {text[pos : pos + 20]!r}"
            raise CaffeFormatError(msg)
        pos = m.end()
        if m.group(1):
            tokens.append(("p", m.group(1)))
        elif m.group(2) is not None:
            tokens.append(("s", m.group(2)))
        elif m.group(3):
            tokens.append(("w", m.group(3)))

    def block(i: int) -> tuple[dict[str, list[Any]], int]:
        out: dict[str, list[Any]] = {}
        while i < len(tokens):
            kind, tok = tokens[i]
            if kind == "p" and tok == "}":
                return out, i + 1
            if kind != "w":
                msg = f"prototxt: expected a field name, got {tok!r}"
                raise CaffeFormatError(msg)
            name = tok
            i += 1
            if i < len(tokens) and tokens[i] == ("p", ":"):
                i += 1
            if i < len(tokens) and tokens[i] == ("p", "{"):
                sub, i = block(i + 1)
                out.setdefault(name, []).append(sub)
            elif i < len(tokens):
                out.setdefault(name, []).append(tokens[i][1])
                i += 1
        return out, i

    result, _ = block(0)
    return result


def _check_prototxt(path: Path) -> None:
    try:
        text = path.read_text()
    except UnicodeDecodeError as err:  # said only "'utf-8' codec can't decode byte 0x89"
        msg = f"{path}: not a prototxt (text) file: {err}"
        raise CaffeFormatError(msg) from err
    net = parse_prototxt(text)
    layers = {str(lay.get("name", [""])[0]): lay for lay in net.get("layer", []) + net.get("layers", [])}
    for name, num_output, kernel, stride, group in _CONVS:
        lay = layers.get(name)
        if lay is None:
            msg = f"{path}: no layer named {name!r}: not the DroneNet definition"
            raise CaffeFormatError(msg)
        cp = (lay.get("convolution_param") or [{}])[0]
        want = {"num_output": num_output, "kernel_size": kernel, "stride": stride, "group": group}
        defaults = {"stride": 1, "group": 1}
        for key, value in want.items():
            got = int(cp.get(key, [defaults.get(key, -1)])[0])
            if got != value:
                msg = f"{path}: layer {name} has {key} {got}, DroneNet needs {value}"
                raise CaffeFormatError(msg)


def _load_mean(path: Path) -> tuple[float, float, float]:
    """The BGR mean of a .npy file: 3 values, or a mean image (3, H, W) or (1, 3, H, W) as Caffe's
    ``blobproto_to_array`` gives it, or (H, W, 3) as an image reads (an array that is both, (3, H, 3),
    is taken as Caffe's)."""
    try:
        mean = np.load(path, allow_pickle=False)
    except (ValueError, EOFError) as err:  # numpy's words ("pickled (object) data") without the file
        msg = f"{path}: not a .npy array of 3 BGR values or a mean image: {err}"
        raise CaffeFormatError(msg) from err
    if not isinstance(mean, np.ndarray):  # np.load opens an .npz as an archive of arrays
        mean.close()
        msg = f"{path}: an .npz archive, not a .npy array of 3 BGR values or a mean image"
        raise CaffeFormatError(msg)
    shape = mean.shape
    if len(shape) == 4 and shape[0] == 1:
        mean = mean[0]
    if mean.ndim <= 2 and mean.size == 3:  # (3,), (1, 3), (3, 1)
        mean = mean.reshape(3)
    elif mean.ndim == 3 and mean.shape[0] == 3:
        mean = mean.reshape(3, -1).mean(1)
    elif mean.ndim == 3 and mean.shape[2] == 3:
        mean = mean.reshape(-1, 3).mean(0)
    if mean.shape != (3,):
        msg = (f"{path}: mean must be 3 BGR values or a 3-channel mean image ((3, H, W), (1, 3, H, W) or"
               f" (H, W, 3)), got shape {shape}")  # fmt: skip
        raise CaffeFormatError(msg)
    mean = np.asarray(mean, dtype=np.float64)
    return float(mean[0]), float(mean[1]), float(mean[2])


def import_caffe(
    caffemodel: str | Path, prototxt: str | Path | None = None, mean: str | Path | None = None
) -> tuple[DroneNet, tuple[float, float, float]]:
    """DroneNet with the weights of a Caffe model, and the BGR mean to subtract from inputs."""
    if prototxt is not None:
        _check_prototxt(Path(prototxt))
    layers = parse_caffemodel(caffemodel)
    with_blobs = [lay for lay in layers if lay.blobs]
    by_name = {lay.name.lower(): lay for lay in with_blobs}
    convs = [lay for lay in with_blobs if lay.type in ("Convolution", "V1:4")]
    prelus = [lay for lay in with_blobs if lay.type == "PReLU"]
    net = DroneNet()
    state = net.state_dict()
    for i, (name, num_output, *_geometry) in enumerate(_CONVS):
        lay = by_name.get(name) or (convs[i] if i < len(convs) else None)
        if lay is None:
            msg = f"{caffemodel}: no weights for {name}"
            raise CaffeFormatError(msg)
        w_shape = tuple(state[f"{name}.weight"].shape)
        got_shape = lay.blobs[0].shape  # a blob of 4 dims must be (out, in, kh, kw); others by their count
        wrong = got_shape != w_shape if len(got_shape) == 4 else lay.blobs[0].data.size != int(np.prod(w_shape))
        if wrong:
            got = lay.blobs[0].shape
            msg = f"{caffemodel}: layer {lay.name} weights have shape {got}, DroneNet's {name} needs {w_shape}"
            raise CaffeFormatError(msg)
        if len(lay.blobs) < 2:
            msg = f"{caffemodel}: layer {lay.name} has no bias blob (bias_term: false?); DroneNet's {name} has biases"
            raise CaffeFormatError(msg)
        if lay.blobs[1].data.size != num_output:
            got = lay.blobs[1].shape
            msg = f"{caffemodel}: layer {lay.name} bias has shape {got}, DroneNet's {name} needs ({num_output},)"
            raise CaffeFormatError(msg)
        state[f"{name}.weight"] = torch.from_numpy(lay.blobs[0].data.reshape(w_shape).copy())
        state[f"{name}.bias"] = torch.from_numpy(lay.blobs[1].data.reshape(num_output).copy())
    for i in range(5):
        key = f"prelu{i + 1}.weight"
        lay = by_name.get(f"prelu{i + 1}") or (prelus[i] if i < len(prelus) else None)
        n = state[key].shape[0]
        if lay is None:
            msg = f"{caffemodel}: no PReLU slopes for Prelu{i + 1} ({n} channels)"
            raise CaffeFormatError(msg)
        slopes = lay.blobs[0].data.reshape(-1)
        if slopes.size == 1:  # channel_shared: true, one slope for every channel
            slopes = np.repeat(slopes, n)
        if slopes.size != n:
            msg = (
                f"{caffemodel}: layer {lay.name} has {slopes.size} PReLU slopes, "
                f"DroneNet's Prelu{i + 1} needs {n} (or 1 shared)"
            )
            raise CaffeFormatError(msg)
        state[key] = torch.from_numpy(slopes.astype(np.float32).copy())
    net.load_state_dict(state)
    return net, _load_mean(Path(mean)) if mean is not None else MEAN_BGR
