"""Batched inference in the mapper (issue 20): several drones' moments in one model call.

Equal to one call per moment on the shipped ONNX model; fair round robin over drones; a bad moment
fails alone; the node's wait for more drones' pairs is bounded (by the node's clock); the config.
"""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest

from common.configcli import parse_config
from common.window import WindowSpec
from proto import HeightMapTile, encode_image, keys
from services.mapper import fusion
from services.mapper.backends import BackendError, OrtBackend
from services.mapper.config import DEFAULT_MODEL, BatchConfig, MapperConfig
from services.mapper.core import MapperCore, Moment
from services.mapper.fusion import Fuser, FusionParams, infer_batch, step_batch
from services.mapper.gridmap import GridMap
from services.mapper.node import MapperNode
from services.mapper.raycast import CameraView
from services.runtime.testing import FakeBus
from sim.render import camera_intrinsics, camera_pose
from tests.mapper.test_fusion import ConstBackend
from tests.mapper.test_node import PARAMS, SPEC, frame, kps, prior_msg

IMG = np.zeros((224, 224, 3), np.uint8)

# --- fusion: one call for several drones equals one call each, on the shipped model ---------------


@pytest.fixture(scope="module")
def lite() -> OrtBackend:
    if not DEFAULT_MODEL.is_file():
        pytest.skip("models/vgfnet_lite.onnx is not shipped here")
    return OrtBackend(DEFAULT_MODEL, threads=1)


def _scene(seed: int) -> tuple[GridMap, np.ndarray]:
    """A 64 x 64 map at 2 m with blocks of buildings and unknown cells, and a camera image."""
    rng = np.random.default_rng(seed)
    h = np.zeros((64, 64), np.float32)
    for _ in range(40):
        r, c = rng.integers(0, 60, 2)
        h[r : r + rng.integers(2, 6), c : c + rng.integers(2, 6)] = rng.uniform(5, 40)
    h[rng.uniform(size=h.shape) < 0.15] = np.nan
    return GridMap.from_prior(h, (0.0, 0.0), 2.0), rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)


def _moment(rng: np.random.Generator, drone: int, step: int):
    """``(pose, keypoints, sigmas, view)``: each drone on its own heading, moving, keypoints ahead."""
    yaw = 0.7 * drone + 0.1 * step
    x, y = 50.0 + 3.0 * step + 2.0 * drone, 60.0 + 1.5 * drone
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    d, side = rng.uniform(4, 36, 60), rng.uniform(-16, 16, 60)
    pts = np.c_[x + d * fwd[0] + side * fwd[1], y + d * fwd[1] - side * fwd[0], rng.uniform(0, 30, 60)]
    intr = tuple(float(v) for v in camera_intrinsics(224, 224))
    view = CameraView(camera_pose(x, y, 20.0, yaw, np.deg2rad(30.0)), intr, 224, 224)
    return (x, y, yaw), pts, rng.uniform(0.05, 1.0, 60), view


