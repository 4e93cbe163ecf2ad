"""Multiple-loss training of DroneNet (the paper's second contribution).

Loss = softmax cross-entropy + lambda * sum over the chosen convolutional layers of a Euclidean loss
pulling each sample's representation towards the mean representation of its class. A sample's
representation at a layer is its activation map averaged over space (a C-vector; for a 128x128 patch
conv6 is already 1x1). The class means are estimated either per batch (``batch``: the mean of the
batch's samples of that class, without gradient; the default) or as running means (``running``: an exponential
moving average over batches with momentum 0.9, the centre-loss estimate); per layer, the squared
distance is divided by the number of channels so that layers weigh alike.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn
from tqdm import tqdm

from ..files import atomic_path
from .data import make_dataset
from .dronenet import CONV_LAYERS, MEAN_BGR, DroneNet
from .errors import ModelError
from .metrics import classification_metrics

if TYPE_CHECKING:
    from .cutouts import Cutout
    from .mining import NegativeMiner

log = logging.getLogger(__name__)

__all__ = [
    "StepPlan",
    "TrainConfig",
    "TrainResult",
    "load_image_folder",
    "plan_steps",
    "predict_patches",
    "preprocess_batch",
    "train",
]

U8 = NDArray[np.uint8]
PATCH_CENTRE = 64  # a 128-px window's centre: its verdict is the heatmap cell of pixels 60..67


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (the command line's flags)."""

    epochs: int = 8
    batch_size: int = 64
    lr: float = 5e-4
    clip_norm: float = 5.0
    weight_decay: float = 1e-4
    lam: float = 0.01
    layers: tuple[str, ...] = CONV_LAYERS
    centers: str = "batch"  # or "running"; batch measured better (docs/benchmarks.md, ablation)
    seed: int = 0
    val_fraction: float = 0.1
    patience: int = 3
    bf16: bool = True
    threads: int = 0  # 0: torch's default
    max_steps: int = 0  # 0: no limit (tests use a few)
    augment: bool = True
    init: str = ""  # weights file to start from ("": He initialisation)
    mine_share: float = 0.125  # share of each batch given to mined hard negatives (when a miner is given)
    mine_from_epoch: int = 0  # first epoch that mines (at its start)
    mine_pool: int = 3000  # mined windows kept, newest first
    # weight of the turn-consistency loss (0: off): half of each batch also goes through the network
    # turned by 90, 180 or 270 degrees, and the squared difference of the two crowd probabilities is
    # added, so that a window's verdict, and with it the heatmap, turns with the image
    equivariance: float = 0.0
    # weight of the labelled edge term (0: off): with edge windows and their truth, the cross-entropy
    # of each window's crowd probability against the share of its central heatmap cell (8 x 8 px)
    # that shows crowd, so that p crosses 0.5 where the crowd's edge is (dense or sparse)
    edge_labels: float = 0.0

    def __post_init__(self) -> None:
        # a batch of 0 divided by zero, one of -1 and --max-steps -1 trained nothing and wrote the
        # weights as trained, --epochs 0 too; a negative patience stopped after the first epoch
        for name, low in (("epochs", 1), ("batch_size", 1), ("patience", 0), ("threads", 0), ("max_steps", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                msg = f"{name} must be a whole number >= {low}, got {v!r}"
                raise ModelError(msg)
        if not (math.isfinite(self.lr) and self.lr > 0):
            msg = f"lr must be a positive number, got {self.lr!r}"
            raise ModelError(msg)
        bad = [name for name in self.layers if name not in CONV_LAYERS]
        if bad:
            msg = f"layers must be among {', '.join(CONV_LAYERS)}, got {bad}"
            raise ModelError(msg)
        if self.centers not in ("running", "batch"):
            msg = f"centers must be 'running' or 'batch', got {self.centers!r}"
            raise ModelError(msg)
        if self.lam < 0 or not math.isfinite(self.lam):
            msg = f"lambda must be >= 0, got {self.lam!r}"
            raise ModelError(msg)
        if not 0.0 <= self.mine_share < 1.0:
            msg = f"mine share must be within [0, 1), got {self.mine_share!r}"
            raise ModelError(msg)
        if not (math.isfinite(self.equivariance) and self.equivariance >= 0):
            msg = f"equivariance weight must be >= 0, got {self.equivariance!r}"
            raise ModelError(msg)
        if not (math.isfinite(self.edge_labels) and self.edge_labels >= 0):
            msg = f"edge label weight must be >= 0, got {self.edge_labels!r}"
            raise ModelError(msg)


@dataclass
class TrainResult:
    """What a run produced: final held-out metrics and the history of epochs."""

    metrics: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)
    steps: int = 0
    seconds: float = 0.0
    mined: int = 0  # hard negatives mined over the run
    # where the time went (``semmap bench train`` extrapolates a command from these): each step's
    # seconds, the mining at the epochs' starts, the held-out evaluations and the patches they scored
    step_seconds: list[float] = field(default_factory=list)
    mine_seconds: float = 0.0
    eval_seconds: float = 0.0
    eval_patches: int = 0


def bf16_supported() -> bool:
    """Whether this CPU runs bf16 matrix work natively (AVX512-BF16 or AMX)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def preprocess_batch(images: U8) -> torch.Tensor:
    """BGR uint8 (N, H, W, 3) -> network input (N, 3, H, W) float32, mean subtracted, channels-last."""
    x = torch.from_numpy(np.ascontiguousarray(images)).float()
    x -= torch.tensor(MEAN_BGR)
    return x.permute(0, 3, 1, 2).contiguous(memory_format=torch.channels_last)


def _augment(images: U8, rng: np.random.Generator) -> U8:
    """Flips, 90-degree rotations, colour jitter and blur, per sample."""
    out = np.empty_like(images)
    for i, img in enumerate(images):
        a = np.rot90(img, int(rng.integers(0, 4)))
        if rng.random() < 0.5:
            a = a[:, ::-1]
        f = a.astype(np.float32) * rng.uniform(0.85, 1.15, 3).astype(np.float32) + rng.uniform(-12, 12)
        if rng.random() < 0.2:
            f = cv2.GaussianBlur(f, (0, 0), rng.uniform(0.3, 1.0))
        out[i] = np.clip(f, 0, 255).astype(np.uint8)
    return out


def load_image_folder(root: Path, size: int = 128, per_image: int = 4, seed: int = 0) -> tuple[U8, NDArray[np.int64]]:
    """Patches from ``root/crowd/*`` (label 1) and ``root/non_crowd/*`` (label 0), any image size:
    ``per_image`` random square crops of each, rescaled to ``size``."""
    rng = np.random.default_rng(seed)
    xs: list[U8] = []
    ys: list[int] = []
    for label, sub in ((1, "crowd"), (0, "non_crowd")):
        folder = root / sub
        if not folder.is_dir():
            msg = f"training data folder {folder} is missing (expected {root}/crowd and {root}/non_crowd)"
            raise ModelError(msg)
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
        for path in files:
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                msg = f"could not read image {path}"
                raise ModelError(msg)
            h, w = img.shape[:2]
            for _ in range(per_image):
                s = int(rng.integers(min(h, w) // 2, min(h, w) + 1)) if min(h, w) > size else min(h, w)
                y0, x0 = int(rng.integers(0, h - s + 1)), int(rng.integers(0, w - s + 1))
                crop = cv2.resize(img[y0 : y0 + s, x0 : x0 + s], (size, size), interpolation=cv2.INTER_AREA)
                xs.append(np.asarray(crop, dtype=np.uint8))
                ys.append(label)
    if not xs:
        msg = f"no .jpg/.png images under {root}/crowd or {root}/non_crowd"
        raise ModelError(msg)
    return np.stack(xs), np.asarray(ys, dtype=np.int64)


class _Centers:
    """Class means of the representations at each layer."""

    def __init__(self, mode: str, momentum: float = 0.9) -> None:
        self.mode = mode
        self.momentum = momentum
        self.means: dict[str, torch.Tensor] = {}

    def loss(self, feats: dict[str, torch.Tensor], y: torch.Tensor, layers: tuple[str, ...]) -> torch.Tensor:
        total = torch.zeros((), dtype=torch.float32)
        for name in layers:
            f = feats[name].float().mean(dim=(2, 3))  # (N, C)
            with torch.no_grad():
                batch_means = torch.stack(
                    [f[y == c].mean(0) if bool((y == c).any()) else torch.full_like(f[0], float("nan")) for c in (0, 1)]
                )
                if self.mode == "running":
                    prev = self.means.get(name)
                    if prev is None:
                        cur = batch_means
                    else:
                        cur = torch.where(
                            torch.isnan(batch_means), prev, self.momentum * prev + (1 - self.momentum) * batch_means
                        )
                    self.means[name] = cur
                else:
                    cur = batch_means
            target = cur[y]
            ok = ~torch.isnan(target).any(dim=1)
            if bool(ok.any()):
                total = total + 0.5 * ((f[ok] - target[ok]) ** 2).sum(1).mean() / f.shape[1]
        return total


def predict_patches(model: DroneNet, images: U8, batch: int, bf16: bool) -> NDArray[np.float64]:
    model.eval()
    probs = []
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        for i in range(0, len(images), batch):
            probs.append(model.probabilities(preprocess_batch(images[i : i + batch])).float().reshape(-1).numpy())
    return np.concatenate(probs).astype(np.float64)


@dataclass(frozen=True)
class StepPlan:
    """How ``train`` splits ``n`` patches and how many steps it runs on them when no epoch stops early."""

    held_out: int
    steps_per_epoch: int
    total_steps: int


def plan_steps(n: int, cfg: TrainConfig) -> StepPlan:
    """The held-out patches, steps per epoch and steps in all that ``train`` runs on ``n`` patches."""
    held_out = max(1, int(round(cfg.val_fraction * n)))
    per_epoch = max(1, (n - held_out) // cfg.batch_size)
    total = per_epoch * cfg.epochs
    return StepPlan(held_out, per_epoch, min(total, cfg.max_steps) if cfg.max_steps else total)


def _held_out(model: DroneNet, images: U8, bf16: bool, result: TrainResult) -> NDArray[np.float64]:
    """The crowd probabilities of the held-out patches, their time counted in ``result``."""
    t0 = time.perf_counter()
    p = predict_patches(model, images, 256, bf16)
    result.eval_seconds += time.perf_counter() - t0
    result.eval_patches += len(images)
    return p


def train(
    images: U8,
    labels: NDArray[np.int64],
    cfg: TrainConfig,
    out: Path | None = None,
    *,
    progress: bool = True,
    miner: NegativeMiner | None = None,
    data_meta: dict[str, Any] | None = None,
    edges: U8 | None = None,
    edge_truth: NDArray[np.bool_] | None = None,
    real_windows: U8 | None = None,
) -> tuple[DroneNet, TrainResult]:
    """Train on patches (N, 128, 128, 3) BGR uint8 with labels (N,); hold out ``val_fraction``.

    Deterministic for a given seed and thread count. With ``out``, writes the best weights there
    and a checkpoint beside it after every epoch, with ``data_meta`` in their metadata. ``cfg.init``
    starts from a weights file (a fine-tune) instead of a random initialisation. With ``miner``,
    every epoch from ``cfg.mine_from_epoch`` on starts by mining false alarms on the real photos of
    its library; ``cfg.mine_share`` of every batch after that comes from the newest
    ``cfg.mine_pool`` of them, as negatives (the held-out patches stay the generator's). With
    ``edges`` (unlabelled windows (M, 128, 128, 3), e.g. across crowd edges) and ``cfg.equivariance``,
    every step also takes half a batch of them through the network plain and turned or mirrored, and
    adds their turn-consistency loss with the same weight. With ``edge_truth`` (their masks (M, 128,
    128): which pixels show crowd) and ``cfg.edge_labels``, the same windows also add that weight x
    the cross-entropy against the share of crowd in their central 8 x 8 pixels (``edge_targets``).
    With ``real_windows`` (unlabelled windows of real photos, (R, 128, 128, 3)) and
    ``cfg.equivariance``, every step also adds their turn-consistency loss on a quarter batch of
    them: the network's verdict on real textures should not change with a turn of the image.
    """
    if images.ndim != 4 or images.shape[1:] != (128, 128, 3):
        msg = f"training images must have shape (N, 128, 128, 3), got {images.shape}"
        raise ModelError(msg)
    if len(labels) != len(images):
        msg = f"{len(labels)} labels for {len(images)} images"
        raise ModelError(msg)
    if edges is not None and (edges.ndim != 4 or edges.shape[1:] != (128, 128, 3) or len(edges) == 0):
        msg = f"edge windows must have shape (M > 0, 128, 128, 3), got {edges.shape}"
        raise ModelError(msg)
    if real_windows is not None and (real_windows.ndim != 4 or real_windows.shape[1:] != (128, 128, 3)
                                     or len(real_windows) == 0 or cfg.equivariance <= 0):  # fmt: skip
        msg = (f"real windows must have shape (R > 0, 128, 128, 3) and need equivariance > 0, got "
               f"{real_windows.shape} and {cfg.equivariance}")  # fmt: skip
        raise ModelError(msg)
    if cfg.edge_labels > 0 and (edges is None or edge_truth is None):
        msg = "the labelled edge term (edge_labels > 0) needs edge windows and their truth"
        raise ModelError(msg)
    targets = None
    if edges is not None and edge_truth is not None:
        if edge_truth.shape != edges.shape[:3]:
            msg = f"edge truth must have shape {edges.shape[:3]} (one mask per window), got {edge_truth.shape}"
            raise ModelError(msg)
        targets = edge_targets(edge_truth)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(len(images))
    plan = plan_steps(len(images), cfg)
    val_idx, tr_idx = order[: plan.held_out], order[plan.held_out :]
    bf16 = cfg.bf16 and bf16_supported()
    model = DroneNet()
    if cfg.init:
        from .detector import load_weights  # the detector imports this module

        start, _, _ = load_weights(cfg.init)
        model.load_state_dict(start.state_dict())
    model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch, total_steps = plan.steps_per_epoch, plan.total_steps
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(total_steps, 1), pct_start=0.15)
    ce = nn.CrossEntropyLoss()
    centers = _Centers(cfg.centers)
    result = TrainResult(metrics={})
    best_loss, best_state, bad_epochs, step = math.inf, None, 0, 0
    t0 = time.perf_counter()
    bar = tqdm(total=total_steps, disable=not progress, desc="train", unit="step")
    pool = np.zeros((0, 128, 128, 3), np.uint8)
    for epoch in range(cfg.epochs):
        if miner is not None and epoch >= cfg.mine_from_epoch and cfg.mine_share > 0:
            t_mine = time.perf_counter()
            fresh = miner.mine(model, rng, bf16)
            result.mine_seconds += time.perf_counter() - t_mine
            result.mined += len(fresh)
            pool = np.concatenate([fresh, pool])[: cfg.mine_pool]
            log.info("epoch %d: mined %d hard negatives (pool %d)", epoch, len(fresh), len(pool))
        model.train()
        perm = rng.permutation(tr_idx)
        run_loss = run_ce = 0.0
        for b in range(steps_per_epoch):
            if step >= total_steps:
                break
            t_step = time.perf_counter()
            idx = perm[b * cfg.batch_size : (b + 1) * cfg.batch_size]
            raw, lab = images[idx], labels[idx]
            k = min(int(round(cfg.mine_share * len(idx))), len(pool))
            if k > 0:  # the last k samples of the batch: mined negatives instead
                raw = np.concatenate([raw[: len(idx) - k], pool[rng.integers(0, len(pool), k)]])
                lab = np.concatenate([lab[: len(idx) - k], np.zeros(k, np.int64)])
            batch = _augment(raw, rng) if cfg.augment else raw
            x = preprocess_batch(batch)
            y = torch.from_numpy(lab)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                feats = model.features(x)
                logits = feats["conv6"].float().flatten(1)
                loss_ce = ce(logits, y)
                loss = loss_ce + cfg.lam * centers.loss(feats, y, cfg.layers) if cfg.lam > 0 else loss_ce
                if cfg.equivariance > 0:
                    loss = loss + cfg.equivariance * _turn_consistency(model, x, logits, int(rng.integers(1, 4)))
                if edges is not None and (cfg.equivariance > 0 or cfg.edge_labels > 0):
                    loss = loss + _edge_terms(model, edges, targets, len(idx) // 2, rng, cfg)
                if real_windows is not None:
                    loss = loss + _edge_terms(model, real_windows, None, len(idx) // 4, rng, cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.clip_norm > 0:
                nn.utils.clip_grad_norm_(model.parameters(), cfg.clip_norm)
            opt.step()
            sched.step()
            step += 1
            run_loss += float(loss.detach())
            run_ce += float(loss_ce.detach())
            result.step_seconds.append(time.perf_counter() - t_step)
            bar.update(1)
            bar.set_postfix(epoch=epoch, loss=f"{run_loss / (b + 1):.3f}")
        p_val = _held_out(model, images[val_idx], bf16, result)
        m = classification_metrics(labels[val_idx], p_val)
        val_loss = float(-np.mean(np.log(np.where(labels[val_idx] == 1, p_val, 1 - p_val).clip(1e-7))))
        entry = {"epoch": float(epoch), "train_loss": run_loss / max(steps_per_epoch, 1), "val_loss": val_loss, **m}
        result.history.append(entry)
        log.info("epoch %d: %s", epoch, {k: round(v, 4) for k, v in entry.items()})
        if val_loss < best_loss - 1e-4:
            best_loss, bad_epochs = val_loss, 0
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            if out is not None:
                meta = {"config": asdict(cfg), "metrics": m, "epoch": epoch, "mined": result.mined, **(data_meta or {})}
                save_weights(model, out, meta)
        else:
            bad_epochs += 1
        if out is not None:
            with atomic_path(out.with_suffix(".ckpt"), fsync=False) as tmp:
                torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch, "step": step},
                           tmp)  # fmt: skip
        if bad_epochs >= cfg.patience or step >= total_steps:
            break
    bar.close()
    if best_state is not None:
        model.load_state_dict(best_state)
    p_val = _held_out(model, images[val_idx], bf16, result)
    result.metrics = classification_metrics(labels[val_idx], p_val)
    result.steps = step
    result.seconds = time.perf_counter() - t0
    return model, result


def _turn_consistency(
    model: DroneNet, x: torch.Tensor, logits: torch.Tensor, quarter_turns: int, mirror: bool = False, n: int = 0
) -> torch.Tensor:
    """Mean squared difference between the crowd probability of the first ``n`` (default: half) of
    the batch ``x`` (its ``logits``) and that of the same patches turned by ``quarter_turns`` x 90
    degrees (and then mirrored left-right with ``mirror``)."""
    n = n or max(len(x) // 2, 1)
    turned = torch.rot90(x[:n], quarter_turns, dims=(2, 3))
    if mirror:
        turned = torch.flip(turned, dims=(3,))
    turned = turned.contiguous(memory_format=torch.channels_last)
    p_turned = torch.softmax(model.features(turned)["conv6"].float().flatten(1), dim=1)[:, 1]
    p = torch.softmax(logits[:n], dim=1)[:, 1]
    return torch.mean((p - p_turned) ** 2)


def edge_targets(truth: NDArray[np.bool_]) -> NDArray[np.float32]:
    """Per window (M, 128, 128) of crowd truth: the share of crowd in its central 8 x 8 pixels, the
    heatmap cell that a 128-px window's verdict stands for (unchanged by the augmentation's turns and
    mirrorings, which map that block onto itself)."""
    c = PATCH_CENTRE
    return np.asarray(truth[:, c - 4 : c + 4, c - 4 : c + 4].mean(axis=(1, 2)), dtype=np.float32)


def _edge_terms(
    model: DroneNet, edges: U8, targets: NDArray[np.float32] | None, n: int, rng: np.random.Generator,
    cfg: TrainConfig,
) -> torch.Tensor:  # fmt: skip
    """On ``n`` random windows of ``edges``: ``cfg.equivariance`` x the turn-consistency loss under one
    of the seven turns and mirrorings that are not the identity, plus ``cfg.edge_labels`` x the
    cross-entropy against ``targets`` (soft labels) where given."""
    pick = rng.integers(0, len(edges), max(n, 1))
    raw = edges[pick]
    x = preprocess_batch(_augment(raw, rng) if cfg.augment else raw)
    logits = model.features(x)["conv6"].float().flatten(1)
    loss = torch.zeros((), dtype=torch.float32)
    if cfg.equivariance > 0:
        k = int(rng.integers(1, 8))  # 1..7: quarter turns k % 4, mirrored when k >= 4
        loss = loss + cfg.equivariance * _turn_consistency(model, x, logits, k % 4, k >= 4, n=len(x))
    if cfg.edge_labels > 0 and targets is not None:
        y = torch.from_numpy(targets[pick])
        logp = torch.log_softmax(logits, dim=1)
        loss = loss + cfg.edge_labels * torch.mean(-(y * logp[:, 1] + (1 - y) * logp[:, 0]))
    return loss


def save_weights(
    model: DroneNet, path: Path, meta: dict[str, Any], mean_bgr: tuple[float, float, float] = MEAN_BGR
) -> None:
    """Weights file: ``{"format": "semmap-dronenet", "version": 1, "state_dict", "mean_bgr", "meta"}``.

    ``mean_bgr`` is the input mean the network expects (what ``load_weights`` hands the Detector):
    the default for our training, the authors' mean for an imported Caffe model."""
    if len(mean_bgr) != 3 or not all(math.isfinite(float(m)) for m in mean_bgr):
        msg = f"mean_bgr must be 3 finite BGR values, got {mean_bgr!r}"
        raise ModelError(msg)
    path.parent.mkdir(parents=True, exist_ok=True)
    # whole or not at all: a training stopped mid-save, or a meta that does not pickle, left the
    # previous best weights (perhaps the shipped file, for ``--out common/model/weights/...``) cut short
    with atomic_path(path) as tmp:
        torch.save(
            {
                "format": "semmap-dronenet",
                "version": 1,
                "state_dict": {k: v.float() for k, v in model.state_dict().items()},
                "mean_bgr": [float(m) for m in mean_bgr],
                "meta": meta,
            },
            tmp,
        )


def synthetic_training_set(
    n: int,
    seed: int,
    car_parks: float = 0.0,
    real_look: float = 0.0,
    photos: tuple[U8, ...] = (),
    people: tuple[Cutout, ...] = (),
) -> tuple[U8, NDArray[np.int64]]:
    """``n`` generated patches with a progress bar (the `--synthetic N` of `semmap train`; ``car_parks``
    its `--car-parks`, ``real_look`` its `--real-look`, ``photos`` the `--backgrounds` photos and
    ``people`` the people cut out of them)."""
    chunk = 500
    xs, ys = [], []
    for i in tqdm(range(0, n, chunk), desc="patches", unit="x500"):
        x, y = make_dataset(min(chunk, n - i), seed * 1_000_003 + i, car_parks=car_parks, real_look=real_look,
                            photos=photos, people=people)  # fmt: skip
        xs.append(x)
        ys.append(y)
    return np.concatenate(xs), np.concatenate(ys)
