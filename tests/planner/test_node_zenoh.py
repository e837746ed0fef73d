"""The planner as a process on real Zenoh: a tile on the path gives a new Path."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from proto import Goal, HeightMap, HeightMapTile, Path, Pose, Status, keys
from services.runtime.service import Service
from tests.conftest import client_config, wait_until

pytestmark = pytest.mark.integration

D = "dz1"


def test_planner_process_replans_on_a_tile(zenoh_router, spawn) -> None:  # type: ignore[no-untyped-def]
    args = ["-m", "services.planner", "--runtime.mode", "client", "--runtime.connect", zenoh_router]
    args += ["--runtime.instance", "pz", "--runtime.drone-id", D, "--runtime.log-level", "WARNING"]
    spawn(args, ready="ready", timeout=60.0)
    got: list[tuple[float, Path]] = []
    lock = threading.Lock()

    def on_path(msg: Path) -> None:
        with lock:
            got.append((time.perf_counter(), msg))

    n = 128
    with Service(client_config(zenoh_router, "tester", "pzt", D)) as svc:
        svc.subscribe(keys.path_key(D), Path, on_path)
        for key in (keys.prior_key(D), keys.pose_key(D), keys.goal_key(D), keys.update_key(D)):
            assert svc.wait_matching(key, timeout=20.0), f"the planner does not subscribe to {key}"
        heights = np.zeros((n, n), dtype=np.float32)
        conf = np.ones((n, n), dtype=np.float32)
        svc.publish(
            keys.prior_key(D),
            HeightMap(drone_id=D, version=1, x0=0.0, y0=0.0, res=2.0, heights=heights, confidence=conf),
        )
        svc.publish(keys.pose_key(D), Pose(drone_id=D, seq=1, x=1.0, y=129.0, z=20.0, yaw=0.0))
        svc.publish(keys.goal_key(D), Goal(drone_id=D, goal_id=3, x=255.0, y=129.0, z=20.0))
        assert wait_until(lambda: any(p.status == "ok" for _, p in got), timeout=60.0), f"no path: {got}"
        first = [p for _, p in got if p.status == "ok"][-1]
        assert first.cost == pytest.approx(127 * 2.0)
        count = len(got)
        wall = np.full((9, 3), 60.0, dtype=np.float32)
        t_sent = time.perf_counter()
        svc.publish(
            keys.update_key(D),
            HeightMapTile(
                drone_id=D, version=2, x0=0.0, y0=0.0, res=2.0, grid_rows=n, grid_cols=n, row0=60,
                col0=80, heights=wall, confidence=np.ones_like(wall),
            ),
        )  # fmt: skip
        assert wait_until(lambda: len(got) > count, timeout=60.0), "no new path after the tile"
        t_got, new = got[count]
        assert new.map_version == 2 and new.status == "ok" and new.cost > first.cost
        print(f"tile -> new path: {(t_got - t_sent) * 1e3:.1f} ms end to end, replan {new.replan_ms:.2f} ms")
        [status] = svc.query(keys.status_key("planner", "pz"), Status)
        assert status.counters["tiles_applied"] == 1 and status.counters["plans_published"] >= 2
