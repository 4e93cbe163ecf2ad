"""`semmap train` and `semmap model {eval,import-caffe,export,average,calibrate,sheet}`: the detector's commands."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from common.model.layers import BACKENDS, CONV_LAYERS, parse_layers
from common.model.views import VIEWS

if TYPE_CHECKING:
    from common.model.backgrounds import BackgroundLibrary
    from common.model.cutouts import Cutout
    from common.model.mining import NegativeMiner
    from common.model.train import TrainConfig, TrainResult

__all__ = ["TrainingJob", "add_model_commands", "prepare_training", "run_training", "train_config"]


def _second_look_parts(
    library: BackgroundLibrary | None, with_people: bool
) -> tuple[tuple[NDArray[np.uint8], ...], tuple[Cutout, ...]]:
    """The second look's real grounds and people: ``library``'s photos and (``with_people``, the
    --cutouts flag) the people cut out of them."""
    if library is None:
        return (), ()
    from common.model.cutouts import cutouts

    return library.images, cutouts(library) if with_people else ()


def _library(args: argparse.Namespace) -> BackgroundLibrary | None:
    if not getattr(args, "backgrounds", None):
        return None
    from common.model.backgrounds import BackgroundLibrary

    return BackgroundLibrary.from_folder(args.backgrounds)


def _check_shares(args: argparse.Namespace) -> None:
    """--car-parks and --real-look, the generator's shares, each within [0, 1]."""
    if not 0.0 <= args.car_parks <= 1.0:
        msg = f"--car-parks must be a share of the negatives in [0, 1], got {args.car_parks}"
        raise ValueError(msg)
    if not 0.0 <= args.real_look <= 1.0:
        msg = f"--real-look must be a share of the patches in [0, 1], got {args.real_look}"
        raise ValueError(msg)


def _check_synthetic(args: argparse.Namespace) -> None:
    """--synthetic, where given, at least one patch (numpy said "need at least one array to
    concatenate")."""
    if args.synthetic is not None and args.synthetic < 1:
        msg = f"--synthetic must be a whole number of patches >= 1, got {args.synthetic}"
        raise ValueError(msg)


def _data(
    args: argparse.Namespace, library: BackgroundLibrary | None = None
) -> tuple[NDArray[np.uint8], NDArray[np.int64]]:
    """The patches of --data or --synthetic (the second look on ``library``'s photos, or those of
    --backgrounds, where given)."""
    from common.model.train import load_image_folder, synthetic_training_set

    if args.data:
        return load_image_folder(Path(args.data), seed=args.seed)
    _check_synthetic(args)
    _check_shares(args)
    photos, people = _second_look_parts((library or _library(args)) if args.real_look else None, args.cutouts)
    return synthetic_training_set(args.synthetic, args.seed, args.car_parks, args.real_look, photos, people)


@dataclass
class TrainingJob:
    """What ``semmap train`` hands to ``train``: its settings and data, and the seconds each part of
    the data took to make (``semmap bench train`` extrapolates a command from them)."""

    cfg: TrainConfig
    images: NDArray[np.uint8]
    labels: NDArray[np.int64]
    miner: NegativeMiner | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    edges: NDArray[np.uint8] | None = None
    edge_truth: NDArray[np.bool_] | None = None
    real_windows: NDArray[np.uint8] | None = None
    seconds: dict[str, float] = field(default_factory=dict)  # library, edge_windows, real_windows, patches


def train_config(args: argparse.Namespace) -> TrainConfig:
    """The training settings of a ``semmap train`` command line (parsed)."""
    from common.model.train import TrainConfig

    return TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        lam=args.lam,
        layers=parse_layers(args.layers),
        centers=args.centers,
        seed=args.seed,
        patience=args.patience,
        bf16=not args.no_bf16,
        threads=args.threads,
        max_steps=args.max_steps,
        init=args.init or "",
        mine_share=args.mine,
        equivariance=args.equivariance,
        edge_labels=args.edge_labels,
    )


