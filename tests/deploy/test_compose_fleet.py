"""deploy/docker-compose.fleet.yml runs what the launcher runs, sharded as documented.

Statically, as ``test_compose.py`` does for the single-drone file (same YAML-subset parser): every SLAM
command is the launcher's for its drone, every mapper / planner replica's is the launcher's with the
replica's own instance name plus ``--fleet.shard`` (and, for a planner, a goals folder of its own); each
service command parses with its service's own config class; the drone routers connect to the ground
router by its service name, with the Zenoh configs exactly as ``vgf router`` builds them. One
integration test starts the three routers from the shipped configs and checks that data and liveliness
tokens cross the mesh (the drones' clients notice a replica's token go).
"""

from __future__ import annotations

import json
import threading
from collections import Counter
from pathlib import PurePosixPath

import pytest
import zenoh

from common.configcli import config_from_dict, load_config_file, parse_config
from proto.keys import alive_key
from proto.limits import TRANSPORT_MAX_MESSAGE_BYTES
from services.cli import RouterCommand
from services.launcher import LauncherConfig, service_argv
from services.mapper.config import MapperConfig
from services.planner.config import PlannerConfig
from services.runtime.config import RX_MAX_MESSAGE_KEY
from services.runtime.ownership import rendezvous_owner
from services.runtime.router import config_endpoints, router_config
from services.slam.config import SlamNodeConfig
from tests.conftest import ROOT, get_free_port, wait_until
from tests.deploy.test_compose import parse_yaml_subset

DEPLOY = ROOT / "deploy"
FLEET_FILE = DEPLOY / "docker-compose.fleet.yml"
ZENOH_IN_IMAGE = "/etc/vgf/zenoh/"  # the Dockerfile copies deploy/zenoh there
WORKDIR = PurePosixPath("/opt/vgf")  # the image's WORKDIR: relative paths in commands start there
FLEET_OPTIONS = ["--fleet.shard"]
"""What every replica adds to the launcher's command (deploy/README.md, "Fleet")."""
FLEET_MAY_ADD = {"--fleet.assign", "--fleet.handoff-timeout-s"}
"""Options a replica may add after those (the same on every replica of a service: see the tests)."""
CONFIGS = {"slam": SlamNodeConfig, "mapper": MapperConfig, "planner": PlannerConfig}


@pytest.fixture(scope="module")
def fleet() -> dict:
    return parse_yaml_subset(FLEET_FILE.read_text())


@pytest.fixture(scope="module")
def launch() -> LauncherConfig:
    return config_from_dict(LauncherConfig, load_config_file(DEPLOY / "vgf.toml"))


def _kind(svc: dict) -> str:
    """``router`` or the service a compose service runs."""
    cmd = svc["command"]
    assert cmd[:1] == ["vgf"], f"runs {cmd[:1]}, not the vgf command"
    return cmd[1]


def _of(fleet: dict, kind: str) -> dict[str, dict]:
    return {n: s for n, s in fleet["services"].items() if _kind(s) == kind}


def _parsed(svc: dict):
    """The service's config as the service itself parses its command line."""
    cmd = svc["command"]
    return parse_config(CONFIGS[cmd[1]], cmd[2:], prog=f"vgf {cmd[1]}")


def _host(endpoint: str) -> str:
    return endpoint.split("/", 1)[1].rsplit(":", 1)[0]


def _local(path: str):
    assert path.startswith(ZENOH_IN_IMAGE), path
    return DEPLOY / "zenoh" / path.removeprefix(ZENOH_IN_IMAGE)


def _router_conf(svc: dict) -> tuple[RouterCommand, zenoh.Config]:
    """The router's command and the zenoh.Config ``vgf router`` builds from it (file from deploy/zenoh)."""
    args = parse_config(RouterCommand, svc["command"][2:], prog="vgf router")
    assert args.zenoh_config, "every fleet router runs a shipped config"
    return args, router_config(args.listen or None, args.connect or None, str(_local(args.zenoh_config)))


def _ground(fleet: dict) -> str:
    """The one router that connects to no other: the ground router."""
    roots = [
        n
        for n, s in _of(fleet, "router").items()
        if not config_endpoints(_router_conf(s)[1], "connect/endpoints")
    ]
    assert len(roots) == 1, f"one ground router expected, got {roots}"
    return roots[0]


