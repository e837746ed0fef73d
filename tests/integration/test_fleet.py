"""Mapper instances sharing a fleet over real Zenoh (issue 20): real processes, one router, 6 drones.

Two mappers with ``--fleet.shard`` split the drones by rendezvous hashing; one is killed (SIGKILL) and
its drones move to the other, whose maps continue from the shared state folder ((epoch, version) never
goes back); a third joins and takes its share over from the live owner by the handoff query, with no
drone served by two instances at any status poll.
"""

from __future__ import annotations

import io
import threading
import time
from collections import defaultdict
from contextlib import redirect_stdout

import numpy as np
import pytest

from proto import (
    Frame,
    Goal,
    HeightMap,
    HeightMapTile,
    Intrinsics,
    MapInfo,
    Path,
    Pose,
    Status,
    decode,
    encode,
    encode_image,
    keys,
)
from services import cli
from services.runtime.config import open_session
from services.runtime.ownership import rendezvous_owner
from tests.conftest import client_config, wait_until
from tests.integration.models import identity_vgf_onnx

pytestmark = pytest.mark.integration

A, B, C = "fleet-a", "fleet-b", "fleet-c"
MOVE_BOUND_S = 10.0
"""The stated longest time a killed instance's drone is without an owner (docs/SCALING.md)."""


def pick_drones() -> list[str]:
    """6 drone ids: 3 owned by each of A and B, and at least 2 moving to C when C joins B."""
    cands = [f"d{i}" for i in range(400)]
    on_a = [d for d in cands if rendezvous_owner(d, {A, B}) == A]
    on_b = [d for d in cands if rendezvous_owner(d, {A, B}) == B]
    to_c = lambda d: rendezvous_owner(d, {B, C}) == C  # noqa: E731
    # of A's three, two go to C once A is gone and C joins; of B's, one does
    pick = [d for d in on_a if to_c(d)][:2] + [d for d in on_a if not to_c(d)][:1]
    pick += [d for d in on_b if to_c(d)][:1] + [d for d in on_b if not to_c(d)][:2]
    assert len(pick) == 6
    return pick


def frame(drone: str, seq: int) -> Frame:
    n = 224
    rgb = np.random.default_rng(seq).integers(0, 256, (n, n, 3), dtype=np.uint8)
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
    pose[:3, 3] = (24.0 + 0.1 * (seq % 50), 24.0, 20.0)
    return Frame(
        drone_id=drone,
        seq=seq,
        stamp=time.time(),
        image=encode_image(rgb, "jpeg"),
        intrinsics=Intrinsics(fx=112.0, fy=112.0, cx=111.5, cy=111.5),
        world_T_camera=pose,
        drone_pose=np.array([pose[0, 3], pose[1, 3], 20.0, 0.0]),
    )


def prior(drone: str, n: int = 24) -> HeightMap:
    h = np.zeros((n, n), np.float32)
    return HeightMap(
        drone_id=drone, version=0, x0=0.0, y0=0.0, res=2.0, heights=h, confidence=h + 1, prior_id=5
    )