@pytest.mark.parametrize("n_drones", [1, 3, 8])
def test_a_batch_equals_one_call_per_moment_on_the_shipped_model(lite, n_drones):
    params = FusionParams(window=WindowSpec(lite.window, 2.0))
    scenes = [_scene(d) for d in range(n_drones)]
    seq = [Fuser(m.copy(), params, lite.n_keypoints) for m, _ in scenes]
    bat = [Fuser(m.copy(), params, lite.n_keypoints) for m, _ in scenes]
    rng = np.random.default_rng(7)
    worst = 0.0
    for step in range(3):  # three moments: the carried offset and the map memory go round too
        moments = [_moment(rng, d, step) for d in range(n_drones)]
        one = [
            f.step(lite, pose, scenes[d][1], pts, sig, view=view)
            for d, (f, (pose, pts, sig, view)) in enumerate(zip(seq, moments))
        ]
        preps = [
            f.begin(pose, scenes[d][1], pts, sig, view=view)
            for d, (f, (pose, pts, sig, view)) in enumerate(zip(bat, moments))
        ]
        many = step_batch(lite, preps)
        for a, b in zip(one, many):
            assert a.tile is not None and b.tile is not None
            assert (a.tile.r0, a.tile.c0) == (b.tile.r0, b.tile.c0)
            assert a.tile.heights.shape == b.tile.heights.shape
            assert a.tile.version == b.tile.version
            np.testing.assert_array_equal(np.isnan(a.tile.heights), np.isnan(b.tile.heights))
            worst = max(worst, float(np.nanmax(np.abs(a.tile.heights - b.tile.heights), initial=0.0)))
            np.testing.assert_allclose(a.window_out, b.window_out, atol=1e-4)
            np.testing.assert_allclose(a.offset_out, b.offset_out, atol=1e-5)
            np.testing.assert_allclose(a.window_in, b.window_in, atol=1e-4)  # the maps stayed alike
            assert a.n_keypoints == b.n_keypoints > 0
            assert (a.batch_size, b.batch_size) == (1, n_drones)
        assert len({r.model_ms for r in many}) == 1  # every moment's share of the one call
    assert worst <= 1e-4
    for s, b in zip(seq, bat):
        ok = np.isfinite(s.map.heights)
        np.testing.assert_array_equal(ok, np.isfinite(b.map.heights))
        assert float(np.max(np.abs(s.map.heights[ok] - b.map.heights[ok]))) <= 1e-4
        np.testing.assert_array_equal(s.map.weight, b.map.weight)


def test_model_ms_of_a_batch_is_the_call_time_shared_by_its_moments(monkeypatch):
    clock = [0.0]

    class EightMs(ConstBackend):
        def _run(self, inputs):
            clock[0] += 0.008  # the model call takes 8 ms on the fake clock
            return super()._run(inputs)

    monkeypatch.setattr(fusion, "time", types.SimpleNamespace(perf_counter=lambda: clock[0]))
    be = EightMs(10.0, n=6, w=SPEC.size)
    fusers = [Fuser(GridMap.empty((40, 40), (0.0, 0.0), 2.0), PARAMS, 6) for _ in range(4)]
    res = step_batch(be, [f.begin((40.0, 40.0, 0.0), IMG, None) for f in fusers])
    assert [r.model_ms for r in res] == pytest.approx([2.0] * 4)
    assert [r.batch_size for r in res] == [4] * 4
    assert len(be.seen) == 1 and be.seen[0]["image"].shape[0] == 4


def test_a_batch_refuses_two_moments_of_one_drone_and_a_short_output():
    f = Fuser(GridMap.empty((40, 40), (0.0, 0.0), 2.0), PARAMS, 6)
    p = f.begin((40.0, 40.0, 0.0), IMG, None)
    with pytest.raises(ValueError, match="one moment per fuser"):
        infer_batch(ConstBackend(n=6), [p, p])

    class Short(ConstBackend):
        def _run(self, inputs):
            return {k: v[:1] for k, v in super()._run(inputs).items()}

    g = Fuser(GridMap.empty((40, 40), (0.0, 0.0), 2.0), PARAMS, 6)
    with pytest.raises(BackendError, match="batch of 2"):
        infer_batch(Short(n=6), [p, g.begin((40.0, 40.0, 0.0), IMG, None)])
    # finishing a moment whose map changed meanwhile would write a window where it was not cut
    f.step(ConstBackend(n=6), (40.0, 40.0, 0.0), IMG, None)
    with pytest.raises(ValueError, match="map changed"):
        f.finish(p, ConstBackend(n=6).step(p.inputs))


# --- core: fair choice of drones, failures one by one ----------------------------------------------


def _core(**kw) -> MapperCore:
    return MapperCore(PARAMS, n_keypoints=6, **kw)


def _prior(value: float = 5.0) -> GridMap:
    return GridMap.from_prior(np.full((40, 40), value, np.float32), (0.0, 0.0), 2.0)


def _fill(core: MapperCore, drones: list[str], seq: int) -> None:
    for d in drones:
        core.on_frame(d, seq, f"{d}-{seq}", 0.0)
        core.on_keypoints(d, seq, "k")