def test_the_fleet_file_is_its_own_project_with_a_profile_per_site(fleet):
    assert fleet["name"] == "vgf-fleet"  # network and volume apart from docker-compose.yml's
    services = fleet["services"]
    kinds = Counter(_kind(s) for s in services.values())
    # at least the documented layout (more replicas or drones may be added): one router per drone + ground
    assert set(kinds) == {"router", "slam", "mapper", "planner"}
    assert kinds["slam"] >= 2 and kinds["mapper"] >= 2 and kinds["planner"] >= 2
    assert kinds["router"] == kinds["slam"] + 1
    documented = {"drone1", "drone2", "slam-d1", "slam-d2", "mapper-a", "mapper-b", "planner-a", "planner-b"}
    assert documented | {_ground(fleet)} <= set(services)
    # every service in `fleet` (one host) and in its site's profile: fleet-<drone> for a drone's router
    # and SLAM, fleet-ground for the ground router and the replicas
    site = {}
    for name, svc in _of(fleet, "slam").items():
        cfg = _parsed(svc)
        site[name] = site[_host(cfg.runtime.connect[0])] = f"fleet-{cfg.runtime.drone_id}"
    for name, svc in services.items():
        assert svc["image"] == "vgfnav:latest" and svc["restart"] == "unless-stopped", name
        assert svc["profiles"] == ["fleet", site.get(name, "fleet-ground")], name


def test_every_fleet_service_command_is_the_launchers_plus_the_fleet_options(fleet, launch):
    for name, svc in fleet["services"].items():
        cmd, kind = svc["command"], _kind(svc)
        if kind == "router":
            continue
        cfg = _parsed(svc)  # and the service accepts every option
        endpoint = cfg.runtime.connect[0]
        if kind == "slam":  # the launcher's SLAM of that drone, joined to its drone router
            expected = service_argv(
                LauncherConfig(**{**launch.__dict__, "endpoint": endpoint, "drone": cfg.runtime.drone_id}),
                kind,
            )
        else:
            instance = cfg.runtime.instance
            extra = [*getattr(launch, kind), *FLEET_OPTIONS]
            if kind == "planner":  # a goals folder of its own, where the launcher puts --state-dir
                extra = ["--state-dir", f"{launch.state_dir}/{instance}", *extra]
            expected = service_argv(
                LauncherConfig(**{**launch.__dict__, "endpoint": endpoint, kind: extra}), kind
            )
            at = expected.index("--runtime.instance") + 1
            assert expected[at] == kind  # the launcher's one instance, renamed per replica
            expected[at] = instance
            rest = cmd[len(expected) :]  # pins and the handoff timeout may follow
            assert {a for a in rest if a.startswith("--")} <= FLEET_MAY_ADD, f"{name}: {rest}"
            cmd = cmd[: len(expected)]
        assert cmd == expected, f"{name}: compose runs\n{cmd}\nthe launcher (+ fleet) runs\n{expected}"


def test_replicas_have_distinct_instances_and_shard_the_fleet(fleet):
    services = {n: s for n, s in fleet["services"].items() if _kind(s) != "router"}
    instances = {n: _parsed(s).runtime.instance for n, s in services.items()}
    # the instance is the compose service name: `--fleet.assign d1=mapper-a`, `docker compose logs mapper-a`
    assert instances == {n: n for n in services}
    assert len(set(instances.values())) == len(instances)
    for kind in ("mapper", "planner"):
        replicas = _of(fleet, kind)
        assert len(replicas) >= 2, kind
        for name, svc in replicas.items():
            cfg = _parsed(svc)
            assert cfg.fleet.shard, f"{name}: no --fleet.shard (it would serve every drone)"
            assert cfg.runtime.mode == "client" and not cfg.runtime.drone_id, name
        # every replica computes the owners alone: the same pins and timeout on each, or they disagree
        fleets = {
            (tuple(sorted(_parsed(s).fleet.assign)), _parsed(s).fleet.handoff_timeout_s)
            for s in replicas.values()
        }
        assert len(fleets) == 1, f"{kind} replicas differ in --fleet.assign / --fleet.handoff-timeout-s"
        for drone, instance in _parsed(next(iter(replicas.values()))).fleet.assignments().items():
            assert instance in replicas, f"--fleet.assign {drone}={instance}: no such {kind} replica"
    for name, svc in _of(fleet, "slam").items():
        assert not any(a.startswith("--fleet.") for a in svc["command"]), f"{name}: a SLAM serves one drone"


