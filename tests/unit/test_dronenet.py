"""DroneNet's layer arithmetic, the patch generator, and a few training steps."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.model.data import Ground, draw_car_park, draw_people, ground_texture, make_dataset, make_patch
from common.model.detector import DEFAULT_WEIGHTS, Detector, load_weights
from common.model.dronenet import DroneNet, output_size
from common.model.errors import ModelError
from common.model.metrics import classification_metrics, roc_auc
from common.model.train import TrainConfig, _Centers, train

from .steps import assert_one_step_reduces


def test_128_input_gives_one_output() -> None:
    net = DroneNet().eval()
    with torch.inference_mode():
        out = net(torch.zeros(2, 3, 128, 128))
    assert out.shape == (2, 2, 1, 1)
    assert output_size(128, 128) == (1, 1)
    with pytest.raises(ValueError, match="smaller than"):
        output_size(100, 300)


def test_full_hd_heatmap_size_follows_the_layer_arithmetic() -> None:
    # conv1: (1080-4)/2+1 = 539; pool ceil: 269; conv2-5: 261; pool: 130; conv6: 120 (and 225 across)
    assert output_size(1080, 1920) == (120, 225)
    net = DroneNet().eval()
    with torch.inference_mode():
        out = net(torch.zeros(1, 3, 1080, 1920))
    assert out.shape[2:] == (120, 225)


def test_parameter_count_matches_the_layer_definitions() -> None:
    convs = [(96, 3, 4), (128, 48, 3), (256, 128, 3), (256, 128, 3), (128, 128, 3), (2, 128, 11)]
    expected = sum(o * i * k * k + o for o, i, k in convs) + (96 + 128 + 256 + 256 + 128)
    n = sum(p.numel() for p in DroneNet().parameters())
    assert n == expected == 829_890


def test_patch_generator_is_deterministic_and_labels_crowds() -> None:
    a, ya = make_dataset(24, seed=5)
    b, yb = make_dataset(24, seed=5)
    c, _ = make_dataset(24, seed=6)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ya, yb)
    assert not np.array_equal(a, c)
    assert a.shape == (24, 128, 128, 3) and a.dtype == np.uint8
    rng = np.random.default_rng(0)
    pos = [make_patch(rng, True)[1] for _ in range(20)]
    neg = [make_patch(rng, False)[1] for _ in range(40)]
    assert all(s.crowd and s.people >= 12 for s in pos)
    assert all(not s.crowd and s.people <= 3 * len(s.distractors) for s in neg)
    assert {s.ground for s in neg} - {Ground.GRASS, Ground.ASPHALT, Ground.PAVING, Ground.SAND, Ground.SOIL}
    assert all(0.02 <= s.gsd <= 0.3 for s in pos + neg)


def test_car_parks_are_negatives_full_of_whole_cars() -> None:
    rng = np.random.default_rng(3)
    neg = [make_patch(rng, False, car_parks=0.1)[1] for _ in range(300)]
    parks = [s for s in neg if "car_park" in s.distractors]
    assert 12 <= len(parks) <= 50  # a tenth of the negatives (binomial: 30 +- 5)
    assert all(s.gsd >= 0.06 and s.ground in (Ground.ASPHALT, Ground.PAVING) for s in parks)
    assert not any("car_park" in make_patch(rng, True, car_parks=0.1)[1].distractors for _ in range(100))
    # without them (the default) the generator draws exactly the patches it drew before car parks existed
    a, _ = make_dataset(12, seed=7)
    b, _ = make_dataset(12, seed=7, car_parks=0.0)
    c, _ = make_dataset(12, seed=7, car_parks=0.5)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    img = ground_texture(Ground.ASPHALT, 160, 160, rng, 0.15)
    before = img.copy()
    cars = draw_car_park(img, 0.15, rng)
    assert cars >= 8  # 24 x 24 m of stalls 2.4-2.8 x 4.8-5.4 m, most of them taken
    changed = np.abs(img - before).sum(axis=2) > 30
    assert changed.mean() > 0.25  # cars and lines over much of the ground, not a few blobs


def test_draw_people_paints_at_the_given_places() -> None:
    rng = np.random.default_rng(1)
    img = ground_texture(Ground.ASPHALT, 200, 200, rng, 0.05)
    before = img.copy()
    draw_people(img, np.array([[50.0, 60.0], [150.0, 140.0]]), 0.05, rng, shadow_dir=(1.0, 0.0))
    diff = np.abs(img - before).sum(axis=2)
    assert diff[55:66, 45:56].mean() > 20  # a person of ~9 px at 5 cm/px
    assert diff[0:30, 170:200].max() == 0  # nothing elsewhere


def test_metrics_against_hand_computed_values() -> None:
    y = np.array([0, 0, 1, 1])
    assert roc_auc(y, [0.1, 0.4, 0.35, 0.8]) == pytest.approx(0.75)
    assert roc_auc(y, [0.5, 0.5, 0.5, 0.5]) == pytest.approx(0.5)
    m = classification_metrics(y, [0.1, 0.6, 0.7, 0.2])
    assert m["accuracy"] == 0.5 and m["precision"] == 0.5 and m["recall"] == 0.5


def test_class_mean_loss_pulls_towards_class_means() -> None:
    feats = {"conv5": torch.tensor([[1.0, 0.0], [3.0, 0.0], [0.0, 5.0], [0.0, 7.0]]).view(4, 2, 1, 1)}
    y = torch.tensor([0, 0, 1, 1])
    loss = _Centers("batch").loss(feats, y, ("conv5",))
    # class means (2, 0) and (0, 6); every sample is 1 away: 0.5 * 1 / 2 channels
    assert float(loss) == pytest.approx(0.25)
    running = _Centers("running", momentum=0.5)
    running.loss(feats, y, ("conv5",))
    shifted = {"conv5": feats["conv5"] + 2.0}
    running.loss(shifted, y, ("conv5",))
    np.testing.assert_allclose(running.means["conv5"].numpy(), [[3.0, 1.0], [1.0, 7.0]])


def test_a_few_training_steps_write_loadable_weights(tmp_path: Path) -> None:
    x, y = make_dataset(96, seed=3)
    cfg = TrainConfig(epochs=1, batch_size=16, max_steps=4, threads=1, lam=0.01, seed=7)
    net, res = train(x, y, cfg, tmp_path / "w.pt", progress=False)
    assert res.steps == 4 and len(res.history) == 1
    assert set(res.metrics) >= {"accuracy", "roc_auc", "precision", "recall"}
    assert (tmp_path / "w.ckpt").is_file()
    loaded, mean, meta = load_weights(tmp_path / "w.pt")
    assert meta["config"]["lam"] == 0.01
    det = Detector(loaded, mean, bf16=False)
    hm = det.infer(x[0], scale=1.0)
    assert hm.prob.shape == (1, 1) and 0.0 <= float(hm.prob[0, 0]) <= 1.0
    net2, _ = train(x, y, cfg, None, progress=False)
    for a, b in zip(net.state_dict().values(), net2.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b)  # same seed, same weights


def test_bad_training_settings_are_named() -> None:
    with pytest.raises(ModelError, match="layers must be among"):
        TrainConfig(layers=("conv9",))
    with pytest.raises(ModelError, match="centers"):
        TrainConfig(centers="median")
    with pytest.raises(ModelError, match="shape"):
        train(np.zeros((4, 64, 64, 3), np.uint8), np.zeros(4, np.int64), TrainConfig(), progress=False)


def test_heatmap_cells_map_to_frame_pixels() -> None:
    det = Detector(DroneNet(), bf16=False, max_side=700)
    frame = np.zeros((1080, 1920, 3), np.uint8)
    hm = det.infer(frame)
    s = 700 / 1920
    assert hm.prob.shape == output_size(round(1080 * s), 700)
    assert hm.stride[0] == pytest.approx(8 / s)
    # cell (0, 0) is centred on network pixel 63.5, i.e. frame pixel (63.5 + 0.5) / s - 0.5
    u, v = hm.cell_to_pixel(np.array([[0.0, 0.0]]))[0]
    assert u == pytest.approx(64 / s - 0.5) and v == pytest.approx(64 / (round(1080 * s) / 1080) - 0.5)
    one = det.infer(frame[:128, :128], scale=1.0)
    np.testing.assert_allclose(one.cell_to_pixel(np.array([[0.0, 0.0]])), [[63.5, 63.5]])
    with pytest.raises(ModelError, match="smaller than the network"):
        det.infer(frame[:100, :100], scale=1.0)
    with pytest.raises(ModelError, match="BGR uint8"):
        det.infer(np.zeros((200, 200), np.uint8))


def test_batched_inference_equals_single_frames() -> None:
    torch.manual_seed(0)
    det = Detector(DroneNet(), bf16=False)
    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 255, (300, 400, 3)).astype(np.uint8) for _ in range(3)]
    frames.append(rng.integers(0, 255, (260, 350, 3)).astype(np.uint8))
    batch = det.infer_batch(frames)
    for f, hm in zip(frames, batch, strict=True):
        np.testing.assert_allclose(det.infer(f).prob, hm.prob, atol=1e-5)


def test_a_frame_with_negative_strides_is_taken_as_its_pixels() -> None:
    """``rgb[..., ::-1]`` (the usual RGB -> BGR) and mirrored views have negative strides, which
    torch cannot wrap; at a scale without resizing they reached the torch backends as they were and
    raised there."""
    torch.manual_seed(0)
    det = Detector(DroneNet(), bf16=False)
    rgb = np.random.default_rng(4).integers(0, 256, (150, 170, 3), dtype=np.uint8)
    want = det.infer(np.ascontiguousarray(rgb[..., ::-1])).prob
    np.testing.assert_array_equal(det.infer(rgb[..., ::-1]).prob, want)
    np.testing.assert_array_equal(det.infer(rgb[:, ::-1]).prob, det.infer(np.ascontiguousarray(rgb[:, ::-1])).prob)


def test_scale_from_telemetry_brings_people_to_the_training_size() -> None:
    det = Detector(DroneNet(), bf16=False)
    # 100 m up at nadir with fx = 1000 px: 10 cm/px; training's typical 12 cm/px -> shrink by 0.83
    assert Detector.frame_gsd(100.0, -90.0, 1000.0) == pytest.approx(0.1)
    assert det.scale_from_telemetry(100.0, -90.0, 1000.0) == pytest.approx(0.1 / 0.12)
    # oblique: the slant range at pitch -30 is twice the height
    assert Detector.frame_gsd(100.0, -30.0, 1000.0) == pytest.approx(0.2)
    with pytest.raises(ModelError, match="looking down"):
        Detector.frame_gsd(100.0, 0.0, 1000.0)


@pytest.mark.parametrize("flag", ["--car-parks", "--real-look"])
def test_train_names_a_bad_share(tmp_path: Path, flag: str) -> None:
    out = subprocess.run([sys.executable, "-m", "services.cli", "train", "--synthetic", "8", flag, "1.5",
                          "--out", str(tmp_path / "w.pt")], capture_output=True, text=True)  # fmt: skip
    assert out.returncode != 0 and flag in out.stderr and "1.5" in out.stderr, out.stderr
    assert not (tmp_path / "w.pt").exists()


def test_the_turn_consistency_loss_is_zero_for_symmetric_patches_and_pulls_turned_verdicts_together() -> None:
    from common.model.train import _turn_consistency, preprocess_batch

    net, _, _ = load_weights(DEFAULT_WEIGHTS)
    net.eval()
    flat = preprocess_batch(np.full((4, 128, 128, 3), (90, 120, 100), np.uint8))  # every turn leaves it as it is
    with torch.no_grad():
        assert float(_turn_consistency(net, flat, net.features(flat)["conv6"].float().flatten(1), 1)) == 0.0
    # on real patches the verdicts differ, and a gradient step on the loss brings them together
    x, y = make_dataset(48, seed=21)
    xb = preprocess_batch(x[:16])

    def loss() -> torch.Tensor:
        return _turn_consistency(net, xb, net.features(xb)["conv6"].float().flatten(1), 2)

    assert_one_step_reduces(net, loss)
    # and train() adds it: the same seed and batches end elsewhere with it than without
    ends = []
    for w in (0.0, 5.0):
        cfg = TrainConfig(epochs=1, batch_size=16, max_steps=1, threads=1, seed=3, bf16=False,
                          init=str(DEFAULT_WEIGHTS), equivariance=w)  # fmt: skip
        ends.append(train(x, y, cfg, None, progress=False)[0].conv6.weight.detach().clone())
    assert not torch.equal(ends[0], ends[1])
    with pytest.raises(ModelError, match="equivariance"):
        TrainConfig(equivariance=-1.0)


def test_a_save_that_fails_leaves_the_previous_weights_whole(tmp_path: Path) -> None:
    """torch.save wrote onto the weights path itself: a training stopped mid-save (or a meta that
    does not pickle) left the previous best weights, perhaps the shipped file, cut short."""
    from common.model.train import save_weights

    path = tmp_path / "w.pt"
    torch.manual_seed(0)
    net = DroneNet()
    save_weights(net, path, {"run": 1})
    before = path.read_bytes()
    with pytest.raises(Exception, match="pickle|lambda"):
        save_weights(DroneNet(), path, {"run": 2, "bad": lambda: None})
    assert path.read_bytes() == before
    _, _, meta = load_weights(path)
    assert meta["run"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["w.pt"]  # no temporary file left
