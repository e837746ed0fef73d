"""``vgf up``: a Zenoh router and the three services as separate processes, from one config.

::

    vgf up                                   # router on tcp/127.0.0.1:7447, slam (drone d1), mapper, planner
    vgf up --config deploy/vgf.toml          # the same from a file (the compose files run these commands)
    vgf up --print-commands                  # show the command of every process and exit
    vgf up --no-restart                      # report exits only; a dead router stops everything

The launcher starts the router (``vgf router``), waits until it accepts connections, then starts each
service (``vgf slam|mapper|planner``, Zenoh client mode, connected to the router) with its stdout and
stderr in ``<log_dir>/<service>.log``, and waits until every service's liveliness token
(``vgf/alive/<service>/<instance>``) is present. It prints the status of each service (from its
``vgf/status/...`` queryable), and then supervises (``restart = true``, the default; ``--no-restart``
turns it off):

* a service whose process exits is restarted after a backoff (``restart_backoff_s``, doubled for each
  restart of that process within ``restart_window_s``, at most ``restart_backoff_max_s``); every
  restart is counted (the ``restarts`` column of the status table) and logged;
* the router, when it exits, is restarted on the same endpoint; the services stay up and reconnect by
  themselves (a Zenoh client session retries its router, every 1 s to 4 s: their liveliness tokens
  and subscriptions come back without a restart); services that exit while the router is down are
  restarted once it listens again;
* a process that exits more than ``max_restarts`` times within ``restart_window_s`` is given up on:
  the launcher logs why (with the tail of its log), stops everything and ``vgf up`` exits with 1.

With ``restart = false`` an exited service is only reported, and a dead router stops everything
(exit 1). A service whose token disappears while its process runs (e.g. while the router is down) is
reported; one whose token stays away ``ready_timeout_s`` with the router up (a session that does not
reconnect) is killed, and restarted as above. SIGINT / SIGTERM stop everything cleanly: each service
gets SIGTERM, then SIGKILL after ``stop_timeout_s``; the router goes last.

:class:`Launcher` is the same machinery as a Python object (tests, ``pipeline.demo``, ``bench/pipeline.py``):
:meth:`Launcher.start` starts the supervisor thread once everything is alive, :meth:`Launcher.stop`
ends it before stopping the processes, and :attr:`Launcher.failure` says why it gave up.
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
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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
    state_dir: str = ""
    """Folder for what the services keep across restarts: the mapper's maps (<state_dir>/mapper) and the
    planner's goals (<state_dir>/planner), unless their own options set --state-dir; empty = none."""
    log_dir: str = "runs/logs"
    """Folder for one log file per process (<name>.log, appended)."""
    ready_timeout_s: float = 120.0
    """Seconds to wait for the router and for each service's liveliness token."""
    stop_timeout_s: float = 5.0
    """Seconds between SIGTERM and SIGKILL when stopping a process."""
    restart: bool = True
    """Restart a process (service or router) that exits while the launcher runs; off = report it only
    (and stop everything when the router exits)."""
    max_restarts: int = 5
    """Give up (stop everything, exit 1) when one process exits again after this many restarts within
    ``restart_window_s``."""
    restart_window_s: float = 60.0
    """The window, seconds, over which ``max_restarts`` counts restarts (and the backoff doubles)."""
    restart_backoff_s: float = 0.5
    """Seconds between an exit and the restart, doubled for each earlier restart within the window."""
    restart_backoff_max_s: float = 10.0
    """The longest backoff, seconds."""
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
        for name in ("ready_timeout_s", "stop_timeout_s", "restart_window_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"LauncherConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("max_restarts", "restart_backoff_s", "restart_backoff_max_s", "status_interval_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"LauncherConfig.{name} must be >= 0, got {getattr(self, name)}")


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
    extra = list(getattr(cfg, service))
    if cfg.state_dir and service in ("mapper", "planner") and "--state-dir" not in extra:
        argv += ["--state-dir", f"{cfg.state_dir.rstrip('/')}/{service}"]
    argv += extra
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
    """Times the process was started (the first start, the supervisor's restarts, API restarts)."""
    restarts: int = 0
    """Times the supervisor restarted it after it exited."""
    wanted: bool = False
    """The launcher means it to run: the supervisor restarts it when it exits (off after stop_child)."""
    started_at: float = 0.0
    """``time.monotonic()`` of the last start."""
    restart_times: deque[float] = field(default_factory=deque)
    """``time.monotonic()`` of the supervisor's restarts within ``restart_window_s``."""
    exit_seen: bool = False
    """The supervisor has seen (and reported) the exit of the current process."""
    due: float | None = None
    """``time.monotonic()`` at which the pending restart is due; None: none pending."""
    _log: Any = None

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


SUPERVISE_PERIOD_S = 0.1
"""How often the supervisor looks at the processes and the liveliness tokens."""


class Launcher:
    """Start, supervise and stop the router and the services (see the module docstring).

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
        self._session: Any = None
        self._alive: set[str] = set()
        self._alive_lock = threading.Condition()
        self._liveliness_sub = None
        self._stop = threading.Event()
        self._lock = threading.RLock()  # processes: spawn, stop_child, the supervisor's look
        self._supervisor: threading.Thread | None = None
        self._changed = threading.Event()
        self.failure: str | None = None
        """Why the supervisor gave up (a process exited too often, or the router with restart off)."""
        self.router_recoveries_s: list[float] = []
        """For each router restart: seconds from its exit until every service's token was back."""
        self._router_down_since: float | None = None
        self._all_alive_pending_since: float | None = None
        self._seen_alive: dict[str, bool] = {}
        self._absent_since: dict[str, float] = {}

    # ------------------------------------------------------------------ processes
    def _spawn(self, name: str, argv: list[str]) -> Child:
        with self._lock:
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
            child.started_at = time.monotonic()
            child.wanted, child.exit_seen, child.due = True, False, None
            self.children[name] = child
            self._absent_since.pop(name, None)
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
        # a client session reconnects to a restarted router by itself, and re-declares this subscriber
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

    def _will_restart(self, ch: Child) -> bool:
        """Whether the supervisor will start ``ch`` again (so its exit is not the end of a wait)."""
        return (
            self.cfg.restart
            and ch.wanted
            and self.failure is None
            and self._supervisor is not None
            and self._supervisor.is_alive()
        )

    def wait_alive(self, services: list[str], timeout: float | None = None) -> None:
        """Block until every service's liveliness token is present.

        LaunchError at timeout, when the supervisor gave up, or when a service exited and will not be
        restarted (while the supervisor restarts it, the wait goes on).
        """
        deadline = time.monotonic() + (timeout or self.cfg.ready_timeout_s)
        want = {s: self.alive_key(s) for s in services}
        with self._alive_lock:
            while True:
                missing = [s for s, k in want.items() if k not in self._alive]
                if not missing:
                    return
                if self.failure is not None:
                    raise LaunchError(f"the launcher gave up: {self.failure}")
                for s in missing:
                    ch = self.children.get(s)
                    if ch is not None and not ch.running and not self._will_restart(ch):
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
        """Router (unless ``router = false``), the launcher's session, every service; wait until alive;
        then supervise them on a thread (see the module docstring)."""
        if self.cfg.router:
            self.start_router()
        self._open_session()
        for s in self.cfg.services:
            self.start_service(s, wait=False)
        self.wait_alive(list(self.cfg.services))
        self._start_supervisor()

    def stop_child(self, name: str, kill: bool = False) -> int | None:
        """SIGTERM (SIGKILL with ``kill``, or after ``stop_timeout_s``) one process; returns its exit code.

        The supervisor does not restart a process stopped this way (:meth:`start_service` does)."""
        with self._lock:
            ch = self.children.get(name)
            if ch is None or ch.popen is None:
                return None
            ch.wanted, ch.due = False, None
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
        """End the supervisor, stop every service (all at once: SIGTERM, then SIGKILL), then the router.

        Returns the exit codes."""
        self._stop.set()
        if self._supervisor is not None and self._supervisor is not threading.current_thread():
            self._supervisor.join(10.0)
        codes: dict[str, int | None] = {}
        with self._lock:
            for ch in self.children.values():
                ch.wanted, ch.due = False, None
            names = [n for n in self.children if n != "router"]
            for n in names:
                ch = self.children[n]
                if ch.popen is not None and ch.running:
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

    # ------------------------------------------------------------------ supervision
    def _start_supervisor(self) -> None:
        if self._supervisor is not None or self._stop.is_set():
            return
        self._seen_alive = {s: self.is_alive(s) for s in self.cfg.services}
        self._supervisor = threading.Thread(
            target=self._supervise, name="vgf-launcher-supervisor", daemon=True
        )
        self._supervisor.start()

    @property
    def supervising(self) -> bool:
        """Whether the supervisor thread runs (it ends at :meth:`stop` or when it gives up)."""
        return self._supervisor is not None and self._supervisor.is_alive()

    def _supervise(self) -> None:
        while not self._stop.wait(SUPERVISE_PERIOD_S):
            try:
                with self._lock:
                    if self._stop.is_set():
                        return
                    self.supervise_once(time.monotonic())
            except Exception as e:  # noqa: BLE001 - the supervisor must not die silently
                log.error("supervisor: %r", e, exc_info=True)
            if self.failure is not None:
                return

    def _give_up(self, why: str) -> None:
        self.failure = why
        log.error("giving up: %s", why)
        self._changed.set()
        with self._alive_lock:
            self._alive_lock.notify_all()

    def _router_ready(self) -> bool:
        """The router runs and listens (always true with ``router = false``: not ours to watch)."""
        if not self.cfg.router:
            return True
        ch = self.children.get("router")
        return ch is not None and ch.running and self._router_down_since is None

    def supervise_once(self, now: float) -> None:
        """One look of the supervisor (called with the process lock held; see the module docstring)."""
        cfg = self.cfg
        names = (["router"] if cfg.router else []) + list(cfg.services)
        for name in names:
            ch = self.children.get(name)
            if ch is None or not ch.wanted or ch.popen is None:
                continue
            if ch.running:
                if name == "router" and self._router_down_since is not None:
                    if port_open(cfg.endpoint, timeout=0.2):
                        log.warning(
                            "router back on %s, %.1f s after it exited",
                            cfg.endpoint,
                            now - self._router_down_since,
                        )
                        self._router_down_since = None
                        self._changed.set()
                    elif now - ch.started_at > cfg.ready_timeout_s:
                        log.error(
                            "router not listening %.0f s after its restart: SIGKILL", cfg.ready_timeout_s
                        )
                        ch.popen.kill()
                continue
            if not ch.exit_seen:
                ch.exit_seen = True
                self._changed.set()
                log.warning("%s (pid %d) exited with %s (log: %s)", name, ch.pid, ch.returncode, ch.log_path)
                if name == "router":
                    self._router_down_since = now
                    self._all_alive_pending_since = now
                if not cfg.restart:
                    ch.wanted = False
                    if name == "router":
                        self._give_up(f"the router exited with {ch.returncode} and restart is off")
                        return
                    continue
                while ch.restart_times and now - ch.restart_times[0] > cfg.restart_window_s:
                    ch.restart_times.popleft()
                recent = len(ch.restart_times)
                if recent >= cfg.max_restarts:
                    ch.wanted = False
                    self._give_up(
                        f"{name} exited with {ch.returncode} after {recent} restarts within "
                        f"{cfg.restart_window_s:g} s (max_restarts = {cfg.max_restarts}); "
                        f"its log {ch.log_path} ends:\n{ch.log_tail(2000)}"
                    )
                    return
                backoff = min(cfg.restart_backoff_max_s, cfg.restart_backoff_s * 2**recent)
                ch.due = now + backoff
                log.warning(
                    "restarting %s in %.1f s (restart %d of at most %d within %g s)",
                    name,
                    backoff,
                    recent + 1,
                    cfg.max_restarts,
                    cfg.restart_window_s,
                )
            if ch.due is None or now < ch.due:
                continue
            if name != "router" and not self._router_ready():
                continue  # a service started while the router is down would fail to connect
            ch.restart_times.append(now)
            argv = router_argv(cfg) if name == "router" else service_argv(cfg, name)
            self._spawn(name, argv)
            ch.restarts += 1  # after the spawn: whoever sees the count sees the new process
            log.warning("restarted %s (restart %d, pid %d)", name, ch.restarts, ch.pid)
        self._look_at_tokens(now)

    def _look_at_tokens(self, now: float) -> None:
        cfg = self.cfg
        for s in cfg.services:
            a = self.is_alive(s)
            if a != self._seen_alive.get(s):
                log.info("%s is %s", s, "alive" if a else "gone")
                self._seen_alive[s] = a
                self._changed.set()
            ch = self.children.get(s)
            if a or ch is None or not ch.running or not ch.wanted or not self._router_ready():
                self._absent_since.pop(s, None)
                continue
            since = self._absent_since.setdefault(s, now)
            if now - since > cfg.ready_timeout_s and cfg.restart:
                log.error(
                    "%s runs but its token is gone for %.0f s with the router up: SIGKILL (it is restarted)",
                    s,
                    now - since,
                )
                if ch.popen is not None:
                    ch.popen.kill()
                self._absent_since.pop(s, None)
        if self._all_alive_pending_since is not None and all(self._seen_alive.get(s) for s in cfg.services):
            took = now - self._all_alive_pending_since
            self.router_recoveries_s.append(took)
            log.warning("all %d services alive again %.1f s after the router exited", len(cfg.services), took)
            self._all_alive_pending_since = None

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
        """One line per process: name, pid, process state, liveliness, restarts and the service's counters."""
        by = {(st.service, st.instance): st for st in self.status(timeout)}
        lines = [f"{'process':<9} {'pid':>7} {'state':<12} {'alive':<5} {'restarts':>8} details"]
        for name, ch in list(self.children.items()):
            if ch.running:
                state = "running"
            elif ch.due is not None:
                state = "restarting"
            else:
                state = f"exited({ch.returncode})"
            head = f"{name:<9} {ch.pid or '-':>7} {state:<12}"
            if name == "router":
                lines.append(f"{head} {'-':<5} {ch.restarts:>8} {self.cfg.endpoint}")
                continue
            st = by.get((name, instance_name(name, self.cfg.drone)))
            alive = "yes" if self.is_alive(name) else "no"
            if st is None:
                detail = "no status reply"
            else:
                counters = " ".join(f"{k}={v}" for k, v in sorted(st.counters.items()) if v)
                detail = f"{st.state} up={st.uptime_s:.0f}s p50={st.latency_p50_ms:.1f}ms {counters}".strip()
            lines.append(f"{head} {alive:<5} {ch.restarts:>8} {detail}")
        return "\n".join(lines)

    def watch(self, stop: threading.Event | None = None) -> None:
        """Until ``stop`` is set or the supervisor gives up (:attr:`failure`): print the status table on
        every change the supervisor reports (exits, restarts, tokens), and every ``status_interval_s``."""
        stop = stop or self._stop
        self._start_supervisor()
        last_status = time.monotonic()
        while not stop.wait(0.5):
            if self.failure is not None:
                return
            interval = self.cfg.status_interval_s
            if self._changed.is_set() or (interval > 0 and time.monotonic() - last_status >= interval):
                self._changed.clear()
                print(self.status_table(), flush=True)
                last_status = time.monotonic()


def main_up(argv: list[str] | None = None) -> int:
    """``vgf up``: start everything, print the status, supervise until SIGINT / SIGTERM, stop cleanly.

    Exit status 0 after a signal, 1 when a process did not start or the supervisor gave up."""
    from common.configcli import parse_config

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
            restart = (
                f"restart on, at most {cfg.max_restarts} per process within {cfg.restart_window_s:g} s"
                if cfg.restart
                else "restart off"
            )
            print(
                f"vgf up: {len(cfg.services)} services alive on {cfg.endpoint}; logs in {cfg.log_dir}/; "
                f"{restart} (Ctrl-C stops everything)",
                flush=True,
            )
            launcher.watch(stop)
            if launcher.failure is not None:
                print(launcher.status_table(), flush=True)
                print(f"vgf up: gave up: {launcher.failure}", file=sys.stderr, flush=True)
                rc = 1
    finally:
        codes = launcher.stop()
        for sig, h in previous.items():
            signal.signal(sig, h)
        if codes:
            print("stopped: " + ", ".join(f"{n}={c}" for n, c in codes.items()), flush=True)
    return rc


if __name__ == "__main__":
    raise SystemExit(main_up())