def test_with_every_replica_alive_each_serves_a_drone(fleet):
    """The file's drones are spread: the hash (and the pins) leave no replica idle while there are drones
    enough (with this file's two drones the hash alone gives both to mapper-b: hence its pin)."""
    drones = [_parsed(s).runtime.drone_id for s in _of(fleet, "slam").values()]
    for kind in ("mapper", "planner"):
        replicas = _of(fleet, kind)
        assign = _parsed(next(iter(replicas.values()))).fleet.assignments()
        owners = {d: rendezvous_owner(d, replicas, assign) for d in drones}
        assert set(owners.values()) == set(replicas) or len(drones) < len(replicas), (kind, owners)


def _state_volume(svc: dict, state_dir: str) -> str | None:
    """The named volume ``state_dir`` (relative to the WORKDIR) lies in, or None."""
    path = WORKDIR / state_dir
    for spec in svc.get("volumes", []):
        source, target = spec.split(":")[:2]
        if path.is_relative_to(target):
            return source
    return None


def test_mappers_share_one_state_volume_and_planners_do_not_share_a_goals_folder(fleet):
    mappers = {n: _parsed(s).state_dir for n, s in _of(fleet, "mapper").items()}
    planners = {n: _parsed(s).state_dir for n, s in _of(fleet, "planner").items()}
    # a new owner loads the map of a drone whose owner died: the same folder, on one shared volume
    assert len(set(mappers.values())) == 1 and all(mappers.values()), mappers
    volumes = {_state_volume(fleet["services"][n], d) for n, d in mappers.items()}
    assert len(volumes) == 1 and None not in volumes and next(iter(volumes)) in fleet["volumes"], volumes
    # one goals.json per folder: never two planners (nor a planner and the mappers) in one folder
    used = [d for d in planners.values() if d]
    assert len(used) == len(set(used)), planners
    for d in used:
        for m in mappers.values():
            assert not (PurePosixPath(d).is_relative_to(m) or PurePosixPath(m).is_relative_to(d)), (d, m)
    for name, d in planners.items():
        if d:  # a folder that survives a restart: on a volume
            assert _state_volume(fleet["services"][name], d) in fleet["volumes"], name


def test_each_slam_serves_a_distinct_drone_through_its_own_drone_router(fleet):
    routers = _of(fleet, "router")
    ground = _ground(fleet)
    drones, via = [], []
    for name, svc in _of(fleet, "slam").items():
        cfg = _parsed(svc)
        drones.append(cfg.runtime.drone_id)
        host = _host(cfg.runtime.connect[0])
        assert host in routers and host != ground, f"{name}: joins {host!r}, not a drone router"
        assert svc["depends_on"] == [host] and svc["profiles"] == routers[host]["profiles"], name
        via.append(host)
    assert {"d1", "d2"} <= set(drones) and len(set(drones)) == len(drones), drones
    assert len(set(via)) == len(via) == len(routers) - 1  # one drone router per SLAM, none idle


def test_drone_routers_connect_to_the_ground_router_by_its_service_name(fleet):
    ground = _ground(fleet)
    assert ground == "ground"  # the name deploy/zenoh/drone.json5 connects to
    gsvc = fleet["services"][ground]
    _, gconf = _router_conf(gsvc)
    port = int(gsvc["ports"][0].split(":")[1])
    assert config_endpoints(gconf, "listen/endpoints") == [f"tcp/0.0.0.0:{port}"]
    for name, svc in _of(fleet, "router").items():
        if name == ground:
            continue
        _, conf = _router_conf(svc)
        assert config_endpoints(conf, "connect/endpoints") == [f"tcp/{ground}:{port}"], name
        # reachable from its SLAM container on the compose network
        assert config_endpoints(conf, "listen/endpoints") == ["tcp/0.0.0.0:7447"], name
    # the replicas join the ground router, by name too
    for kind in ("mapper", "planner"):
        for name, svc in _of(fleet, kind).items():
            assert _parsed(svc).runtime.connect == [f"tcp/{ground}:{port}"], name
            assert svc["depends_on"] == [ground] and svc["profiles"] == gsvc["profiles"], name


def _referenced_configs(fleet: dict) -> list[str]:
    out = []
    for svc in fleet["services"].values():
        cmd = svc["command"]
        out += [cmd[i + 1] for i, a in enumerate(cmd) if a in ("--zenoh-config", "--runtime.zenoh-config")]
    return sorted(set(out))


