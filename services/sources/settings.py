"""Settings of the replay source (``[replay]``, ``SEMMAP_REPLAY_*``, ``semmap run replay --...``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from common.config import ConfigError, check_bounds
from common.files import output_file_problem


@dataclass(frozen=True, kw_only=True)
class ReplaySettings:
    bundle: str = field(default="", metadata={"help": "the flight bundle folder"})
    rate: float = field(default=1.0, metadata={"help": "real-time factor (2 = twice as fast) when not lossless"})
    lossless: bool = field(
        default=False,
        metadata={
            "help": "as fast as the pipeline takes the frames, none lost "
            "(the analyzer and projector need --lossless too)"
        },
    )
    fps: float = field(default=0.0, metadata={"help": "publish at most this many frames per second of video (0: all)"})
    drone: str = field(default="", metadata={"help": "drone id (default: the bundle's)"})
    encoding: str = field(default="jpeg", metadata={"help": "frame encoding", "choices": ["jpeg", "png", "bgr8"]})
    jpeg_quality: int = field(default=90, metadata={"help": "JPEG quality of published frames, 1-100"})
    window: int = field(default=6, metadata={"help": "lossless: frames in the pipeline at once"})
    lookahead_s: float = field(default=1.0, metadata={"help": "lossless: telemetry published ahead of the frames, s"})
    wait_for: tuple[str, ...] = field(
        default=("analyzer", "projector", "mapper"),
        metadata={"help": "lossless: services whose liveliness token must be up before the first frame"},
    )
    complete_at: str = field(
        default="mapper", metadata={"help": "lossless: the stage that finishes a frame",
                                    "choices": ["analyzer", "projector", "mapper"]}
    )  # fmt: skip
    idle_timeout_s: float = field(
        default=120.0, metadata={"help": "lossless: give up after this long without progress, s"}
    )
    loops: int = field(
        default=1,
        metadata={"help": "replay the flight this many times, each pass later on the clocks by the flight's length"},
    )
    max_frames: int = field(default=0, metadata={"help": "stop after this many frames (0: all)"})
    report: str = field(default="", metadata={"help": "write the replay's report (JSON) to this file (empty: none)"})

    def __post_init__(self) -> None:
        if not self.bundle:
            raise ConfigError("replay.bundle: a flight bundle folder is required (--bundle DIR)")
        check_bounds("replay", self, at_least={"fps": 0, "window": 1, "lookahead_s": 0, "max_frames": 0},
                     above={"rate": 0, "idle_timeout_s": 0})  # fmt: skip
        if self.loops < 1:
            raise ConfigError(f"replay.loops must be >= 1, got {self.loops}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"replay.jpeg_quality must be within 1-100, got {self.jpeg_quality}")
        from services.runner import SERVICES  # light: names and module paths

        unknown = [name for name in self.wait_for if name not in SERVICES]
        if unknown:  # a token nothing declares: the lossless replay waited for it for ever
            raise ConfigError(
                f"replay.wait_for names no service: {', '.join(unknown)} (services: {', '.join(SERVICES)})"
            )
        if self.report and (why := output_file_problem(self.report)):  # said at the start, not after the flight
            raise ConfigError(f"replay.report {self.report!r}: {why}")


def _host_port(name: str, value: str) -> tuple[str, int]:
    host, sep, port = value.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not sep or not host or not 0 <= p <= 65535:
        raise ConfigError(f"ingest.{name} must be HOST:PORT, got {value!r}")
    return host.strip("[]"), p


@dataclass(frozen=True, kw_only=True)
class IngestSettings:
    """Live inputs of drones that do not speak Zenoh (``[ingest]``, ``SEMMAP_INGEST_*``,
    ``semmap run ingest --...``). Each input is optional; several run at once."""

    drone: str = field(default="drone1", metadata={"help": "drone id (JSON lines may name their own)"})
    json_udp: str = field(default="", metadata={"help": "HOST:PORT: telemetry as JSON lines in UDP datagrams"})
    json_tcp: str = field(default="", metadata={"help": "HOST:PORT: telemetry as JSON lines over TCP"})
    http: str = field(default="", metadata={"help": "HOST:PORT: telemetry as JSON lines in HTTP POST bodies"})
    max_line_bytes: int = field(default=65536, metadata={"help": "longest JSON line (TCP), bytes"})
    max_body_bytes: int = field(default=4 << 20, metadata={"help": "largest HTTP POST body, bytes"})
    max_connections: int = field(
        default=64, metadata={"help": "open connections per TCP or HTTP input at most; one more is closed at once"}
    )
    idle_s: float = field(
        default=60.0,
        metadata={
            "help": "a TCP or HTTP client that sends nothing (HTTP: or leaves its answers unread) for this long "
            "is disconnected, s (0: never)"
        },
    )
    request_s: float = field(
        default=120.0,
        metadata={
            "help": "an HTTP request not whole this long after its first byte is answered 408 and its "
            "connection closed, s (0: never); ample for a --max-body-bytes body over a slow uplink"
        },
    )
    mavlink: str = field(
        default="", metadata={"help": "udpin:HOST:PORT, serial:/dev/ttyX:BAUD or tcp:HOST:PORT (pymavlink)"}
    )
    mavlink_time: str = field(
        default="auto", metadata={"help": "stamps: auto (SYSTEM_TIME when seen) or arrival",
                                  "choices": ["auto", "arrival"]}
    )  # fmt: skip
    mavlink_system: int = field(
        default=0, metadata={"help": "the drone's MAVLink system id; others' state is dropped (0: the first to send)"}
    )
    mount_yaw: str = field(
        default="vehicle", metadata={"help": "MOUNT_STATUS yaw is relative to the vehicle or the earth",
                                     "choices": ["vehicle", "earth"]}
    )  # fmt: skip
    video: str = field(default="", metadata={"help": "camera device index, video file or stream URL (OpenCV)"})
    video_realtime: bool = field(default=True, metadata={"help": "a video file plays at its own frame rate"})
    video_max_fps: float = field(default=0.0, metadata={"help": "publish at most this many frames/s (0: all)"})
    jpeg_quality: int = field(default=90, metadata={"help": "JPEG quality of published frames, 1-100"})
    camera: str = field(
        default="", metadata={"help": "the video's camera: a model of the camera table (gives the sensor size)"}
    )
    camera_sensor: str = field(default="", metadata={"help": "the video's camera: sensor W,H in mm"})
    camera_focal_mm: float | None = field(default=None, metadata={"help": "the video's camera: focal length, mm"})
    camera_focal35_mm: float | None = field(
        default=None, metadata={"help": "the video's camera: 35 mm-equivalent focal length, mm"}
    )
    camera_every_s: float = field(default=5.0, metadata={"help": "republish the last CameraInfo this often, s"})
    drone_idle_s: float = field(
        default=600.0,
        metadata={
            "help": "a drone (but --drone) that sent nothing for this long gives its place (one of 256) to a new one, s"
        },
    )

    def __post_init__(self) -> None:
        from common.keys import KeyExprError, check_name

        try:
            check_name("drone", self.drone)
        except KeyExprError as err:
            raise ConfigError(f"ingest.drone: {err}") from None
        if not (self.json_udp or self.json_tcp or self.http or self.mavlink or self.video):
            raise ConfigError("ingest: no input (give --json-udp, --json-tcp, --http, --mavlink or --video)")
        for name in ("json_udp", "json_tcp", "http"):
            if getattr(self, name):
                _host_port(name, getattr(self, name))
        self.mavlink_endpoint()
        if not 0 <= self.mavlink_system <= 255:
            raise ConfigError(f"ingest.mavlink_system must be a MAVLink system id 0-255, got {self.mavlink_system}")
        check_bounds("ingest", self, at_least={"max_line_bytes": 16, "max_body_bytes": 16, "video_max_fps": 0,
                                               "max_connections": 1, "idle_s": 0,
                                               "request_s": 0},
                     above={"camera_every_s": 0, "drone_idle_s": 0})  # fmt: skip
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"ingest.jpeg_quality must be within 1-100, got {self.jpeg_quality}")
        self.sensor_mm()

    def address(self, name: str) -> tuple[str, int]:
        return _host_port(name, getattr(self, name))

    def mavlink_endpoint(self) -> tuple[str, str, int] | None:
        """(kind, address, port or baud): ``("udpin", host, port)``, ``("serial", device, baud)``,
        ``("tcp", host, port)``; None without MAVLink."""
        if not self.mavlink:
            return None
        kind, _, rest = self.mavlink.partition(":")
        if kind in ("udpin", "udp", "tcp"):
            host, port = _host_port("mavlink", rest)
            return ("udpin" if kind == "udp" else kind), host, port
        if kind == "serial":
            device, sep, baud = rest.rpartition(":")
            if not sep or not device or not baud.isdigit():
                raise ConfigError(f"ingest.mavlink serial needs serial:DEVICE:BAUD, got {self.mavlink!r}")
            return "serial", device, int(baud)
        raise ConfigError(f"ingest.mavlink must be udpin:HOST:PORT, serial:DEVICE:BAUD or tcp:HOST:PORT, got "
                          f"{self.mavlink!r}")  # fmt: skip

    def sensor_mm(self) -> tuple[float, float] | None:
        if not self.camera_sensor:
            return None
        try:
            w, h = (float(v) for v in self.camera_sensor.split(","))
        except ValueError:
            w = h = -1.0
        if not (w > 0 and h > 0):
            raise ConfigError(f"ingest.camera_sensor must be W,H in mm, got {self.camera_sensor!r}")
        return w, h
