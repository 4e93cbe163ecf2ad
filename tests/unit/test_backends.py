"""The detector's backends against fp32 on a real aerial frame, the auto-selection and its refusals,
ONNX export and int8 calibration. Small frames; nothing here is timed (`semmap bench model` is)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from numpy.typing import NDArray

from common.model.backends import BACKENDS, Backend, OrtBackend, build_backend, reference_backend
from common.model.detector import DEFAULT_WEIGHTS, Detector, load_detector, load_weights
from common.model.dronenet import DroneNet, output_size
from common.model.errors import ModelError
from common.model.fastnet import InferenceNet
from common.model.metrics import logit
from common.model.selection import Bounds, Check, check_backend, load_check_frames, reference_probs, select_backend
from common.model.train import bf16_supported
from tests.conftest import SHARED

REAL = SHARED / "realdata" / "images"
REAL_TRAIN = REAL / "train"
W, H = 256, 192  # network input size of the tests: a 22 x 14 heatmap... small and quick
pytestmark = pytest.mark.skipif(not REAL_TRAIN.is_dir(), reason=f"real aerial frames not found at {REAL_TRAIN}")
U8 = NDArray[np.uint8]
Weights = tuple[DroneNet, tuple[float, float, float]]


@pytest.fixture(scope="module")
def weights() -> Weights:
    net, mean, _ = load_weights(DEFAULT_WEIGHTS)
    return net, mean


@pytest.fixture(scope="module")
def frames() -> list[U8]:
    """Two real frames from shared/realdata/images/train, cut to the test size."""
    return load_check_frames(W, H, REAL_TRAIN, limit=2)


@pytest.fixture(scope="module")
def expected(weights: Weights, frames: list[U8]) -> list[NDArray[np.float32]]:
    return reference_probs(weights[0], weights[1], frames)


def test_check_frames_are_real_images_at_the_working_size(frames: list[U8]) -> None:
    assert len(frames) == 2
    direct = cv2.imread(str(sorted(REAL_TRAIN.glob("*.jpg"))[0]))
    assert direct is not None
    for f in frames:
        assert f.shape == (H, W, 3) and f.dtype == np.uint8
        assert f.std() > 10  # an aerial photograph, not a blank stand-in


def test_inference_net_is_dronenet_rewritten(
    weights: Weights, frames: list[U8], expected: list[NDArray[np.float32]]
) -> None:
    net, mean = weights
    fast = InferenceNet(net, mean)
    with torch.inference_mode():
        p = fast(torch.from_numpy(frames[0][None]).permute(0, 3, 1, 2)).numpy()
    assert p.shape == (1, *output_size(H, W))
    assert np.abs(p - expected[0]).max() < 1e-4


def test_inference_net_pooling_holds_for_every_size_parity(weights: Weights) -> None:
    net, mean = weights
    fast = InferenceNet(net, mean)
    reference = reference_backend(net, mean)
    rng = np.random.default_rng(5)
    with torch.inference_mode():
        for h in range(128, 136):  # every residue of the two stride-2 layers and both ceil-mode pools
            for w in (128, 131):
                x = rng.integers(0, 256, (1, h, w, 3), dtype=np.uint8)
                p = fast(torch.from_numpy(x).permute(0, 3, 1, 2)).numpy()
                assert p.shape == (1, *output_size(h, w))
                assert np.abs(p - reference(x)).max() < 1e-4


CASES = [(b, bf) for b in BACKENDS if b != "int8" for bf in ([True, False] if b in ("eager", "compile") else [False])]


@pytest.mark.parametrize(("name", "bf16"), CASES)
def test_backend_heatmap_matches_fp32(
    name: str, bf16: bool, weights: Weights, frames: list[U8], expected: list[NDArray[np.float32]]
) -> None:
    if bf16 and not bf16_supported():
        pytest.skip("no native bf16 on this CPU")
    backend = build_backend(name, weights[0], weights[1], bf16=bf16)
    check = check_backend(backend, frames, expected)
    assert backend.name == name and backend.dtype == ("bf16" if bf16 else "fp32")
    assert check.max_abs_dp <= 0.01  # the bound for the default path
    assert check.flipped_fraction <= 0.005


def _logit_error(backend: Backend, frames: list[U8], expected: list[NDArray[np.float32]]) -> float:
    """Mean |logit(p) - logit(p_fp32)| over every cell: int8's error in the network's own units,
    which does not depend on where on the sigmoid the weights put these frames."""
    return float(np.mean(np.concatenate([np.abs(logit(backend(f[None])) - logit(r)).ravel()
                                         for f, r in zip(frames, expected, strict=True)])))  # fmt: skip


def test_int8_heatmap_near_fp32(
    weights: Weights, frames: list[U8], expected: list[NDArray[np.float32]], tmp_path: Path
) -> None:
    from common.model.export import export_onnx
    from common.model.quantize import quantize_onnx

    backend = build_backend("int8", weights[0], weights[1], bf16=False)
    check = check_backend(backend, frames, expected)
    assert backend.dtype == "int8"
    assert check.flipped_fraction <= 0.005
    assert check.max_abs_dp <= 0.02  # the bound, which `auto` applies on the real frames
    # The percentile ranges must beat the whole-range (min-max) calibration used before, in logits:
    # on these frames 0.033 against 0.051 with the shipped `s5e2c`, 0.061 against 0.106 with `so5`
    # before it (docs/benchmarks.md); a broken quantisation is off by > 0.3 in p.
    src = export_onnx(weights[0], weights[1], tmp_path / "m.onnx")
    whole = OrtBackend("int8", quantize_onnx(src, tmp_path / "minmax.onnx", percentile=100.0), "int8", 2)
    assert _logit_error(backend, frames, expected) < 0.8 * _logit_error(whole, frames, expected)


def test_int8_calibration_is_reproducible(weights: Weights, tmp_path: Path) -> None:
    import onnx

    from common.model.export import export_onnx
    from common.model.quantize import calibration_frames, quantize_onnx

    a, b = calibration_frames(2), calibration_frames(2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert a[0].shape == (384, 640, 3)
    src = export_onnx(weights[0], weights[1], tmp_path / "m.onnx")
    q1 = onnx.load(str(quantize_onnx(src, tmp_path / "q1.onnx", a)))
    q2 = onnx.load(str(quantize_onnx(src, tmp_path / "q2.onnx", b)))
    init1 = {t.name: t.SerializeToString() for t in q1.graph.initializer}
    init2 = {t.name: t.SerializeToString() for t in q2.graph.initializer}
    assert init1 == init2
    assert sum(n.op_type == "QuantizeLinear" for n in q1.graph.node) >= 4  # conv2..conv5 inputs


def test_onnx_export_round_trip(weights: Weights, tmp_path: Path) -> None:
    import onnxruntime as ort

    from common.model.export import export_onnx

    net, mean = weights
    path = export_onnx(net, mean, tmp_path / "dronenet.onnx")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    reference = reference_backend(net, mean)
    rng = np.random.default_rng(3)
    for n, h, w in ((1, 128, 128), (2, 200, 330)):  # sizes other than the one traced
        x = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
        p = session.run(None, {"image": x.transpose(0, 3, 1, 2).astype(np.float32)})[0]
        assert p.shape == (n, *output_size(h, w))
        assert np.abs(p - reference(x)).max() < 1e-4


class _Zeros:
    """A broken backend: instant, and wrong (always p = 0)."""

    name, dtype, batching = "zeros", "fp32", True

    def __call__(self, frames: U8) -> NDArray[np.float32]:
        return np.zeros((frames.shape[0], *output_size(frames.shape[1], frames.shape[2])), np.float32)


class _Perturbed:
    """A backend off by 0.03 in p, beyond the bounds on max |dp| but flipping few cells: on every
    frame, or ``only`` on the one frame given and right on the others."""

    name, dtype, batching = "perturbed", "fp32", True

    def __init__(self, inner: object, only: U8 | None = None) -> None:
        self.inner, self.only = inner, only

    def __call__(self, frames: U8) -> NDArray[np.float32]:
        p = self.inner(frames)  # type: ignore[operator]
        off = [self.only is None or np.array_equal(f, self.only) for f in frames]
        return np.where(np.array(off)[:, None, None], np.clip(p + 0.03, 0, 1), p).astype(np.float32)


def test_auto_selection_refuses_wrong_backends(weights: Weights, tmp_path: Path) -> None:
    net, mean = weights
    eager = build_backend("eager", net, mean, bf16=False)
    chosen, records = select_backend(
        net,
        mean,
        W,
        H,
        bf16=False,
        candidates=[_Zeros(), _Perturbed(eager), "eager"],
        check_dir=REAL_TRAIN,
        cache_dir=tmp_path,
        use_cache=False,
    )
    assert chosen.name == "eager"
    by_name = {r["backend"]: r for r in records}
    assert "refused" in by_name["perturbed"] and by_name["perturbed"]["max_abs_dp"] > 0.02
    assert "refused" in by_name["zeros"]  # the real frames show no crowd: it is max |dp| that fails it
    assert "refused" not in by_name["eager"] and by_name["eager"]["max_abs_dp"] < 1e-4
    with pytest.raises(ModelError, match="no backend"):  # a bound no backend meets
        select_backend(
            net,
            mean,
            W,
            H,
            bf16=False,
            candidates=["eager"],
            bounds=Bounds(max_abs_dp=0.0),
            check_dir=REAL_TRAIN,
            cache_dir=tmp_path,
            use_cache=False,
        )


def test_the_gate_checks_every_real_frame_in_the_folder(weights: Weights, tmp_path: Path) -> None:
    net, mean = weights
    every = load_check_frames(W, H, REAL_TRAIN, limit=0)
    assert 4 < len(every) <= 12, len(every)  # more frames than the four the gate used to spread over
    eager = build_backend("eager", net, mean, bf16=False)
    # off on one frame only (int8 was 0.028 from fp32 on one of the 12 real frames while the four the
    # gate used to check passed it): one that a spread of four over the folder skips
    off = _Perturbed(eager, only=every[1])
    chosen, records = select_backend(net, mean, W, H, bf16=False, candidates=[off, "eager"], check_dir=REAL_TRAIN,
                                     cache_dir=tmp_path, use_cache=False)  # fmt: skip
    by_name = {r["backend"]: r for r in records}
    assert chosen.name == "eager"
    assert "refused" in by_name["perturbed"] and by_name["perturbed"]["max_abs_dp"] > 0.02
    assert by_name["eager"]["frames"] == len(every)


def test_flip_fraction_alone_refuses() -> None:
    assert not Check(max_abs_dp=0.001, flipped_fraction=0.006, frames=1).passes(Bounds())
    assert Check(max_abs_dp=0.02, flipped_fraction=0.005, frames=1).passes(Bounds())


def test_auto_detector_chooses_caches_and_warms_up(tmp_path: Path) -> None:
    kw = {"check_dir": REAL_TRAIN, "cache_dir": tmp_path, "candidates": ("eager", "onnx")}
    det = load_detector(backend="auto", bf16=False, **kw)
    assert det.backend == "auto"
    frame = np.full((H, W, 3), 90, np.uint8)
    name = det.warm_up(W, H, scale=1.0)
    assert name == det.backend and name in ("eager", "onnx") and det.dtype == "fp32"
    assert {r["backend"] for r in det.selection} == {"eager", "onnx"}
    choices = list((tmp_path / "detector").glob("choice-*.json"))
    assert len(choices) == 1
    again = load_detector(backend="auto", bf16=False, **kw)
    assert again.warm_up(W, H, scale=1.0) == name  # the cached choice, checked again
    a, b = det.infer(frame, scale=1.0), again.infer(frame, scale=1.0)
    assert np.abs(a.prob - b.prob).max() < 1e-4


def test_a_choice_made_before_the_int8_model_changed_is_not_reused(
    weights: Weights, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A machine whose cached choice refused int8 would otherwise keep it after int8 got better (as
    `semmap bench model` showed: the fp32 path kept `compile` with the new int8 passing)."""
    from common.model import selection

    net, mean = weights
    now = selection._choice_file(tmp_path, net, mean, W, H, False, Bounds())
    monkeypatch.setattr(selection, "INT8_VERSION", selection.INT8_VERSION + 1)
    later = selection._choice_file(tmp_path, net, mean, W, H, False, Bounds())
    assert now != later and now.parent == later.parent


