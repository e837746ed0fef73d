"""The runtime over real Zenoh: separate processes, a Python router, free localhost ports."""

from __future__ import annotations

import io
import json
import threading
import time
from collections.abc import Iterator
from contextlib import redirect_stdout

import pytest

from proto import Goal, Pose, Status
from services import cli
from services.runtime.service import Service
from tests.conftest import Proc, client_config, get_free_port, wait_until

pytestmark = pytest.mark.integration

IN_KEY = "vgf/d1/pose"
OUT_KEY = "vgf/d1/echo"


@pytest.fixture(scope="module")
def router(tmp_path_factory) -> Iterator[str]:
    """One router for the module (each test uses its own keys / instance ids)."""
    endpoint = f"tcp/127.0.0.1:{get_free_port()}"
    proc = Proc(
        ["-m", "services.cli", "router", "--listen", endpoint, "--log-level", "WARNING"],
        tmp_path_factory.mktemp("router") / "router.log",
    )
    proc.wait_for("router ready")
    yield endpoint
    proc.stop()


def start_echo(spawn, endpoint: str, instance: str, *extra: str) -> Proc:
    args = ["-m", "services.runtime.echo", "--runtime.mode", "client", "--runtime.connect", endpoint]
    args += ["--runtime.instance", instance, "--in-key", IN_KEY, "--out-key", OUT_KEY, *extra]
    return spawn(args, ready="ready")


def pose(seq: int, drone: str = "d1") -> Pose:
    return Pose(drone_id=drone, seq=seq, x=float(seq), y=-1.0, z=30.0, yaw=0.25, stamp=100.0 + seq)


def test_two_processes_exchange_messages(router, spawn):
    start_echo(spawn, router, "e-exchange")
    got: list[Pose] = []
    with Service(client_config(router, "tester", "x1")) as svc:
        svc.subscribe(OUT_KEY, Pose, got.append)
        assert svc.wait_matching(IN_KEY)
        sent = [pose(i) for i in range(50)]
        for p in sent:
            svc.publish(IN_KEY, p)
        assert wait_until(lambda: len(got) == 50), f"got {len(got)} of 50"
        assert got == sent  # every field, in order
        assert svc.counters.get("published") == 50 and svc.counters.get("received") == 50


def test_garbage_flood_keeps_serving_and_status_counts_it(router, spawn):
    start_echo(spawn, router, "e-flood")
    got: list[Pose] = []
    garbage = [b"", b"\x00", b"\xc1\xc1", b"not msgpack at all", b"\x81\xa1v\x02", b"\x93\x01\x02\x03"]
    with Service(client_config(router, "tester", "x2")) as svc:
        svc.subscribe(OUT_KEY, Pose, got.append)
        assert svc.wait_matching(IN_KEY)
        n_bad = 0
        for i in range(20):
            for g in garbage:
                svc.publish_raw(IN_KEY, g)
                n_bad += 1
            svc.publish(IN_KEY, pose(i, drone="d2"))  # valid message, but for another drone than the key
            n_bad += 1
            svc.publish(IN_KEY, pose(i))
        assert wait_until(lambda: len(got) == 20), f"echoed {len(got)} of 20 valid messages"
        assert [p.seq for p in got] == list(range(20))
        (st,) = svc.query("vgf/status/echo/e-flood", Status)
    assert st.counters["decode_errors"] == n_bad == 140
    assert st.counters["received"] == 160
    assert st.counters["published"] == 20
    assert st.counters["handler_errors"] == 0 and st.counters["dropped"] == 0
    assert st.latency_p95_ms >= st.latency_p50_ms > 0.0


def test_sigterm_ends_a_service_within_2_s(router, spawn):
    proc = start_echo(spawn, router, "e-term")
    with Service(client_config(router, "tester", "x3")) as svc:  # some traffic first, so threads are busy
        svc.wait_matching(IN_KEY)
        for i in range(20):
            svc.publish(IN_KEY, pose(i))
        t0 = time.monotonic()
        rc = proc.terminate(timeout=10.0)
        elapsed = time.monotonic() - t0
    assert rc == 0, proc.log_text()
    assert elapsed < 2.0, f"took {elapsed:.2f} s"
    assert "closed" in proc.log_text()