def prepare_training(args: argparse.Namespace) -> TrainingJob:
    """The settings and data of a ``semmap train`` command line (parsed), each flag checked."""
    cfg = train_config(args)
    _check_synthetic(args)  # said before the library and the windows
    if not 0.0 <= args.mine_min_p < 1.0:  # NaN mined nothing, 1 or more too
        msg = f"--mine-min-p must be a probability within [0, 1), got {args.mine_min_p}"
        raise ValueError(msg)
    if cfg.init:  # said before the minutes the data takes, not after
        from common.model.detector import load_weights

        load_weights(cfg.init)
    seconds: dict[str, float] = {}
    miner, meta = None, ({"car_parks": args.car_parks} if args.car_parks else {})
    if args.real_look:
        meta = {**meta, "real_look": args.real_look}
    t0 = time.perf_counter()
    library = _library(args)
    if library is not None:
        from common.model.mining import NegativeMiner

        miner = NegativeMiner(library, min_p=args.mine_min_p)
        meta = {**meta, "backgrounds": library.manifest(), "mine_min_p": args.mine_min_p}
        seconds["library"] = time.perf_counter() - t0
    edges = None
    if args.edge_windows < 0:
        msg = f"--edge-windows must be >= 0, got {args.edge_windows}"
        raise ValueError(msg)
    if args.edge_labels and not args.edge_windows:
        msg = f"--edge-labels {args.edge_labels} needs --edge-windows N (the windows it labels)"
        raise ValueError(msg)
    truth = None
    if args.edge_windows:
        if args.equivariance <= 0 and args.edge_labels <= 0:
            msg = (f"--edge-windows {args.edge_windows} needs --equivariance > 0 or --edge-labels > 0 (their use), "
                   f"got {args.equivariance} and {args.edge_labels}")  # fmt: skip
            raise ValueError(msg)
        from common.sim.crops import edge_windows

        t0 = time.perf_counter()
        edges, truth = edge_windows(args.edge_windows, seed=args.seed)
        seconds["edge_windows"] = time.perf_counter() - t0
        meta = {**meta, "edge_windows": args.edge_windows, "edge_crowd_share": round(float(truth.mean()), 3)}
    real = None
    if args.real_windows < 0:
        msg = f"--real-windows must be >= 0, got {args.real_windows}"
        raise ValueError(msg)
    if args.real_windows:
        if library is None or args.equivariance <= 0:
            msg = (f"--real-windows {args.real_windows} needs --backgrounds DIR (their photos) and --equivariance > 0 "
                   f"(their use), got {args.backgrounds!r} and {args.equivariance}")  # fmt: skip
            raise ValueError(msg)
        t0 = time.perf_counter()
        real = library.windows(args.real_windows, np.random.default_rng(args.seed + 7919))
        seconds["real_windows"] = time.perf_counter() - t0
        meta = {**meta, "real_windows": args.real_windows}
    t0 = time.perf_counter()
    images, labels = _data(args, library)
    seconds["patches"] = time.perf_counter() - t0
    return TrainingJob(cfg, images, labels, miner, meta, edges, truth if args.edge_labels else None, real, seconds)


def run_training(job: TrainingJob, out: Path) -> TrainResult:
    """``train`` on a prepared job, the weights written to ``out``."""
    from common.model.train import train

    _, result = train(job.images, job.labels, job.cfg, out, miner=job.miner, data_meta=job.meta, edges=job.edges,
                      edge_truth=job.edge_truth, real_windows=job.real_windows)  # fmt: skip
    return result


def _cmd_train(args: argparse.Namespace) -> int:
    result = run_training(prepare_training(args), Path(args.out))
    line = {"weights": args.out, "steps": result.steps, "seconds": round(result.seconds, 1), "mined": result.mined,
            **result.metrics}  # fmt: skip
    print(json.dumps(line), flush=True)
    return 0


