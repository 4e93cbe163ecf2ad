"""Caffe import: a caffemodel the test writes (protobuf wire format) against a numpy Caffe forward pass."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from numpy.lib.stride_tricks import sliding_window_view

from common.model.caffe import CaffeFormatError, import_caffe, parse_caffemodel, parse_prototxt
from common.model.detector import Detector
from common.model.dronenet import output_size

# -- a minimal protobuf encoder (test side) -----------------------------------------------------------


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _ld(num: int, payload: bytes) -> bytes:
    return _varint(num << 3 | 2) + _varint(len(payload)) + payload


def _blob(arr: np.ndarray, legacy: bool = False) -> bytes:
    data = _ld(5, arr.astype("<f4").tobytes())
    if legacy:  # num/channels/height/width varints
        dims = list(arr.shape) + [1] * (4 - arr.ndim)
        return b"".join(_varint(i + 1 << 3 | 0) + _varint(d) for i, d in enumerate(dims)) + data
    shape = _ld(7, _ld(1, b"".join(_varint(d) for d in arr.shape)))
    return shape + data


def _layer(name: str, typ: str, blobs: list[np.ndarray], legacy: bool = False) -> bytes:
    body = _ld(1, name.encode()) + _ld(2, typ.encode()) + _ld(3, b"data") + _ld(4, name.encode())
    for b in blobs:
        body += _ld(7, _blob(b, legacy))
    return _ld(100, body)


PROTOTXT = """
name: "DroneNet"
input: "data"
input_dim: 1 input_dim: 3 input_dim: 128 input_dim: 128
layer { name: "conv1" type: "Convolution" bottom: "data" top: "conv1"
  convolution_param { num_output: 96 kernel_size: 4 stride: 2 } }
layer { name: "Prelu1" type: "PReLU" bottom: "conv1" top: "conv1" }
layer { name: "pool1" type: "Pooling" bottom: "conv1" top: "pool1"
  pooling_param { pool: MAX kernel_size: 3 stride: 2 } }
layer { name: "norm1" type: "LRN" bottom: "pool1" top: "norm1"
  lrn_param { local_size: 5 alpha: 0.0001 beta: 0.75 } }  # across channels
layer { name: "conv2" type: "Convolution" bottom: "norm1" top: "conv2"
  convolution_param { num_output: 128 kernel_size: 3 group: 2 } }
layer { name: "Prelu2" type: "PReLU" bottom: "conv2" top: "conv2" }
layer { name: "conv3" type: "Convolution" bottom: "conv2" top: "conv3"
  convolution_param { num_output: 256 kernel_size: 3 } }
layer { name: "Prelu3" type: "PReLU" bottom: "conv3" top: "conv3" }
layer { name: "conv4" type: "Convolution" bottom: "conv3" top: "conv4"
  convolution_param { num_output: 256 kernel_size: 3 group: 2 } }
layer { name: "Prelu4" type: "PReLU" bottom: "conv4" top: "conv4" }
layer { name: "conv5" type: "Convolution" bottom: "conv4" top: "conv5"
  convolution_param { num_output: 128 kernel_size: 3 group: 2 } }
layer { name: "Prelu5" type: "PReLU" bottom: "conv5" top: "conv5" }
layer { name: "pool5" type: "Pooling" bottom: "conv5" top: "pool5"
  pooling_param { pool: MAX kernel_size: 3 stride: 2 } }
layer { name: "conv6" type: "Convolution" bottom: "pool5" top: "conv6"
  convolution_param { num_output: 2 kernel_size: 11 } }