def test_status_query_and_liveliness_of_an_in_process_service(router):
    cfg = client_config(router, "counting", "c1", drone_id="d1")
    with Service(cfg) as svc, Service(client_config(router, "tester", "x4")) as peer:
        release = threading.Event()
        started = threading.Event()
        handled: list[int] = []

        def slow(p: Pose) -> None:
            started.set()
            release.wait(10)
            handled.append(p.seq)
            if p.seq == 3:
                raise RuntimeError("bad seq")

        svc.subscribe("vgf/d1/pose", Pose, slow, latest_only=True)
        svc.subscribe("vgf/d1/plan/goal", Goal, lambda g: None)
        assert peer.wait_matching("vgf/d1/pose") and peer.wait_matching("vgf/d1/plan/goal")
        peer.publish("vgf/d1/pose", pose(0))
        assert started.wait(10)
        for i in range(1, 4):  # arrive while the handler is busy: only the newest is kept
            peer.publish("vgf/d1/pose", pose(i))
        peer.publish_raw("vgf/d1/plan/goal", b"\x01junk")
        assert wait_until(
            lambda: svc.counters.get("received") == 5 and svc.counters.get("decode_errors") == 1
        )
        release.set()
        assert wait_until(lambda: svc.counters.get("handler_errors") == 1)
        assert handled == [0, 3]
        svc.publish("vgf/d1/plan/path-test", pose(9))
        (st,) = peer.query("vgf/status/counting/*", Status)
        assert (st.service, st.instance, st.drone_id) == ("counting", "c1", "d1")
        want = {"received": 5, "published": 1, "dropped": 2, "decode_errors": 1, "handler_errors": 1}
        assert {k: st.counters[k] for k in want} == want
        assert st.latency_p95_ms >= st.latency_p50_ms > 0.0
        alive = [str(r.ok.key_expr) for r in peer.session.liveliness().get("vgf/alive/counting/*", timeout=2)]
        assert alive == ["vgf/alive/counting/c1"]
    # and `vgf status` finds services through the router
    with Service(client_config(router, "listed", "l1")):
        out = io.StringIO()
        with redirect_stdout(out):
            rc = cli.main(["status", "listed", "--connect", router, "--json"])
        assert rc == 0
        (line,) = out.getvalue().splitlines()
        assert json.loads(line)["instance"] == "l1"


def test_a_lookup_error_is_a_not_found_reply_not_a_fault(router):
    with (
        Service(client_config(router, "finder", "f1")) as svc,
        Service(client_config(router, "asker", "a1")) as peer,
    ):

        def answer(key: str, params: dict[str, str]) -> Pose:
            if key.endswith("/known"):
                return pose(1)
            raise LookupError(f"nothing at {key}")

        svc.declare_queryable("vgf/finder/*", answer)
        assert wait_until(lambda: len(peer.query("vgf/finder/known", Pose)) == 1)
        assert peer.query("vgf/finder/missing", Pose) == []
        assert svc.counters.get("queries_not_found") == 1 and svc.counters.get("handler_errors") == 0
        assert peer.counters.get("error_replies") == 1 and peer.counters.get("decode_errors") == 0


def test_wait_matching_is_false_without_a_subscriber(router):
    with Service(client_config(router, "tester", "x-nomatch")) as svc:
        t0 = time.monotonic()
        assert svc.wait_matching("vgf/nobody/listens/here", timeout=0.3) is False
        assert time.monotonic() - t0 >= 0.3


def test_a_signal_before_run_stops_a_service_that_handles_signals(router):
    """With handle_signals the SIGTERM handler is in place before the liveliness token shows the service
    alive: a launcher's SIGTERM that comes before run() sets the stop flag (run returns at once) instead
    of killing the process; close() puts the previous handler back."""
    import os
    import signal

    before = signal.getsignal(signal.SIGTERM)
    svc = Service(client_config(router, "tester", "sig1"), handle_signals=True)
    try:
        assert signal.getsignal(signal.SIGTERM) != before
        os.kill(os.getpid(), signal.SIGTERM)
        assert wait_until(lambda: svc.stopping, 5.0)
        t0 = time.monotonic()
        svc.run()
        assert time.monotonic() - t0 < 3.0
    finally:
        svc.close()
    assert signal.getsignal(signal.SIGTERM) == before
