"""The shipped secure Zenoh configs work: user/password and access control (and TLS where openssl exists).

A router is started from Python with ``deploy/zenoh/secure/ground.json5`` (only the listen endpoint and
the file paths are overridden for the test), a ``services`` client subscribes to every frame, and
clients try to publish camera frames:

* without credentials, or with a wrong password: the session cannot even open;
* as ``viewer`` (valid credentials, read-only by ACL): nothing is delivered;
* as ``drone1``: its own frames are delivered, frames put on another drone's key are not.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from tests.conftest import ROOT, get_free_port, wait_until

SECURE = ROOT / "deploy" / "zenoh" / "secure"
CREDS = {
    line.split(":", 1)[0]: line.split(":", 1)[1]
    for line in (SECURE / "credentials.example.txt").read_text().split()
    if ":" in line
}

ROUTER_SCRIPT = """
import json, sys, zenoh
conf = zenoh.Config.from_file(sys.argv[1])
for key, value in json.loads(sys.argv[2]).items():
    conf.insert_json5(key, json.dumps(value))
session = zenoh.open(conf)
print("router ready", flush=True)
sys.stdin.read()
session.close()
"""

pytestmark = pytest.mark.integration


def start_secure_router(spawn_stdin, overrides: dict):
    """A router process running the shipped ground config with ``overrides`` (key path -> value)."""
    proc = spawn_stdin(["-c", ROUTER_SCRIPT, str(SECURE / "ground.json5"), json.dumps(overrides)])
    proc.wait_for("router ready", 20)
    return proc


@pytest.fixture
def spawn_stdin(tmp_path):
    """Like ``spawn`` but keeps stdin open (the router script waits on it)."""
    import sys

    procs = []

    class P:
        def __init__(self, args):
            self.log = open(tmp_path / f"r{len(procs)}.log", "wb")  # noqa: SIM115
            self.popen = subprocess.Popen(
                [sys.executable, *args],
                cwd=ROOT,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=self.log,
            )

        def wait_for(self, prefix, timeout):
            import selectors

            sel = selectors.DefaultSelector()
            sel.register(self.popen.stdout, selectors.EVENT_READ)
            deadline = time.monotonic() + timeout
            buf = b""
            while time.monotonic() < deadline:
                if sel.select(max(0.0, deadline - time.monotonic())):
                    chunk = self.popen.stdout.read1(4096)
                    if not chunk:
                        break
                    buf += chunk
                    if prefix.encode() in buf:
                        return
            self.log.flush()
            pytest.fail(f"router did not start: {buf!r}\n{(tmp_path / 'r0.log').read_text()[-3000:]}")

    def _spawn(args):
        p = P(args)
        procs.append(p)
        return p

    yield _spawn
    for p in procs:
        p.popen.stdin.close()
        try:
            p.popen.wait(5)
        except subprocess.TimeoutExpired:
            p.popen.kill()
            p.popen.wait(5)
        p.log.close()


def client(endpoint: str, user: str | None, password: str | None, tls_ca: Path | None = None):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    if tls_ca is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls_ca)))
    return zenoh.open(conf)


def check_rules(endpoint: str, tls_ca: Path | None = None) -> None:
    got: list[tuple[str, bytes]] = []
    ground = client(endpoint, "services", CREDS["services"], tls_ca)
    try:
        ground.declare_subscriber(
            "vgf/*/camera/frame", lambda s: got.append((str(s.key_expr), s.payload.to_bytes()))
        )
        # no credentials / wrong password: the router refuses the session
        for user, pw in ((None, None), ("drone1", "wrong-password")):
            with pytest.raises(zenoh.ZError):
                client(endpoint, user, pw, tls_ca).close()
        # viewer: valid user, but the ACL lets it only read
        viewer = client(endpoint, "viewer", CREDS["viewer"], tls_ca)
        drone = client(endpoint, "drone1", CREDS["drone1"], tls_ca)
        try:
            # the authorised drone's own frame arrives (retry until routes exist)
            assert wait_until(
                lambda: (drone.put("vgf/drone1/camera/frame", b"drone1") or True) and bool(got), 10, poll=0.05
            )
            assert got[-1] == ("vgf/drone1/camera/frame", b"drone1")
            n = len(got)
            for _ in range(5):
                viewer.put("vgf/drone1/camera/frame", b"viewer")
                drone.put("vgf/drone2/camera/frame", b"drone1-as-drone2")
                time.sleep(0.1)
            drone.put("vgf/drone1/camera/frame", b"marker")
            assert wait_until(lambda: any(p == b"marker" for _, p in got[n:]))
            payloads = [p for _, p in got[n:]]
            assert b"viewer" not in payloads, "a read-only client published a frame"
            assert b"drone1-as-drone2" not in payloads, "drone1 published on another drone's key"
        finally:
            viewer.close()
            drone.close()
    finally:
        ground.close()


def test_usrpwd_and_acl_from_the_shipped_ground_config(spawn_stdin, tmp_path):
    creds = tmp_path / "credentials.txt"
    creds.write_text((SECURE / "credentials.example.txt").read_text())
    endpoint = f"tcp/127.0.0.1:{get_free_port()}"
    start_secure_router(
        spawn_stdin,
        {"listen/endpoints": [endpoint], "transport/auth/usrpwd/dictionary_file": str(creds)},
    )
    check_rules(endpoint)


def _make_certs(d: Path) -> None:
    def run(*args):
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca-key.pem",
        "-out",
        "ca.pem",
        "-days",
        "1",
        "-subj",
        "/CN=vgf-test-ca",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
    )
    run(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ground-key.pem",
        "-out",
        "ground.csr",
        "-subj",
        "/CN=localhost",
    )
    (d / "ext.cnf").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
        "extendedKeyUsage=serverAuth,clientAuth\n"
    )
    run(
        "x509",
        "-req",
        "-in",
        "ground.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca-key.pem",
        "-CAcreateserial",
        "-out",
        "ground.pem",
        "-days",
        "1",
        "-extfile",
        "ext.cnf",
    )


@pytest.mark.skipif(
    shutil.which("openssl") is None, reason="openssl is not installed: TLS stays a documented example"
)
def test_tls_with_usrpwd_and_acl(spawn_stdin, tmp_path):
    _make_certs(tmp_path)
    creds = tmp_path / "credentials.txt"
    creds.write_text((SECURE / "credentials.example.txt").read_text())
    endpoint = f"tls/localhost:{get_free_port()}"
    start_secure_router(
        spawn_stdin,
        {
            "listen/endpoints": [endpoint],
            "transport/auth/usrpwd/dictionary_file": str(creds),
            "transport/link/tls/root_ca_certificate": str(tmp_path / "ca.pem"),
            "transport/link/tls/listen_certificate": str(tmp_path / "ground.pem"),
            "transport/link/tls/listen_private_key": str(tmp_path / "ground-key.pem"),
        },
    )
    # a plain TCP client cannot talk to the TLS listener at all
    with pytest.raises(zenoh.ZError):
        client(endpoint.replace("tls/", "tcp/"), "drone1", CREDS["drone1"]).close()
    check_rules(endpoint, tls_ca=tmp_path / "ca.pem")