def test_next_pairs_serves_each_drone_once_per_round():
    core = _core()
    drones = [f"d{i}" for i in range(5)]
    served: list[str] = []
    for s in range(1, 6):  # every drone always has a pair: under load
        _fill(core, drones, s)
        got = core.next_pairs(max_n=2)
        assert len(got) == 2 and len({st.drone_id for st, *_ in got}) == 2
        assert all(f == f"{st.drone_id}-{s}" for st, _, f, _ in got)  # each drone's newest pair
        served += [st.drone_id for st, *_ in got]
    # 10 pairs handed out of 5 drones: every run of 5 in a row names each drone once
    for i in range(len(served) - 4):
        assert sorted(served[i : i + 5]) == drones
    # more room than drones: every drone with work at once, none twice
    _fill(core, drones, 10)
    assert sorted(st.drone_id for st, *_ in core.next_pairs(max_n=8)) == drones
    assert core.next_pairs(max_n=8) == []
    # a drone without work is passed over
    _fill(core, ["d1", "d3"], 11)
    assert [st.drone_id for st, *_ in core.next_pairs(max_n=4)] == ["d1", "d3"]
    with pytest.raises(ValueError, match="max_n"):
        core.next_pairs(max_n=0)


def test_a_bad_moment_fails_alone_and_the_others_run_in_one_call():
    core = _core()
    for d in ("a", "b", "c", "d"):
        core.set_map(d, _prior())
    sts = [core.drone(d) for d in ("a", "b", "c", "d")]
    before = sts[1].map.copy()
    be = ConstBackend(20.0, n=6)
    moments = [Moment(seq=1, pose=(40.0, 40.0, 0.0), image=IMG) for _ in sts]
    moments[1] = Moment(seq=1, pose=(float("nan"), 40.0, 0.0), image=IMG)  # a pose that is not finite
    res = core.run_batch(list(zip(sts, moments)), be)
    assert res[1] is None and all(r is not None and r.batch_size == 3 for i, r in enumerate(res) if i != 1)
    assert len(be.seen) == 1 and be.seen[0]["image"].shape[0] == 3
    c = core.drone_counters()
    assert [c[d]["processed"] for d in "abcd"] == [1, 0, 1, 1]
    assert [c[d]["step_errors"] for d in "abcd"] == [0, 1, 0, 0]
    assert "b seq 1" in core.last_error and "finite" in core.last_error
    np.testing.assert_array_equal(sts[1].map.heights, before.heights)
    assert sts[1].map.version == before.version
    assert core.counters()["batches"] == 1 and core.counters()["batch_fallbacks"] == 0


def test_a_depth_missing_fails_alone_and_a_drone_without_map_is_no_map():
    core = MapperCore(PARAMS, n_keypoints=6, uses_depth=True)
    core.set_map("a", _prior())
    core.set_map("b", _prior())
    sts = [core.drone(d) for d in ("a", "b", "c")]  # c has no map
    depth = np.full((32, 32), 20.0, np.float32)
    moments = [
        Moment(seq=1, pose=(40.0, 40.0, 0.0), image=IMG, depth=depth),
        Moment(seq=1, pose=(40.0, 40.0, 0.0), image=IMG),  # no depth for a depth model
        Moment(seq=1, pose=(40.0, 40.0, 0.0), image=IMG, depth=depth),
    ]
    res = core.run_batch(list(zip(sts, moments)), ConstBackend(20.0, n=6))
    assert res[0] is not None and res[1] is None and res[2] is None
    c = core.drone_counters()
    assert (c["a"]["processed"], c["b"]["step_errors"], c["c"]["no_map"]) == (1, 1, 1)
    assert "depth" in core.last_error


