"""`semmap simulate` and `semmap score`."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from common.sim.scene import SCENES

__all__ = ["add_sim_commands"]


def _cmd_simulate(args: argparse.Namespace) -> int:
    from common.sim.bundle import simulate
    from common.sim.flight import FlightPlan

    plan = FlightPlan(
        pattern=args.pattern or ("orbit" if args.scene == "festival" else "lawnmower"),
        heading=args.heading,
        speed=args.speed,
        altitude=args.altitude,
        pitch=args.pitch,
        yaw=args.yaw,
        fps=args.fps,
        gps_sigma_h=args.gps_noise,
        gps_sigma_v=args.gps_noise * 0.6,
        angle_sigma=args.angle_noise,
        clock_offset_s=args.clock_offset,
    )
    if args.frames == 0 and plan.pattern != "cover":  # main() prints it as every command's error line
        msg = f"--frames 0 (as many as the flight takes) needs --pattern cover, got --pattern {plan.pattern}"
        raise ValueError(msg)
    res = simulate(
        Path(args.out),
        scene_name=args.scene,
        seed=args.seed,
        frames=args.frames,
        width=args.width,
        height=args.height,
        plan=plan,
        frames_dir=args.frames_dir,
        drone=args.drone,
        force=args.force,
    )
    print(json.dumps({"out": str(res.out), "frames": res.frames, "seconds": round(res.seconds, 1)}))
    return 0


def _cmd_score(args: argparse.Namespace) -> int:
    from common.sim.score import score_files

    s = score_files(args.truth, args.pred)  # a ScoreError (a ValueError): main() prints its error line
    d = s.as_dict()
    if args.json:
        print(json.dumps({k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}))
    else:
        for k, v in d.items():
            print(f"{k:22s} {v:.4f}")
    return 0


def add_sim_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    s = sub.add_parser("simulate", help="render a synthetic flight with ground truth into a flight bundle")
    s.add_argument("--out", required=True, help="bundle folder to write (video, telemetry, terrain, truth.geojson)")
    s.add_argument("--seed", type=int, default=0, help="seed of the scene's people and of the telemetry's noise")
    s.add_argument("--frames", type=int, default=200, help="frames of video (0 with --pattern cover: the whole flight)")
    s.add_argument("--scene", choices=SCENES, default="square", help="the preset scene flown over")
    s.add_argument("--frames-dir", action="store_true", help="write frames/*.jpg instead of video.mp4")
    s.add_argument("--width", type=int, default=1280, help="frame width, pixels")
    s.add_argument("--height", type=int, default=720, help="frame height, pixels")
    s.add_argument("--fps", type=float, default=10.0, help="video frames per second")
    s.add_argument(
        "--pattern",
        choices=["lawnmower", "orbit", "cover"],
        default=None,
        help="flight pattern (cover: passes over every crowd; default orbit for festival, else lawnmower)",
    )
    s.add_argument("--heading", choices=["ns", "ew"], default="ns", help="cover: lines north-south or east-west")
    s.add_argument("--speed", type=float, default=6.0, help="ground speed, m/s")
    s.add_argument("--altitude", type=float, default=100.0, help="metres above the take-off point")
    s.add_argument("--pitch", type=float, default=-75.0, help="gimbal pitch, degrees (-90 = nadir)")
    s.add_argument("--yaw", choices=["follow", "fixed"], default="follow",
                   help="gimbal yaw: along the flight direction (follow) or north (fixed)")  # fmt: skip
    s.add_argument("--gps-noise", type=float, default=0.5, help="GPS sigma, metres (horizontal)")
    s.add_argument("--angle-noise", type=float, default=0.3, help="gimbal angle sigma, degrees")
    s.add_argument("--clock-offset", type=float, default=0.12, help="telemetry clock minus video clock, s")
    s.add_argument("--drone", default="sim1", help="the drone's id in the bundle (and on the bus when replayed)")
    s.add_argument("--force", action="store_true", help="replace a bundle already in --out (a folder not empty)")
    for a in s._actions:  # every default said, as `semmap run`'s flags say theirs
        if a.help and a.default is not None and a.default is not False and a.default != argparse.SUPPRESS:
            a.help += " (default %(default)s)"
    s.set_defaults(func=_cmd_simulate)

    c = sub.add_parser("score", help="IoU, precision, recall of predicted vs true regions")
    c.add_argument("--truth", required=True, help="the true regions: a bundle's truth.geojson (GeoJSON or KML)")
    c.add_argument("--pred", required=True, help="map.geojson or map.kml")
    c.add_argument("--json", action="store_true", help="one JSON object instead of a table")
    c.set_defaults(func=_cmd_score)