def _scales(text: str | None) -> tuple[float, ...]:
    if not text:
        return ()
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError as err:
        msg = f"--pyramid must be comma-separated scales such as 1,0.5, got {text!r}"
        raise ValueError(msg) from err


def _cmd_eval_real(args: argparse.Namespace) -> int:
    from common.model.detector import load_detector
    from common.model.realeval import evaluate_real, summarise

    det = load_detector(args.weights, backend=args.backend, bf16=None if not args.no_bf16 else False,
                        threads=args.threads, views=args.views)  # fmt: skip
    results = evaluate_real(det, Path(args.real), args.threshold, _scales(args.pyramid))
    summary = summarise(results, args.threshold)
    summary["weights"] = str(args.weights or "default")
    summary["views"] = args.views
    if args.json:
        print(json.dumps(summary))
        return 0
    for r in results:
        print(f"{r.file:48s} crowd {100 * r.fraction:6.2f} %   max p {r.max_p:.3f}   ({r.cells} cells)")
    print(
        f"{'overall':48s} worst {100 * summary['max_fraction']:6.2f} %   mean {100 * summary['mean_fraction']:.2f} %"
        f"   max p {summary['max_p']:.3f}   over {100 * summary['target_fraction']:.0f} %: "
        f"{summary['files_over_target']} of {summary['n']}"
    )
    return 0


def _check_eval(args: argparse.Namespace) -> None:
    """--threshold within (0, 1) (2 or NaN called nothing crowd, and the figures were printed as
    measured) and --threads >= 0, before the network is loaded."""
    if not 0.0 < args.threshold < 1.0:
        msg = f"--threshold must be a probability within (0, 1), got {args.threshold}"
        raise ValueError(msg)
    if args.threads < 0:
        msg = f"--threads must be >= 0 (0: torch's default), got {args.threads}"
        raise ValueError(msg)


def _cmd_eval(args: argparse.Namespace) -> int:
    from common.model.detector import load_detector
    from common.model.metrics import classification_metrics

    _check_eval(args)
    if args.real:
        return _cmd_eval_real(args)
    det = load_detector(args.weights, backend=args.backend, bf16=None if not args.no_bf16 else False,
                        threads=args.threads, views=args.views)  # fmt: skip
    images, labels = _data(args)
    probs: list[float] = []
    for i in range(0, len(images), 128):
        hms = det.infer_batch(list(images[i : i + 128]), scale=1.0)
        probs.extend(float(h.prob.max()) for h in hms)
    m = classification_metrics(labels, np.asarray(probs), threshold=args.threshold)
    m["threshold"] = args.threshold
    m["views"] = args.views
    if args.json:
        print(json.dumps(m))
    else:
        for k, v in m.items():
            print(f"{k:10s} {v:.4f}")
    return 0


def _cmd_sheet(args: argparse.Namespace) -> int:
    import cv2

    from common.files import output_file_problem
    from common.model.backgrounds import BackgroundLibrary
    from common.model.sheet import contact_sheet

    for flag, value in (("--rows", args.rows), ("--cols", args.cols)):  # 0 or -1 wrote an empty sheet
        if not 1 <= value <= SHEET_MAX:
            msg = f"{flag} must be within 1-{SHEET_MAX}, got {value}"
            raise ValueError(msg)
    why = output_file_problem(args.out)
    if why is None and not cv2.haveImageWriter(str(args.out)):
        why = "no image format has its suffix (a .png, say)"
    if why:  # OpenCV's "could not find a writer for the specified extension" traceback after the work
        msg = f"--out {args.out!r}: {why}"
        raise ValueError(msg)

    photos, people = _second_look_parts(_library(args), args.cutouts)
    real = BackgroundLibrary.from_folder(args.real).images if args.real else ()
    sheet = contact_sheet(args.seed, args.rows, args.cols, real_look=args.real_look, car_parks=args.car_parks,
                          photos=photos, people=people, real=real)  # fmt: skip
    if not cv2.imwrite(str(args.out), sheet):
        msg = f"--out {args.out}: could not write the sheet there"
        raise ValueError(msg)
    print(f"wrote {args.out} ({sheet.shape[1]} x {sheet.shape[0]} px)", file=sys.stderr)
    return 0


