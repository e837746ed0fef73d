"""Faults with real processes: the launcher restarts a SIGKILLed router and a SIGKILLed service.

Each test starts the stack through :class:`services.launcher.Launcher` (``vgf up``'s machinery, with
its supervisor: ``restart = true``, the default) on a free localhost port, kills a process with SIGKILL
behind the launcher's back (as a crash would), and checks that the launcher brings it back and that the
services work again:

* the router: the launcher restarts it on the same endpoint; the services are *not* restarted, their
  Zenoh client sessions reconnect by themselves (liveliness tokens back, the status queryables answer,
  a Frame gives Keypoints from SLAM, a Goal on a small synthetic prior gives a Path from the planner);
* a service: the launcher restarts it (a new pid, its token back, its restart counted).
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from proto import (
    Frame,
    Goal,
    HeightMap,
    Intrinsics,
    Keypoints,
    Path,
    Pose,
    decode,
    encode,
    encode_image,
    keys,
)
from services.launcher import Launcher, LauncherConfig
from services.runtime.config import open_session
from tests.conftest import client_config, get_free_port, wait_until
from tests.integration.models import LOOP_MAPPER_ARGS

pytestmark = pytest.mark.integration

DRONE = "d1"
ALTITUDE = 20.0


def fault_config(tmp_path, services: list[str], model: str | None = None, **kw) -> LauncherConfig:
    return LauncherConfig(
        endpoint=f"tcp/127.0.0.1:{get_free_port()}",
        drone=DRONE,
        services=services,
        log_dir=str(tmp_path / "logs"),
        mapper=["--model", model, *LOOP_MAPPER_ARGS] if model else [],
        planner=["--costmap.flight-altitude", f"{ALTITUDE:g}"],
        ready_timeout_s=60.0,
        stop_timeout_s=3.0,
        **({"restart_backoff_s": 0.2} | kw),
    )


@pytest.fixture
def launcher_factory() -> Iterator[Callable[[LauncherConfig], Launcher]]:
    made: list[Launcher] = []

    def make(cfg: LauncherConfig) -> Launcher:
        launcher = Launcher(cfg)
        made.append(launcher)
        launcher.start()
        return launcher

    yield make
    for launcher in made:
        launcher.stop()


def logs(launcher: Launcher) -> str:
    return "\n".join(f"--- {n}.log ---\n{ch.log_tail(2000)}" for n, ch in launcher.children.items())


class Client:
    """The test's own Zenoh client session: puts messages, collects the decoded replies by key."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(client_config(endpoint, "faulttest", "ft0", DRONE))
        self.got: dict[str, list] = {}
        self._lock = threading.Lock()
        self._subs: list = []

    def collect(self, key: str, msg_type: type) -> None:
        self.got[key] = []

        def on_sample(sample) -> None:
            msg = decode(sample.payload.to_bytes(), msg_type)
            with self._lock:
                self.got[key].append(msg)

        self._subs.append(self.session.declare_subscriber(key, on_sample))

    def received(self, key: str) -> list:
        with self._lock:
            return list(self.got[key])

    def put(self, key: str, msg) -> None:
        self.session.put(key, encode(msg))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


