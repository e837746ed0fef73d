"""``vgf view``: follow one drone over Zenoh and log it to Rerun (:class:`LiveView`, :func:`main_view`).

Zenoh delivers samples on its own threads; they are only queued there (bounded: ``ViewConfig.queue``,
the overflow dropped and counted) and one thread of the view decodes and logs them, so Rerun's
per-thread time is never shared and a slow sink never stalls Zenoh.
"""

from __future__ import annotations

import logging
import queue
import signal
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import zenoh

from common.configcli import parse_config
from proto import HeightMap, keys
from services.runtime.config import RuntimeConfig, open_session
from services.runtime.log import setup_logging
from services.runtime.service import get_messages
from services.view.config import DEFAULT_VIEWER, ViewConfig
from services.view.core import ViewCore
from services.view.scene import height_mesh

log = logging.getLogger("vgf.view")

SPAWN_PORT = 9876
"""Port of the viewer ``--spawn`` starts (Rerun's default)."""


def open_recording(cfg: ViewConfig) -> rr.RecordingStream:
    """A new recording with the sinks of ``cfg``: the .rrd file, a spawned viewer, a running viewer."""
    rec = rr.RecordingStream(cfg.app_id)
    sinks: list[Any] = []
    if cfg.save:
        Path(cfg.save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(cfg.save))
    urls: list[str] = []
    if cfg.spawn:
        rec.spawn(port=SPAWN_PORT, connect=False)
        urls.append(DEFAULT_VIEWER.replace("9876", str(SPAWN_PORT)))
    if cfg.viewer and cfg.viewer not in urls:
        urls.append(cfg.viewer)
    sinks += [rr.GrpcSink(u) for u in urls]
    rec.set_sinks(*sinks)
    return rec


class LiveView:
    """One drone's streams over Zenoh into a Rerun recording, on a thread of its own.

    Args:
        cfg: the view's config.
        session: a Zenoh session to use (kept open at :meth:`stop`); None: one is opened from
            ``cfg.connect`` / ``cfg.zenoh_config`` in client mode and closed at :meth:`stop`.
    """

    def __init__(self, cfg: ViewConfig, session: zenoh.Session | None = None) -> None:
        self.cfg = cfg
        self._session = session
        self._own_session = session is None
        self._queue: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=cfg.queue)
        self._dropped = 0
        self._drop_lock = threading.Lock()
        self._core_lock = threading.Lock()
        """Held by the logging thread around the core's work, so :meth:`counters` reads a still copy."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subs: list[Any] = []
        self.rec: rr.RecordingStream | None = None
        self.core: ViewCore | None = None

    def __enter__(self) -> LiveView:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Open the recording and the session, subscribe, ask for the map, start logging."""
        cfg = self.cfg
        self.rec = open_recording(cfg)
        self.core = ViewCore(self.rec, cfg.drone, cfg.log)
        if self._session is None:
            rc = RuntimeConfig(
                service="view", mode="client", connect=[cfg.connect], zenoh_config=cfg.zenoh_config or None
            )
            self._session = open_session(rc)
        height = keys.height_key(cfg.drone)
        for key in self.core.streams:
            if key != height:  # map/height is a queryable: asked below, not put
                self._subs.append(self._session.declare_subscriber(key, self._on_sample))
        self._thread = threading.Thread(target=self._loop, name="vgf-view", daemon=True)
        self._thread.start()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            with self._drop_lock:
                self._dropped += 1

    def _query_map(self) -> None:
        assert self.core is not None and self._session is not None
        try:
            replies, errors = get_messages(self._session, keys.height_key(self.cfg.drone), HeightMap, 5.0)
        except Exception as e:  # noqa: BLE001 - a closed or failing session: the tiles still come
            log.warning("could not ask for the map of %s: %r", self.cfg.drone, e)
            return
        if not replies:
            log.info(
                "no map of %s yet (%s): following its tiles", self.cfg.drone, "; ".join(errors) or "no reply"
            )
            return
        with self._core_lock:
            self.core.handle_message("map", max(replies, key=lambda m: (m.epoch or 0, m.version)))

    def _loop(self) -> None:
        assert self.core is not None
        if self.cfg.query_map:
            self._query_map()
        while not self._stop.is_set():
            try:
                key, payload = self._queue.get(timeout=0.05)
            except queue.Empty:
                with self._core_lock:
                    self.core.flush()
                continue
            with self._core_lock:
                self.core.handle(key, payload)
        while True:  # what arrived before the stop is logged too
            try:
                key, payload = self._queue.get_nowait()
            except queue.Empty:
                break
            with self._core_lock:
                self.core.handle(key, payload)
        with self._core_lock:
            self.core.flush(force=True)

    def log_height_map(
        self, entity: str, heights: np.ndarray, origin: tuple[float, float], res: float
    ) -> None:
        """A reference height map (e.g. the simulator's true map) as a static mesh at ``entity``."""
        assert self.rec is not None and self.core is not None
        mesh = height_mesh(
            heights, origin[0], origin[1], res, self.cfg.log.map_max_cells, self.cfg.log.map_top_m
        )
        self.rec.log(
            entity,
            rr.Mesh3D(
                vertex_positions=mesh.positions,
                triangle_indices=mesh.triangles,
                vertex_normals=mesh.normals,
                vertex_colors=mesh.colors,
            ),
            static=True,
        )

    def counters(self) -> Counter[str]:
        """What was received, logged, refused and dropped so far."""
        with self._core_lock:
            out = Counter(self.core.counters) if self.core is not None else Counter()
        with self._drop_lock:
            if self._dropped:
                out["dropped_queue_full"] = self._dropped
        return out

    def stop(self, timeout: float = 10.0) -> Counter[str]:
        """Stop following, log what is pending, close the sinks (the .rrd is complete); the counters."""
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - a session closed under us
                pass
        self._subs.clear()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self._own_session and self._session is not None:
            self._session.close()
            self._session = None
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()
        return self.counters()


