"""``vgf up``: a Zenoh router and the three services as separate processes, from one config.

::

    vgf up                                   # router on tcp/127.0.0.1:7447, slam (drone d1), mapper, planner
    vgf up --config deploy/vgf.toml          # the same from a file (the compose files run these commands)
    vgf up --print-commands                  # show the command of every process and exit

The launcher starts the router (``vgf router``), waits until it accepts connections, then starts each
service (``vgf slam|mapper|planner``, Zenoh client mode, connected to the router) with its stdout and
stderr in ``<log_dir>/<service>.log``, and waits until every service's liveliness token
(``vgf/alive/<service>/<instance>``) is present. It prints the status of each service (from its
``vgf/status/...`` queryable), and then watches: a service whose process exits or whose token
disappears is reported (and restarted with ``restart = true``). SIGINT / SIGTERM stop everything
cleanly: each service gets SIGTERM, then SIGKILL after ``stop_timeout_s``; the router goes last.

:class:`Launcher` is the same machinery as a Python object (tests, ``sim.demo``, ``bench/pipeline.py``).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("vgf.launcher")

SERVICES = ("slam", "mapper", "planner")
"""The services ``vgf up`` runs, in start order."""
ROOT = Path(__file__).resolve().parents[1]


@dataclass
class LauncherConfig:
    """``vgf up``: a Zenoh router and the SLAM, mapper and planner services, each its own process."""

    drone: str = "d1"
    """Drone id the SLAM service serves (the mapper and the planner serve every drone)."""
    router: bool = True
    """Start a Zenoh router (``vgf router``); off = join the router already running at ``endpoint``."""
    endpoint: str = "tcp/127.0.0.1:7447"
    """The router's endpoint: where it listens and where every service connects."""
    router_config: str = ""
    """Zenoh json5 file for the router (e.g. deploy/zenoh/secure/ground.json5); empty = safe default."""
    zenoh_config: str = ""
    """Zenoh json5 file for the services and the launcher's own session (credentials, TLS); empty = none."""
    services: list[str] = field(default_factory=lambda: list(SERVICES))
    """Services to run, of slam, mapper, planner."""
    slam: list[str] = field(default_factory=list)
    """Extra options for ``vgf slam`` (e.g. ["--tracker.n-features", "1000"])."""
    mapper: list[str] = field(default_factory=list)
    """Extra options for ``vgf mapper`` (e.g. ["--model", "models/vgfnet_lite.onnx", "--state-dir", "x"])."""
    planner: list[str] = field(default_factory=list)
    """Extra options for ``vgf planner`` (e.g. ["--costmap.flight-altitude", "20"])."""
    log_dir: str = "runs/logs"
    """Folder for one log file per process (<name>.log, appended)."""
    ready_timeout_s: float = 120.0
    """Seconds to wait for the router and for each service's liveliness token."""
    stop_timeout_s: float = 5.0
    """Seconds between SIGTERM and SIGKILL when stopping a process."""
    restart: bool = False
    """Restart a service whose process exits while the launcher runs."""
    status_interval_s: float = 0.0
    """Print every service's status this often (seconds); 0 = only at start and on changes."""
    print_commands: bool = False
    """Print the command line of every process and exit."""

    def __post_init__(self) -> None:
        bad = [s for s in self.services if s not in SERVICES]
        if bad:
            raise ValueError(f"LauncherConfig.services: unknown {bad}; choose from {list(SERVICES)}")
        if "/" not in self.endpoint:
            raise ValueError(f"LauncherConfig.endpoint looks like tcp/host:port, got {self.endpoint!r}")
        for name in ("ready_timeout_s", "stop_timeout_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"LauncherConfig.{name} must be > 0, got {getattr(self, name)}")


def instance_name(service: str, drone: str) -> str:
    """The instance id the launcher gives a service (``slam-<drone>``, ``mapper``, ``planner``)."""
    return f"slam-{drone}" if service == "slam" else service


def router_argv(cfg: LauncherConfig) -> list[str]:
    """``vgf router ...`` as the launcher runs it."""
    argv = ["vgf", "router"]
    if cfg.router_config:
        argv += ["--zenoh-config", cfg.router_config]
    argv += ["--listen", cfg.endpoint]
    return argv


def service_argv(cfg: LauncherConfig, service: str) -> list[str]:
    """``vgf <service> ...`` as the launcher runs it (the docker-compose commands are these)."""
    if service not in SERVICES:
        raise ValueError(f"unknown service {service!r}")
    argv = ["vgf", service, "--runtime.mode", "client", "--runtime.connect", cfg.endpoint]
    argv += ["--runtime.instance", instance_name(service, cfg.drone)]
    if service == "slam":
        argv += ["--runtime.drone-id", cfg.drone]
    if cfg.zenoh_config:
        argv += ["--runtime.zenoh-config", cfg.zenoh_config]
    argv += list(getattr(cfg, service))
    return argv


def python_argv(argv: list[str], python: str = sys.executable) -> list[str]:
    """A ``vgf ...`` command as ``python -m services.cli ...`` (no console script needed)."""
    assert argv[0] == "vgf"
    return [python, "-m", "services.cli", *argv[1:]]


def _host_port(endpoint: str) -> tuple[str, int] | None:
    """``("127.0.0.1", 7447)`` of ``tcp/127.0.0.1:7447`` (None for forms we cannot probe)."""
    try:
        proto, addr = endpoint.split("/", 1)
        host, port = addr.rsplit(":", 1)
        host = host.strip("[]")
        if host in ("0.0.0.0", "::"):
            host = "127.0.0.1"
        return host, int(port.split("#")[0])
    except ValueError:
        return None


def port_open(endpoint: str, timeout: float = 0.5) -> bool:
    """Whether something accepts TCP connections at the endpoint's host and port."""
    hp = _host_port(endpoint)
    if hp is None:
        return False
    try:
        with socket.create_connection(hp, timeout=timeout):
            return True
    except OSError:
        return False


class LaunchError(RuntimeError):
    """A process did not start or did not come alive in time."""


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen | None = None
    starts: int = 0
    _log: object = None

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None

    @property
    def running(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.popen is None else self.popen.poll()

    def log_tail(self, n: int = 3000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""


class Launcher:
    """Start, watch and stop the router and the services (see the module docstring).

    Args:
        cfg: the config.
        python: interpreter for the children (default: this one).
        env: extra environment variables for the children.
    """

    def __init__(self, cfg: LauncherConfig, python: str = sys.executable, env: dict[str, str] | None = None):
        self.cfg = cfg
        self.python = python
        self.log_dir = Path(cfg.log_dir)
        self.env = dict(os.environ)
        self.env.pop("ZENOH_CONFIG", None)
        self.env["PYTHONUNBUFFERED"] = "1"
        self.env["PYTHONPATH"] = str(ROOT) + (
            os.pathsep + self.env["PYTHONPATH"] if self.env.get("PYTHONPATH") else ""
        )
        self.env.update(env or {})
        self.children: dict[str, Child] = {}
        self._session = None
        self._alive: set[str] = set()
        self._alive_lock = threading.Condition()
        self._liveliness_sub = None
        self._stop = threading.Event()

    # ------------------------------------------------------------------ processes
    def _spawn(self, name: str, argv: list[str]) -> Child:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        child = self.children.get(name) or Child(name, argv, self.log_dir / f"{name}.log")
        child.argv = argv
        if child._log is None:
            child._log = open(child.log_path, "ab")  # noqa: SIM115 - closed in stop()
        child._log.write(f"\n--- {time.strftime('%Y-%m-%d %H:%M:%S')} start: {' '.join(argv)}\n".encode())
        child._log.flush()
        child.popen = subprocess.Popen(
            python_argv(argv, self.python),
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=child._log,
            stderr=subprocess.STDOUT,
            env=self.env,
            start_new_session=True,
        )
        child.starts += 1
        self.children[name] = child
        log.info("started %s (pid %d): %s", name, child.pid, " ".join(argv))
        return child

    def start_router(self) -> None:
        """Start the router and wait until its port accepts connections."""
        if port_open(self.cfg.endpoint):
            raise LaunchError(
                f"something already listens on {self.cfg.endpoint}: stop it, or set router = false"
            )
        child = self._spawn("router", router_argv(self.cfg))
        deadline = time.monotonic() + self.cfg.ready_timeout_s
        while not port_open(self.cfg.endpoint):
            if not child.running:
                raise LaunchError(f"router exited with {child.returncode}:\n{child.log_tail()}")
            if time.monotonic() > deadline:
                raise LaunchError(
                    f"router not listening on {self.cfg.endpoint} after {self.cfg.ready_timeout_s} s"
                )
            time.sleep(0.05)

    def _open_session(self) -> None:
        import zenoh

        from services.runtime.config import RuntimeConfig, open_session

        rc = RuntimeConfig(
            service="launcher",
            instance=f"launcher-{os.getpid()}",
            mode="client",
            connect=[self.cfg.endpoint],
            zenoh_config=self.cfg.zenoh_config or None,
        )
        self._session = open_session(rc)

        def on_token(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            with self._alive_lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    self._alive.add(key)
                else:
                    self._alive.discard(key)
                self._alive_lock.notify_all()

        self._liveliness_sub = self._session.liveliness().declare_subscriber(
            "vgf/alive/**", on_token, history=True
        )

    def alive_key(self, service: str) -> str:
        return f"vgf/alive/{service}/{instance_name(service, self.cfg.drone)}"

    def is_alive(self, service: str) -> bool:
        with self._alive_lock:
            return self.alive_key(service) in self._alive

    def wait_alive(self, services: list[str], timeout: float | None = None) -> None:
        """Block until every service's liveliness token is present (LaunchError on exit or timeout)."""
        deadline = time.monotonic() + (timeout or self.cfg.ready_timeout_s)
        want = {s: self.alive_key(s) for s in services}
        with self._alive_lock:
            while True:
                missing = [s for s, k in want.items() if k not in self._alive]
                if not missing:
                    return
                for s in missing:
                    ch = self.children.get(s)
                    if ch is not None and not ch.running:
                        raise LaunchError(
                            f"{s} exited with {ch.returncode} before it was alive:\n{ch.log_tail()}"
                        )
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LaunchError(f"not alive after {timeout or self.cfg.ready_timeout_s} s: {missing}")
                self._alive_lock.wait(min(left, 0.2))

    def wait_gone(self, service: str, timeout: float = 10.0) -> bool:
        """Block until the service's liveliness token disappears; True if it did."""
        deadline = time.monotonic() + timeout
        key = self.alive_key(service)
        with self._alive_lock:
            while key in self._alive:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._alive_lock.wait(min(left, 0.2))
        return True

    def start_service(self, service: str, wait: bool = True) -> Child:
        ch = self._spawn(service, service_argv(self.cfg, service))
        if wait:
            self.wait_alive([service])
        return ch

    def start(self) -> None:
        """Router (unless ``router = false``), the launcher's session, every service; wait until alive."""
        if self.cfg.router:
            self.start_router()
        self._open_session()
        for s in self.cfg.services:
            self.start_service(s, wait=False)
        self.wait_alive(list(self.cfg.services))

    def stop_child(self, name: str, kill: bool = False) -> int | None:
        """SIGTERM (SIGKILL with ``kill``, or after ``stop_timeout_s``) one process; returns its exit code."""
        ch = self.children.get(name)
        if ch is None or ch.popen is None:
            return None
        if ch.running:
            ch.popen.send_signal(signal.SIGKILL if kill else signal.SIGTERM)
            try:
                ch.popen.wait(self.cfg.stop_timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.1f s: SIGKILL", name, self.cfg.stop_timeout_s)
                ch.popen.kill()
                ch.popen.wait(5)
        return ch.returncode

    def restart(self, service: str, kill: bool = False) -> Child:
        self.stop_child(service, kill=kill)
        if self._session is not None:
            self.wait_gone(service)
        return self.start_service(service)

    def stop(self) -> dict[str, int | None]:
        """Stop every service (all at once: SIGTERM, then SIGKILL), then the router. Returns exit codes."""
        codes: dict[str, int | None] = {}
        names = [n for n in self.children if n != "router"]
        for n in names:
            ch = self.children[n]
            if ch.running:
                ch.popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.cfg.stop_timeout_s
        for n in names:
            ch = self.children[n]
            if ch.popen is None:
                continue
            try:
                ch.popen.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.1f s: SIGKILL", n, self.cfg.stop_timeout_s)
                ch.popen.kill()
                ch.popen.wait(5)
            codes[n] = ch.returncode
        if self._liveliness_sub is not None:
            try:
                self._liveliness_sub.undeclare()
            except Exception:  # noqa: BLE001 - the session may be gone with the router
                pass
            self._liveliness_sub = None
        if self._session is not None:
            self._session.close()
            self._session = None
        if "router" in self.children:
            codes["router"] = self.stop_child("router")
        for ch in self.children.values():
            if ch._log is not None:
                ch._log.close()
                ch._log = None
        return codes

    def __enter__(self) -> Launcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ status
    @property
    def session(self):
        return self._session

    def status(self, timeout: float = 2.0) -> list:
        """The ``Status`` of every running service instance (``vgf/status/**``)."""
        from proto import Status
        from services.runtime.service import get_messages

        if self._session is None:
            return []
        replies, _ = get_messages(self._session, "vgf/status/**", Status, timeout)
        return sorted(replies, key=lambda s: (s.service, s.instance))

    def status_table(self, timeout: float = 2.0) -> str:
        """One line per process: name, pid, process state, liveliness, and the service's counters."""
        by = {(st.service, st.instance): st for st in self.status(timeout)}
        lines = [f"{'process':<9} {'pid':>7} {'state':<12} {'alive':<5} details"]
        for name, ch in self.children.items():
            state = "running" if ch.running else f"exited({ch.returncode})"
            if name == "router":
                lines.append(f"{name:<9} {ch.pid or '-':>7} {state:<12} {'-':<5} {self.cfg.endpoint}")
                continue
            st = by.get((name, instance_name(name, self.cfg.drone)))
            alive = "yes" if self.is_alive(name) else "no"
            if st is None:
                detail = "no status reply"
            else:
                counters = " ".join(f"{k}={v}" for k, v in sorted(st.counters.items()) if v)
                detail = f"{st.state} up={st.uptime_s:.0f}s p50={st.latency_p50_ms:.1f}ms {counters}".strip()
            lines.append(f"{name:<9} {ch.pid or '-':>7} {state:<12} {alive:<5} {detail}")
        return "\n".join(lines)

    def watch(self, stop: threading.Event | None = None) -> None:
        """Until ``stop`` is set: report exits and lost tokens, restart when configured, print status."""
        stop = stop or self._stop
        last_status = time.monotonic()
        seen = {s: self.is_alive(s) for s in self.cfg.services}
        while not stop.wait(0.5):
            changed = False
            for s in self.cfg.services:
                ch = self.children.get(s)
                if ch is not None and not ch.running and ch.popen is not None:
                    log.warning("%s exited with %s (log: %s)", s, ch.returncode, ch.log_path)
                    if self.cfg.restart:
                        log.info("restarting %s", s)
                        self.start_service(s, wait=False)
                    else:
                        ch.popen = None
                    changed = True
                a = self.is_alive(s)
                if a != seen[s]:
                    log.info("%s is %s", s, "alive" if a else "gone")
                    seen[s] = a
                    changed = True
            if "router" in self.children and not self.children["router"].running:
                log.error("the router exited with %s: stopping", self.children["router"].returncode)
                return
            interval = self.cfg.status_interval_s
            if changed or (interval > 0 and time.monotonic() - last_status >= interval):
                print(self.status_table(), flush=True)
                last_status = time.monotonic()


def main_up(argv: list[str] | None = None) -> int:
    """``vgf up``: start everything, print the status, run until SIGINT / SIGTERM, stop cleanly."""
    from services.runtime.configcli import parse_config

    cfg = parse_config(LauncherConfig, argv, prog="vgf up", description=__doc__.split("\n\n")[0])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if cfg.print_commands:
        if cfg.router:
            print(json.dumps(router_argv(cfg)))
        for s in cfg.services:
            print(json.dumps(service_argv(cfg, s)))
        return 0
    launcher = Launcher(cfg)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    rc = 0
    try:
        try:
            launcher.start()
        except LaunchError as e:
            print(f"vgf up: {e}", file=sys.stderr)
            rc = 1
        else:
            print(launcher.status_table(), flush=True)
            print(
                f"vgf up: {len(cfg.services)} services alive on {cfg.endpoint}; logs in {cfg.log_dir}/ "
                "(Ctrl-C stops everything)",
                flush=True,
            )
            launcher.watch(stop)
    finally:
        codes = launcher.stop()
        for sig, h in previous.items():
            signal.signal(sig, h)
        if codes:
            print("stopped: " + ", ".join(f"{n}={c}" for n, c in codes.items()), flush=True)
    return rc


if __name__ == "__main__":
    raise SystemExit(main_up())
