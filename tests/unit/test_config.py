"""Settings layers: defaults < TOML file < SEMMAP_* environment < command line, checked by type."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from common.config import BusConfig, ConfigError, load_settings
from services.projector.settings import ProjectorSettings
from services.runner import SERVICES, settings_from_args
from tests.ports import free_port


def test_layers_override_field_by_field(tmp_path: Path) -> None:
    f = tmp_path / "semmap.toml"
    f.write_text('[bus]\nroot = "fleet"\nconnect = ["tcp/10.0.0.1:7447"]\n[projector]\nthreshold = 0.6\nwait_s = 3\n')
    sections = {"bus": BusConfig, "projector": ProjectorSettings}
    env = {"SEMMAP_PROJECTOR_WAIT_S": "4.5", "SEMMAP_CONNECT": "tcp/a:1,tcp/b:2", "SEMMAP_UNRELATED": "x"}
    got = load_settings(sections, file=f, env=env, cli={"projector": {"wait_s": 5.0, "threshold": None}})
    assert got["bus"].root == "fleet"  # file
    assert got["bus"].connect == ("tcp/a:1", "tcp/b:2")  # environment over file
    assert got["projector"].threshold == 0.6  # file (the command line did not say)
    assert got["projector"].wait_s == 5.0  # command line over environment over file
    assert got["projector"].keep_s == ProjectorSettings().keep_s  # default


@pytest.mark.parametrize(
    ("toml", "env", "match"),
    [
        ("[projector]\nthreshhold = 0.5\n", {}, "unknown setting projector.threshhold"),
        ("[projector]\nwait_s = 'soon'\n", {}, "projector.wait_s must be a number"),
        ("[bus]\nmode = 'mesh'\n", {}, "bus.mode must be one of"),
        ("[nonsense]\n", {}, "unknown section"),
        ("", {"SEMMAP_PROJECTOR_THRESHOLD": "1.5"}, "threshold"),
        ("[bus\n", {}, "semmap.toml"),
        # a whole number is asked for: TOML's 3.7 is not cut to 3, inf is no OverflowError traceback
        ("[projector]\nqueue = 3.7\n", {}, r"projector.queue must be an integer, got 3.7"),
        ("[projector]\nqueue = inf\n", {}, r"projector.queue must be an integer, got inf"),
        ("", {"SEMMAP_PROJECTOR_QUEUE": "2.5"}, r"projector.queue must be an integer, got '2.5'"),
        # NaN passes every `x < 0` range check, inf every `x > 0`: neither is a setting
        ("[projector]\nsimplify_px = nan\n", {}, r"projector.simplify_px must be a finite number, got nan"),
        ("", {"SEMMAP_PROJECTOR_GROUND_H": "-inf"}, r"projector.ground_h must be a finite number, got '-inf'"),
        ("[bus]\nroot = ''\n", {}, r"bus.root: key root must be"),
        ("", {"SEMMAP_ROOT": "fleet/*"}, r"bus.root: key root must be .* got 'fleet/\*'"),
    ],
)
def test_bad_settings_name_the_field_and_the_value(tmp_path: Path, toml: str, env: dict[str, str], match: str) -> None:
    f = tmp_path / "semmap.toml"
    f.write_text(toml)
    with pytest.raises(ConfigError, match=match):
        load_settings({"bus": BusConfig, "projector": ProjectorSettings}, file=f, env=env)


def test_whole_numbers_and_floats_pass_as_themselves(tmp_path: Path) -> None:
    f = tmp_path / "semmap.toml"
    f.write_text("[projector]\nqueue = 3.0\nsimplify_px = 2\n")
    got = load_settings({"bus": BusConfig, "projector": ProjectorSettings}, file=f, env={"SEMMAP_ROOT": "fleet/a"})
    assert got["projector"].queue == 3 and isinstance(got["projector"].queue, int)
    assert got["projector"].simplify_px == 2.0 and got["bus"].root == "fleet/a"


def test_a_command_line_nan_is_refused_like_the_file_s(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from common import runtime
    from services.cli import main

    monkeypatch.setattr(runtime, "run_service", lambda service, bus: 0)  # were it let through
    assert main(["run", "projector", "--simplify-px", "nan"]) == 2
    assert "projector.simplify_px must be a finite number, got nan" in capsys.readouterr().err


def test_a_file_that_is_not_text_is_named(tmp_path: Path) -> None:
    f = tmp_path / "semmap.toml"
    f.write_bytes(b"[bus]\nroot = '\xff\xfe'\n")
    with pytest.raises(ConfigError, match="could not read the configuration file .*semmap.toml"):
        load_settings({"bus": BusConfig}, file=f, env={})


def test_a_file_with_a_number_python_will_not_read_is_named(tmp_path: Path) -> None:
    """Python's tomllib refuses an integer of over 4,300 digits with a ValueError that is no
    TOMLDecodeError: the error line named neither the file nor the setting."""
    f = tmp_path / "semmap.toml"
    f.write_text("[analyzer]\nqueue_size = 1" + "0" * 5000 + "\n")
    with pytest.raises(ConfigError, match=r"could not read the configuration file .*semmap.toml: Exceeds the limit"):
        load_settings({"bus": BusConfig}, file=f, env={}, other_sections=("analyzer",))


def test_a_number_setting_past_a_doubles_range_is_named(tmp_path: Path) -> None:
    """float() of a TOML integer of 400 digits: an OverflowError traceback."""
    f = tmp_path / "semmap.toml"
    f.write_text("[projector]\nwait_s = 1" + "0" * 400 + "\n")
    with pytest.raises(ConfigError, match=r"projector.wait_s must be a finite number, got an integer of 401 digits"):
        load_settings({"projector": ProjectorSettings}, file=f, env={})


def test_a_file_nested_past_pythons_recursion_limit_is_named(tmp_path: Path) -> None:
    """tomllib reads nested arrays by recursion: 5,000 deep was a RecursionError traceback."""
    f = tmp_path / "semmap.toml"
    f.write_text("[analyzer]\nlabels = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(
        ConfigError, match=r"could not read the configuration file .*semmap.toml: values nested too deep"
    ):
        load_settings({"bus": BusConfig}, file=f, env={}, other_sections=("analyzer",))


def test_every_service_command_line_builds_its_settings() -> None:
    from services.cli import build_parser

    p = build_parser()
    args = p.parse_args(["run", "projector", "--root", "x", "--connect", "tcp/h:1", "--threshold", "0.7",
                         "--drone-clock-offsets", "d1=0.2", "--no-share"])  # fmt: skip
    bus, s = settings_from_args(SERVICES["projector"], args)
    assert bus.root == "x" and bus.connect == ("tcp/h:1",)
    assert s.threshold == 0.7 and s.offsets() == {"d1": 0.2} and s.share is False
    for name in SERVICES:
        assert p.parse_args(["run", name, *(["--bundle", "b"] if name == "replay" else [])]).service == name


def test_the_zenoh_file_keeps_its_mode_unless_the_bus_names_one(tmp_path: Path) -> None:
    from common.bus import zenoh_config

    f = tmp_path / "client.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] } }')
    assert zenoh_config(BusConfig(zenoh_config=str(f))).get_json("mode") == '"client"'
    assert zenoh_config(BusConfig(zenoh_config=str(f), mode="peer")).get_json("mode") == '"peer"'
    assert zenoh_config(BusConfig()).get_json("mode") == '"peer"'
    with pytest.raises(ConfigError, match="bus.mode"):
        BusConfig(mode="mesh")


@pytest.mark.parametrize(
    ("service", "toml", "match"),
    [
        ("analyzer", "max_side = -5", r"analyzer.max_side must be >= 64, got -5"),
        ("analyzer", "threads = -5", r"analyzer.threads must be >= 0, got -5"),
        ("mapper", "queue = -1", r"mapper.queue must be >= 1, got -1"),
        ("mapper", "snapshot_every = -3", r"mapper.snapshot_every must be >= 1, got -3"),
        ("mapper", "history = -2", r"mapper.history must be >= 0, got -2"),
        ("mapper", "simplify_m = -1", r"mapper.simplify_m must be >= 0, got -1"),
        ("projector", "regions_history = -1", r"projector.regions_history must be >= 0, got -1"),
        ("projector", "handover_buffer = -1", r"projector.handover_buffer must be >= 0, got -1"),
        ("projector", "simplify_px = -2", r"projector.simplify_px must be >= 0, got -2"),
        ("projector", "densify_px = 0", r"projector.densify_px must be > 0, got 0"),
        ("replay", "bundle = 'b'\nidle_timeout_s = -1", r"replay.idle_timeout_s must be > 0, got -1"),
        # each field by its name (these were one message for several fields: "replay: rate 0, fps ...")
        ("analyzer", "batch = 0", r"analyzer.batch must be >= 1, got 0"),
        ("analyzer", "handover_buffer = -1", r"analyzer.handover_buffer must be >= 0, got -1"),
        ("analyzer", "handover_bytes = -1", r"analyzer.handover_bytes must be >= 0, got -1"),
        ("analyzer", "queue_bytes = 0", r"analyzer.queue_bytes must be >= 1, got 0"),
        ("projector", "handover_bytes = -1", r"projector.handover_bytes must be >= 0, got -1"),
        ("replay", "bundle = 'b'\nrate = 0", r"replay.rate must be > 0, got 0"),
        ("replay", "bundle = 'b'\nwindow = 0", r"replay.window must be >= 1, got 0"),
        ("ingest", "http = '127.0.0.1:1'\nmax_body_bytes = 8", r"ingest.max_body_bytes must be >= 16, got 8"),
        ("ingest", "http = '127.0.0.1:1'\ncamera_every_s = 0", r"ingest.camera_every_s must be > 0, got 0"),
        ("groundstation", "preview_size = 50", r"groundstation.preview_size must be >= 100, got 50"),
        ("groundstation", "query_timeout_s = 0", r"groundstation.query_timeout_s must be > 0, got 0"),
        # how long a drone may stay quiet before its place goes: 0 or less would evict drones at work
        ("analyzer", "drone_idle_s = 0", r"analyzer.drone_idle_s must be > 0, got 0.0"),
        ("projector", "drone_idle_s = -1", r"projector.drone_idle_s must be > 0, got -1.0"),
        ("ingest", "http = '127.0.0.1:1'\ndrone_idle_s = 0", r"ingest.drone_idle_s must be > 0, got 0.0"),
        # a drone held (its heatmaps waiting for its telemetry, lossless) sends nothing the projector takes
        (
            "projector",
            "wait_s = 30\ndrone_idle_s = 30",
            r"projector.drone_idle_s must be longer than projector.wait_s \(30.0 s\).*got 30.0",
        ),
        ("mapper", "p_hit = 0.4", r"mapper.p_miss and mapper.p_hit must be 0 < p_miss < 0.5 < p_hit < 1, got .*, 0.4"),
    ],
)
def test_counts_and_sizes_out_of_range_are_refused_by_name(tmp_path: Path, service: str, toml: str, match: str) -> None:
    """A negative count or size ran (a queue of -1 failed later, at start; a negative tolerance or
    history did whatever the code under it made of it)."""
    f = tmp_path / "semmap.toml"
    f.write_text(f"[{service}]\n{toml}\n")
    with pytest.raises(ConfigError, match=match):
        load_settings({"bus": BusConfig, service: SERVICES[service].settings_class()}, file=f, env={})


@pytest.mark.parametrize(
    ("toml", "env", "match"),
    [
        # the environment: the variable's exact name, not only the setting it feeds
        ("", {"SEMMAP_PROJECTOR_CLOCK_OFFSET_S": "abc"},
         r"projector.clock_offset_s must be a number, got 'abc' "
         r"\(from the environment variable SEMMAP_PROJECTOR_CLOCK_OFFSET_S\)$"),
        ("", {"SEMMAP_PROJECTOR_THRESHHOLD": "0.5"},
         r"^unknown setting projector.threshhold \(from the environment variable SEMMAP_PROJECTOR_THRESHHOLD; known: "),
        ("", {"SEMMAP_BUS_MODE": "mesh"}, r"got 'mesh' \(from the environment variable SEMMAP_BUS_MODE\)$"),
        ("", {"SEMMAP_ROOT": "fleet/*"}, r"got 'fleet/\*' \(from the environment variable SEMMAP_ROOT\)$"),
        # the file: its path and [section] key
        ("[projector]\nwait_s = 'soon'\n", {}, r"got 'soon' \(from .*semmap.toml \[projector\] wait_s\)$"),
        ("[projector]\nthreshhold = 0.5\n", {}, r"^unknown setting projector.threshhold \(from .*semmap.toml "
         r"\[projector\] threshhold; known: "),
        # the checks of the settings class (__post_init__, check_bounds, check_clock_settings) too
        ("[projector]\ndensify_px = 0\n", {}, r"projector.densify_px must be > 0, got 0.0 "
         r"\(from .*semmap.toml \[projector\] densify_px\)$"),
        ("[projector]\nthreshold = 0.7\n", {"SEMMAP_PROJECTOR_THRESHOLD": "1.5"},  # the layer that won
         r"projector.threshold must be within \(0, 1\), got 1.5 \(from the environment variable "
         r"SEMMAP_PROJECTOR_THRESHOLD\)$"),
        ("[projector]\nthreshold = 1.5\n", {"SEMMAP_PROJECTOR_WAIT_S": "3"},
         r"got 1.5 \(from .*semmap.toml \[projector\] threshold\)$"),
        ("", {"SEMMAP_PROJECTOR_DRONE_CLOCK_OFFSETS": "d1=0.2,d2"}, r"entries must be DRONE=SECONDS, got 'd2' "
         r"\(from the environment variable SEMMAP_PROJECTOR_DRONE_CLOCK_OFFSETS\)$"),
    ],
)  # fmt: skip
def test_a_bad_value_names_where_it_came_from(tmp_path: Path, toml: str, env: dict[str, str], match: str) -> None:
    """An operator told about projector.clock_offset_s had to guess whether the environment (a
    compose file, a unit's EnvironmentFile) or the TOML file set it."""
    f = tmp_path / "semmap.toml"
    f.write_text(toml)
    with pytest.raises(ConfigError, match=match):
        load_settings({"bus": BusConfig, "projector": ProjectorSettings}, file=f, env=env)


def test_a_value_left_at_its_default_has_no_origin() -> None:
    with pytest.raises(ConfigError, match=r"^replay.bundle: a flight bundle folder is required \(--bundle DIR\)$"):
        load_settings({"replay": SERVICES["replay"].settings_class()}, env={"SEMMAP_REPLAY_LOOPS": "2"})


def test_a_bad_command_line_value_names_its_flag(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from common import runtime
    from services.cli import build_parser, main

    monkeypatch.setattr(runtime, "run_service", lambda service, bus: 0)  # were it let through
    assert main(["run", "projector", "--simplify-px", "nan"]) == 2
    assert "got nan (from the command-line flag --simplify-px)" in capsys.readouterr().err
    args = build_parser().parse_args(["run", "projector", "--threshold", "1.5", "--root", "a/*"])
    with pytest.raises(ConfigError, match=r"got 'a/\*' \(from the command-line flag --root\)$"):
        settings_from_args(SERVICES["projector"], args)
    args = build_parser().parse_args(["run", "projector", "--threshold", "1.5"])
    with pytest.raises(ConfigError, match=r"got 1.5 \(from the command-line flag --threshold\)$"):
        settings_from_args(SERVICES["projector"], args)
    # a caller that does not name its flags
    with pytest.raises(ConfigError, match=r"got 1.5 \(from the command line\)$"):
        load_settings({"projector": ProjectorSettings}, env={}, cli={"projector": {"threshold": 1.5}})


def test_the_variables_read_elsewhere_are_no_setting_of_any_section() -> None:
    """The SEMMAP_* variables that the code reads itself (the caches, the check frames) stay out of
    every service's settings: none of them starts with a section's name, which would make it an
    unknown setting of that section."""
    root = Path(__file__).resolve().parents[2]
    read = set()
    for path in [*(root / "common").rglob("*.py"), *(root / "services").rglob("*.py")]:
        read.update(re.findall(r"""environ(?:\.get\(|\[)["'](SEMMAP_\w+)["']""", path.read_text()))
    assert {"SEMMAP_CACHE_DIR", "SEMMAP_CHECK_FRAMES", "SEMMAP_BENCH_CACHE"} <= read
    env = dict.fromkeys(read, "x")
    for name, spec in SERVICES.items():
        sections = {"bus": BusConfig, name: spec.settings_class()}
        required = {"replay": {"SEMMAP_REPLAY_BUNDLE": "b"}, "ingest": {"SEMMAP_INGEST_HTTP": "127.0.0.1:1"}}
        load_settings(sections, env={**env, **required.get(name, {})})


def test_a_check_of_several_fields_names_the_origin_of_each() -> None:
    """A check of one field among several ("analyzer.queue/batch/handover_buffer out of range") could
    not say which one came from where."""
    analyzer, mapper = SERVICES["analyzer"].settings_class(), SERVICES["mapper"].settings_class()
    env = {"SEMMAP_ANALYZER_QUEUE": "1", "SEMMAP_ANALYZER_BATCH": "0"}
    with pytest.raises(ConfigError, match=r"analyzer.batch must be >= 1, got 0 "
                       r"\(from the environment variable SEMMAP_ANALYZER_BATCH\)$"):  # fmt: skip
        load_settings({"analyzer": analyzer}, env=env)
    with pytest.raises(ConfigError, match=r"got 0.6, 0.65 \(mapper.p_miss from the environment variable "
                       r"SEMMAP_MAPPER_P_MISS\)$"):  # fmt: skip
        load_settings({"mapper": mapper}, env={"SEMMAP_MAPPER_P_MISS": "0.6"})
    with pytest.raises(ConfigError, match=r"got 0.6, 0.4 \(mapper.p_miss from the environment variable "
                       r"SEMMAP_MAPPER_P_MISS; mapper.p_hit from the command line\)$"):  # fmt: skip
        load_settings({"mapper": mapper}, env={"SEMMAP_MAPPER_P_MISS": "0.6"}, cli={"mapper": {"p_hit": 0.4}})


def test_other_sections_of_a_file_are_skipped_unread_and_no_section_at_all_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "semmap.toml"
    f.write_text('[bus]\nroot = "fleet"\n[projector]\nthreshold = 7\n[mapper]\nnot_a_field = 1\n')
    got = load_settings({"bus": BusConfig}, file=f, env={}, other_sections=SERVICES)
    assert got == {"bus": BusConfig(root="fleet")}
    f.write_text('[bus]\nroot = "fleet"\n[nonsense]\n')
    with pytest.raises(ConfigError, match=r"unknown section \[nonsense\] \(known: bus, analyzer, projector, "):
        load_settings({"bus": BusConfig}, file=f, env={}, other_sections=SERVICES)
    with pytest.raises(ConfigError, match=r"unknown section \[nonsense\] \(known: bus\)"):
        load_settings({"bus": BusConfig}, file=f, env={})


def test_every_service_reads_its_table_from_one_file_shared_by_all(tmp_path: Path) -> None:
    """`semmap run X --config F` refused F's tables of the other services ('unknown section'), so a
    host could not give its services one file; each reads its own table and skips the others'."""
    from services.cli import build_parser

    f = tmp_path / "semmap.toml"
    f.write_text('[bus]\nroot = "fleet"\n[projector]\nthreshold = 0.7\n[mapper]\ncell_m = 0.5\n'
                 '[analyzer]\nthreads = 1\n[replay]\nbundle = "b"\n[ingest]\nhttp = "127.0.0.1:1"\n')  # fmt: skip
    for name in SERVICES:
        args = build_parser().parse_args(["run", name, "--config", str(f)])
        bus, _ = settings_from_args(SERVICES[name], args)
        assert bus.root == "fleet", name
    args = build_parser().parse_args(["run", "projector", "--config", str(f)])
    assert settings_from_args(SERVICES["projector"], args)[1].threshold == 0.7
    args = build_parser().parse_args(["run", "mapper", "--config", str(f)])
    assert settings_from_args(SERVICES["mapper"], args)[1].cell_m == 0.5
    f.write_text("[projector]\nthreshold = 0.7\n[nonsense]\n")
    with pytest.raises(ConfigError, match=r"unknown section \[nonsense\]"):
        settings_from_args(SERVICES["projector"], build_parser().parse_args(["run", "projector", "--config", str(f)]))


def test_two_names_of_one_bus_field_that_disagree_are_refused() -> None:
    """SEMMAP_CONNECT and SEMMAP_BUS_CONNECT both set: whichever came later in the environment won."""
    both = {"SEMMAP_CONNECT": "tcp/a:1", "SEMMAP_BUS_CONNECT": "tcp/b:2"}
    with pytest.raises(ConfigError, match=r"SEMMAP_BUS_CONNECT and SEMMAP_CONNECT both set bus.connect, "
                       r"to 'tcp/b:2' and 'tcp/a:1'"):  # fmt: skip
        load_settings({"bus": BusConfig}, env=both)
    with pytest.raises(ConfigError, match="both set bus.connect"):
        load_settings({"bus": BusConfig}, env=dict(reversed(both.items())))
    same = {"SEMMAP_CONNECT": "tcp/a:1", "SEMMAP_BUS_CONNECT": "tcp/a:1"}
    assert load_settings({"bus": BusConfig}, env=same)["bus"].connect == ("tcp/a:1",)


def test_no_router_names_the_endpoint_tried_without_zenohs_source_path(capsys: pytest.CaptureFixture[str]) -> None:
    """`semmap health analyzer` said "(client, connect [], listen []): ... Timeout! at
    /root/.cargo/git/checkouts/.../orchestrator.rs:388" although it had tried the default endpoint."""
    from services.cli import main

    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    assert main(["health", "analyzer", "--connect", endpoint, "--timeout", "1"]) == 1
    err = capsys.readouterr().err
    assert f"could not open a Zenoh session (client mode; connect to {endpoint}; listen on none): " in err, err
    assert f"Unable to connect to any of [{endpoint}]" in err and ".rs:" not in err and "Single(" not in err


def test_the_endpoints_said_are_those_zenoh_is_given() -> None:
    from common.bus import _where, zenoh_config

    # no endpoint flag: the defaults (a client connects to the local router's meeting point)
    got = _where(zenoh_config(BusConfig(mode="client")))
    assert got == "client mode; connect to tcp/127.0.0.1:7447; listen on none"
    got = _where(zenoh_config(BusConfig()))
    assert got == "peer mode; connect to tcp/127.0.0.1:7447; listen on tcp/127.0.0.1:7447, tcp/127.0.0.1:0"
    got = _where(zenoh_config(BusConfig(mode="router", cfg=('listen/endpoints:["tcp/0.0.0.0:7448"]',))))
    assert got == "router mode; connect to none; listen on tcp/0.0.0.0:7448"  # a --cfg insertion counts too


def test_a_router_or_a_listen_asked_for_fails_where_it_cannot_listen_and_only_the_default_peer_may_not() -> None:
    """A router with no --listen takes the meeting point as its own; where that port was taken (a
    router already there) it ran listening nowhere, reachable by nobody. Only the default peer
    set-up may find the meeting point taken (tests/integration/test_bus_listen.py binds for real)."""
    from common.bus import zenoh_config

    def strict(cfg: BusConfig) -> bool:
        return bool(json.loads(zenoh_config(cfg).get_json("listen/exit_on_failure")))

    assert strict(BusConfig(mode="router"))
    assert strict(BusConfig(mode="peer", listen=("tcp/127.0.0.1:7450",)))
    assert not strict(BusConfig())  # the default peer: the first on the machine takes the meeting point


def test_zenoh_setting_errors_are_without_rust_wrappings() -> None:
    from common.bus import zenoh_config

    with pytest.raises(ConfigError) as got:
        zenoh_config(BusConfig(cfg=("nonsense/x:1",)))
    assert str(got.value) == "zenoh setting nonsense/x=1: unknown key"