def summary(drone: str, c: Counter[str], save: str = "") -> str:
    """One line of what the view logged."""
    tiles = c["tiles_merged"] + c["tiles_empty"] + c["tiles_stale"]
    line = (
        f"vgf view {drone}: {c['frames_logged']} frames, {c['keypoints_logged']} keypoint sets, "
        f"{c['map_updates']} map meshes ({tiles} tiles, {c['maps_taken']} full maps), "
        f"{c['poses_logged']} poses ({c['flown_logged']} flown-path logs), {c['paths_logged']} paths; "
        f"{c['bad_messages']} bad messages, {c['log_errors']} log errors, {c['dropped_queue_full']} dropped"
    )
    return line + (f"; wrote {save}" if save else "")


def main_view(argv: list[str] | None = None) -> int:
    """``vgf view DRONE [--spawn] [--viewer URL] [--save out.rrd] [--duration S]``."""
    cfg = parse_config(
        ViewConfig, argv, prog="vgf view", description=(ViewConfig.__doc__ or "").split("\n")[0]
    )
    setup_logging("view", cfg.drone, cfg.log_level)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(sig, lambda *_: stop.set())
        except ValueError:  # not the main thread (an embedding caller stops us by --duration)
            pass
    view = LiveView(cfg)
    try:
        view.start()
    except Exception as e:  # noqa: BLE001 - no viewer to spawn, a bad endpoint, an unwritable file
        print(f"vgf view: could not start: {type(e).__name__}: {e}", file=sys.stderr)
        view.stop()
        return 2
    where = ", ".join(x for x in (cfg.save, cfg.viewer, "spawned viewer" if cfg.spawn else "") if x)
    print(
        f"vgf view {cfg.drone}: following vgf/{cfg.drone}/** on {cfg.connect}, logging to {where}", flush=True
    )
    t0 = time.monotonic()
    while not stop.wait(0.1):
        if cfg.duration and time.monotonic() - t0 >= cfg.duration:
            break
    counters = view.stop()
    print(summary(cfg.drone, counters, cfg.save), flush=True)
    return 0
