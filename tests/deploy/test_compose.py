"""The compose file runs what the launcher runs, and its profiles split drone and ground as documented.

PyYAML is not a dependency, so the compose file is read with a small parser of the YAML subset it is
written in (block mappings, ``key: value`` scalars, JSON-style flow lists and ``{}``), and the parser
itself is checked on a snippet.
"""

from __future__ import annotations

import json
import re
import tomllib

import pytest

from common.configcli import config_from_dict, load_config_file
from services.launcher import SERVICES, LauncherConfig, service_argv
from tests.conftest import ROOT

DEPLOY = ROOT / "deploy"


def _scalar(text: str):
    text = text.strip()
    if text == "":
        return None
    if text[0] in "[{":
        return json.loads(text)
    if text[0] in "\"'":
        return text[1:-1]
    if re.fullmatch(r"-?\d+", text):
        return int(text)
    return {"true": True, "false": False, "null": None}.get(text, text)


def parse_yaml_subset(text: str) -> dict:
    """Block mappings by indentation, scalars and flow (JSON) values; comments and blank lines ignored."""
    root: dict = {}
    stack: list[tuple[int, dict]] = [(-1, root)]
    for raw in text.splitlines():
        line = raw.split(" #", 1)[0].rstrip() if not raw.lstrip().startswith("#") else ""
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip(" "))
        key, sep, rest = line.strip().partition(":")
        if not sep:
            raise ValueError(f"unsupported YAML line: {raw!r}")
        while stack[-1][0] >= indent:
            stack.pop()
        parent = stack[-1][1]
        if rest.strip() == "":
            parent[key] = {}
            stack.append((indent, parent[key]))
        else:
            parent[key] = _scalar(rest)
    return root


def test_parser_reads_the_subset():
    doc = parse_yaml_subset('a:\n  b: ["x", "y"]  # c\n  c: 3\n# top\nd:\n  e: {}\nf: "g"\n')
    assert doc == {"a": {"b": ["x", "y"], "c": 3}, "d": {"e": {}}, "f": "g"}


@pytest.fixture(scope="module")
def compose() -> dict:
    return parse_yaml_subset((DEPLOY / "docker-compose.yml").read_text())


def _opt(argv: list[str], name: str) -> str:
    return argv[argv.index(name) + 1]


def test_every_service_command_is_the_launchers(compose):
    launch = config_from_dict(LauncherConfig, load_config_file(DEPLOY / "vgf.toml"))
    seen = set()
    for name, svc in compose["services"].items():
        cmd = svc["command"]
        assert cmd[0] == "vgf", f"{name}: runs {cmd[0]!r}, not the vgf command"
        if cmd[1] == "router":
            cfg_file = _opt(cmd, "--zenoh-config")
            assert cfg_file.startswith("/etc/vgf/zenoh/")
            assert (DEPLOY / "zenoh" / cfg_file.removeprefix("/etc/vgf/zenoh/")).is_file(), cfg_file
            continue
        assert cmd[1] in SERVICES, f"{name}: unknown service {cmd[1]!r}"
        seen.add(cmd[1])
        # the same config, joined to this network's router
        expected = service_argv(
            LauncherConfig(**{**launch.__dict__, "endpoint": _opt(cmd, "--runtime.connect")}), cmd[1]
        )
        assert cmd == expected, f"{name}: compose runs\n{cmd}\nthe launcher runs\n{expected}"
    assert seen == set(SERVICES)


def test_profiles_split_drone_and_ground(compose):
    services = compose["services"]
    prof = {n: s["profiles"] for n, s in services.items()}
    assert prof["slam"] == ["drone"] and prof["drone"] == ["drone"]
    assert prof["mapper"] == ["ground"] and prof["planner"] == ["ground"] and prof["ground"] == ["ground"]
    # each side's services connect to that side's router, which is a service of the same profile
    for name, s in services.items():
        cmd = s["command"]
        if cmd[1] == "router":
            continue
        host = _opt(cmd, "--runtime.connect").split("/", 1)[1].rsplit(":", 1)[0]
        assert host in services and services[host]["profiles"] == s["profiles"], name
        assert s["depends_on"] == [host]
    # the drone router reaches the ground router by the ground service's name
    drone_cfg = (DEPLOY / "zenoh" / "drone.json5").read_text()
    assert "tcp/ground:7447" in drone_cfg
    assert services["ground"]["ports"] == ["7447:7447"]


def test_dockerfile_installs_the_vgf_command_and_ships_the_configs():
    text = (DEPLOY / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.1[1-9]", text, re.M)
    # the console script `vgf` and the repo-relative model path; the ros2 extra for `vgf ros2` / replay,
    # the slam extra (pycolmap) for the SLAM service's bundle adjustment
    assert "pip install -e '.[ros2,slam]'" in text
    assert "/etc/vgf/zenoh" in text and "COPY models models" in text
    assert "WORKDIR /opt/vgf" in text
    # every package the project installs is copied in before `pip install -e .`
    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    install = text.index("pip install -e '.[ros2,slam]'")
    for pattern in packages["include"]:
        name = pattern.rstrip("*")
        at = text.find(f"COPY {name} {name}")
        assert 0 <= at < install, f"the image does not copy {name}/ before installing"


@pytest.mark.parametrize(
    "name",
    [
        "router.json5",
        "drone.json5",
        "ground.json5",
        "secure/ground.json5",
        "secure/drone.json5",
        "secure/service.json5",
        "secure/viewer.json5",
    ],
)
def test_zenoh_configs_load(name: str):
    import zenoh

    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / name))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/unicast/lowlatency")) is False  # never lowlatency
