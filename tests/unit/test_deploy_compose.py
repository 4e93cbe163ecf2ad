"""docker-compose.yml, checked the way Compose and semmap would read it (no Docker engine here).

- The schema: the Compose Specification's own JSON schema (``schema/compose-spec.json`` of the
  compose-spec/compose-spec project, Apache-2.0), as the check-jsonschema package ships it
  (``--builtin-schema vendor.compose-spec``); the file is validated with check-jsonschema's command
  line and, for the broken variants, with jsonschema in-process against the same schema.
- Every ``command:`` of a semmap container and every healthcheck ``test`` is parsed by semmap's own
  parser (``services.cli.build_parser``), so a wrong flag, service or choice fails; each service's
  settings and Zenoh configuration are built as ``semmap run`` builds them from its environment and
  flags.
- The wiring: dependencies and their conditions, healthchecks that ask for their own service and
  instance, volumes, the image and the router's version and configuration file.
"""

from __future__ import annotations

import copy
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import jsonschema
from check_jsonschema.builtin_schemas import get_builtin_schema
from ruamel.yaml import YAML

from tests.deploy_checks import ROOT, CommandError, build_command, env_problems, parse_semmap

COMPOSE = ROOT / "docker-compose.yml"
IMAGE = "semmap:latest"


def load(path: Path = COMPOSE) -> dict[str, Any]:
    # YAML 1.2 with merge keys, as Compose reads it (check-jsonschema loads it the same way)
    doc: dict[str, Any] = YAML(typ="safe").load(path.read_text())
    return doc


def schema_errors(doc: dict[str, Any]) -> list[str]:
    schema = get_builtin_schema("vendor.compose-spec")
    validator = jsonschema.Draft202012Validator(schema, format_checker=jsonschema.Draft202012Validator.FORMAT_CHECKER)
    return [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(doc)]