def test_compile_backend_serves_every_size_with_one_graph(frames: list[U8]) -> None:
    from torch._dynamo.utils import counters

    det = load_detector(backend="compile", bf16=False)
    assert det.warm_up(W, H, scale=1.0) == "compile"
    graphs = counters["stats"]["unique_graphs"]
    both = det.infer_batch([frames[0], frames[1]], scale=1.0)  # one by one: no batch graph
    one = det.infer(frames[1], scale=1.0)
    assert np.array_equal(both[1].prob, one.prob)
    other = det.infer(frames[0], scale=0.77)  # a scale from telemetry: another network input size
    assert other.prob.shape == output_size(round(H * 0.77), round(W * 0.77))
    assert counters["stats"]["unique_graphs"] == graphs  # no recompilation for the new size


def test_unknown_backend_is_a_model_error() -> None:
    with pytest.raises(ModelError, match="backend must be one of"):
        load_detector(backend="tensorrt")
    with pytest.raises(ModelError, match="backend must be one of"):
        Detector(load_weights(DEFAULT_WEIGHTS)[0], backend="gpu")


def test_a_backend_whose_build_products_cannot_be_written_is_refused_not_fatal(
    weights: Weights, tmp_path: Path
) -> None:
    """The ONNX export is written under the cache folder: where that cannot be written (an installed
    package's default, root's) the analyzer's warm-up ended with the OSError instead of running eager."""
    pytest.importorskip("onnxruntime")
    net, mean = weights
    blocked = tmp_path / "not-a-folder"
    blocked.write_text("")
    chosen, records = select_backend(net, mean, W, H, bf16=False, candidates=["onnx", "eager"], check_dir=REAL_TRAIN,
                                     cache_dir=blocked, use_cache=False)  # fmt: skip
    by_name = {r["backend"]: r for r in records}
    assert chosen.name == "eager" and "refused" in by_name["onnx"], records
