"""Settings of the ground station (``[groundstation]``, ``SEMMAP_GROUNDSTATION_*``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from common.config import ConfigError, check_bounds
from common.files import output_folder_problem
from common.keys import KeyExprError, check_name

LIVE, LIVE_MAPS = "live.kml", "live-maps.kml"  # the ground station's own files
# labels whose <label>.kml would be one of the ground station's own files
RESERVED_LABELS = frozenset({LIVE.removesuffix(".kml"), LIVE_MAPS.removesuffix(".kml")})


@dataclass(frozen=True, kw_only=True)
class GroundStationSettings:
    out: str = field(default="groundstation_out", metadata={"help": "folder for the local files"})
    bundle: str = field(
        default="", metadata={"help": "a flight bundle: its overview under the preview, its truth (empty: none)"}
    )
    labels: tuple[str, ...] = field(default=(), metadata={"help": "labels to follow (default: all)"})
    refresh_s: float = field(default=2.0, metadata={"help": "Google Earth reloads live.kml this often, seconds"})
    preview: bool = field(default=True, metadata={"help": "draw preview.png on every map update"})
    preview_size: int = field(default=1000, metadata={"help": "preview.png side, pixels"})
    query_timeout_s: float = field(
        default=5.0, metadata={"help": "start-up: wait this long for a mapper, then for its answer, s"}
    )

    def __post_init__(self) -> None:
        if why := output_folder_problem(self.out):  # mkdir said "[Errno 17] File exists" once the bus was up
            raise ConfigError(f"groundstation.out {self.out!r}: {why}")
        check_bounds(
            "groundstation", self, at_least={"preview_size": 100}, above={"refresh_s": 0, "query_timeout_s": 0}
        )
        for label in self.labels:  # each becomes a file name at start (<label>.kml, its link in live-maps.kml)
            try:
                check_name("label", label)
            except KeyExprError as err:  # no MapState can carry it: its file would be written as given
                msg = f"groundstation.labels: {err}"
                raise ConfigError(msg) from err
            if label in RESERVED_LABELS:  # its map would overwrite the ground station's own file
                msg = f"groundstation.labels: {label!r} is the name of the ground station's own {label}.kml"
                raise ConfigError(msg)
