"""The closed loop with every service as a real process: an episode, a planner restart, a garbage flood.

Each test starts the router and the three services through the launcher (``vgf up``'s code) on a free
localhost port, and flies a short episode with the simulated drone (JPEG frames and poses over Zenoh,
following the published paths). The mapper runs an identity stand-in model (see ``models.py``) in a
scene whose prior is right: what is tested is the loop, not the model.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import rasterio
import zenoh

from pipeline.drone import LiveDrone, LiveDroneConfig, drone_runtime
from proto import keys
from services import maptools
from tests.conftest import ROOT

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def drone_for(stack, short_episode) -> LiveDrone:
    city, ep = short_episode
    cfg = LiveDroneConfig(runtime=drone_runtime("d1", stack.cfg.endpoint), altitude=ep.altitude, wait_s=60.0)
    return LiveDrone(cfg, city=city, episode=ep)


def counters(stack) -> dict[str, dict[str, int]]:
    return {st.service: st.counters for st in stack.status(timeout=3.0)}


def failure_report(stack, result: dict, episode=None) -> str:
    """What a failed flight needs for a diagnosis: the result, the fused map's wrong cells, each service's
    counters and log tail."""
    parts = [json.dumps(result, default=str)]
    if episode is not None:
        try:
            hm = maptools.query_map(stack.session, "d1")
            wrong = np.argwhere(np.asarray(hm.heights) > episode.true_map + 3.0)
            top = np.asarray(hm.heights)[tuple(wrong.T)] - episode.true_map[tuple(wrong.T)]
            order = np.argsort(-top)[:20]
            worst = f"{wrong[order].tolist()} by {top[order].round(1).tolist()}"
            parts.append(f"{len(wrong)} cells >3 m above the truth; worst {worst}")
        except Exception as e:  # noqa: BLE001
            parts.append(f"no map: {e!r}")
    try:
        parts.append(json.dumps(counters(stack)))
    except Exception as e:  # noqa: BLE001 - the report must not hide the failure
        parts.append(f"no status: {e!r}")
    for name, child in stack.children.items():
        parts.append(f"--- {name}.log ---\n{child.log_tail(3000)}")
    return "\n".join(parts)


def test_end_to_end_episode_and_the_map_tools(stack, short_episode, tmp_path, capsys):
    with drone_for(stack, short_episode) as drone:
        result = drone.fly()
    assert result["outcome"] == "success", failure_report(stack, result, short_episode[1])
    assert result["flown_m"] == pytest.approx(short_episode[1].shortest_m, rel=0.1)
    c = result["counters"]
    assert c["paths"] >= 1 and c["tiles"] >= result["frames"] // 4 and c["bad_messages"] == 0
    svc = counters(stack)
    assert svc["slam"]["keypoints_published"] > 0
    assert svc["mapper"]["processed"] >= c["tiles"] // 2
    p = svc["planner"]
    sent = p["plans_published"] + p.get("unchanged_published", 0)
    assert p["tiles_applied"] >= 1 and c["paths"] <= sent <= c["paths"] + 3  # the last may be in flight
    # nothing lost: the prior and the goal were confirmed, and every tile got an answer from the planner
    assert result["unconfirmed"] == [] and c["paths_unchanged"] >= 1
    assert svc["mapper"]["priors"] >= 1 and svc["mapper"].get("priors_replaced", 0) == 0
    # vgf map get: the whole map, as a picture, numbers and GeoTIFF
    png, npz, tif = tmp_path / "m.png", tmp_path / "m.npz", tmp_path / "m.tif"
    rc = maptools.main_map(
        [
            "get",
            "d1",
            "--connect",
            stack.cfg.endpoint,
            "--png",
            str(png),
            "--npz",
            str(npz),
            "--tif",
            str(tif),
        ]
    )
    assert rc == 0 and png.stat().st_size > 10_000
    saved = np.load(npz)
    ep = short_episode[1]
    assert saved["heights"].shape == ep.prior.shape and float(saved["res"]) == ep.res
    # the oracle: the identity model and no keypoint floor (models.LOOP_MAPPER_ARGS) keep the prior exactly
    np.testing.assert_allclose(saved["heights"], ep.prior, atol=1e-4)
    with rasterio.open(tif) as g:  # band 1 the heights (north row first), band 2 the confidence
        np.testing.assert_array_equal(g.read(1)[::-1], saved["heights"])
        assert g.count == 2
    # vgf map watch: a new prior makes the mapper publish the whole map as one tile
    watch = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.maptools",
            "watch",
            "d1",
            "--connect",
            stack.cfg.endpoint,
            "--interval",
            "0.3",
            "--count",
            "1",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert watch.stdout.readline().startswith("watching vgf/d1/map/update")
        time.sleep(1.0)
        from proto import HeightMap, encode

        heights = ep.prior.copy()
        heights[0, 0] += 1.0
        s = stack.session
        s.put(
            keys.prior_key("d1"),
            encode(
                HeightMap(
                    drone_id="d1",
                    version=0,
                    x0=ep.origin[0],
                    y0=ep.origin[1],
                    res=ep.res,
                    heights=heights,
                    confidence=np.ones_like(heights),
                )
            ),
        )
        text, _ = watch.communicate(timeout=60)
    finally:
        watch.kill()
    assert "tiles=1" in text and f"rows 0-{heights.shape[0] - 1}" in text, text


def test_minimal_client_against_the_real_services(stack):
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "examples" / "minimal_client.py"),
            "--connect",
            stack.cfg.endpoint,
            "--drone",
            "d1",
            "--frames",
            "12",
            "--min-tiles",
            "3",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["tiles"] >= 3 and summary["bad"] == 0
    assert summary["versions"] == sorted(summary["versions"])


def test_planner_killed_mid_run_is_restarted_and_planning_resumes(stack, short_episode):
    with drone_for(stack, short_episode) as drone:
        box: dict = {}
        t = threading.Thread(target=lambda: box.update(drone.fly()), daemon=True)
        t.start()
        deadline = time.monotonic() + 90
        while len(drone.path_log) < 3 or drone.counters["frames"] < 20:
            assert time.monotonic() < deadline and t.is_alive(), (drone.counters, box)
            time.sleep(0.1)
        stack.stop_child("planner", kill=True)  # SIGKILL: no clean shutdown
        assert stack.wait_gone("planner", timeout=20)
        n_before = len(drone.path_log)
        killed_at = time.time()
        stack.start_service("planner")  # waits for its liveliness token
        t.join(120)
        assert not t.is_alive()
    result = box
    after = [p for p in drone.path_log if p[0] > killed_at]
    assert after, "no path after the restart"
    assert after[0][1] == 1  # a fresh planner process (plan_seq restarts)...
    assert len(drone.path_log) > n_before
    assert result["outcome"] == "success", failure_report(
        stack, result, short_episode[1]
    )  # ...that brought the drone to the goal
    assert drone.counters["goals_sent"] >= 2  # the drone re-sent its goal when the planner came back


GARBAGE = [
    b"",
    b"\xc1",  # never-used msgpack byte
    b"\x00" * 64,
    msgpack.packb([1, 2, 3]),
    msgpack.packb({"v": 1, "type": "Frame"}),
    msgpack.packb({"v": 99, "type": "Pose", "drone_id": "d1"}),
    msgpack.packb(
        {
            "v": 1,
            "type": "Path",
            "drone_id": "d1",
            "goal_id": 1,
            "plan_seq": 1,
            "status": "ok",
            "waypoints": {"dtype": "float64", "shape": [2, 3], "data": b"\x00" * 7},
            "cost": 1.0,
        }
    ),
]


def test_a_flood_of_malformed_messages_is_counted_and_the_drone_keeps_flying(stack, short_episode):
    rng = np.random.default_rng(0)
    streams = ["camera/frame", "pose", "slam/keypoints", "map/prior", "map/update", "plan/goal", "plan/path"]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([stack.cfg.endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    flooder = zenoh.open(conf)
    sent = {s: 0 for s in streams}
    stop = threading.Event()

    def flood():
        pubs = {s: flooder.declare_publisher(f"vgf/d1/{s}") for s in streams}
        while not stop.is_set():
            for s, pub in pubs.items():
                for g in GARBAGE + [rng.bytes(int(rng.integers(1, 4000)))]:
                    pub.put(g)
                    sent[s] += 1
            time.sleep(0.02)

    ft = threading.Thread(target=flood, daemon=True)
    try:
        with drone_for(stack, short_episode) as drone:
            ft.start()
            result = drone.fly()
            stop.set()
            ft.join(5)
    finally:
        stop.set()
        flooder.close()
    assert result["outcome"] == "success", failure_report(stack, result, short_episode[1])
    assert drone.counters["bad_messages"] > 0  # garbage on plan/path and map/update, counted and ignored
    assert min(sent.values()) > 50
    svc = counters(stack)
    for name in ("slam", "mapper", "planner"):
        assert svc[name].get("decode_errors", 0) > 50, (name, svc[name])
