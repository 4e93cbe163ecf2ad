"""`semmap ...`: the command line of DESIGN.md. Each subcommand lives in its own module."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Sequence
from typing import Any


def _whole(low: int) -> Any:
    """An argparse ``type``: a whole number >= ``low`` (argparse names the flag in its error)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if value < low:
            msg = f"must be a whole number >= {low}, got {text!r}"
            raise argparse.ArgumentTypeError(msg)
        return value

    return parse


def _positive(text: str) -> float:
    """An argparse ``type``: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        msg = f"must be a positive number, got {text!r}"
        raise argparse.ArgumentTypeError(msg)
    return value


def _bench_lists(args: argparse.Namespace) -> tuple[tuple[float, ...], tuple[str, ...]]:
    """``ablation``'s --lambdas and --layers, each checked (said before the patches are made); the
    layers as ``semmap train`` reads its own."""
    from common.model.layers import parse_layers

    try:
        lambdas = tuple(float(x) for x in args.lambdas.split(","))
    except ValueError:
        lambdas = (math.nan,)
    if not all(math.isfinite(x) and x >= 0 for x in lambdas):
        msg = f"--lambdas must be comma-separated numbers >= 0 such as 0,0.01, got {args.lambdas!r}"
        raise ValueError(msg)
    return lambdas, parse_layers(args.layers)


def _print_results(results: list[dict[str, Any]], as_json: bool) -> None:
    for r in results:
        if as_json:
            print(json.dumps(r), flush=True)
        else:
            print(f"== {r.get('name')}")
            for k, v in r.items():
                if k != "name":
                    print(f"  {k:40s} {v:.4g}" if isinstance(v, float) else f"  {k:40s} {v}")


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "raycast":
        from services.bench import raycast

        if args.octomap_rays > args.rays:
            msg = f"--octomap-rays ({args.octomap_rays}) must be at most --rays ({args.rays}): they are some of those"
            raise ValueError(msg)

        _print_results(raycast.run(n_rays=args.rays, n_octomap=args.octomap_rays), args.json)
        return 0
    if args.what == "ablation":
        from services.bench import ablation

        lambdas, layers = _bench_lists(args)
        _print_results(ablation.run(lambdas=lambdas, layers=layers, centers=args.centers), args.json)
        return 0
    if args.what == "pipeline":
        from services.bench import pipeline

        _print_results(pipeline.run(frames=args.frames, window=args.window, encoding=args.encoding), args.json)
        return 0
    if args.what == "overload":
        from services.bench import overload

        _print_results(overload.run(minutes=args.minutes, factor=args.factor), args.json)
        return 0
    if args.what == "mapping":
        from services.bench import mapping

        scenes = tuple(x for x in args.scenes.split(",") if x)
        _print_results(mapping.run(scenes=scenes), args.json)
        return 0
    if args.what == "model":
        from services.bench import model

        _print_results(model.run(), args.json)
        return 0
    if args.what == "train":
        from services.bench import train

        _print_results(train.run(patches=args.patches, steps=args.steps), args.json)
        return 0
    if args.what == "telemetry":
        from services.bench import telemetry

        _print_results(telemetry.run(), args.json)
        return 0
    print(f"semmap bench: unknown benchmark {args.what!r}", file=sys.stderr)
    return 2


def _summary(report: dict[str, Any], out: str) -> dict[str, Any]:
    keys = ("frames", "frames_done", "fps", "iou", "precision", "recall", "iou_observed", "seconds")
    line = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in report.items() if k in keys}
    return {**line, "out": out}


def _process_options(args: argparse.Namespace) -> Any:
    from services.process import ProcessOptions

    return ProcessOptions(fusion=args.fusion, analyzers=args.analyzers, clock_offset_s=args.clock_offset,
                          analyzer_args=tuple(args.analyzer_arg or ()), projector_args=tuple(args.projector_arg or ()),
                          mapper_args=tuple(args.mapper_arg or ()), heatmap_cache=args.heatmap_cache,
                          frame_encoding=args.frame_encoding)  # fmt: skip


def _cmd_demo(args: argparse.Namespace) -> int:
    from pathlib import Path

    from services.demo import run_demo

    report = run_demo(Path(args.out), drones=args.drones, scene=args.scene, opts=_process_options(args))
    print(json.dumps(_summary(report, args.out)))
    return 0


def _cmd_process(args: argparse.Namespace) -> int:
    from services.process import process

    report = process(args.bundle, args.out, _process_options(args))
    print(json.dumps(_summary(report, args.out)))
    return 0


def _add_process_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fusion", choices=["union", "evidence"], default="evidence", help="the mapper's fusion rule")
    p.add_argument("--analyzers", type=int, default=1, help="analyzer instances sharing the drones")
    p.add_argument(
        "--clock-offset", type=float, default=None, help="telemetry clock minus video clock, s (default: each bundle's)"
    )
    p.add_argument("--heatmap-cache", default="", metavar="DIR",
                   help="keep the heatmaps in DIR and reuse them when a flight is mapped again")  # fmt: skip
    p.add_argument("--frame-encoding", choices=["bgr8", "jpeg", "png"], default="bgr8",
                   help="how the replay sends frames (bgr8: raw, no codec: every service is local)")  # fmt: skip
    p.add_argument("--analyzer-arg", action="append", metavar="FLAG", help="extra flag for the analyzer (repeat)")
    p.add_argument("--projector-arg", action="append", metavar="FLAG", help="extra flag for the projector (repeat)")
    p.add_argument("--mapper-arg", action="append", metavar="FLAG", help="extra flag for the mapper (repeat)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="semmap", description="Crowd regions from drone video, on a 3D map.")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="the whole system on an embedded default")
    d.add_argument("--out", default="demo_out", help="output folder")
    d.add_argument("--drones", type=int, default=1, help="1, or 2 drones over the same scene at once")
    from common.sim.scene import SCENES  # sim_cli (below) imports it too

    d.add_argument("--scene", choices=SCENES, default="square",
                   help=f"the preset scene flown over: {', '.join(SCENES)} (default %(default)s)")  # fmt: skip
    _add_process_flags(d)
    d.set_defaults(func=_cmd_demo)

    pr = sub.add_parser("process", help="recorded flights through the services into KML/GeoJSON/preview/report")
    pr.add_argument("bundle", nargs="+", help="flight bundle folders (replayed together)")
    pr.add_argument("--out", required=True, help="output folder")
    _add_process_flags(pr)
    pr.set_defaults(func=_cmd_process)

    from services.model_cli import add_model_commands

    add_model_commands(sub)
    from services.sim_cli import add_sim_commands

    add_sim_commands(sub)
    from services.bundle_cli import add_bundle_commands

    add_bundle_commands(sub)
    from services.runner import add_run_command

    add_run_command(sub)
    from services.health import add_health_command

    add_health_command(sub)

    b = sub.add_parser("bench", help="benchmarks (one JSON object per result line with --json)")
    b.add_argument(
        "what", choices=["raycast", "model", "ablation", "pipeline", "mapping", "telemetry", "overload", "train"]
    )
    b.add_argument("--json", action="store_true")
    b.add_argument("--rays", type=_whole(1), default=200_000, help="rays cast by our raycaster")
    b.add_argument("--octomap-rays", type=_whole(1), default=20_000, help="of those, rays cast by pyoctomap")
    b.add_argument("--lambdas", default="0,0.01", help="ablation: the lambda values to compare")
    b.add_argument("--layers", default="conv1,conv2,conv3,conv4,conv5,conv6",
                   help="ablation: class-mean loss layers (',': none)")  # fmt: skip
    b.add_argument("--centers", choices=["running", "batch"], default="batch", help="ablation: class means")
    b.add_argument("--frames", type=_whole(1), default=150, help="pipeline: frames of the flight")
    b.add_argument("--window", type=_whole(1), default=2, help="pipeline: frames in flight (lossless credits)")
    b.add_argument("--encoding", choices=["jpeg", "png", "bgr8"], default="bgr8",
                   help="pipeline: frame encoding (semmap process's default)")  # fmt: skip
    b.add_argument("--scenes", default="square,hills,festival", help="mapping: the scenes")
    b.add_argument("--minutes", type=_positive, default=3.0, help="overload: how long")
    b.add_argument("--factor", type=_positive, default=2.0, help="overload: input rate over what the analyzer sustains")
    b.add_argument(
        "--patches", type=_whole(1), default=640, help="train: patches (and windows, at most) made per command"
    )
    b.add_argument("--steps", type=_whole(1), default=8, help="train: steps timed per command (after one untimed)")
    b.set_defaults(func=_cmd_bench)
    _name_leaves(p)
    return p


def _name_leaves(p: argparse.ArgumentParser) -> None:
    """Every command that runs (a parser without subcommands) keeps its own name (``semmap bundle
    make``, ``semmap run analyzer``), for its errors to say, as argparse's own do."""
    subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        p.set_defaults(command_prog=p.prog)
    for action in subs:
        for child in action.choices.values():
            _name_leaves(child)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        code: int = args.func(args)
    except (ValueError, OSError, RuntimeError) as err:  # our errors name the field and the value
        print(f"{args.command_prog}: error: {err}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    sys.exit(main())