#: The most rows (of each kind) and columns of `semmap model sheet`: 100 columns are 12,800 px
SHEET_MAX = 100


def _cmd_import_caffe(args: argparse.Namespace) -> int:
    from common.model.caffe import import_caffe
    from common.model.train import save_weights

    net, mean = import_caffe(args.caffemodel, args.prototxt, args.mean)
    save_weights(net, Path(args.out), {"source": "caffe", "caffemodel": str(args.caffemodel)}, mean_bgr=mean)
    net_mean = ", ".join(f"{m:.2f}" for m in mean)
    print(f"wrote {args.out} (mean BGR {net_mean})", file=sys.stderr)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from common.model.detector import DEFAULT_WEIGHTS, load_weights
    from common.model.export import export_onnx

    net, mean, _ = load_weights(args.weights or DEFAULT_WEIGHTS)
    out = export_onnx(net, mean, Path(args.onnx))
    print(f"wrote {out} (input image: N x 3 x H x W float32 BGR 0-255, output prob: N x h x w)", file=sys.stderr)
    return 0


def _cmd_average(args: argparse.Namespace) -> int:
    from common.model.average import average_weights
    from common.model.train import save_weights

    net, mean, meta = average_weights(args.a, args.b, args.share)
    save_weights(net, Path(args.out), meta, mean)
    print(f"wrote {args.out}: {1 - args.share:g} x {args.a} + {args.share:g} x {args.b}", file=sys.stderr)
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from common.model.calibrate import calibrate_weights
    from common.model.data import make_dataset
    from common.model.train import save_weights

    if args.fpr is not None and not 0.0 < args.fpr < 1.0:  # said after the negatives were made
        msg = f"--fpr must be a share of the negatives within (0, 1), got {args.fpr}"
        raise ValueError(msg)
    if args.negatives < 100:
        msg = f"--negatives must be at least 100 (a false alarm rate needs them), got {args.negatives}"
        raise ValueError(msg)
    _check_shares(args)
    photos, _ = _second_look_parts(_library(args) if args.real_look else None, False)
    negatives, _ = make_dataset(args.negatives, args.seed * 1_000_003, crowd_fraction=0.0, car_parks=args.car_parks,
                                real_look=args.real_look, photos=photos)  # fmt: skip
    net, mean, meta = calibrate_weights(args.weights, negatives, fpr=args.fpr, match=args.match)
    meta["calibration"] |= {"seed": args.seed, "car_parks": args.car_parks, "real_look": args.real_look,
                            "backgrounds": args.backgrounds}  # fmt: skip
    save_weights(net, Path(args.out), meta, mean)
    c = meta["calibration"]
    b = c["logit_shift"]  # p' = sigmoid(logit(p) - b): a positive shift lowers every crowd logit
    moved = f"lowered by {b:.3f}" if b >= 0 else f"raised by {-b:.3f}"
    print(f"wrote {args.out}: crowd logit {moved} (logit_shift {b:+.3f}); false alarms on {c['negatives']} "
          f"negatives {c['fpr_before']:.4f} -> {c['fpr_after']:.4f} (target {c['target_fpr']:.4f})",
          file=sys.stderr)  # fmt: skip
    return 0


