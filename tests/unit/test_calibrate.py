"""`semmap model calibrate`: one shift of the crowd logit, chosen on generated negatives."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.model import load_detector
from common.model.calibrate import bias_for_fpr, calibrate_weights, false_alarm_rate, shift_crowd_logit
from common.model.data import make_dataset
from common.model.detector import DEFAULT_WEIGHTS, load_weights
from common.model.errors import ModelError
from common.model.metrics import logit
from common.model.train import predict_patches, save_weights


@pytest.fixture(scope="module")
def negatives() -> np.ndarray:
    """Generated patches without crowd, half of them in the second look (where the shipped weights
    raise false alarms to match)."""
    x, y = make_dataset(120, 424_242, crowd_fraction=0.0, car_parks=0.1, real_look=0.5)
    assert not y.any()
    return x


@pytest.fixture(scope="module")
def biased(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped weights made crowd-happy: their crowd logit raised by 1 everywhere."""
    net, mean, _ = load_weights(DEFAULT_WEIGHTS)
    with torch.no_grad():
        net.conv6.bias[1] += 1.0
    path = tmp_path_factory.mktemp("cal") / "biased.pt"
    save_weights(net, path, {"what": "biased"}, mean)
    return path


def test_the_shift_moves_every_crowd_logit_by_the_same_amount(negatives: np.ndarray) -> None:
    net = load_weights(DEFAULT_WEIGHTS)[0]
    p = predict_patches(net, negatives, 64, bf16=False)
    for b in (-1.0, 0.7):
        q = predict_patches(shift_crowd_logit(net, b), negatives, 64, bf16=False)
        keep = (p > 1e-4) & (p < 1 - 1e-4)  # where the logit is not clipped
        assert keep.sum() > 50
        np.testing.assert_allclose(logit(q[keep]), logit(p[keep]) - b, atol=2e-3)
    before = net.conv6.bias.detach().clone()
    shifted = shift_crowd_logit(net, 0.5)
    assert torch.equal(net.conv6.bias, before)  # a copy: the source is untouched
    assert torch.allclose(shifted.conv6.bias, before - torch.tensor([0.0, 0.5]))


def test_the_bias_leaves_floor_fpr_n_negatives_above_one_half() -> None:
    rng = np.random.default_rng(3)
    p = rng.beta(0.5, 3.0, 1000)
    for fpr in (0.001, 0.04, 0.25, 0.9):
        b = bias_for_fpr(p, fpr)
        after = 1 / (1 + np.exp(-(logit(p) - b)))
        assert int(np.sum(after > 0.5)) == math.floor(fpr * 1000), fpr
    assert int(np.sum(1 / (1 + np.exp(-(logit(p) - bias_for_fpr(p, 0.0005)))) > 0.5)) == 0
    for bad in (0.0, 1.0, -0.1, float("nan")):
        with pytest.raises(ModelError, match="false alarm rate to calibrate to must be within"):
            bias_for_fpr(p, bad)


def test_matching_the_shipped_weights_undoes_a_bias_and_leaves_as_many_false_alarms(
    negatives: np.ndarray, biased: Path
) -> None:
    ref = predict_patches(load_weights(DEFAULT_WEIGHTS)[0], negatives, 64, bf16=False)
    want = false_alarm_rate(ref)
    assert 0 < want < 0.5  # the second look's negatives hold some
    raw = predict_patches(load_weights(biased)[0], negatives, 64, bf16=False)
    assert false_alarm_rate(raw) > want  # the raised logit raises more
    net, mean, meta = calibrate_weights(biased, negatives, match=DEFAULT_WEIGHTS)
    got = predict_patches(net, negatives, 64, bf16=False)
    assert false_alarm_rate(got) == pytest.approx(want)
    c = meta["calibration"]
    assert c["fpr_after"] == pytest.approx(want) and c["fpr_before"] == pytest.approx(false_alarm_rate(raw))
    # the shift found lies where the shipped weights' own boundary is: between the logits of the
    # negatives just above and just below 0.5, raised by the bias
    z = np.sort(logit(ref))
    below, above = z[z <= 0].max(), z[z > 0].min()
    assert below + 1.0 - 1e-3 <= c["logit_shift"] <= above + 1.0 + 1e-3
    assert mean == load_weights(DEFAULT_WEIGHTS)[1] and meta["source_meta"] == {"what": "biased"}
    fixed = calibrate_weights(biased, negatives, fpr=0.1)[0]
    assert false_alarm_rate(predict_patches(fixed, negatives, 64, bf16=False)) == pytest.approx(12 / 120)


def test_it_refuses_no_target_two_targets_bad_patches_and_other_means(
    negatives: np.ndarray, biased: Path, tmp_path: Path
) -> None:
    with pytest.raises(ModelError, match="either a false alarm rate"):
        calibrate_weights(biased, negatives)
    with pytest.raises(ModelError, match="either a false alarm rate"):
        calibrate_weights(biased, negatives, fpr=0.1, match=DEFAULT_WEIGHTS)
    with pytest.raises(ModelError, match=r"negatives must have shape \(N > 0, 128, 128, 3\), got \(3, 64, 64, 3\)"):
        calibrate_weights(biased, np.zeros((3, 64, 64, 3), np.uint8), fpr=0.1)
    net, _, _ = load_weights(biased)
    moved = tmp_path / "moved.pt"
    save_weights(net, moved, {}, (100.0, 110.0, 120.0))
    with pytest.raises(ModelError, match="expect different input means"):
        calibrate_weights(moved, negatives, match=DEFAULT_WEIGHTS)
    with pytest.raises(ModelError, match="logit shift must be finite"):
        shift_crowd_logit(net, float("inf"))


def test_the_command_writes_calibrated_weights_the_detector_runs(biased: Path, tmp_path: Path) -> None:
    out = tmp_path / "cal.pt"
    cmd = [sys.executable, "-m", "services.cli", "model", "calibrate", str(biased)]
    run = subprocess.run([*cmd, "--fpr", "0.05", "--negatives", "100", "--seed", "7", "--out", str(out)],
                         capture_output=True, text=True, check=False)  # fmt: skip
    assert run.returncode == 0, run.stderr
    meta = torch.load(out, weights_only=False)["meta"]["calibration"]
    # the biased weights raise too many false alarms: the shift is positive and lowers the logit
    # (the message said "shifted by +2.836" of a logit that went down)
    assert meta["logit_shift"] > 0
    assert f"crowd logit lowered by {meta['logit_shift']:.3f}" in run.stderr and "(target 0.0500)" in run.stderr
    assert meta["fpr_after"] == pytest.approx(0.05) and meta["seed"] == 7 and meta["negatives"] == 100
    frame = np.random.default_rng(0).integers(0, 255, (200, 300, 3), dtype=np.uint8)
    hm = load_detector(out, backend="eager", bf16=False).infer(frame)
    base = load_detector(biased, backend="eager", bf16=False).infer(frame)
    np.testing.assert_allclose(logit(hm.prob), logit(base.prob) - meta["logit_shift"], atol=5e-3)
    bad = subprocess.run([*cmd, "--fpr", "0.05", "--negatives", "50", "--out", str(tmp_path / "x.pt")],
                         capture_output=True, text=True, check=False)  # fmt: skip
    assert bad.returncode != 0 and "--negatives must be at least 100" in bad.stderr and "got 50" in bad.stderr