layer { name: "prob" type: "Softmax" bottom: "conv6" top: "prob" }
"""

SHAPES = {
    "conv1": (96, 3, 4, 4),
    "conv2": (128, 48, 3, 3),
    "conv3": (256, 128, 3, 3),
    "conv4": (256, 128, 3, 3),
    "conv5": (128, 128, 3, 3),
    "conv6": (2, 128, 11, 11),
}
PRELU = {"Prelu1": 96, "Prelu2": 128, "Prelu3": 256, "Prelu4": 256, "Prelu5": 128}


def _random_weights(seed: int) -> dict[str, list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    w: dict[str, list[np.ndarray]] = {}
    for name, shape in SHAPES.items():
        fan_in = np.prod(shape[1:])
        w[name] = [rng.normal(0, np.sqrt(2 / fan_in), shape).astype(np.float32), rng.normal(0, 0.05, shape[0])]
    w["conv1"][0] /= 60.0
    for name, n in PRELU.items():
        w[name] = [rng.uniform(0.05, 0.4, n).astype(np.float32)]
    return w


def _write_caffemodel(path: Path, w: dict[str, list[np.ndarray]], legacy: bool = False) -> None:
    order = ["conv1", "Prelu1", "conv2", "Prelu2", "conv3", "Prelu3", "conv4", "Prelu4", "conv5", "Prelu5", "conv6"]
    buf = _ld(1, b"DroneNet") + _layer("data", "Input", [])
    for name in order:
        buf += _layer(name, "Convolution" if name.startswith("conv") else "PReLU", w[name], legacy)
    path.write_bytes(buf)


# -- numpy Caffe semantics ------------------------------------------------------------------------------


def np_conv(x: np.ndarray, w: np.ndarray, b: np.ndarray, stride: int = 1, group: int = 1) -> np.ndarray:
    c_in = x.shape[0] // group
    c_out = w.shape[0] // group
    outs = []
    for g in range(group):
        xs = x[g * c_in : (g + 1) * c_in].astype(np.float64)
        win = sliding_window_view(xs, w.shape[2:], axis=(1, 2))[:, ::stride, ::stride]  # (C, H', W', kh, kw)
        wg = w[g * c_out : (g + 1) * c_out].astype(np.float64)
        outs.append(np.einsum("chwij,ocij->ohw", win, wg))
    return np.concatenate(outs) + b[:, None, None]


def np_prelu(x: np.ndarray, a: np.ndarray) -> np.ndarray:
    return np.where(x > 0, x, x * a[:, None, None])


def np_maxpool_ceil(x: np.ndarray, k: int = 3, s: int = 2) -> np.ndarray:
    c, h, w = x.shape
    oh = int(np.ceil((h - k) / s)) + 1
    ow = int(np.ceil((w - k) / s)) + 1
    if (oh - 1) * s >= h:
        oh -= 1
    if (ow - 1) * s >= w:
        ow -= 1
    out = np.empty((c, oh, ow))
    for i in range(oh):
        for j in range(ow):
            out[:, i, j] = x[:, i * s : min(i * s + k, h), j * s : min(j * s + k, w)].max(axis=(1, 2))
    return out


def np_lrn(x: np.ndarray, n: int = 5, alpha: float = 1e-4, beta: float = 0.75) -> np.ndarray:
    sq = np.pad(x**2, ((n // 2, n // 2), (0, 0), (0, 0)))
    acc = sum(sq[i : i + x.shape[0]] for i in range(n))
    return x / (1 + alpha / n * acc) ** beta


def np_forward(img_bgr: np.ndarray, w: dict[str, list[np.ndarray]], mean: tuple[float, float, float]) -> np.ndarray:
    x = img_bgr.astype(np.float64).transpose(2, 0, 1) - np.array(mean)[:, None, None]
    x = np_prelu(np_conv(x, *w["conv1"], stride=2), w["Prelu1"][0])
    x = np_lrn(np_maxpool_ceil(x))
    x = np_prelu(np_conv(x, *w["conv2"], group=2), w["Prelu2"][0])
    x = np_prelu(np_conv(x, *w["conv3"]), w["Prelu3"][0])
    x = np_prelu(np_conv(x, *w["conv4"], group=2), w["Prelu4"][0])
    x = np_prelu(np_conv(x, *w["conv5"], group=2), w["Prelu5"][0])
    x = np_conv(np_maxpool_ceil(x), *w["conv6"])
    e = np.exp(x - x.max(0))
    return (e / e.sum(0))[1]


@pytest.mark.parametrize("legacy", [False, True])
def test_import_matches_numpy_caffe_forward(tmp_path: Path, legacy: bool) -> None:
    w = _random_weights(3)
    _write_caffemodel(tmp_path / "crowd.caffemodel", w, legacy=legacy)
    (tmp_path / "deploy.prototxt").write_text(PROTOTXT)
    np.save(tmp_path / "mean.npy", np.array([100.0, 110.0, 120.0]))
    net, mean = import_caffe(tmp_path / "crowd.caffemodel", tmp_path / "deploy.prototxt", tmp_path / "mean.npy")
    assert mean == (100.0, 110.0, 120.0)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (139, 147, 3)).astype(np.uint8)  # odd sizes exercise ceil pooling
    want = np_forward(img, w, mean)
    det = Detector(net, mean, bf16=False, max_side=10_000)
    got = det.infer(img, scale=1.0)
    assert got.prob.shape == want.shape == output_size(139, 147) == (3, 4)
    np.testing.assert_allclose(got.prob, want, atol=1e-5)


def test_caffemodel_blobs_and_prototxt_are_parsed(tmp_path: Path) -> None:
    w = _random_weights(1)
    _write_caffemodel(tmp_path / "m.caffemodel", w)
    layers = parse_caffemodel(tmp_path / "m.caffemodel")
    by = {lay.name: lay for lay in layers}
    assert by["conv2"].blobs[0].shape == (128, 48, 3, 3)
    np.testing.assert_array_equal(by["Prelu3"].blobs[0].data, w["Prelu3"][0])
    net = parse_prototxt(PROTOTXT)
    assert [lay["name"][0] for lay in net["layer"]][:3] == ["conv1", "Prelu1", "pool1"]
    assert net["layer"][0]["convolution_param"][0]["stride"] == ["2"]


def test_wrong_network_is_refused_with_the_layer_named(tmp_path: Path) -> None:
    w = _random_weights(1)
    _write_caffemodel(tmp_path / "m.caffemodel", w)
    (tmp_path / "bad.prototxt").write_text(
        PROTOTXT.replace("num_output: 256 kernel_size: 3 group: 2", "num_output: 256 kernel_size: 5 group: 2")
    )
    with pytest.raises(CaffeFormatError, match="conv4 has kernel_size 5"):
        import_caffe(tmp_path / "m.caffemodel", tmp_path / "bad.prototxt")
    w["conv3"][0] = w["conv3"][0][:, :64]
    _write_caffemodel(tmp_path / "small.caffemodel", w)
    with pytest.raises(CaffeFormatError, match="conv3"):
        import_caffe(tmp_path / "small.caffemodel")
    (tmp_path / "junk.caffemodel").write_bytes(b"\xff\xff\xff")
    with pytest.raises(CaffeFormatError, match="junk.caffemodel"):
        import_caffe(tmp_path / "junk.caffemodel")


def test_a_prototxt_or_a_mean_that_is_not_what_it_should_be_is_named(tmp_path: Path) -> None:
    """A binary prototxt said only "'utf-8' codec can't decode byte 0x89"; a mean that is no .npy
    said numpy's "This file contains pickled (object) data ...", neither naming the file."""
    _write_caffemodel(tmp_path / "m.caffemodel", _random_weights(2))
    (tmp_path / "p.prototxt").write_bytes(b"\x89PNG\r\n\x1a\n")
    with pytest.raises(CaffeFormatError, match=r"p.prototxt: not a prototxt \(text\) file"):
        import_caffe(tmp_path / "m.caffemodel", tmp_path / "p.prototxt")
    for content in (b"104 117 123\n", b""):
        (tmp_path / "mean.npy").write_bytes(content)
        with pytest.raises(CaffeFormatError, match=r"mean.npy: not a .npy array of 3 BGR values or a mean image"):
            import_caffe(tmp_path / "m.caffemodel", mean=tmp_path / "mean.npy")