def _data_args(p: argparse.ArgumentParser, default_seed: int, real: bool = False) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--data", help="folder with crowd/ and non_crowd/ images")
    g.add_argument("--synthetic", type=int, help="generate N synthetic patches")
    if real:
        g.add_argument("--real", help="folder of real frames without crowds: the fraction of each called crowd")
    p.add_argument("--seed", type=int, default=default_seed)
    p.add_argument(
        "--car-parks", type=float, default=0.0,
        help="with --synthetic: share of the negatives drawn as car parks (0: none, the issue-3 training's patches)",
    )  # fmt: skip
    p.add_argument(
        "--real-look", type=float, default=0.0,
        help="with --synthetic: share of the patches drawn with the second look (people under one sun, street "
        "crowds, look-alikes, the camera; on crops of the --backgrounds photos where given); 0: none",
    )  # fmt: skip
    p.add_argument(
        "--cutouts", action="store_true",
        help="with --real-look and --backgrounds: a third of its crowds and walkers are real people cut out of the "
        "photos named in common/model/cutouts.py (off: measured worse on the real photos, docs/benchmarks.md)",
    )  # fmt: skip


def add_model_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    t = sub.add_parser("train", help="train DroneNet with the multiple-loss regulariser")
    _data_args(t, 0)
    t.add_argument("--out", required=True, help="weights file to write (.pt); a .ckpt lands beside it")
    t.add_argument("--epochs", type=int, default=8)
    t.add_argument("--batch-size", type=int, default=64)
    t.add_argument("--lr", type=float, default=5e-4)
    t.add_argument("--lambda", dest="lam", type=float, default=0.01, help="weight of the class-mean loss (0: off)")
    t.add_argument("--layers", default=",".join(CONV_LAYERS), help="layers the class-mean loss attaches to (',': none)")
    t.add_argument("--centers", choices=["running", "batch"], default="batch", help="class-mean estimate")
    t.add_argument("--patience", type=int, default=3, help="epochs without held-out improvement before stopping")
    t.add_argument("--threads", type=int, default=0)
    t.add_argument("--max-steps", type=int, default=0)
    t.add_argument("--no-bf16", action="store_true", help="train in fp32 even where bf16 is native")
    t.add_argument("--init", default=None, help="weights file to start from (default: random initialisation)")
    t.add_argument(
        "--backgrounds", default=None, help="folder of real photos without crowds: false alarms there become negatives"
    )
    t.add_argument(
        "--mine", type=float, default=0.125, help="with --backgrounds: share of each batch given to mined false alarms"
    )
    t.add_argument(
        "--mine-min-p", type=float, default=0.3, help="with --backgrounds: windows with p above this are mined"
    )
    t.add_argument(
        "--equivariance", type=float, default=0.0,
        help="weight of the turn-consistency loss: a patch and its turned copy get the same verdict (0: off)",
    )  # fmt: skip
    t.add_argument(
        "--real-windows", type=int, default=0,
        help="with --backgrounds and --equivariance: N unlabelled windows of the photos (zoom 0.2-1, turned) "
             "whose turn-consistency loss is added on a quarter batch every step (default 0: none)",
    )  # fmt: skip
    t.add_argument(
        "--edge-windows", type=int, default=0,
        help="with --equivariance and/or --edge-labels: N windows across crowd edges of simulated frames "
        "(scene seeds 1-2), held to the turn-consistency loss and/or labelled by their truth",
    )  # fmt: skip
    t.add_argument(
        "--edge-labels", type=float, default=0.0,
        help="with --edge-windows: weight of their cross-entropy against the share of crowd in each window's "
        "central heatmap cell (0: off), so that p crosses 0.5 at the crowd's edge",
    )  # fmt: skip
    t.set_defaults(func=_cmd_train)

    m = sub.add_parser("model", help="model tools")
    msub = m.add_subparsers(dest="model_command", required=True)
    e = msub.add_parser(
        "eval", help="accuracy, ROC AUC, precision/recall on held-out patches; --real: false crowd on real frames"
    )
    e.add_argument("--weights", default=None, help="weights file (default: the shipped ones)")
    _data_args(e, 10_001, real=True)
    e.add_argument(
        "--backgrounds", default=None,
        help="with --synthetic and --real-look: real photos for the second look's grounds (and the people cut "
        "out of those named in common/model/cutouts.py)",
    )  # fmt: skip
    e.add_argument("--threshold", type=float, default=0.5)
    e.add_argument("--pyramid", default=None, help="with --real: relative scales combined per cell, e.g. 1,0.5")
    e.add_argument(
        "--views", type=int, choices=sorted(VIEWS), default=1,
        help="turns and mirrorings of each frame or patch averaged per cell (1: as it is; that many passes)",
    )  # fmt: skip
    e.add_argument("--threads", type=int, default=0)
    e.add_argument("--json", action="store_true")
    e.add_argument("--no-bf16", action="store_true")
    # the figures are the network's: the reference backend by default, not the one "auto" times fastest
    e.add_argument("--backend", choices=["auto", *BACKENDS], default="eager", help="inference backend")
    e.set_defaults(func=_cmd_eval)
    sh = msub.add_parser("sheet", help="a contact sheet of generated patches beside windows of real photos")
    sh.add_argument("--out", required=True, help="PNG to write")
    sh.add_argument("--seed", type=int, default=0)
    sh.add_argument("--rows", type=int, default=3, help="rows of each kind")
    sh.add_argument("--cols", type=int, default=10)
    sh.add_argument("--real-look", type=float, default=0.0, help="share of patches drawn with the second look")
    sh.add_argument("--car-parks", type=float, default=0.0, help="share of the negatives drawn as car parks")
    sh.add_argument("--backgrounds", default=None, help="photos for the second look's grounds (and people)")
    sh.add_argument("--cutouts", action="store_true", help="with --backgrounds: real people cut out of them too")
    sh.add_argument("--real", default=None, help="folder of real photos to show windows of, at three zooms")
    sh.set_defaults(func=_cmd_sheet)
    c = msub.add_parser("import-caffe", help="import the authors' Caffe model")
    c.add_argument("--prototxt", required=True)
    c.add_argument("--caffemodel", required=True)
    c.add_argument("--mean", default=None, help="mean.npy: 3 BGR values or a mean image")
    c.add_argument("--out", required=True)
    c.set_defaults(func=_cmd_import_caffe)
    x = msub.add_parser("export", help="export the network for other runtimes (ONNX)")
    x.add_argument("--onnx", required=True, help="ONNX file to write")
    x.add_argument("--weights", default=None, help="weights file (default: the shipped ones)")
    x.set_defaults(func=_cmd_export)
    a = msub.add_parser("average", help="average two fine-tunes of one start, parameter by parameter (a model soup)")
    a.add_argument("a", help="first weights file")
    a.add_argument("b", help="second weights file")
    a.add_argument("--share", type=float, default=0.5, help="share of the second file, in [0, 1]")
    a.add_argument("--out", required=True, help="weights file to write")
    a.set_defaults(func=_cmd_average)
    k = msub.add_parser(
        "calibrate", help="shift the crowd logit so that generated negatives raise a given share of false alarms"
    )
    k.add_argument("weights", help="weights file to calibrate")
    kt = k.add_mutually_exclusive_group(required=True)
    kt.add_argument("--fpr", type=float, help="share of the negatives to leave above 0.5, in (0, 1)")
    kt.add_argument("--match", help="another weights file (e.g. the shipped one): raise as many false alarms as it")
    k.add_argument("--negatives", type=int, default=3000, help="generated patches without crowd to calibrate on")
    k.add_argument("--seed", type=int, default=20_001, help="their seed (the evaluations use 10001 and 10002)")
    k.add_argument("--car-parks", type=float, default=0.1, help="share of them drawn as car parks")
    k.add_argument("--real-look", type=float, default=1 / 3, help="share of them drawn with the second look")
    k.add_argument("--backgrounds", default=None, help="photos for the second look's grounds (never the val set)")
    k.add_argument("--out", required=True, help="weights file to write")
    k.set_defaults(func=_cmd_calibrate)
