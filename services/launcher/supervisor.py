"""The launcher's machinery (:class:`Launcher`): start the router and the services, wait for their
liveliness tokens, supervise and restart them, stop them (the behaviour is described in
:mod:`services.launcher`)."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from proto import Status
from services.launcher.config import (
    ROOT,
    LauncherConfig,
    instance_name,
    port_open,
    python_argv,
    router_argv,
    service_argv,
)
from services.launcher.process import Child, LaunchError
from services.runtime.config import RuntimeConfig, open_session
from services.runtime.service import get_messages

log = logging.getLogger("vgf.launcher")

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