class Client:
    """The drones' side: priors until confirmed, frames at a steady rate, every tile recorded."""

    def __init__(self, endpoint: str, drones: list[str]) -> None:
        self.session = open_session(client_config(endpoint, "test", "fleet-client"))
        self.drones = drones
        self.lock = threading.Lock()
        self.tiles: dict[str, list[tuple[float, int, int]]] = defaultdict(list)
        self.confirmed: set[str] = set()
        self.stop = threading.Event()
        self.seq = 0
        self.priors_put = 0

        def on_tile(sample) -> None:
            t = decode(sample.payload.to_bytes(), HeightMapTile)
            with self.lock:
                self.tiles[t.drone_id].append((time.monotonic(), t.epoch, t.version))

        def on_info(sample) -> None:
            m = decode(sample.payload.to_bytes(), MapInfo)
            if m.state == "mapping" and m.prior_id == 5:
                with self.lock:
                    self.confirmed.add(m.drone_id)

        def on_alive(sample) -> None:  # a mapper came or went: priors again until confirmed (pipeline.drone)
            with self.lock:
                self.confirmed.clear()

        self.subs = [
            self.session.declare_subscriber("vgf/*/map/update", on_tile),
            self.session.declare_subscriber("vgf/*/map/info", on_info),
            self.session.liveliness().declare_subscriber("vgf/alive/mapper/*", on_alive),
        ]
        self.thread = threading.Thread(target=self._fly, daemon=True)

    def send_priors(self) -> None:
        def done() -> bool:
            with self.lock:
                missing = [d for d in self.drones if d not in self.confirmed]
            for d in missing:
                self.put_prior(d)
            return not missing

        assert wait_until(done, 30, poll=0.5), f"priors not confirmed: {self.confirmed}"

    def put_prior(self, d: str) -> None:
        self.priors_put += 1
        self.session.put(keys.prior_key(d), encode(prior(d)))

    def _fly(self) -> None:
        while not self.stop.wait(0.2):
            if self.seq % 5 == 0:  # every second, the priors no mapper has confirmed since the last change
                with self.lock:
                    missing = [d for d in self.drones if d not in self.confirmed]
                for d in missing:
                    self.put_prior(d)
            self.seq += 1
            for d in self.drones:
                self.session.put(keys.frame_key(d), encode(frame(d, self.seq)))

    def statuses(self, what: str = "drones") -> dict[str, dict[str, int]]:
        """Each mapper's ``Status.drones`` (or its ``counters``)."""
        out = {}
        for reply in self.session.get("vgf/status/mapper/*", timeout=2.0):
            if reply.ok is not None:
                st = decode(reply.ok.payload.to_bytes(), Status)
                out[st.instance] = dict(st.drones or {}) if what == "drones" else dict(st.counters)
        return out

    def tiles_after(self, drone: str, t: float) -> list[tuple[float, int, int]]:
        with self.lock:
            return [x for x in self.tiles[drone] if x[0] > t]

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        for s in self.subs:
            s.undeclare()
        self.session.close()


def start_mapper(spawn, endpoint: str, instance: str, model, state, subscribe: str) -> object:
    return spawn(
        [
            "-m", "services.mapper", "--fleet.subscribe", subscribe,
            "--runtime.mode", "client", "--runtime.connect", endpoint,
            "--runtime.instance", instance, "--fleet.shard", "--model", str(model), "--state-dir", str(state),
            "--save-interval-s", "0.2", "--unpaired-after-s", "0.01", "--fusion.kp-floor", "0",
            "--runtime.log-level", "INFO",
        ],
        ready="ready",
        timeout=60,
    )  # fmt: skip


def assert_disjoint(st: dict[str, dict[str, int]]) -> None:
    seen: dict[str, str] = {}
    for inst, drones in st.items():
        for d in drones:
            assert d not in seen, f"{d} served by {seen[d]} and {inst}: {st}"
            seen[d] = inst


def assert_never_back(tiles: list[tuple[float, int, int]], drone: str) -> None:
    ev = [(e, v) for _, e, v in tiles]
    assert all(a <= b for a, b in zip(ev, ev[1:])), f"{drone}: (epoch, version) went back: {ev}"
    assert ev[-1] > ev[0], f"{drone}: the map never changed: {ev}"