def semmap_services(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {name: s for name, s in doc["services"].items() if s.get("image") == IMAGE}


def command_problems(doc: dict[str, Any]) -> list[str]:
    """Every semmap command and healthcheck that semmap's parser refuses, or that is no exec form."""
    problems = []
    for name, s in semmap_services(doc).items():
        lines = [("command", s.get("command"))]
        if "healthcheck" in s:
            test = s["healthcheck"].get("test")
            if not (isinstance(test, list) and test[:2] == ["CMD", "semmap"]):
                problems.append(f"{name}: healthcheck test must be [CMD, semmap, ...], got {test!r}")
                continue
            lines.append(("healthcheck", test[2:]))
        for what, argv in lines:
            if not (isinstance(argv, list) and all(isinstance(a, str) for a in argv)):
                problems.append(f"{name}: {what} must be a list of strings (exec form), got {argv!r}")
                continue
            try:
                parse_semmap(argv)
            except CommandError as err:
                problems.append(f"{name}: {what}: {err}")
    return problems


def test_the_file_is_valid_compose_for_check_jsonschema() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec", str(COMPOSE)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stdout + res.stderr


def test_the_schema_check_finds_nothing_in_the_file_and_rejects_broken_ones() -> None:
    doc = load()
    assert schema_errors(doc) == []
    typo = copy.deepcopy(doc)
    typo["services"]["analyzer"]["comand"] = typo["services"]["analyzer"].pop("command")
    ports = copy.deepcopy(doc)
    ports["services"]["router"]["ports"] = {"7447": 7447}
    condition = copy.deepcopy(doc)
    condition["services"]["replay"]["depends_on"]["mapper"]["condition"] = "service_ready"
    for broken, where in ((typo, "services/analyzer"), (ports, "services/router/ports"),
                          (condition, "services/replay/depends_on")):  # fmt: skip
        errors = schema_errors(broken)
        assert errors and any(e.startswith(where) for e in errors), errors


def test_every_command_and_healthcheck_is_a_semmap_command() -> None:
    doc = load()
    assert command_problems(doc) == []
    # and the parser really is the judge: each of these breaks one line
    for service, field, argv in (
        ("mapper", "command", ["run", "mapper", "--instance", "mapper", "--outt", "/out/map"]),
        ("analyzer", "command", ["run", "analyser", "--instance", "analyzer"]),
        ("mapper", "command", ["run", "mapper", "--fusion", "average"]),
        ("simulate", "command", ["simulate", "--scene", "square"]),  # --out is required
        ("projector", "healthcheck", ["CMD", "semmap", "health", "projektor"]),
        ("mapper", "healthcheck", ["CMD", "semmap", "health", "mapper", "--timeout", "soon"]),
        ("mapper", "healthcheck", ["CMD-SHELL", "semmap health mapper"]),
    ):
        broken = copy.deepcopy(doc)
        if field == "command":
            broken["services"][service]["command"] = argv
        else:
            broken["services"][service]["healthcheck"]["test"] = argv
        problems = command_problems(broken)
        assert len(problems) == 1 and problems[0].startswith(f"{service}: "), (argv, problems)


def _container_env(s: dict[str, Any]) -> dict[str, str]:
    """The container's SEMMAP_* environment, with the image's paths mapped to this checkout."""
    env = {k: str(v) for k, v in (s.get("environment") or {}).items()}
    # deploy/Dockerfile copies deploy/zenoh to /etc/semmap/zenoh (test_deploy_image.py checks it)
    for k, v in env.items():
        if v.startswith("/etc/semmap/zenoh/"):
            env[k] = str(ROOT / "deploy" / "zenoh" / v.removeprefix("/etc/semmap/zenoh/"))
    return env


def test_every_service_builds_its_settings_and_its_zenoh_session_from_its_environment() -> None:
    doc = load()
    for name, s in semmap_services(doc).items():
        env = _container_env(s)
        assert env_problems(env) == [], name
        built = build_command(s["command"], env)
        if built.args.command != "run":
            continue
        assert built.bus.mode == "client", name
        assert Path(built.bus.zenoh_config).name == "client.json5", name
        probe = build_command(s["healthcheck"]["test"][2:], env)
        assert probe.bus.mode == "client" and probe.bus.zenoh_config == built.bus.zenoh_config, name


def test_a_misspelt_or_refused_setting_in_an_environment_is_found() -> None:
    assert env_problems({"SEMMAP_MODE": "client", "SEMMAP_ANALYZER_LOSSLES": "1"}) != []
    assert env_problems({"SEMMAP_ANALYSER_BF16": "off"}) != []  # the loader would ignore it silently
    assert env_problems({"SEMMAP_MODE": "broker"}) != []
    assert env_problems({"SEMMAP_ANALYZER_BF16": "sometimes"}) != []
    assert env_problems({"SEMMAP_MODE": "client", "SEMMAP_ANALYZER_BF16": "off", "PATH": "/bin"}) == []


def _flag(argv: list[str], flag: str) -> str | None:
    return argv[argv.index(flag) + 1] if flag in argv else None


def test_the_stack_is_wired_as_the_issue_asks() -> None:
    doc = load()
    services = doc["services"]
    ours = semmap_services(doc)
    assert set(services) == {"router", "simulate", "mapper", "projector", "analyzer", "groundstation", "replay"}
    assert set(ours) == set(services) - {"router"}

    # one image, built from deploy/Dockerfile
    for s in ours.values():
        assert s["build"] == {"context": ".", "dockerfile": "deploy/Dockerfile"}
    assert (ROOT / "deploy" / "Dockerfile").is_file()

    # a service per container, each with its own instance id, checked by its own healthcheck
    instances = []
    for name, s in ours.items():
        argv = s["command"]
        if argv[0] != "run":
            continue
        assert argv[1] == name
        instances.append(_flag(argv, "--instance"))
        test = s["healthcheck"]["test"]
        assert test[2:4] == ["health", name] and _flag(test, "--instance") == _flag(argv, "--instance"), name
    assert None not in instances and len(set(instances)) == len(instances)
    assert "--lossless" not in services["analyzer"]["command"]  # live

    # dependencies exist, and their conditions can be met
    for name, s in services.items():
        for dep, how in (s.get("depends_on") or {}).items():
            assert dep in services, (name, dep)
            if how["condition"] == "service_healthy":
                assert "healthcheck" in services[dep], (name, dep)
            if how["condition"] == "service_completed_successfully":
                assert services[dep].get("restart") == "no", (name, dep)
    assert services["replay"]["depends_on"]["simulate"]["condition"] == "service_completed_successfully"

    # the bundle that simulate writes is the one the replay, the projector, the analyzer (its clock
    # offset) and the ground station read
    bundle = _flag(services["simulate"]["command"], "--out")
    for name in ("replay", "projector", "analyzer", "groundstation"):
        assert _flag(ours[name]["command"], "--bundle") == bundle, name
        assert "data:/data:ro" in ours[name]["volumes"], name

    # outputs in the shared named volume
    declared = set(doc["volumes"])
    for name in ("mapper", "groundstation"):
        out = _flag(ours[name]["command"], "--out")
        assert out is not None and out.startswith("/out/"), name
        assert "out:/out" in ours[name]["volumes"], name
    for s in services.values():
        for v in s.get("volumes", []):
            source = v.split(":")[0]
            if source.startswith("."):
                assert (ROOT / source).exists(), v
            else:
                assert source in declared, v


def test_the_router_is_zenohd_of_the_services_zenoh_line_with_deploy_router_json5() -> None:
    router = load()["services"]["router"]
    image, _, tag = router["image"].partition(":")
    assert image == "eclipse/zenoh"
    pinned = re.search(r"^eclipse-zenoh==(\S+)$", (ROOT / "deploy" / "constraints.txt").read_text(), re.M)
    assert pinned is not None
    # one Zenoh 1.x minor line: the router image and the Python package the image installs
    assert tag.split(".")[:2] == pinned.group(1).split(".")[:2], (tag, pinned.group(1))
    assert router["command"][0] in ("-c", "--config")
    mounted = {v.split(":")[1]: v.split(":")[0] for v in router["volumes"]}
    assert mounted[router["command"][1]] == "./deploy/zenoh/router.json5"
    assert "7447:7447" in router["ports"]