def test_a_mean_image_is_read_in_the_layouts_caffe_and_numpy_give_and_others_are_named(tmp_path: Path) -> None:
    """An .npz mean was a traceback ('NpzFile' has no attribute 'ndim'); a (1, 3, H, W) mean, as
    Caffe's blobproto_to_array gives it, was refused as shape (90,); an (H, W, 4) image was taken
    and averaged into three wrong values."""
    _write_caffemodel(tmp_path / "m.caffemodel", _random_weights(3))
    bgr = np.array([101.0, 112.0, 125.0])
    image = np.broadcast_to(bgr, (5, 6, 3)) + np.random.default_rng(0).normal(0, 1, (5, 6, 3))
    for name, array in (("hwc", image), ("chw", image.transpose(2, 0, 1)), ("nchw", image.transpose(2, 0, 1)[None]),
                        ("flat", bgr)):  # fmt: skip
        np.save(tmp_path / f"{name}.npy", array)
        _, got = import_caffe(tmp_path / "m.caffemodel", mean=tmp_path / f"{name}.npy")
        np.testing.assert_allclose(got, image.reshape(-1, 3).mean(0) if name != "flat" else bgr, err_msg=name)
    np.savez(tmp_path / "mean.npz", mean=bgr)
    with pytest.raises(CaffeFormatError, match=r"mean.npz: an .npz archive, not a .npy array"):
        import_caffe(tmp_path / "m.caffemodel", mean=tmp_path / "mean.npz")
    for name, array in (("rgba", np.ones((5, 6, 4))), ("two", np.ones((2, 3, 5, 6))), ("four", np.ones(4))):
        np.save(tmp_path / f"{name}.npy", array)
        says = rf"{name}.npy: mean must be 3 BGR values or a 3-channel mean image .*, got shape {array.shape}"
        with pytest.raises(CaffeFormatError, match=says.replace("(", r"\(").replace(")", r"\)")):
            import_caffe(tmp_path / "m.caffemodel", mean=tmp_path / f"{name}.npy")