@pytest.mark.parametrize("subscribe", ["all", "owned"])
def test_killed_instance_hands_its_drones_over_and_a_joiner_takes_its_share(
    zenoh_router, spawn, tmp_path, subscribe
):
    model = identity_vgf_onnx(tmp_path / "raise.onnx", raise_m=0.5)
    state = tmp_path / "state"
    drones = pick_drones()
    ma = start_mapper(spawn, zenoh_router, A, model, state, subscribe)
    start_mapper(spawn, zenoh_router, B, model, state, subscribe)
    cl = Client(zenoh_router, drones)
    try:
        cl.send_priors()
        cl.thread.start()
        t0 = time.monotonic()
        assert wait_until(lambda: all(len(cl.tiles_after(d, t0)) >= 3 for d in drones), 30)
        st = cl.statuses()
        assert_disjoint(st)
        assert {d: i for i, ds in st.items() for d in ds} == {d: rendezvous_owner(d, {A, B}) for d in drones}
        time.sleep(0.6)  # two saves of every map

        # --- A dies: its drones move to B, maps from the shared state folder
        of_a = [d for d in drones if rendezvous_owner(d, {A, B}) == A]
        ma.popen.kill()
        t_kill = time.monotonic()
        assert wait_until(lambda: set(cl.statuses().get(B, {})) == set(drones), MOVE_BOUND_S + 5)
        assert wait_until(lambda: all(cl.tiles_after(d, t_kill) for d in of_a), MOVE_BOUND_S + 5)
        moved_s = max(cl.tiles_after(d, t_kill)[0][0] - t_kill for d in of_a)
        assert moved_s < MOVE_BOUND_S, moved_s
        for d in of_a:
            before = [x for x in cl.tiles[d] if x[0] <= t_kill][-1]
            after = cl.tiles_after(d, t_kill)[0]
            assert after[1:] > before[1:], (d, before, after)  # continues above the last tile

        # --- C joins: it takes its share from the live B, never two owners at any status poll
        want = {d: rendezvous_owner(d, {B, C}) for d in drones}
        polls: list[dict[str, dict[str, int]]] = []
        done = threading.Event()

        def poll() -> None:  # from before C starts until the shares settle
            while not done.wait(0.02):
                polls.append(cl.statuses())

        poller = threading.Thread(target=poll, daemon=True)
        poller.start()
        t_join = time.monotonic()
        start_mapper(spawn, zenoh_router, C, model, state, subscribe)
        settled = lambda: polls and {d: i for i, ds in polls[-1].items() for d in ds} == want  # noqa: E731
        assert wait_until(settled, 30, poll=0.1), polls[-1:]
        done.set()
        poller.join(5)
        for st in polls:
            assert_disjoint(st)
        assert len(polls) >= 3
        to_c = [d for d in drones if want[d] == C]
        assert len(to_c) >= 2
        assert wait_until(lambda: all(len(cl.tiles_after(d, time.monotonic() - 1.0)) for d in drones), 15)
        t_settled = time.monotonic()
        assert wait_until(lambda: all(cl.tiles_after(d, t_settled) for d in to_c), 15)
        for d in to_c:  # handed over live: the version itself continues, not only the epoch
            before = max(v for t, _, v in cl.tiles[d] if t <= t_join)
            after = min(v for _, _, v in cl.tiles_after(d, t_settled))
            assert after > before, (d, before, after)
        out = io.StringIO()
        with redirect_stdout(out):
            assert cli.main(["status", "mapper", "--connect", zenoh_router]) == 0
        serves = [line.split(": ", 1)[1].split() for line in out.getvalue().splitlines() if "serves" in line]
        listed = sorted(x.split("@")[0] for line in serves for x in line)
        assert len(serves) == 2 and listed == sorted(drones), out.getvalue()  # B and C, each drone once
        # --fleet.subscribe owned: a mapper receives its own drones' frames only (others' priors aside)
        refused = sum(c.get("not_owned", 0) for c in cl.statuses("counters").values())
        frames_put = cl.seq * len(drones)
        if subscribe == "owned":  # only priors, each refused by the other (at most two) instances
            assert refused <= 2 * cl.priors_put, (refused, cl.priors_put, frames_put)
        else:
            assert refused > frames_put / 4, (refused, frames_put)
        print(f"{subscribe}: {refused} messages refused as not owned of {frames_put} frames put; ", end="")
        print(f"killed instance's drones moved in {moved_s:.2f} s; {len(polls)} status polls during the join")
        # the maps continued from the old owners' versions, on every drone, through both moves
        for d in drones:
            assert_never_back(cl.tiles[d], d)
    finally:
        cl.close()


# ------------------------------------------------------------------------------------------ planners
PA, PB, PC = "plan-a", "plan-b", "plan-c"


def start_planner(spawn, endpoint: str, instance: str) -> object:
    return spawn(
        [
            "-m", "services.planner", "--runtime.mode", "client", "--runtime.connect", endpoint,
            "--runtime.instance", instance, "--fleet.shard", "--costmap.flight-altitude", "20",
            "--goal-min-interval-s", "0",
        ],
        ready="ready",
        timeout=60,
    )  # fmt: skip