def test_a_failed_batched_call_falls_back_to_one_call_per_moment():
    class RefusesWhite(ConstBackend):
        """Fails any call holding an all-white image (the engine refusing one moment)."""

        def _run(self, inputs):
            if (inputs["image"].reshape(len(inputs["image"]), -1).min(axis=1) > 0.99).any():
                raise BackendError("engine refused the input")
            return super()._run(inputs)

    core = _core()
    for d in ("a", "b", "c"):
        core.set_map(d, _prior())
    sts = [core.drone(d) for d in ("a", "b", "c")]
    before = sts[2].map.copy()
    white = np.full((224, 224, 3), 255, np.uint8)
    moments = [Moment(seq=1, pose=(40.0, 40.0, 0.0), image=im) for im in (IMG, IMG, white)]
    be = RefusesWhite(20.0, n=6)
    res = core.run_batch(list(zip(sts, moments)), be)
    assert [r is not None for r in res] == [True, True, False]
    assert [r.batch_size for r in res[:2]] == [1, 1]  # they ran one by one
    assert [x["image"].shape[0] for x in be.seen] == [1, 1]  # the two good ones' calls after the failed one
    counters = core.counters()
    assert (counters["batches"], counters["batch_fallbacks"]) == (1, 1)
    assert (counters["processed"], counters["step_errors"]) == (2, 1)
    np.testing.assert_array_equal(sts[2].map.heights, before.heights)
    assert sts[2].map.version == before.version
    with pytest.raises(ValueError, match="one moment per drone"):
        core.run_batch([(sts[0], moments[0]), (sts[0], moments[0])], be)


# --- node: batches on the bus, the bounded wait ------------------------------------------------------


def _node(batch: BatchConfig, drones=("d1", "d2", "d3"), now=None):
    now = now if now is not None else [100.0]
    bus = FakeBus("mapper", "t")
    core = MapperCore(PARAMS, n_keypoints=6)
    backend = ConstBackend(10.0, n=6, w=SPEC.size)
    node = MapperNode(bus, core, backend, clock=lambda: now[0], batch=batch)
    node.declare()
    for d in drones:
        bus.inject(keys.prior_key(d), prior_msg(d, 5.0))
    bus.clear()
    return bus, core, node, backend, now


def _pair(bus: FakeBus, drone: str, seq: int, **kw) -> None:
    bus.inject(keys.keypoints_key(drone), kps(drone, seq, stamp=99.9))
    bus.inject(keys.frame_key(drone), frame(drone, seq, stamp=99.9, **kw))


def test_batched_tiles_are_those_of_one_moment_at_a_time():
    runs = {}
    for size in (1, 4):
        bus, core, node, backend, _ = _node(BatchConfig(max_size=size))
        for i, d in enumerate(("d1", "d2", "d3")):
            _pair(bus, d, 1, x=40.0 + 4 * i, yaw=0.3 * i)
        assert node.process_pending() == 3
        tiles = {m.drone_id: m for m in bus.messages(keys.any_drone("update"), HeightMapTile)}
        st = bus.status()
        runs[size] = (tiles, st, [x["image"].shape[0] for x in backend.seen])
    (one, st1, calls1), (four, st4, calls4) = runs[1], runs[4]
    assert calls1 == [1, 1, 1] and calls4 == [3]
    assert sorted(one) == sorted(four) == ["d1", "d2", "d3"]
    for d in one:
        a, b = one[d], four[d]
        fields = ("version", "frame_seq", "frame_stamp", "row0", "col0", "grid_rows", "res")
        assert [getattr(a, f) for f in fields] == [getattr(b, f) for f in fields]
        np.testing.assert_array_equal(a.heights, b.heights)
        np.testing.assert_array_equal(a.confidence, b.confidence)
    assert st1.counters["processed"] == st4.counters["processed"] == 3
    assert (st1.counters["batches"], st4.counters["batches"]) == (3, 1)
    assert (st1.metrics["batch_size_p50"], st4.metrics["batch_size_p50"]) == (1.0, 3.0)
    assert st4.metrics["batch_size_mean"] == 3.0
    assert st1.metrics["frame_to_tile_ms_p50"] == st4.metrics["frame_to_tile_ms_p50"] == pytest.approx(100.0)