def textured_frame(seq: int) -> Frame:
    """A 224 x 224 random texture seen from a camera sliding sideways (ORB finds corners in it)."""
    n = 224
    rgb = np.random.default_rng(7).integers(0, 256, (n // 8, n // 8, 3), dtype=np.uint8)
    rgb = np.repeat(np.repeat(rgb, 8, axis=0), 8, axis=1)
    rgb = np.roll(rgb, 2 * seq, axis=1)
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down (a z-up world, as SLAM requires)
    pose[:3, 3] = (0.2 * seq, 0.0, 20.0)
    return Frame(
        drone_id=DRONE,
        seq=seq,
        image=encode_image(rgb, "png"),
        intrinsics=Intrinsics(fx=200.0, fy=200.0, cx=n / 2, cy=n / 2),
        world_T_camera=pose,
    )


def flat_prior(n: int = 24, res: float = 2.0) -> HeightMap:
    heights = np.zeros((n, n), np.float32)
    return HeightMap(
        drone_id=DRONE,
        version=0,
        x0=0.0,
        y0=0.0,
        res=res,
        heights=heights,
        confidence=np.ones_like(heights),
        prior_id=1,
    )


def test_router_killed_is_restarted_and_the_services_reconnect(tmp_path, stand_in_model, launcher_factory):
    launcher = launcher_factory(fault_config(tmp_path, ["slam", "mapper", "planner"], str(stand_in_model)))
    services = list(launcher.cfg.services)
    service_pids = {s: launcher.children[s].pid for s in services}
    router = launcher.children["router"]
    old_router_pid = router.pid

    t_kill = time.monotonic()
    os.kill(old_router_pid, signal.SIGKILL)
    # the launcher restarts the router on the same endpoint, and the services' tokens come back by themselves
    assert wait_until(lambda: router.restarts == 1 and router.running, timeout=15), logs(launcher)
    assert router.pid != old_router_pid
    assert wait_until(lambda: launcher.router_recoveries_s, timeout=20), logs(launcher)
    launcher.wait_alive(services, timeout=5)
    back_after = time.monotonic() - t_kill
    assert launcher.failure is None
    # the services were not restarted: the same processes reconnected
    assert {s: launcher.children[s].pid for s in services} == service_pids
    assert all(launcher.children[s].restarts == 0 for s in services)
    # their status queryables answer again
    assert wait_until(lambda: len(launcher.status(1.0)) == len(services), timeout=10, poll=0.2), logs(
        launcher
    )

    client = Client(launcher.cfg.endpoint)
    try:
        kp_key, path_key = keys.keypoints_key(DRONE), keys.path_key(DRONE)
        client.collect(kp_key, Keypoints)
        client.collect(path_key, Path)
        # SLAM: frames put after the restart give keypoints (re-sent until the route is up)
        seq = 0
        deadline = time.monotonic() + 15
        while not client.received(kp_key):
            assert time.monotonic() < deadline, "no keypoints after the router restart\n" + logs(launcher)
            seq += 1
            client.put(keys.frame_key(DRONE), textured_frame(seq))
            time.sleep(0.2)
        assert all(k.drone_id == DRONE and 1 <= k.frame_seq <= seq for k in client.received(kp_key))
        # the planner: a prior, a pose and a goal give a path
        prior = flat_prior()
        goal = Goal(drone_id=DRONE, goal_id=42, x=40.0, y=40.0, z=ALTITUDE)
        deadline = time.monotonic() + 15
        while not [p for p in client.received(path_key) if p.goal_id == 42 and p.status == "ok"]:
            assert time.monotonic() < deadline, (
                f"no path after the router restart: {client.received(path_key)}\n{logs(launcher)}"
            )
            client.put(keys.prior_key(DRONE), prior)
            client.put(keys.pose_key(DRONE), Pose(drone_id=DRONE, seq=1, x=5.0, y=5.0, z=ALTITUDE, yaw=0.0))
            client.put(keys.goal_key(DRONE), goal)
            time.sleep(0.5)
    finally:
        client.close()
    path = [p for p in client.received(path_key) if p.goal_id == 42 and p.status == "ok"][0]
    assert len(path.waypoints) >= 2 and np.isfinite(path.cost)
    print(
        f"router SIGKILL -> restarted, every service token back {launcher.router_recoveries_s[0]:.2f} s "
        f"after the launcher saw the exit ({back_after:.2f} s after the kill)"
    )


def test_killed_service_is_restarted_and_counted(tmp_path, launcher_factory):
    launcher = launcher_factory(fault_config(tmp_path, ["slam", "planner"]))
    planner = launcher.children["planner"]
    old_pid = planner.pid
    os.kill(old_pid, signal.SIGKILL)
    assert wait_until(lambda: planner.restarts == 1, timeout=15), logs(launcher)
    assert planner.pid != old_pid and planner.starts == 2
    launcher.wait_alive(["planner"], timeout=30)  # its token is back
    assert wait_until(
        lambda: any(st.service == "planner" for st in launcher.status(1.0)), timeout=10, poll=0.2
    )
    # the other service and the router were left alone
    assert launcher.children["slam"].restarts == 0 and launcher.children["router"].restarts == 0
    assert launcher.failure is None
    table = launcher.status_table(1.0)
    line = next(x for x in table.splitlines() if x.startswith("planner "))
    assert line.split()[2:5] == ["running", "yes", "1"], table


def test_a_service_that_keeps_dying_is_given_up_loudly(tmp_path, launcher_factory):
    cfg = fault_config(tmp_path, ["planner"], max_restarts=2, restart_backoff_s=0.05)
    launcher = launcher_factory(cfg)
    planner = launcher.children["planner"]
    for n in range(3):
        assert wait_until(lambda: planner.running, timeout=20)
        os.kill(planner.pid, signal.SIGKILL)
        assert wait_until(lambda n=n: planner.restarts == n + 1 or launcher.failure is not None, timeout=15)
    assert wait_until(lambda: launcher.failure is not None, timeout=10), logs(launcher)
    assert "planner" in launcher.failure and "2 restarts" in launcher.failure
    assert planner.restarts == 2 and not planner.running and not launcher.supervising


def test_killed_planner_and_mapper_recover_goal_and_map_from_their_state_dirs(
    tmp_path, stand_in_model, launcher_factory
):
    """The planner SIGKILLed: its goal comes back from its state dir and its map from the mapper's
    ``map/height``, with no help from the client (which only keeps sending poses). The mapper
    SIGKILLed: its map comes back from its state dir under a higher epoch, the version not below
    the saved one."""
    from proto import MapInfo

    cfg = fault_config(
        tmp_path, ["mapper", "planner"], str(stand_in_model), state_dir=str(tmp_path / "state")
    )
    cfg.mapper.extend(["--save-interval-s", "0.5"])
    launcher = launcher_factory(cfg)
    client = Client(launcher.cfg.endpoint)
    try:
        path_key, info_key = keys.path_key(DRONE), keys.info_key(DRONE)
        client.collect(path_key, Path)
        client.collect(info_key, MapInfo)
        prior = flat_prior(40)
        prior.heights[:, 20] = 30.0  # a wall with a gap: the plan is no straight line
        prior.heights[30:, 20] = 0.0
        pose = Pose(drone_id=DRONE, seq=1, x=5.0, y=5.0, z=ALTITUDE, yaw=0.0)
        goal = Goal(drone_id=DRONE, goal_id=3, x=75.0, y=5.0, z=ALTITUDE)

        def confirmed() -> bool:  # re-sent until the mapper and the planner confirm them
            client.put(keys.prior_key(DRONE), prior)
            client.put(keys.pose_key(DRONE), pose)
            client.put(keys.goal_key(DRONE), goal)
            ok_info = any(i.prior_id == 1 for i in client.received(info_key))
            return ok_info and any(p.goal_id == 3 and p.status == "ok" for p in client.received(path_key))

        assert wait_until(confirmed, timeout=30, poll=0.5), "prior and goal confirmed"
        first = [p for p in client.received(path_key) if p.status == "ok"][-1]
        time.sleep(1.5)  # a save interval: the map (and the goal) are on disk
        os.kill(launcher.children["planner"].pid, signal.SIGKILL)
        n = len(client.received(path_key))
        seq = 2

        def replanned() -> bool:  # only poses from the client, as a flying drone sends them
            nonlocal seq
            seq += 1
            client.put(keys.pose_key(DRONE), Pose(drone_id=DRONE, seq=seq, x=5.0, y=5.0, z=ALTITUDE, yaw=0.0))
            return any(p.status == "ok" and p.plan_seq == 1 for p in client.received(path_key)[n:])

        assert wait_until(replanned, timeout=60, poll=0.2), "a plan from the restarted planner"
        again = [p for p in client.received(path_key)[n:] if p.status == "ok"][0]
        assert again.goal_id == 3 and again.cost == pytest.approx(first.cost)  # same goal, same map

        info_before = max(client.received(info_key), key=lambda i: (i.epoch, i.version))
        os.kill(launcher.children["mapper"].pid, signal.SIGKILL)
        time.sleep(0.5)
        mapper_back = lambda: launcher.children["mapper"].running and launcher.is_alive("mapper")  # noqa: E731
        assert wait_until(mapper_back, timeout=60), "the mapper back"
        replies: list = []

        def answered() -> bool:
            replies[:] = [
                decode(r.ok.payload.to_bytes(), MapInfo)
                for r in client.session.get(info_key, timeout=2.0)
                if r.ok is not None
            ]
            return bool(replies) and replies[0].state == "mapping"

        assert wait_until(answered, timeout=30, poll=0.2), "map/info from the restarted mapper"
        info = replies[0]
        assert info.prior_id == 1 and info.epoch > info_before.epoch
        assert (info.epoch, info.version) > (info_before.epoch, info_before.version)
        assert info.version >= info_before.version
    except AssertionError:
        print(logs(launcher))
        raise
    finally:
        client.close()


def test_router_killed_mid_flight_the_drone_still_reaches_the_goal(
    tmp_path, stand_in_model, launcher_factory, short_episode
):
    """A flying drone (the simulated one, with its own client session) loses the router for the time
    the launcher takes to restart it: the drone flies on, its session and the services' reconnect, and
    tiles and paths flow again; it reaches the goal."""
    from pipeline.drone import LiveDrone, LiveDroneConfig, drone_runtime

    city, ep = short_episode
    launcher = launcher_factory(fault_config(tmp_path, ["slam", "mapper", "planner"], str(stand_in_model)))
    router = launcher.children["router"]
    cfg = LiveDroneConfig(
        runtime=drone_runtime(DRONE, launcher.cfg.endpoint), altitude=ep.altitude, wait_s=60.0
    )
    box: dict = {}
    with LiveDrone(cfg, city=city, episode=ep) as drone:
        t = threading.Thread(target=lambda: box.update(drone.fly()), daemon=True)
        t.start()
        assert wait_until(lambda: drone.counters["frames"] >= 30 or not t.is_alive(), timeout=90, poll=0.05)
        assert t.is_alive(), box  # still flying when the router goes
        os.kill(router.pid, signal.SIGKILL)
        killed_at = time.time()
        t.join(240)
        assert not t.is_alive(), drone.counters
    assert router.restarts == 1, logs(launcher)
    assert box["outcome"] == "success", f"{box}\n{logs(launcher)}"
    assert [p for p in drone.path_log if p[0] > killed_at + 0.5], "no path after the router restart"
    assert [tl for tl in drone.tile_log if tl[0] > killed_at + 0.5], "no tile after the router restart"