def test_a_weights_blob_of_the_right_size_but_another_shape_is_refused(tmp_path: Path) -> None:
    """Weights were checked by their count alone: a blob of conv2's count in another shape (its
    axes swapped, as a converter that writes (in, out, kh, kw) does) was reshaped into nonsense."""
    w = _random_weights(4)
    w["conv2"][0] = np.ascontiguousarray(w["conv2"][0].transpose(1, 0, 2, 3))
    _write_caffemodel(tmp_path / "t.caffemodel", w)
    says = r"layer conv2 weights have shape \(48, 128, 3, 3\), DroneNet's conv2 needs \(128, 48, 3, 3\)"
    with pytest.raises(CaffeFormatError, match=says):
        import_caffe(tmp_path / "t.caffemodel")


def test_weights_round_trip_through_semmap_format(tmp_path: Path) -> None:
    from common.model.detector import load_detector, load_weights
    from common.model.dronenet import MEAN_BGR
    from common.model.errors import ModelError
    from common.model.train import save_weights

    w = _random_weights(2)
    _write_caffemodel(tmp_path / "m.caffemodel", w)
    np.save(tmp_path / "mean.npy", np.array([90.5, 101.25, 130.0]))
    net, mean = import_caffe(tmp_path / "m.caffemodel", mean=tmp_path / "mean.npy")
    assert mean != MEAN_BGR  # a mean that differs from the default, so that losing it shows
    save_weights(net, tmp_path / "w.pt", {"source": "caffe"}, mean_bgr=mean)
    net2, mean2, meta = load_weights(tmp_path / "w.pt")
    assert meta == {"source": "caffe"} and mean2 == mean == (90.5, 101.25, 130.0)
    assert load_detector(tmp_path / "w.pt", bf16=False).mean == mean
    with pytest.raises(ModelError, match="mean_bgr"):
        save_weights(net, tmp_path / "bad.pt", {}, mean_bgr=(1.0, float("nan"), 2.0))
    for (k, a), (_, b) in zip(net.state_dict().items(), net2.state_dict().items(), strict=True):
        assert torch.equal(a, b), k