def test_a_frame_that_does_not_decode_is_dropped_alone_from_its_batch():
    bus, core, node, backend, _ = _node(BatchConfig(max_size=4))
    _pair(bus, "d1", 1)
    _pair(bus, "d3", 1)
    img = encode_image(np.zeros((64, 64, 3), np.uint8), "png")
    bad = dataclasses.replace(frame("d2", 1, stamp=99.9), image=dataclasses.replace(img, data=img.data[:40]))
    bus.inject(keys.keypoints_key("d2"), kps("d2", 1, stamp=99.9))
    bus.inject(keys.frame_key("d2"), bad)
    assert node.process_pending() == 3
    assert sorted(m.drone_id for m in bus.messages(keys.any_drone("update"), HeightMapTile)) == ["d1", "d3"]
    c = bus.status().counters
    assert (c["bad_messages"], c["processed"], c["batches"]) == (1, 2, 1)
    assert [x["image"].shape[0] for x in backend.seen] == [2]


def test_the_wait_for_more_drones_is_bounded_by_max_wait():
    bus, core, node, backend, now = _node(BatchConfig(max_size=4, max_wait_ms=50.0))
    assert node.batch_wait_s() is None  # nothing ready
    _pair(bus, "d1", 1)
    assert node.batch_wait_s() == pytest.approx(0.050)  # 1 of the 3 drones held: wait for the others
    now[0] = 100.030
    _pair(bus, "d2", 1)
    assert node.batch_wait_s() == pytest.approx(0.020)  # the wait runs from the first pair, not the last
    assert not bus.messages(keys.any_drone("update"))
    now[0] = 100.050
    assert node.batch_wait_s() == 0.0  # the bound: run the partial batch now
    assert node.process_pending(max_moments=4) == 2
    assert [x["image"].shape[0] for x in backend.seen] == [2]
    assert sorted(m.drone_id for m in bus.messages(keys.any_drone("update"), HeightMapTile)) == ["d1", "d2"]
    assert node.batch_wait_s() is None
    # the next wait starts afresh, and ends at once when every drone held has a pair ready
    _pair(bus, "d3", 2)
    assert node.batch_wait_s() == pytest.approx(0.050)
    _pair(bus, "d1", 2)
    _pair(bus, "d2", 2)
    assert node.batch_wait_s() == 0.0
    assert node.process_pending(max_moments=4) == 3


def test_no_wait_when_the_batch_is_full_or_waiting_is_off():
    bus, core, node, backend, _ = _node(BatchConfig(max_size=2, max_wait_ms=50.0))
    _pair(bus, "d1", 1)
    _pair(bus, "d2", 1)
    assert node.batch_wait_s() == 0.0  # max_size drones ready of 3
    bus, core, node, backend, _ = _node(BatchConfig(max_size=4, max_wait_ms=0.0))
    _pair(bus, "d1", 1)
    assert node.batch_wait_s() == 0.0  # the default: never wait
    assert node.process_pending(max_moments=4) == 1


# --- config ---------------------------------------------------------------------------------------


def test_batch_config_on_the_command_line_and_its_checks():
    assert MapperConfig().batch == BatchConfig(max_size=4, max_wait_ms=0.0)
    cfg = parse_config(MapperConfig, ["--batch.max-size", "8", "--batch.max-wait-ms", "2.5"])
    assert cfg.batch == BatchConfig(max_size=8, max_wait_ms=2.5)
    for bad, field in (
        ({"max_size": 0}, "max_size"),
        ({"max_size": 2.0}, "max_size"),
        ({"max_size": True}, "max_size"),
        ({"max_wait_ms": -1.0}, "max_wait_ms"),
        ({"max_wait_ms": float("nan")}, "max_wait_ms"),
        ({"max_wait_ms": float("inf")}, "max_wait_ms"),
    ):
        with pytest.raises(ValueError, match=f"BatchConfig.{field}"):
            BatchConfig(**bad)
    with pytest.raises(SystemExit):
        parse_config(MapperConfig, ["--batch.max-size", "0"])
    with pytest.raises(ValueError, match="MapperConfig.batch"):
        MapperConfig(batch={"max_size": 2})  # type: ignore[arg-type]
