"""Fine-tuning: a warm start from a weights file, and hard negatives mined from real photos."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from common.model.backgrounds import BackgroundLibrary
from common.model.data import make_dataset
from common.model.detector import load_weights
from common.model.dronenet import RECEPTIVE_FIELD, DroneNet
from common.model.errors import ModelError
from common.model.mining import NegativeMiner
from common.model.train import TrainConfig, save_weights, train
from tests.conftest import SHARED

TRAIN_PHOTOS = SHARED / "realdata" / "images" / "train"


def _biased(crowd_logit: float) -> DroneNet:
    """A network whose output is dominated by its last bias: p(crowd) = sigmoid(crowd_logit) everywhere."""
    net = DroneNet()
    with torch.no_grad():
        net.conv6.weight.zero_()
        net.conv6.bias.copy_(torch.tensor([0.0, crowd_logit]))
    return net


@pytest.fixture(scope="module")
def library() -> BackgroundLibrary:
    if not TRAIN_PHOTOS.is_dir():
        pytest.fail(f"the real training photos are missing: {TRAIN_PHOTOS}")
    return BackgroundLibrary.from_folder(TRAIN_PHOTOS)


def test_the_library_reads_every_photo_with_its_hash(library: BackgroundLibrary) -> None:
    files = sorted(p.name for p in TRAIN_PHOTOS.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    assert list(library.names) == files
    assert all(img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8 for img in library.images)
    assert [m["file"] for m in library.manifest()] == files
    assert all(len(m["sha256"]) == 64 for m in library.manifest())


def test_the_library_names_a_missing_or_empty_folder(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="not found"):
        BackgroundLibrary.from_folder(tmp_path / "nowhere")
    with pytest.raises(ModelError, match="no .jpg/.png"):
        BackgroundLibrary.from_folder(tmp_path)


def test_mining_takes_windows_of_the_photos_where_the_network_says_crowd(library: BackgroundLibrary) -> None:
    small = BackgroundLibrary(library.images[:2], library.names[:2], library.sha256[:2])
    miner = NegativeMiner(small, zooms=(0.2,), per_round=40)
    wins = miner.mine(_biased(4.0), np.random.default_rng(0), bf16=False)  # p = 0.98 everywhere
    assert wins.shape[1:] == (RECEPTIVE_FIELD, RECEPTIVE_FIELD, 3) and 0 < len(wins) <= 40
    # every window is a crop of one of the photos (at the mining zoom, in one of four turns)
    crops = []
    for img in small.images:
        z = cv2.resize(img, (round(img.shape[1] * 0.2), round(img.shape[0] * 0.2)), interpolation=cv2.INTER_AREA)
        crops += [np.rot90(z, k) for k in range(4)]

    def found(w: np.ndarray) -> bool:
        for c in crops:
            res = cv2.matchTemplate(np.ascontiguousarray(c), w, cv2.TM_SQDIFF)
            if float(res.min()) == 0.0:
                return True
        return False

    assert all(found(w) for w in wins[:5])
    # a network that sees no crowd anywhere gives nothing to mine
    assert len(miner.mine(_biased(-4.0), np.random.default_rng(0), bf16=False)) == 0


def test_a_warm_start_begins_at_the_given_weights(tmp_path: Path) -> None:
    start = _biased(1.5)
    save_weights(start, tmp_path / "start.pt", {"note": "test"})
    x, y = make_dataset(64, seed=5)
    cfg = TrainConfig(
        epochs=1, batch_size=16, max_steps=1, threads=1, lr=1e-12, seed=3, init=str(tmp_path / "start.pt")
    )
    warm, _ = train(x, y, cfg, None, progress=False)
    torch.testing.assert_close(warm.conv6.bias, start.conv6.bias, rtol=0, atol=1e-6)
    torch.testing.assert_close(warm.conv3.weight, start.conv3.weight, rtol=0, atol=1e-6)
    cold, _ = train(x, y, TrainConfig(epochs=1, batch_size=16, max_steps=1, threads=1, lr=1e-12, seed=3), None,
                    progress=False)  # fmt: skip
    assert not torch.allclose(cold.conv3.weight, start.conv3.weight)


def test_mined_negatives_go_into_the_batches_and_the_metadata(tmp_path: Path, library: BackgroundLibrary) -> None:
    small = BackgroundLibrary(library.images[:1], library.names[:1], library.sha256[:1])
    start = _biased(3.0)  # calls every window of the photo crowd: plenty to mine
    save_weights(start, tmp_path / "start.pt", {})
    x, y = make_dataset(64, seed=6)
    cfg = TrainConfig(epochs=1, batch_size=16, max_steps=2, threads=1, lr=1e-3, seed=4, init=str(tmp_path / "start.pt"),
                      mine_share=0.5)  # fmt: skip
    miner = NegativeMiner(small, zooms=(0.2,), per_round=20)
    _, res = train(
        x, y, cfg, tmp_path / "w.pt", progress=False, miner=miner, data_meta={"backgrounds": small.manifest()}
    )
    assert 0 < res.mined <= 20  # windows showing the photo's no-data fill are refused
    _, _, meta = load_weights(tmp_path / "w.pt")
    assert meta["mined"] == res.mined and meta["backgrounds"] == small.manifest()
    assert meta["config"]["init"] == str(tmp_path / "start.pt")
    # the negatives did their work: after two steps of mostly-negative batches the bias fell
    trained, _, _ = load_weights(tmp_path / "w.pt")
    assert float(trained.conv6.bias[1] - trained.conv6.bias[0]) < 3.0


def test_a_bad_mine_share_is_named() -> None:
    with pytest.raises(ModelError, match="mine share"):
        TrainConfig(mine_share=1.5)


def test_real_windows_are_crops_of_the_photos_at_random_zooms_without_no_data(library: BackgroundLibrary) -> None:
    wins = library.windows(40, np.random.default_rng(5))
    assert wins.shape == (40, RECEPTIVE_FIELD, RECEPTIVE_FIELD, 3) and wins.dtype == np.uint8
    np.testing.assert_array_equal(wins, library.windows(40, np.random.default_rng(5)))  # deterministic
    nodata = (wins.min(axis=3) >= 250) | (wins.max(axis=3) <= 4)
    assert float(nodata.reshape(40, -1).mean(axis=1).max()) <= 0.01
    assert len({w.tobytes() for w in wins}) == 40 and float(wins.reshape(40, -1).std(axis=1).min()) > 2.0
    # every window is a photo's crop: its mean colour is one the photos have (within a zoom's blur)
    means = np.array([img.reshape(-1, 3).mean(axis=0) for img in library.images])
    gap = np.abs(wins.reshape(40, -1, 3).mean(axis=1)[:, None] - means[None]).max(axis=2).min(axis=1)
    assert float(gap.max()) < 120
    with pytest.raises(ModelError, match="windows need n >= 1 and photos, got n=0"):
        library.windows(0, np.random.default_rng(0))


def test_train_holds_real_windows_to_the_consistency_loss_and_refuses_them_without_it(
    library: BackgroundLibrary,
) -> None:
    from common.model.detector import DEFAULT_WEIGHTS
    from common.sim.crops import edge_windows

    x, y = make_dataset(32, seed=21)
    cfg = TrainConfig(epochs=1, batch_size=16, max_steps=1, threads=1, seed=3, bf16=False,
                      init=str(DEFAULT_WEIGHTS), equivariance=5.0)  # fmt: skip
    plain = train(x, y, cfg, None, progress=False)[0].conv6.weight.detach().clone()
    # windows whose verdict changes with a turn (crowd edges): a term too small to change the sign of any
    # parameter's gradient would leave Adam's first step as it was
    inconsistent = edge_windows(8, seed=4, seeds=(1,), names=("square",), progress=False)[0]
    held = train(x, y, cfg, None, progress=False, real_windows=inconsistent)[0].conv6.weight.detach().clone()
    assert not torch.equal(plain, held)
    real = library.windows(16, np.random.default_rng(1))
    off = TrainConfig(epochs=1, batch_size=16, max_steps=1, threads=1, seed=3, bf16=False)
    with pytest.raises(ModelError, match="real windows .* need equivariance > 0, got .* and 0.0"):
        train(x, y, off, None, progress=False, real_windows=real)


def test_the_command_line_refuses_real_windows_without_photos_or_the_consistency_loss(tmp_path: Path) -> None:
    import subprocess
    import sys

    for extra, said in (([], "--real-windows 5 needs --backgrounds DIR"),
                        (["--backgrounds", str(TRAIN_PHOTOS)], "and --equivariance > 0")):  # fmt: skip
        cmd = [sys.executable, "-m", "services.cli", "train", "--synthetic", "8", "--real-windows", "5", *extra]
        out = subprocess.run([*cmd, "--out", str(tmp_path / "w.pt")], capture_output=True, text=True, check=False)
        assert out.returncode != 0 and said in out.stderr, out.stderr
        assert not (tmp_path / "w.pt").exists()
