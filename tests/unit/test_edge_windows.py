"""Windows across crowd edges for the turn-consistency loss and the labelled edge term
(`semmap train --edge-windows N [--equivariance W] [--edge-labels W]`)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.model.data import make_dataset
from common.model.detector import DEFAULT_WEIGHTS, load_weights
from common.model.errors import ModelError
from common.model.train import TrainConfig, _edge_terms, _turn_consistency, edge_targets, preprocess_batch, train
from common.sim.crops import edge_windows

from .steps import assert_one_step_reduces


@pytest.fixture(scope="module")
def windows() -> tuple[np.ndarray, np.ndarray]:  # windows and their truth
    return edge_windows(24, seed=4, seeds=(1,), names=("square",), progress=False)


def test_edge_windows_hold_part_crowd_and_part_ground(windows: tuple[np.ndarray, np.ndarray]) -> None:
    wins, truth = windows
    assert wins.shape == (24, 128, 128, 3) and wins.dtype == np.uint8 and truth.shape == (24, 128, 128)
    # centred by a crowd edge: the middle (the edge pixel is within 6 px of the centre) holds both
    middle = truth[:, 56:72, 56:72].reshape(24, -1)
    assert np.all(middle.any(axis=1) & ~middle.all(axis=1)), middle.mean(axis=1)
    share = truth.reshape(24, -1).mean(axis=1)
    assert 0.15 < float(share.mean()) < 0.85, share
    assert np.all(wins.reshape(24, -1).std(axis=1) > 5.0)  # rendered content, not sky or a flat fill
    again, _ = edge_windows(24, seed=4, seeds=(1,), names=("square",), progress=False)
    assert np.array_equal(wins, again)  # deterministic for a seed
    with pytest.raises(ValueError, match="edge windows must be > 0, got 0"):
        edge_windows(0)


def test_edge_consistency_is_positive_on_edges_and_a_step_on_it_reduces_it(
    windows: tuple[np.ndarray, np.ndarray],
) -> None:
    net, _, _ = load_weights(DEFAULT_WEIGHTS)
    net.eval()
    flat = preprocess_batch(np.full((4, 128, 128, 3), (90, 120, 100), np.uint8))
    with torch.no_grad():  # a flat patch is its own mirror image as well
        assert float(_turn_consistency(net, flat, net.features(flat)["conv6"].float().flatten(1), 1, True)) == 0.0
    wins = windows[0]
    x = preprocess_batch(wins)

    def loss() -> torch.Tensor:  # a fixed transform (a half turn, mirrored) so that the two are comparable
        return _turn_consistency(net, x, net.features(x)["conv6"].float().flatten(1), 2, True, n=len(x))

    assert_one_step_reduces(net, loss)
    with torch.no_grad():
        drawn = _edge_terms(net, wins, None, 8, np.random.default_rng(0), TrainConfig(equivariance=1.0))
    assert drawn.ndim == 0 and float(drawn) >= 0.0


def test_train_adds_the_edge_term_and_refuses_bad_windows(windows: tuple[np.ndarray, np.ndarray]) -> None:
    x, y = make_dataset(32, seed=21)
    cfg = TrainConfig(epochs=1, batch_size=16, max_steps=1, threads=1, seed=3, bf16=False,
                      init=str(DEFAULT_WEIGHTS), equivariance=5.0)  # fmt: skip
    plain = train(x, y, cfg, None, progress=False)[0].conv6.weight.detach().clone()
    edged = train(x, y, cfg, None, progress=False, edges=windows[0])[0].conv6.weight.detach().clone()
    assert not torch.equal(plain, edged)
    with pytest.raises(ModelError, match=r"edge windows must have shape .*\(5, 64, 64, 3\)"):
        train(x, y, cfg, None, progress=False, edges=np.zeros((5, 64, 64, 3), np.uint8))


def test_the_command_line_refuses_edge_windows_without_the_consistency_loss(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "services.cli", "train", "--synthetic", "8", "--edge-windows", "5",
                          "--out", str(tmp_path / "w.pt")], capture_output=True, text=True, check=False)  # fmt: skip
    assert out.returncode != 0 and "--edge-windows 5 needs --equivariance > 0 or --edge-labels > 0" in out.stderr, (
        out.stderr
    )
    assert not (tmp_path / "w.pt").exists()
    out = subprocess.run([sys.executable, "-m", "services.cli", "train", "--synthetic", "8", "--edge-labels", "1",
                          "--out", str(tmp_path / "w.pt")], capture_output=True, text=True, check=False)  # fmt: skip
    assert out.returncode != 0 and "--edge-labels 1.0 needs --edge-windows N" in out.stderr, out.stderr
    assert not (tmp_path / "w.pt").exists()


def test_edge_targets_are_the_crowd_share_of_the_central_cell_under_every_turn(
    windows: tuple[np.ndarray, np.ndarray],
) -> None:
    half = np.zeros((3, 128, 128), bool)
    half[0, :, :64] = True  # west half crowd: the central 8 x 8 block (pixels 60..67) half crowd
    half[1] = True
    half[2, :62, :] = True  # two of its eight rows
    assert np.allclose(edge_targets(half), [0.5, 1.0, 0.25])
    truth = windows[1]
    t = edge_targets(truth)
    assert t.shape == (len(truth),) and t.dtype == np.float32 and np.all((t >= 0) & (t <= 1))
    for k in range(1, 4):  # the augmentation turns and mirrors a window: its label must not change
        assert np.array_equal(edge_targets(np.rot90(truth, k, axes=(1, 2)).copy()), t)
        assert np.array_equal(edge_targets(np.rot90(truth, k, axes=(1, 2))[:, :, ::-1].copy()), t)
    # windows centred by an edge: their labels are not all one class
    assert 0.1 < float(t.mean()) < 0.9, t


def test_a_step_on_the_labelled_edge_term_moves_p_towards_the_truth(windows: tuple[np.ndarray, np.ndarray]) -> None:
    net, _, _ = load_weights(DEFAULT_WEIGHTS)
    net.eval()  # no dropout: the same windows give the same loss
    wins, truth = windows
    targets = edge_targets(truth)
    cfg = TrainConfig(edge_labels=1.0, augment=False)

    def loss() -> torch.Tensor:  # the same windows every call
        return _edge_terms(net, wins, targets, len(wins), np.random.default_rng(0), cfg)

    with torch.no_grad():
        x = preprocess_batch(wins)
        p = torch.softmax(net.features(x)["conv6"].float().flatten(1), 1)[:, 1].numpy()
        pick = np.random.default_rng(0).integers(0, len(wins), len(wins))  # the windows it draws
        y, q = torch.from_numpy(targets[pick]), torch.from_numpy(p[pick])
        expected = float(torch.mean(-(y * torch.log(q) + (1 - y) * torch.log(1 - q))))
        assert abs(float(loss()) - expected) < 1e-3  # the cross-entropy against the soft labels
    assert_one_step_reduces(net, loss, lr=1e-4)  # the shipped net is confident here: larger steps overshoot


def test_train_adds_the_labelled_edge_term_and_refuses_it_without_truth(windows: tuple[np.ndarray, np.ndarray]) -> None:
    x, y = make_dataset(32, seed=21)
    wins, truth = windows
    cfg = TrainConfig(epochs=1, batch_size=16, max_steps=1, threads=1, seed=3, bf16=False,
                      init=str(DEFAULT_WEIGHTS), equivariance=5.0)  # fmt: skip
    labelled = TrainConfig(**{**cfg.__dict__, "edge_labels": 1.0})
    unlabelled = train(x, y, cfg, None, progress=False, edges=wins)[0].conv6.weight.detach().clone()
    both = train(x, y, labelled, None, progress=False, edges=wins, edge_truth=truth)[0].conv6.weight.detach().clone()
    assert not torch.equal(unlabelled, both)
    with pytest.raises(ModelError, match="needs edge windows and their truth"):
        train(x, y, labelled, None, progress=False, edges=wins)
    with pytest.raises(ModelError, match=r"edge truth must have shape \(24, 128, 128\)"):
        train(x, y, labelled, None, progress=False, edges=wins, edge_truth=truth[:5])
    with pytest.raises(ModelError, match="edge label weight must be >= 0, got -1.0"):
        TrainConfig(edge_labels=-1.0)
