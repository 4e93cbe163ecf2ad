"""`semmap model average`: two fine-tunes of one start averaged parameter by parameter."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.model import load_detector
from common.model.average import average_weights
from common.model.detector import DEFAULT_WEIGHTS, load_weights
from common.model.errors import ModelError
from common.model.train import save_weights


@pytest.fixture(scope="module")
def other(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped weights with every parameter moved: a second "fine-tune"."""
    net, mean, _ = load_weights(DEFAULT_WEIGHTS)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.01 * torch.randn(p.shape, generator=g))
    path = tmp_path_factory.mktemp("avg") / "other.pt"
    save_weights(net, path, {"what": "perturbed"}, mean)
    return path


def test_the_average_is_the_weighted_mean_of_every_parameter(other: Path) -> None:
    a = load_weights(DEFAULT_WEIGHTS)[0].state_dict()
    b = load_weights(other)[0].state_dict()
    for share in (0.0, 0.25, 1.0):
        net, mean, meta = average_weights(DEFAULT_WEIGHTS, other, share)
        got = net.state_dict()
        assert set(got) == set(a)
        for k in a:
            assert torch.allclose(got[k], (1 - share) * a[k] + share * b[k], atol=1e-7), k
        assert mean == load_weights(DEFAULT_WEIGHTS)[1]
        assert meta["average"] == {"a": str(DEFAULT_WEIGHTS), "b": str(other), "share_b": share}
        assert meta["b_meta"] == {"what": "perturbed"}
    half = average_weights(DEFAULT_WEIGHTS, other, 0.5)[0].state_dict()
    assert not torch.equal(half["conv1.weight"], a["conv1.weight"])


def test_it_refuses_a_share_outside_0_1_and_files_of_different_means(other: Path, tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"share of the second weights file must be within \[0, 1\], got 1.5"):
        average_weights(DEFAULT_WEIGHTS, other, 1.5)
    net, _, _ = load_weights(other)
    moved = tmp_path / "moved_mean.pt"
    save_weights(net, moved, {}, (100.0, 110.0, 120.0))
    with pytest.raises(ModelError, match="expect different input means"):
        average_weights(DEFAULT_WEIGHTS, moved, 0.5)


def test_the_command_writes_weights_the_detector_runs(other: Path, tmp_path: Path) -> None:
    out = tmp_path / "soup.pt"
    cmd = [sys.executable, "-m", "services.cli", "model", "average", str(DEFAULT_WEIGHTS), str(other)]
    run = subprocess.run([*cmd, "--share", "0.25", "--out", str(out)], capture_output=True, text=True, check=False)
    assert run.returncode == 0, run.stderr
    assert torch.allclose(load_weights(out)[0].state_dict()["conv6.weight"],
                          average_weights(DEFAULT_WEIGHTS, other, 0.25)[0].state_dict()["conv6.weight"])  # fmt: skip
    frame = np.random.default_rng(0).integers(0, 255, (200, 300, 3), dtype=np.uint8)
    hm = load_detector(out, backend="eager").infer(frame)
    assert hm.prob.size > 0 and np.all((hm.prob >= 0) & (hm.prob <= 1))
    bad = subprocess.run([*cmd, "--share", "-0.1", "--out", str(tmp_path / "x.pt")], capture_output=True, text=True,
                         check=False)  # fmt: skip
    assert bad.returncode != 0 and "got -0.1" in bad.stderr and not (tmp_path / "x.pt").exists()
