"""RuntimeConfig and the safe Zenoh default."""

from __future__ import annotations

import json
import os

import pytest

from proto import ProtoError
from services.runtime.config import DEFAULT_ROUTER, RuntimeConfig, zenoh_config


def conf_json(cfg: RuntimeConfig, key: str):
    return json.loads(zenoh_config(cfg).get_json(key))


def test_safe_default_is_loopback_without_multicast(monkeypatch):
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    cfg = RuntimeConfig(service="mapper", instance="m1")
    assert conf_json(cfg, "scouting/multicast/enabled") is False
    assert conf_json(cfg, "mode") == "peer"
    assert conf_json(cfg, "connect/endpoints") == [DEFAULT_ROUTER]
    assert conf_json(cfg, "listen/endpoints") == ["tcp/127.0.0.1:0"]


def test_explicit_endpoints_and_mode_override(monkeypatch):
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    cfg = RuntimeConfig(service="s", instance="i", mode="client", connect=["tcp/127.0.0.1:9000"])
    assert conf_json(cfg, "mode") == "client"
    assert conf_json(cfg, "connect/endpoints") == ["tcp/127.0.0.1:9000"]


def test_config_file_from_env_is_the_base(tmp_path, monkeypatch):
    path = tmp_path / "z.json5"
    path.write_text(
        '{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:9100"] }, '
        "scouting: { multicast: { enabled: false } } }"
    )
    monkeypatch.setenv("ZENOH_CONFIG", str(path))
    cfg = RuntimeConfig(service="s", instance="i")
    assert conf_json(cfg, "mode") == "client"
    assert conf_json(cfg, "connect/endpoints") == ["tcp/127.0.0.1:9100"]
    over = RuntimeConfig(service="s", instance="i", connect=["tcp/127.0.0.1:9200"])
    assert conf_json(over, "connect/endpoints") == ["tcp/127.0.0.1:9200"]


def test_runtime_config_validation():
    with pytest.raises(ProtoError):
        RuntimeConfig(service="a/b")
    with pytest.raises(ProtoError):
        RuntimeConfig(service="s", drone_id="d*")
    with pytest.raises(ValueError, match="mode"):
        RuntimeConfig(service="s", mode="broker")
    with pytest.raises(ValueError, match="endpoints"):
        RuntimeConfig(service="s", connect=["localhost"])
    assert RuntimeConfig(service="s", connect="tcp/a:1,tcp/b:2").connect == ["tcp/a:1", "tcp/b:2"]  # type: ignore[arg-type]
    assert RuntimeConfig(service="s").instance  # a default instance id is filled in


def test_deploy_configs_load_with_multicast_off():
    import glob

    import zenoh

    files = sorted(glob.glob(str(__import__("pathlib").Path(__file__).parents[2] / "deploy/zenoh/*.json5")))
    assert len(files) >= 3
    for f in files:
        conf = zenoh.Config.from_file(f)
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False, f


def test_transport_limit_in_the_safe_default(monkeypatch):
    from proto.limits import DEFAULT_LIMITS, TRANSPORT_MAX_MESSAGE_BYTES
    from services.runtime.config import RX_MAX_MESSAGE_KEY

    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    assert (
        conf_json(RuntimeConfig(service="s", instance="i"), RX_MAX_MESSAGE_KEY) == TRANSPORT_MAX_MESSAGE_BYTES
    )
    # just above the codec's limit: every message the codec accepts passes the transport
    assert (
        DEFAULT_LIMITS.max_message_bytes
        < TRANSPORT_MAX_MESSAGE_BYTES
        <= DEFAULT_LIMITS.max_message_bytes + (1 << 20)
    )


def test_transport_limit_applies_to_a_config_file_unless_it_sets_one(tmp_path, monkeypatch):
    from proto.limits import TRANSPORT_MAX_MESSAGE_BYTES
    from services.runtime.config import RX_MAX_MESSAGE_KEY

    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    silent = tmp_path / "silent.json5"
    silent.write_text('{ mode: "client", scouting: { multicast: { enabled: false } } }')
    cfg = RuntimeConfig(service="s", instance="i", zenoh_config=str(silent))
    assert conf_json(cfg, RX_MAX_MESSAGE_KEY) == TRANSPORT_MAX_MESSAGE_BYTES
    own = tmp_path / "own.json5"
    own.write_text('{ mode: "client", transport: { link: { rx: { max_message_size: 20000000 } } } }')
    monkeypatch.setenv("ZENOH_CONFIG", str(own))
    assert conf_json(RuntimeConfig(service="s", instance="i"), RX_MAX_MESSAGE_KEY) == 20_000_000


@pytest.mark.parametrize(
    ("host", "expected"),
    [("node-7.lab", "node-7.lab"), ("-weird host!", "weird-host"), ("日本", "host"), ("a" * 60, "a" * 40)],
)
def test_default_instance_is_the_host_in_the_id_alphabet(monkeypatch, host, expected):
    monkeypatch.setattr("socket.gethostname", lambda: host)
    cfg = RuntimeConfig(service="s")
    assert cfg.instance == f"{expected}-{os.getpid()}"  # and RuntimeConfig validated it


@pytest.mark.parametrize("bad", ["", "status", "a/b", "-lead", "x" * 65])
def test_a_bad_drone_id_fails_at_the_config(bad):
    with pytest.raises(ProtoError, match="drone_id"):
        RuntimeConfig(service="s", instance="i", drone_id=bad)