def test_every_referenced_zenoh_config_exists_and_loads(fleet):
    refs = _referenced_configs(fleet)
    assert refs, "the routers run shipped configs"
    for ref in refs:
        path = _local(ref)
        assert path.is_file(), ref
        conf = zenoh.Config.from_file(str(path))
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False, ref
        assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False, ref
        assert json.loads(conf.get_json(RX_MAX_MESSAGE_KEY)) == TRANSPORT_MAX_MESSAGE_BYTES, ref
        assert json.loads(conf.get_json("transport/unicast/lowlatency")) is False, ref


def _client(port: int) -> zenoh.Session:
    """A service's session on a router of the mesh (deploy/zenoh/service.json5, pointed at ``port``)."""
    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "service.json5"))
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return zenoh.open(conf)


@pytest.mark.integration
def test_the_shipped_router_configs_mesh_drones_and_ground(fleet):
    """The fleet's three routers, each built from its compose command, on loopback ports instead of the
    compose network's: a pose of each drone reaches the ground, a ground reply reaches the drone, and a
    drone's client sees the replicas' tokens appear and one go when that replica's session closes."""
    routers = _of(fleet, "router")
    ground = _ground(fleet)
    ports = {name: get_free_port() for name in routers}
    sessions: list[zenoh.Session] = []
    try:
        for name in [ground, *sorted(set(routers) - {ground})]:  # the ground first, as in the file
            args, conf = _router_conf(routers[name])
            conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{ports[name]}"]))
            if name != ground:
                assert args.connect == [] and config_endpoints(conf, "connect/endpoints") == [
                    f"tcp/{ground}:7447"
                ]
                conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{ports[ground]}"]))
            sessions.append(zenoh.open(conf))
        drone_routers = {
            _parsed(s).runtime.drone_id: _host(_parsed(s).runtime.connect[0])
            for s in _of(fleet, "slam").values()
        }
        on_ground = _client(ports[ground])
        on_drone = {d: _client(ports[r]) for d, r in drone_routers.items()}
        sessions += [on_ground, *on_drone.values()]
        lock = threading.Lock()
        poses: set[str] = set()
        paths: set[str] = set()
        alive: dict[str, bool] = {}

        def on_pose(s: zenoh.Sample) -> None:
            with lock:
                poses.add(str(s.key_expr))

        def on_path(s: zenoh.Sample) -> None:
            with lock:
                paths.add(str(s.key_expr))

        def on_token(s: zenoh.Sample) -> None:
            with lock:
                alive[str(s.key_expr)] = s.kind == zenoh.SampleKind.PUT

        subs = [on_ground.declare_subscriber("vgf/*/pose", on_pose)]
        subs += [sess.declare_subscriber(f"vgf/{d}/plan/path", on_path) for d, sess in on_drone.items()]
        watcher = on_drone["d1"].liveliness().declare_subscriber("vgf/alive/mapper/*", on_token, history=True)
        replicas = {n: _client(ports[ground]) for n in _of(fleet, "mapper")}
        sessions += replicas.values()
        tokens = [r.liveliness().declare_token(alive_key("mapper", n)) for n, r in replicas.items()]
        keys = {alive_key("mapper", n) for n in replicas}
        assert wait_until(lambda: {k for k, up in dict(alive).items() if up} == keys, 20.0), alive

        def both_ways() -> bool:
            for d, sess in on_drone.items():
                sess.put(f"vgf/{d}/pose", b"p")
                on_ground.put(f"vgf/{d}/plan/path", b"q")
            with lock:
                return poses == {f"vgf/{d}/pose" for d in on_drone} and paths == {
                    f"vgf/{d}/plan/path" for d in on_drone
                }

        assert wait_until(both_ways, 20.0, poll=0.1), (poses, paths)
        # a replica dies: its token goes, and a drone's client (which re-sends its prior and goal) sees it
        gone = sorted(replicas)[0]
        replicas[gone].close()
        assert wait_until(lambda: alive.get(alive_key("mapper", gone)) is False, 20.0), alive
        assert alive[alive_key("mapper", sorted(replicas)[1])] is True
        del subs, watcher, tokens
    finally:
        for s in reversed(sessions):
            if not s.is_closed():
                s.close()
