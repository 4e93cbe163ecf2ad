"""Correctness check of a backend against fp32, and the automatic choice of the fastest correct one.

The check runs the backend and the fp32 reference (:func:`~common.model.backends.reference_backend`)
on real aerial frames (``../shared/realdata/images`` beside the project, or ``$SEMMAP_CHECK_FRAMES``,
or a folder given; up to :data:`CHECK_FRAMES` of them), cut to the working size, and measures the
largest ``|p - p_fp32|`` over all cells and the fraction of cells on the other side of 0.5. A
backend passes within :class:`Bounds` (by default the issue's int8 bounds: 0.02 and 0.5 %). Where
no real frames are found, procedural frames stand in, with a warning.

:func:`select_backend` builds each candidate, checks it, times a few frames at the working size and
keeps the fastest that passes; the choice is cached on disk per machine, weights, size and dtype
(``<cache>/detector/``), so a restart rebuilds only the chosen backend and checks it again.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from ..files import write_atomic
from .backends import BACKENDS, INT8_VERSION, Backend, BackendUnavailableError, build_backend, reference_backend
from .cache import PROJECT_ROOT, cache_root, machine_key, net_digest
from .dronenet import DroneNet
from .errors import ModelError

__all__ = [
    "CHECK_FRAMES",
    "Bounds",
    "Check",
    "check_backend",
    "default_check_dir",
    "load_check_frames",
    "reference_probs",
    "select_backend",
]

log = logging.getLogger(__name__)

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
CHOICE_VERSION = 2
# Every frame of the folder up to this many (the 12 of ../shared/realdata/images, what `semmap bench
# model` checks): with four of them the gate passed an int8 model at 0.0197 that was 0.028 from fp32
# on the twelve (docs/benchmarks.md), so `auto` would have run it outside the bound it enforces.
CHECK_FRAMES = 12


@dataclass(frozen=True)
class Bounds:
    """The most a backend may differ from fp32: max |dp| and the fraction of flipped cells."""

    max_abs_dp: float = 0.02
    max_flipped: float = 0.005


@dataclass(frozen=True)
class Check:
    """A backend against fp32 on ``frames`` frames: max |dp| and fraction of cells whose p > 0.5 flips."""

    max_abs_dp: float
    flipped_fraction: float
    frames: int

    def passes(self, bounds: Bounds) -> bool:
        return self.max_abs_dp <= bounds.max_abs_dp and self.flipped_fraction <= bounds.max_flipped


def default_check_dir() -> Path | None:
    """``$SEMMAP_CHECK_FRAMES``, else ``../shared/realdata/images`` beside the project, if present."""
    env = os.environ.get("SEMMAP_CHECK_FRAMES")
    for p in ([Path(env)] if env else []) + [PROJECT_ROOT.parent / "shared" / "realdata" / "images"]:
        if p.is_dir():
            return p
    return None


def _cover_crop(img: U8, width: int, height: int) -> U8:
    """Resize (INTER_AREA, or linear when enlarging) so the image covers width x height, then crop the centre."""
    h, w = img.shape[:2]
    s = max(width / w, height / h)
    nw, nh = max(round(w * s), width), max(round(h * s), height)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    r = cv2.resize(img, (nw, nh), interpolation=interp)
    y0, x0 = (nh - height) // 2, (nw - width) // 2
    return np.ascontiguousarray(r[y0 : y0 + height, x0 : x0 + width], dtype=np.uint8)


def load_check_frames(width: int, height: int, folder: str | Path | None = None, limit: int = CHECK_FRAMES) -> list[U8]:
    """Up to ``limit`` real frames (0: all; sorted by path, spread over the folder), each cut to width x height.
    Procedural frames stand in, with a warning, where there is no folder with images."""
    root = Path(folder) if folder is not None else default_check_dir()
    paths = sorted(p for p in root.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png")) if root else []
    if limit > 0 and len(paths) > limit:
        paths = [paths[round(i * (len(paths) - 1) / (limit - 1))] for i in range(limit)] if limit > 1 else paths[:1]
    images = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in paths]
    frames: list[U8] = [np.asarray(img, np.uint8) for img in images if img is not None]
    if frames:
        return [_cover_crop(f, width, height) for f in frames]
    from .quantize import calibration_frames

    log.warning("no real frames to check backends on (%s): using procedural frames", root)
    return [_cover_crop(f, width, height) for f in calibration_frames(max(limit, 1), seed=7)]


def reference_probs(net: DroneNet, mean_bgr: tuple[float, float, float], frames: Sequence[U8]) -> list[F32]:
    """The fp32 reference's probabilities for each frame (each at the network's input size)."""
    reference = reference_backend(net, mean_bgr)
    return [reference(f[None]) for f in frames]


def check_backend(backend: Backend, frames: Sequence[U8], expected: Sequence[F32]) -> Check:
    """``backend`` on ``frames`` against the fp32 probabilities ``expected`` (:func:`reference_probs`)."""
    worst, flipped, cells = 0.0, 0, 0
    for f, r in zip(frames, expected, strict=True):
        p = backend(f[None])
        worst = max(worst, float(np.abs(p - r).max()))
        flipped += int(((p > 0.5) != (r > 0.5)).sum())
        cells += r.size
    return Check(worst, flipped / max(cells, 1), len(frames))


def _time_ms(backends: Sequence[Backend], frame: U8, reps: int) -> list[float]:
    """Best of ``reps`` interleaved rounds per backend (ms for one frame): other work on the machine
    then slows every candidate alike."""
    x = frame[None]
    best = [float("inf")] * len(backends)
    for _ in range(reps):
        for i, b in enumerate(backends):
            t0 = time.perf_counter()
            b(x)
            best[i] = min(best[i], time.perf_counter() - t0)
    return [1000.0 * t for t in best]


def _choice_file(cache: Path, net: DroneNet, mean: tuple[float, float, float], width: int, height: int,
                 bf16: bool, bounds: Bounds) -> Path:  # fmt: skip
    b = f"{bounds.max_abs_dp:g}-{bounds.max_flipped:g}"
    # the int8 model's version too: a choice made when int8 was refused must not outlive its change
    name = (
        f"v{CHOICE_VERSION}-{machine_key()}-{net_digest(net, mean)}-{width}x{height}-{'bf16' if bf16 else 'fp32'}-{b}"
        f"-int8v{INT8_VERSION}"
    )
    return cache / "detector" / f"choice-{name}.json"


def select_backend(
    net: DroneNet,
    mean_bgr: tuple[float, float, float],
    width: int,
    height: int,
    *,
    bf16: bool,
    threads: int = 0,
    candidates: Sequence[str | Backend] = BACKENDS,
    bounds: Bounds | None = None,
    check_dir: str | Path | None = None,
    cache_dir: str | Path | None = None,
    reps: int = 3,
    use_cache: bool = True,
) -> tuple[Backend, list[dict[str, Any]]]:
    """The fastest of ``candidates`` (backend names, or backends built already) that passes the check
    at the network input size width x height, and one record per candidate (name, dtype, check,
    build seconds, ms per frame, or why it was refused)."""
    bounds = bounds or Bounds()
    cache = cache_root(cache_dir)
    choice = _choice_file(cache, net, mean_bgr, width, height, bf16, bounds)
    if not use_cache:
        return _select(net, mean_bgr, width, height, bf16, threads, candidates, bounds, check_dir, cache, reps, None)
    # Analyzers starting together on one machine choose once: the others wait, then take the choice.
    try:
        choice.parent.mkdir(parents=True, exist_ok=True)
        lock = open(choice.with_suffix(".lock"), "w")  # noqa: SIM115 (held across the selection)
    except OSError as err:
        log.warning("backend choice not cached (%s): choosing without the cache", err)
        return _select(net, mean_bgr, width, height, bf16, threads, candidates, bounds, check_dir, cache, reps, None)
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return _select(net, mean_bgr, width, height, bf16, threads, candidates, bounds, check_dir, cache, reps, choice)


def _select(
    net: DroneNet,
    mean_bgr: tuple[float, float, float],
    width: int,
    height: int,
    bf16: bool,
    threads: int,
    candidates: Sequence[str | Backend],
    bounds: Bounds,
    check_dir: str | Path | None,
    cache: Path,
    reps: int,
    choice: Path | None,
) -> tuple[Backend, list[dict[str, Any]]]:
    """:func:`select_backend`'s work; ``choice``: the cached choice's file (None: no cache)."""
    frames = load_check_frames(width, height, check_dir)
    expected = reference_probs(net, mean_bgr, frames)
    if choice is not None and choice.is_file():
        try:
            cached = json.loads(choice.read_text())
            name = str(cached["backend"])
        except (OSError, ValueError, KeyError) as err:
            log.warning("ignoring unreadable backend choice %s: %s", choice, err)
        else:
            if name in candidates:  # a backend name, not one of the objects passed in
                try:
                    backend = build_backend(name, net, mean_bgr, bf16=bf16, threads=threads, cache_dir=cache)
                    check = check_backend(backend, frames, expected)
                except (BackendUnavailableError, OSError) as err:  # OSError: its build products unwritable
                    log.warning("cached backend choice %s cannot be built now: %s", name, err)
                else:
                    if check.passes(bounds):
                        log.info("backend %s (cached choice, checked again: %s)", name, check)
                        return backend, list(cached.get("results", []))
                    log.warning("cached backend choice %s fails the check now (%s): choosing again", name, check)
    results: list[dict[str, Any]] = []
    passed: list[tuple[dict[str, Any], Backend]] = []
    names = [c if isinstance(c, str) else c.name for c in candidates]
    for name, cand in zip(names, candidates, strict=True):
        rec: dict[str, Any] = {"backend": name}
        try:
            t0 = time.perf_counter()
            if isinstance(cand, str):
                backend = build_backend(cand, net, mean_bgr, bf16=bf16, threads=threads, cache_dir=cache)
            else:
                backend = cand
            check = check_backend(backend, frames, expected)  # the first call also compiles
            rec.update(dtype=backend.dtype, build_s=round(time.perf_counter() - t0, 2), **asdict(check))
        except (BackendUnavailableError, OSError) as err:  # OSError: its export or kernels cannot be written
            rec.update(refused=str(err))
            results.append(rec)
            log.info("backend %s unavailable: %s", name, err)
            continue
        if not check.passes(bounds):
            rec.update(refused=f"differs from fp32 beyond {bounds}")
            results.append(rec)
            log.warning("backend %s refused: %s beyond %s", name, check, bounds)
            continue
        results.append(rec)
        passed.append((rec, backend))
    if not passed:
        msg = f"no backend of {names} passes the check against fp32 ({bounds}): {results}"
        raise ModelError(msg)
    ms = _time_ms([b for _, b in passed], frames[0], reps)
    for (rec, _), t in zip(passed, ms, strict=True):
        rec["ms_per_frame"] = round(t, 2)
    chosen = passed[int(np.argmin(ms))][1]
    log.info("backend %s/%s chosen at %dx%d: %s", chosen.name, chosen.dtype, width, height, results)
    if choice is not None:
        try:
            write_atomic(choice, json.dumps({"backend": chosen.name, "results": results}, indent=1))
        except OSError as err:
            log.warning("could not cache the backend choice at %s: %s", choice, err)
    return chosen, results