def test_planners_share_the_fleet_and_a_goal_moves_with_its_drone(zenoh_router, spawn):
    """Two planners split 4 drones; a third joins and takes its drones' goals from the live owner by the
    handoff query: the client sends each goal once, and paths for it keep coming from the new owner."""
    cands = [f"p{i}" for i in range(400)]
    to_c = [d for d in cands if rendezvous_owner(d, {PA, PB, PC}) == PC]
    stay = [d for d in cands if rendezvous_owner(d, {PA, PB, PC}) != PC]
    drones = to_c[:2] + stay[:2]
    start_planner(spawn, zenoh_router, PA)
    start_planner(spawn, zenoh_router, PB)
    session = open_session(client_config(zenoh_router, "test", "planner-client"))
    lock = threading.Lock()
    paths: dict[str, list[tuple[float, int, str]]] = defaultdict(list)

    def on_path(sample) -> None:
        p = decode(sample.payload.to_bytes(), Path)
        with lock:
            paths[p.drone_id].append((time.monotonic(), p.goal_id, p.status))

    def planner_status() -> dict[str, Status]:
        out = {}
        for reply in session.get("vgf/status/planner/*", timeout=2.0):
            if reply.ok is not None:
                st = decode(reply.ok.payload.to_bytes(), Status)
                out[st.instance] = st
        return out

    sub = session.declare_subscriber("vgf/*/plan/path", on_path)
    try:
        assert wait_until(lambda: {PA, PB} <= set(planner_status()), 20)
        for d in drones:  # prior and goal until a path names the goal (the client's usual re-sends)
            session.put(keys.prior_key(d), encode(prior(d, n=40)))

            def named(d: str = d) -> bool:
                session.put(keys.goal_key(d), encode(Goal(drone_id=d, goal_id=9, x=70.0, y=70.0, z=20.0)))
                with lock:
                    return any(g == 9 for _, g, _ in paths[d])

            assert wait_until(named, 20, poll=0.5), d
        st = planner_status()
        owners = {d: i for i, s in st.items() for d in (s.drones or {})}
        assert owners == {d: rendezvous_owner(d, {PA, PB}) for d in drones}

        start_planner(spawn, zenoh_router, PC)
        want = {d: rendezvous_owner(d, {PA, PB, PC}) for d in drones}
        seq = 0

        def settled() -> bool:  # poses keep coming (the planner replans on them); no goal is sent again
            nonlocal seq
            seq += 1
            for d in drones:
                pose = Pose(drone_id=d, seq=seq, x=5.0 + 0.1 * seq, y=5.0, z=20.0, yaw=0.0)
                session.put(keys.pose_key(d), encode(pose))
                if seq % 5 == 1:  # the prior again, as a client does when a token appears (there is no
                    session.put(keys.prior_key(d), encode(prior(d, n=40)))  # mapper to ask for the map)
            st = planner_status()
            return {d: i for i, s in st.items() for d in (s.drones or {})} == want

        assert wait_until(settled, 30, poll=0.3)
        t_settled = time.monotonic()  # from here only the new owners serve these drones
        for k in range(5):  # the drones move on, a cell at a time: the owners replan and say so
            for d in drones:
                pose = Pose(drone_id=d, seq=seq + 1 + k, x=8.0 + 2.0 * k, y=8.0 + 2.0 * k, z=20.0, yaw=0.0)
                session.put(keys.pose_key(d), encode(pose))
            time.sleep(0.3)
        st = planner_status()
        assert st[PC].counters.get("handoffs_in", 0) == 2
        assert sum(s.counters.get("handoffs_out", 0) for s in st.values()) == 2
        for d in to_c[:2]:  # the new owner plans to the goal it was handed (never sent to it)
            with lock:
                after = [(g, status) for t, g, status in paths[d] if t > t_settled]
            assert (9, "ok") in after, (d, after[-3:])
    finally:
        sub.undeclare()
        session.close()