def test_import_and_eval_commands(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    w = _random_weights(4)
    _write_caffemodel(tmp_path / "m.caffemodel", w)
    (tmp_path / "deploy.prototxt").write_text(PROTOTXT)
    run = [sys.executable, "-m", "services.cli", "model"]
    np.save(tmp_path / "mean.npy", np.array([80.0, 95.5, 140.25]))
    subprocess.run(
        [*run, "import-caffe", "--prototxt", str(tmp_path / "deploy.prototxt"), "--caffemodel",
         str(tmp_path / "m.caffemodel"), "--mean", str(tmp_path / "mean.npy"), "--out", str(tmp_path / "w.pt")],
        check=True, capture_output=True,
    )  # fmt: skip
    from common.model.detector import load_detector

    # the mean given on the command line is the one the Detector subtracts
    assert load_detector(tmp_path / "w.pt", bf16=False).mean == (80.0, 95.5, 140.25)
    out = subprocess.run(
        [*run, "eval", "--weights", str(tmp_path / "w.pt"), "--synthetic", "40", "--json"],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    m = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(m) >= {"accuracy", "roc_auc", "precision", "recall"}
    assert 0.0 <= m["accuracy"] <= 1.0 and m["n"] == 40
    bad = subprocess.run(
        [*run, "eval", "--weights", str(tmp_path / "missing.pt"), "--synthetic", "4"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "missing.pt not found" in bad.stderr and "Traceback" not in bad.stderr


def test_a_shared_prelu_slope_applies_to_every_channel(tmp_path: Path) -> None:
    w = _random_weights(5)
    w["Prelu2"] = [np.array([0.2], dtype=np.float32)]  # prelu_param { channel_shared: true }: one slope
    _write_caffemodel(tmp_path / "m.caffemodel", w)
    net, _ = import_caffe(tmp_path / "m.caffemodel")
    np.testing.assert_array_equal(net.state_dict()["prelu2.weight"].numpy(), np.full(128, 0.2, np.float32))
    w["Prelu2"] = [np.full(64, 0.2, dtype=np.float32)]
    _write_caffemodel(tmp_path / "bad.caffemodel", w)
    with pytest.raises(CaffeFormatError, match="layer Prelu2 has 64 PReLU slopes, DroneNet's Prelu2 needs 128"):
        import_caffe(tmp_path / "bad.caffemodel")


def test_damaged_blobs_are_refused_with_the_layer_or_field_named(tmp_path: Path) -> None:
    w = _random_weights(6)
    w["conv3"][1] = w["conv3"][1][:255]
    _write_caffemodel(tmp_path / "bias.caffemodel", w)
    with pytest.raises(CaffeFormatError, match=r"layer conv3 bias has shape \(255,\), DroneNet's conv3 needs \(256,\)"):
        import_caffe(tmp_path / "bias.caffemodel")
    w = _random_weights(6)
    w["conv5"] = w["conv5"][:1]  # bias_term: false
    _write_caffemodel(tmp_path / "nobias.caffemodel", w)
    with pytest.raises(CaffeFormatError, match="layer conv5 has no bias blob"):
        import_caffe(tmp_path / "nobias.caffemodel")
    blob = _ld(5, b"\x00" * 7)  # packed float32 data of 7 bytes
    (tmp_path / "odd.caffemodel").write_bytes(_ld(100, _ld(1, b"conv1") + _ld(2, b"Convolution") + _ld(7, blob)))
    with pytest.raises(CaffeFormatError, match=r"odd.caffemodel: .*field 5\) of 7 bytes"):
        parse_caffemodel(tmp_path / "odd.caffemodel")
