"""The Zenoh transport limit: every shipped config sets it, and Zenoh drops a larger message on arrival.

``proto.limits.TRANSPORT_MAX_MESSAGE_BYTES`` (8 MiB + 64 KiB) is the receive limit
``transport/link/rx/max_message_size`` in the runtime's default config and in every json5 under
``deploy/zenoh/``. Two real sessions over loopback TCP show what it does: a payload over it is not
delivered (Zenoh drops it while the fragments arrive), the largest payload the codec accepts (8 MiB)
still is, and so is the next small message (the link stays up).
"""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

from proto.limits import DEFAULT_LIMITS, TRANSPORT_MAX_MESSAGE_BYTES
from services.runtime.config import RX_MAX_MESSAGE_KEY, RuntimeConfig, zenoh_config
from tests.conftest import ROOT, get_free_port, wait_until

CONFIGS = sorted((ROOT / "deploy" / "zenoh").rglob("*.json5"))


def test_there_are_configs_to_check():
    names = {p.relative_to(ROOT / "deploy" / "zenoh").as_posix() for p in CONFIGS}
    assert {"router.json5", "service.json5", "secure/ground.json5", "secure/service.json5"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.relative_to(ROOT / "deploy" / "zenoh").as_posix())
def test_every_shipped_config_sets_the_transport_limit(path):
    conf = zenoh.Config.from_file(str(path))
    assert json.loads(conf.get_json(RX_MAX_MESSAGE_KEY)) == TRANSPORT_MAX_MESSAGE_BYTES


def _receiver_config(kind: str, endpoint: str) -> zenoh.Config:
    if kind == "runtime-default":
        return zenoh_config(RuntimeConfig(service="limits", instance="rx", mode="router", listen=[endpoint]))
    conf = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / "router.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    return conf


def _plain_sender(endpoint: str) -> zenoh.Session:
    """A client with Zenoh's defaults (no limit of its own), shared memory off: the bytes go over TCP."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return zenoh.open(conf)


@pytest.mark.integration
@pytest.mark.parametrize("kind", ["runtime-default", "deploy/zenoh/router.json5"])
def test_zenoh_drops_a_message_over_the_limit_and_delivers_one_under_it(kind):
    endpoint = f"tcp/127.0.0.1:{get_free_port()}"
    got: list[int] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got.append(len(sample.payload.to_bytes()))

    rx = zenoh.open(_receiver_config(kind, endpoint))
    try:
        sub = rx.declare_subscriber("limits/test", on_sample)
        tx = _plain_sender(endpoint)
        try:
            pub = tx.declare_publisher("limits/test", congestion_control=zenoh.CongestionControl.BLOCK)
            assert wait_until(lambda: pub.matching_status.matching, 10.0)
            time.sleep(0.2)
            sizes = [
                TRANSPORT_MAX_MESSAGE_BYTES + 1024,  # just over: dropped
                20 * 1024 * 1024,  # well over: dropped
                DEFAULT_LIMITS.max_message_bytes,  # the codec's largest message: delivered
                100,  # the link is still up
            ]
            for n in sizes:
                pub.put(b"\x01" * n)
            assert wait_until(lambda: 100 in got, 10.0), got
            time.sleep(0.2)
            assert got == [DEFAULT_LIMITS.max_message_bytes, 100]
        finally:
            tx.close()
        sub.undeclare()
    finally:
        rx.close()
