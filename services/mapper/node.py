"""The mapper node: wires :class:`services.mapper.core.MapperCore` to a bus (Zenoh or the FakeBus).

(About 700 lines: the handlers of its six streams, its queries and its persistence hooks share
one drone state and its lock, and read best together; the logic is in ``core`` and ``fusion``.)

Subscriptions (every drone at once; the runtime's per-drone dispatcher,
:class:`services.runtime.drones.Drones`, takes the drone id from the key, validated there by
``proto.keys``, and hands the message to the drone's state in the core):

* ``vgf/*/camera/frame`` (Frame) and ``vgf/*/slam/keypoints`` (Keypoints): paired by seq in the core;
* ``vgf/*/map/prior`` (HeightMap): replaces the drone's map (unless it is the prior the map already
  started from: the same ``prior_id``, or the same content when the client gives no id), then the whole
  new map is published as one tile. A prior without one finite height is refused (``priors_rejected``).
  Every prior taken (installed or ignored as the same) is confirmed with a ``MapInfo``. The prior's
  ``crs`` stays with the drone's map (saved with it) and is put on every tile, reply and MapInfo of it.

Frames go through the runtime's epoch rule (:mod:`services.runtime.epochs`): a restarted drone or a seq
jump opens a new epoch and clears the drone's pairing cache; stale frames are dropped (``dropped_stale``).

Outputs:

* ``vgf/<drone>/map/update`` (HeightMapTile): after every mapping moment, the bounding box of the cells
  it changed (an empty 0 x 0 tile when it changed none, so that every frame used is answered), with the
  map ``(epoch, version)`` and the ``frame_seq`` / ``frame_stamp`` of the frame;
* ``vgf/<drone>/map/info`` (MapInfo, put and queryable): what the mapper holds for the drone (state,
  prior id, epoch, version); put when a prior is taken, and (at most every ``NO_MAP_INFO_S``) while
  frames arrive for a drone with no map, so the client knows to send its prior;
* ``vgf/<drone>/map/height`` (queryable, HeightMap): the whole map, or a region given by the selector
  parameters ``r0;c0;h;w`` (cells) or ``x0;y0;x1;y1`` (world metres), separated by ``;`` or ``&``.
  A region answer is itself a HeightMap whose ``x0, y0`` is the region's corner. A wildcard query
  (``vgf/*/map/height``) gets one reply per drone.

One worker thread runs the mapping moments (the model is the slow part), always on the newest pair
of each drone with work; the subscription handlers only file messages into the pairing cache. The
worker takes the pairs of up to ``batch.max_size`` different drones at once, round robin, and runs
them through the model in one call (:meth:`MapperCore.run_batch`; a moment that fails does so alone);
when fewer drones than that have a pair ready and it holds more, it may wait up to
``batch.max_wait_ms`` for theirs (0, the default: it never waits). Each drone's tile is published once
its batch is done. Status metrics: ``step_ms_p50`` and ``model_ms_p50`` (a moment's share of its
batch), ``frame_to_tile_ms_p50``, ``batch_size_p50`` / ``batch_size_mean``; counters ``batches``
(model calls) and ``batch_fallbacks`` (a batched call that failed and ran one call per moment).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np

from proto import Frame, HeightMap, HeightMapTile, Keypoints, MapInfo, Message, ProtoError, decode_image, keys
from services.mapper.backends import Backend
from services.mapper.config import BatchConfig
from services.mapper.core import DroneState, MapperCore, Moment, parse_query_params, parse_region
from services.mapper.fusion import StepResult
from services.mapper.gridmap import GridMap, Tile
from services.mapper.inputs import pose_from_camera
from services.mapper.persist import MapStore, load_map, load_prior_file
from services.mapper.raycast import CameraView
from services.runtime.bus import BaseBus, Outputs
from services.runtime.config import FleetConfig
from services.runtime.drones import Drones
from services.runtime.epochs import NEW_EPOCH, STALE, EpochTracker
from services.runtime.log import RateLimitedLog
from services.runtime.ownership import HANDOFF_PARAM, FleetShare, handoff_requester

log = logging.getLogger("vgf.mapper")

FRAME_QUEUE = 8
"""Newest frames held per drone by the frame subscription before the pairing cache."""
PRIOR_QUEUE = 2
"""Newest priors held per drone by the prior subscription (each drone its own queue): a burst keeps the
newest, which supersedes the older ones (counted ``dropped``); a client re-sends until confirmed."""
NO_MAP_INFO_S = 2.0
"""How often a ``MapInfo`` with state ``no-map`` is put while frames arrive for a drone without map."""


def next_epoch(folder: Path | None, clock: Callable[[], float] = time.time) -> int:
    """The mapper's epoch for this start: milliseconds since the Unix epoch, and above the last one
    recorded in ``folder/epoch`` (written back), so ``(epoch, version)`` never goes back across restarts
    even when the clock does."""
    now = int(clock() * 1000)
    if folder is None:
        return now
    f = Path(folder) / "epoch"
    try:
        last = int(f.read_text().strip() or 0)
    except (OSError, ValueError):
        last = 0
    epoch = max(now, last + 1)
    try:
        tmp = f.with_suffix(".tmp")
        tmp.write_text(f"{epoch}\n")
        tmp.replace(f)
    except OSError as e:
        log.warning("could not record the mapper epoch in %s: %r", f, e)
    return epoch


def frame_keypoints_match(frame: Frame, kp: Keypoints) -> bool:
    """Keypoints belong to a frame of the same seq only when they carry its stamp and session."""
    if kp.stamp != frame.stamp:
        return False
    return kp.session is None or frame.session is None or kp.session == frame.session


def prior_id_of(gmap: GridMap | None) -> int | None:
    """The client's ``prior_id`` a map started from (kept as its prior digest ``id:<n>``)."""
    if gmap is None or not gmap.prior_digest.startswith("id:"):
        return None
    try:
        return int(gmap.prior_digest[3:])
    except ValueError:
        return None


def crs_of(gmap: GridMap | None) -> str:
    """The CRS a map's origin and cell size are in (its prior's; "" for none)."""
    return gmap.crs if gmap is not None else ""


def _is_service_key(key: str) -> bool:
    """``vgf/status/**`` and ``vgf/alive/**`` also match ``vgf/*/map/...``: not a query for maps."""
    parts = key.split("/")
    return len(parts) > 1 and parts[1] in keys.RESERVED_DRONE_IDS


def tile_message(
    drone_id: str,
    tile: Tile,
    epoch: int = 0,
    frame: tuple[int, float] | None = None,
    prior_id: int | None = None,
    crs: str = "",
) -> HeightMapTile:
    """A fusion tile as the wire message (``frame``: the seq and stamp of the frame behind it; ``crs``:
    the map's)."""
    return HeightMapTile(
        drone_id=drone_id,
        crs=crs or None,
        version=tile.version,
        epoch=epoch,
        frame_seq=frame[0] if frame is not None else None,
        frame_stamp=frame[1] if frame is not None else None,
        prior_id=prior_id,
        x0=tile.origin[0],
        y0=tile.origin[1],
        res=tile.res,
        grid_rows=tile.map_shape[0],
        grid_cols=tile.map_shape[1],
        row0=tile.r0,
        col0=tile.c0,
        heights=tile.heights,
        confidence=tile.confidence,
    )


def full_tile(gmap: GridMap, weight_cap: float) -> Tile:
    """The whole map as one tile (published after a new prior)."""
    return Tile(
        r0=0,
        c0=0,
        heights=gmap.heights.copy(),
        confidence=gmap.confidence(weight_cap),
        version=gmap.version,
        origin=gmap.origin,
        res=gmap.res,
        map_shape=gmap.shape,
    )


def empty_tile(gmap: GridMap) -> Tile:
    """A 0 x 0 tile at the map's version: a moment that changed no cell."""
    z = np.zeros((0, 0), np.float32)
    return Tile(
        r0=0,
        c0=0,
        heights=z,
        confidence=z,
        version=gmap.version,
        origin=gmap.origin,
        res=gmap.res,
        map_shape=gmap.shape,
    )


def map_message(drone_id: str, gmap: GridMap, weight_cap: float, epoch: int = 0) -> HeightMap:
    return HeightMap(
        drone_id=drone_id,
        version=gmap.version,
        epoch=epoch,
        prior_id=prior_id_of(gmap),
        crs=gmap.crs or None,
        x0=gmap.origin[0],
        y0=gmap.origin[1],
        res=gmap.res,
        heights=gmap.heights,
        confidence=gmap.confidence(weight_cap),
    )


def frame_pose(frame: Frame) -> tuple[float, float, float]:
    """The drone's ``(x, y, yaw)``: the frame's ``drone_pose`` when given, else from the camera pose."""
    if frame.drone_pose is not None:
        p = frame.drone_pose
        return float(p[0]), float(p[1]), float(p[3])
    return pose_from_camera(frame.world_T_camera)


def moment_of(frame: Frame, kp: Keypoints | None) -> Moment:
    """Decode a pair into plain data (raises ``ProtoError`` for an image that does not decode)."""
    image = decode_image(frame.image)
    k = frame.intrinsics
    return Moment(
        seq=frame.seq,
        pose=frame_pose(frame),
        image=image,
        kp_world=kp.points if kp is not None else None,
        kp_sigma=kp.sigma if kp is not None else None,
        depth=frame.depth,
        stamp=frame.stamp,
        view=CameraView(frame.world_T_camera, (k.fx, k.fy, k.cx, k.cy), image.shape[1], image.shape[0]),
    )


class MapperNode:
    """The mapper on a bus.

    Args:
        bus: a ``services.runtime.Service`` or a ``FakeBus``.
        core: drones, pairing and fusion.
        backend: the inference engine.
        store: where maps are saved (None: no persistence).
        save_interval_s: seconds between saves of changed maps.
        allowed: serve only these drone ids (None: every valid id).
        clock: wall-clock source (``time.time``), for pairing timeouts, latency figures and the batch wait.
        epoch: the mapper epoch (default :func:`next_epoch` of the store's folder).
        batch: how several drones' moments share one model call (default :class:`BatchConfig`'s).
        fleet: how several mapper instances share the drones (``--fleet.shard``; default: this one serves
            every drone). A drone this instance comes to own is taken over from the instance that held
            it (its map by a ``map/height?handoff=<me>`` query, which releases it there), else from the
            store, else from the client's prior.
    """

    def __init__(
        self,
        bus: BaseBus,
        core: MapperCore,
        backend: Backend,
        store: MapStore | None = None,
        save_interval_s: float = 5.0,
        allowed: set[str] | None = None,
        clock: Callable[[], float] = time.time,
        epoch: int | None = None,
        batch: BatchConfig | None = None,
        fleet: FleetConfig | None = None,
    ) -> None:
        self.bus = bus
        self.core = core
        if core.pair_match is None:
            core.pair_match = frame_keypoints_match
        if store is not None:  # a drone evicted from memory (max_drones) gets its saved map back first
            fallback = core.map_factory

            def factory(drone_id: str, near: tuple[float, float]) -> GridMap | None:
                saved = self._saved_map(drone_id)
                if saved is not None:
                    return saved
                return fallback(drone_id, near) if fallback is not None else None

            core.map_factory = factory
            if core.on_evict is None:
                core.on_evict = self._save_one
        self.epoch = epoch if epoch is not None else next_epoch(store.folder if store is not None else None)
        """This start's mapper epoch (``next_epoch``): tiles, replies and MapInfo carry it."""
        self._epochs = EpochTracker()
        self._no_map_warned: dict[str, float] = {}
        self._last_frame: dict[str, int] = {}
        self.backend = backend
        self.store = store
        self.save_interval_s = save_interval_s
        self.allowed = allowed
        self.clock = clock
        self._wake = threading.Condition()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._last_save = time.monotonic()
        self._synced: dict[str, int] = {}
        self._sync_lock = threading.Lock()
        self._step_ms: deque[float] = deque(maxlen=256)
        self._model_ms: deque[float] = deque(maxlen=256)
        self._f2t_ms: deque[float] = deque(maxlen=256)
        self.batch = batch if batch is not None else BatchConfig()
        self._batch_sizes: deque[float] = deque(maxlen=256)
        self._ready_since: float | None = None
        """The node-clock time the worker first found a pair ready and waited for more (batch wait)."""
        self._declared = False
        self._ratelog = RateLimitedLog(log)
        self.drones: Drones[DroneState] = Drones(
            self._state, count=self._count_core, log=log, allowed=allowed, keep=False
        )
        """The runtime's per-drone dispatcher over the core's drones (``MapperCore.drone`` creates,
        limits and evicts them)."""
        self.fleet = fleet if fleet is not None else FleetConfig()
        self._takeover_lock = threading.Lock()
        self.share: FleetShare | None = FleetShare(bus, self.fleet, bus.service) if self.fleet.shard else None
        """This instance's share of the fleet (``--fleet.shard``), else None."""
        if self.share is not None:
            bus.set_drones_source(self.served)

    # ------------------------------------------------------------------------------ epochs, fleet
    def epoch_of(self, gmap: GridMap | None) -> int:
        """The epoch a drone's tiles, replies and MapInfo carry: this start's, or the map's when that is
        later (a map taken over from an instance that started later, or loaded from a store it wrote)."""
        return max(self.epoch, gmap.epoch) if gmap is not None else self.epoch

    def serves(self, drone: str) -> bool:
        """Whether this instance serves ``drone`` (always, unless it shares a fleet)."""
        return self.share is None or self.share.serves(drone)

    def served(self) -> dict[str, int]:
        """The drones this instance serves now, each with its map version (Status ``drones``)."""
        out = {}
        for d, st in list(self.core.drones.items()):
            if self.serves(d):
                gmap = st.map
                out[d] = gmap.version if gmap is not None else 0
        return out

    def _take_over(self, drone: str) -> bool:
        """A drone this instance now owns and does not hold: ask the other instances for its map
        (``map/height?handoff=<me>``; the one holding it answers and releases it). True when a map came."""
        assert self.share is not None
        sel = f"{keys.height_key(drone)}?{self.share.handoff_params()}"
        try:
            replies = self.bus.query(sel, HeightMap, timeout=self.fleet.handoff_timeout_s)
        except Exception as e:  # no answer: the store or the client's prior will do
            log.info("handoff query for %s failed: %r", drone, e)
            replies = []
        maps = [m for m in replies if isinstance(m, HeightMap) and m.drone_id == drone]
        if not maps:
            self.bus.count("takeovers_without_state")
            return False
        best = max(maps, key=lambda m: (m.epoch or 0, m.version))
        cap = self.core.params.weight_cap
        weight = np.clip(best.confidence, 0, 1).astype(np.float32) * np.float32(cap)
        gmap = GridMap(
            best.heights,
            weight,
            (weight > 0).astype(np.int32),
            (best.x0, best.y0),
            best.res,
            version=best.version,
            prior_digest=f"id:{best.prior_id}" if best.prior_id is not None else "",
            crs=best.crs or "",
            epoch=best.epoch or 0,
        )
        if not self.core.set_map(drone, gmap, is_prior=False):
            return False
        self.bus.count("handoffs_in")
        log.info(
            "took %s over: map %dx%d, epoch %s, version %d", drone, *gmap.shape, best.epoch, best.version
        )
        return True

    def _release(self, drone: str, to: str) -> None:
        """Hand ``drone`` over to instance ``to`` (its handoff query was answered): save and drop it here."""
        st = self.core.drones.get(drone)
        if st is not None and self.store is not None and st.dirty:
            try:
                self._save_one(st)
            except OSError as e:
                log.error("saving the map of %s before its handoff failed: %r", drone, e)
        self.core.release(drone)
        self._epochs.forget(drone)
        if self.share is not None:
            self.share.release(drone, to)

    # ------------------------------------------------------------------------------ setup
    def restore(self) -> int:
        """Load every saved map from the store (before :meth:`declare`); returns how many."""
        if self.store is None:
            return 0
        if self.share is not None:  # a shared fleet: a drone's map is taken over when it is first heard
            log.info("sharing a fleet: saved maps are loaded per drone at takeover, not at start")
            return 0  # of (from its live holder first, whose map may be newer than the saved one)
        maps, problems = self.store.load_all()
        for p in problems:
            log.warning("skipped a saved map: %s", p)
            self.bus.count("bad_saved_maps")
        n = 0
        for drone, gmap in maps.items():
            if self.allowed is not None and drone not in self.allowed:
                continue
            gmap.epoch += 1  # tiles after the last save may have been published at the saved epoch
            if self.core.set_map(drone, gmap, is_prior=False):
                self.core.drones[drone].dirty = False
                n += 1
                log.info("restored map of %s: %dx%d, version %d", drone, *gmap.shape, gmap.version)
        return n

    def _saved_map(self, drone: str) -> GridMap | None:
        """The drone's map saved in the store, or None."""
        if self.store is None:
            return None
        try:
            path = self.store.path_for(drone)
            if not path.is_file():
                return None
            _, gmap = load_map(path)
        except (OSError, ValueError, KeyError) as e:
            log.warning("could not read the saved map of %s: %r", drone, e)
            return None
        gmap.epoch += 1  # tiles after the last save may have been published at the saved epoch
        log.info("map of %s (version %d) reloaded from %s", drone, gmap.version, path)
        return gmap

    def declare(self) -> None:
        """Subscribe and declare the queryable on the bus."""
        b = self.bus
        route = self.drones.route
        owned = self.share is not None and self.fleet.subscribe == "owned"
        frames = b.subscribe(
            keys.any_drone("frame"),
            Frame,
            route(self.on_frame),
            latest_only=True,
            queue=FRAME_QUEUE,
            with_key=True,
            dynamic=owned,
        )
        kps = b.subscribe(
            keys.any_drone("keypoints"), Keypoints, route(self.on_keypoints), with_key=True, dynamic=owned
        )
        b.subscribe(
            keys.any_drone("prior"),
            HeightMap,
            route(self.on_prior),
            latest_only=True,
            queue=PRIOR_QUEUE,
            with_key=True,
            filtered=not owned,  # --fleet.subscribe owned: every drone's prior, to learn its id
        )
        if owned:
            assert self.share is not None

            def gain(drone: str) -> None:
                b.add_key(frames, keys.frame_key(drone))
                b.add_key(kps, keys.keypoints_key(drone))
                log.info("subscribed to the frames and keypoints of %s (owned here)", drone)

            def lose(drone: str) -> None:
                b.remove_key(frames, keys.frame_key(drone))
                b.remove_key(kps, keys.keypoints_key(drone))
                log.info("unsubscribed from %s (owned by another instance now)", drone)

            self.share.watch_owned(gain, lose)
        b.declare_queryable(keys.any_drone("height"), self.on_height_query)
        b.declare_queryable(keys.any_drone("info"), self.on_info_query)
        b.set_metric("epoch", float(self.epoch))
        b.set_metric("window", float(self.core.params.window.size))
        b.set_metric("n_keypoints", float(self.core.n_keypoints))
        self._declared = True

    def start(self) -> None:
        """:meth:`restore` (when not done), :meth:`declare` and start the worker thread."""
        if not self._declared:
            self.declare()
        self._worker = threading.Thread(target=self._loop, name="vgf-mapper-worker", daemon=True)
        self._worker.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the worker and save every changed map (idempotent)."""
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        if self._worker is not None and self._worker is not threading.current_thread():
            self._worker.join(timeout)
        self.save_all()

    # ------------------------------------------------------------------------------ handlers
    def _count_core(self, name: str, n: int = 1) -> None:
        """A refusal of the dispatcher, counted with the core's service counters."""
        self.core.count_service(name, n)
        self._sync_counters()

    def _state(self, drone: str) -> DroneState | None:
        """The core's state of ``drone`` (None, counted by the core, when it serves too many; None,
        counted ``not_owned``, for a drone another instance of a shared fleet serves). A drone this
        instance comes to own is first taken over (:meth:`_take_over`)."""
        if self.share is not None:
            self.share.track(drone)  # --fleet.subscribe owned: the frames of a drone owned here
            if not self.share.serves(drone):
                self.bus.count("not_owned")
                return None
            if drone not in self.core.drones:
                with self._takeover_lock:
                    if drone not in self.core.drones:
                        self._take_over(drone)
        st = self.core.drone(drone)
        if st is None:
            self._sync_counters()
        return st

    def on_frame(self, drone: str, st: DroneState, msg: Frame) -> Outputs:
        verdict = self._epochs.observe(drone, msg.seq, msg.session)
        if verdict.gap > 0:
            with st.cache_lock:  # seqs the drone skipped: lost on the way (frames go out droppable)
                st.counters["frames_missing"] += verdict.gap
        if verdict.action == STALE:
            with st.cache_lock:
                st.counters["dropped_stale"] += 1
            self._ratelog.info(f"stale:{drone}", "frame of %s dropped: %s", drone, verdict.reason)
            self._sync_counters()
            return None
        if verdict.action == NEW_EPOCH and verdict.epoch > 1:
            self.core.new_epoch(drone)
            log.warning("drone %s epoch %d: %s; pairing starts over", drone, verdict.epoch, verdict.reason)
        if self.core.on_frame(drone, msg.seq, msg, self.clock()):
            self._notify()
        elif self.core.unpaired_after_s is not None:
            self._notify()
        self._sync_counters()
        return None

    def on_keypoints(self, drone: str, st: DroneState, msg: Keypoints) -> Outputs:
        if self.core.on_keypoints(drone, msg.frame_seq, msg):
            self._notify()
        self._sync_counters()
        return None

    def on_prior(self, drone: str, st: DroneState, msg: HeightMap) -> Outputs:
        if not np.isfinite(msg.heights).any():
            with st.lock:
                st.counters["priors_rejected"] += 1
            log.warning("prior for %s refused: no cell has a finite height (the map is kept)", drone)
            self._sync_counters()
            return None
        p = self.core.params
        gmap = GridMap.from_prior(
            msg.heights, (msg.x0, msg.y0), msg.res, p.prior_weight, msg.confidence, crs=msg.crs or ""
        )
        gmap.version = msg.version
        gmap.epoch = self.epoch
        if msg.prior_id is not None:
            gmap.prior_digest = f"id:{msg.prior_id}"
        if st.map is None:  # a drone evicted from memory: its saved map, when it started from this prior
            saved = self._saved_map(drone)
            if saved is not None and saved.prior_digest == gmap.prior_digest:
                self.core.set_map(drone, saved, is_prior=False)
        rejected_before = st.counters["priors_rejected"]
        installed = self.core.set_map(drone, gmap)
        self._sync_counters()
        if st.counters["priors_rejected"] > rejected_before:
            return None  # refused (its resolution; counted and logged by the core): no confirmation
        self._no_map_warned.pop(drone, None)
        out: list[tuple[str, Message]] = []
        if not installed:
            log.info("prior for %s ignored (the current map already started from it)", drone)
        else:
            with st.lock:
                tile = full_tile(st.map, p.weight_cap)
                pid = prior_id_of(st.map)
                crs = crs_of(st.map)
            log.info(
                "prior %s for %s installed: %dx%d at res %.2f, version %d, CRS %s",
                msg.prior_id if msg.prior_id is not None else "(no id)",
                drone,
                *gmap.shape,
                gmap.res,
                tile.version,
                (crs[:40] + "...") if len(crs) > 40 else (crs or "none"),
            )
            ep = self.epoch_of(st.map)
            out.append((keys.update_key(drone), tile_message(drone, tile, ep, prior_id=pid, crs=crs)))
        out.append((keys.info_key(drone), self.map_info(drone)))
        return out

    def map_info(self, drone: str) -> MapInfo:
        """What the mapper holds for ``drone`` (the ``map/info`` message)."""
        st = self.core.drones.get(drone)
        gmap = st.map if st is not None else None
        if gmap is None:
            return MapInfo(
                drone_id=drone,
                state="no-map",
                epoch=self.epoch,
                version=0,
                last_frame_seq=self._last_frame.get(drone),
            )
        with st.lock:  # type: ignore[union-attr]
            return MapInfo(
                drone_id=drone,
                state="mapping",
                epoch=self.epoch_of(gmap),
                version=gmap.version,
                prior_id=prior_id_of(gmap),
                grid_rows=gmap.shape[0],
                grid_cols=gmap.shape[1],
                res=gmap.res,
                x0=gmap.origin[0],
                y0=gmap.origin[1],
                last_frame_seq=self._last_frame.get(drone),
                crs=gmap.crs or None,
            )

    def on_info_query(self, key: str, params: dict[str, str]):
        """``map/info``: one MapInfo per drone the key names (a wildcard: every drone with state)."""
        if _is_service_key(key):
            return None
        if "*" in key:
            return [(keys.info_key(d), self.map_info(d)) for d in list(self.core.drones) if self.serves(d)]
        drone = self.drones.drone_of(key)
        if drone is None:
            raise ValueError(f"{key!r}: not a valid drone key")
        if not self.serves(drone):  # a shared fleet: the owner answers for it
            raise LookupError(f"drone {drone!r} is served by another instance")
        return self.map_info(drone)

    def on_height_query(self, key: str, params: dict[str, str]):
        """``map/height``: the whole map or a region (module docstring)."""
        if _is_service_key(key):  # a status query (vgf/status/**) is no map query: answer nothing
            return None
        if any("&" in v for v in params.values()):  # "r0=1&c0=2" as well as Zenoh's "r0=1;c0=2"
            params = parse_query_params(";".join(f"{k}={v}" for k, v in params.items()))
        to = handoff_requester(params, self.bus.instance)
        params = {k: v for k, v in params.items() if k != HANDOFF_PARAM}
        if "*" in key:
            out = []
            for drone, st in list(self.core.drones.items()):
                if not self.serves(drone):  # held until its new owner asks: not this instance's to answer
                    continue
                msg = self._answer(st, params)
                if msg is not None:
                    out.append((keys.height_key(drone), msg))
            return out
        drone = self.drones.drone_of(key)
        if drone is None:
            raise ValueError(f"{key!r}: not a valid drone key")
        st = self.core.drones.get(drone)
        if to is not None and self.share is not None:  # a new owner takes the drone over
            if st is None:
                raise LookupError(f"drone {drone!r} is not held here")
            with st.lock:  # the answer is the map as it is handed over: no moment runs in between
                msg = self._answer(st, {}) if st.map is not None else None
                self._release(drone, to)
            if msg is None:
                raise LookupError(f"no map for drone {drone!r} (released to {to})")
            return msg
        if st is None or st.map is None or not self.serves(drone):
            raise LookupError(f"no map for drone {drone!r}")
        return self._answer(st, params, strict=True)

    def _answer(self, st: DroneState, params: dict[str, str], strict: bool = False) -> HeightMap | None:
        cap = self.core.params.weight_cap
        with st.lock:
            gmap = st.map
            if gmap is None:
                return None
            st.counters["queries"] += 1
            try:
                region = parse_region(params, gmap)
            except ValueError:
                st.counters["bad_queries"] += 1
                if strict:
                    raise
                return None
            part = gmap.copy() if region is None else gmap.crop(*region)
        return map_message(st.drone_id, part, cap, self.epoch_of(part))

    # ------------------------------------------------------------------------------ worker
    def _notify(self) -> None:
        with self._wake:
            self._wake.notify()

    def process_pending(self, max_moments: int | None = None) -> int:
        """Run mapping moments until no pair is ready (the worker's body; tests call it directly), in
        batches of up to ``batch.max_size`` drones (:meth:`MapperCore.next_pairs`, round robin), one
        model call each; ``max_moments`` bounds the moments run (the worker runs one batch)."""
        n = 0
        while max_moments is None or n < max_moments:
            k = self.batch.max_size if max_moments is None else min(self.batch.max_size, max_moments - n)
            got = self.core.next_pairs(self.clock(), k)
            if not got:
                break
            self._ready_since = None
            self._process(got)
            n += len(got)
        self._sync_counters()
        return n

    def batch_wait_s(self) -> float | None:
        """How long the worker may still wait for more drones' pairs before it runs a batch, seconds:
        None when no pair is ready, 0 when a batch is due (``batch.max_size`` drones ready, every drone
        held ready, or ``batch.max_wait_ms`` passed, by the node's clock, since the worker first found
        a pair ready). The loop waits that long (woken early by each new pair) before
        :meth:`process_pending`; tests drive it with a fake clock."""
        now = self.clock()
        ready = self.core.ready_drones(now)
        if ready == 0:
            self._ready_since = None
            return None
        b = self.batch
        if b.max_wait_ms <= 0 or ready >= b.max_size or ready >= len(self.core.drones):
            return 0.0
        if self._ready_since is None:
            self._ready_since = now
        return max(0.0, self._ready_since + b.max_wait_ms / 1e3 - now)

    def _process(self, pairs: list[tuple[DroneState, int, Frame, Keypoints | None]]) -> None:
        """Decode the pairs, run their moments as one batch (:meth:`MapperCore.run_batch`), publish each
        drone's tile. A pair that does not decode is dropped alone (``bad_messages``)."""
        todo: list[tuple[DroneState, int, Moment]] = []
        for st, seq, frame, kp in pairs:
            if not self.serves(st.drone_id):  # another instance owns it now: it maps the newer frames
                self.bus.count("not_owned")
                continue
            try:
                todo.append((st, seq, moment_of(frame, kp)))
            except (ProtoError, ValueError) as e:
                self.core.count_service("bad_messages")
                self._ratelog.warning("bad-frame", "frame %s/%d dropped: %s", st.drone_id, seq, e)
        if not todo:
            return
        t0 = time.perf_counter()
        results = self.core.run_batch([(st, m) for st, _, m in todo], self.backend)
        step_ms = (time.perf_counter() - t0) * 1e3 / len(todo)  # a moment's share of the batch
        ran = [r for r in results if r is not None]
        if ran:
            self._batch_sizes.append(float(max(r.batch_size for r in ran)))
        for (st, seq, moment), res in zip(todo, results):
            self._publish_moment(st, seq, moment, res, step_ms)
        self._update_metrics()

    def _publish_moment(
        self, st: DroneState, seq: int, moment: Moment, res: StepResult | None, step_ms: float
    ) -> None:
        """One moment's outcome: its tile on ``map/update`` (an empty tile when it changed no cell), or
        for a moment that did not run the no-map notice or the (rate-limited) error log."""
        if res is None:
            if st.released:
                return
            if st.map is None:
                self._no_map(st.drone_id)
            elif self.core.last_error:
                self._ratelog.warning("step", "mapping moment failed: %s", self.core.last_error)
            return
        self._last_frame[st.drone_id] = seq
        self._step_ms.append(step_ms)
        self._model_ms.append(res.model_ms)
        with st.lock:
            tile = res.tile
            if tile is None:
                st.counters["moments_unchanged"] += 1
                tile = empty_tile(st.map)
            pid = prior_id_of(st.map)
            crs = crs_of(st.map)
            ep = self.epoch_of(st.map)
        try:
            self.bus.publish(
                keys.update_key(st.drone_id),
                tile_message(st.drone_id, tile, ep, (seq, moment.stamp), pid, crs),
            )
        except Exception as e:  # closed session at shutdown, or an encode limit
            if not self._stop.is_set():
                log.error("publishing the tile of %s failed: %r", st.drone_id, e)
            return
        if moment.stamp > 0:
            self._f2t_ms.append((self.clock() - moment.stamp) * 1e3)

    def _no_map(self, drone: str) -> None:
        """Frames of a drone without map: say so once at WARNING, and put a ``no-map`` MapInfo (at most
        every ``NO_MAP_INFO_S``) so that the client sends its prior."""
        now = time.monotonic()
        last = self._no_map_warned.get(drone)
        if last is None:
            log.warning(
                "frames of %s arrive but it has no map: waiting for a prior on %s",
                drone,
                keys.prior_key(drone),
            )
        if last is None or now - last >= NO_MAP_INFO_S:
            self._no_map_warned[drone] = now
            try:
                self.bus.publish(keys.info_key(drone), self.map_info(drone))
            except Exception as e:
                if not self._stop.is_set():
                    log.error("publishing the map info of %s failed: %r", drone, e)

    def _update_metrics(self) -> None:
        b = self.bus
        for name, values in (
            ("step_ms", self._step_ms),
            ("model_ms", self._model_ms),
            ("frame_to_tile_ms", self._f2t_ms),
            ("batch_size", self._batch_sizes),
        ):
            if values:
                b.set_metric(f"{name}_p50", float(np.median(np.fromiter(values, float))))
        if self._batch_sizes:
            b.set_metric("batch_size_mean", float(np.mean(np.fromiter(self._batch_sizes, float))))

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                wait = self.batch_wait_s()
                if wait is not None and wait <= 0:
                    self.process_pending(max_moments=self.batch.max_size)  # one batch
                else:  # nothing ready, or waiting for more drones' pairs (woken by each new one)
                    with self._wake:
                        self._wake.wait(timeout=0.05 if wait is None else min(wait, 0.05))
                if time.monotonic() - self._last_save >= self.save_interval_s:
                    self.save_all()
            except Exception as e:  # the worker must survive anything
                self.bus.count("handler_errors")
                log.error("mapper worker: %r", e, exc_info=True)
                time.sleep(0.05)

    # ------------------------------------------------------------------------------ persistence
    def _save_one(self, st: DroneState) -> None:
        """Save one drone's map now (a drone about to be evicted with unsaved changes)."""
        assert self.store is not None
        with st.lock:
            if st.map is None:
                return
            snapshot = st.map.copy()
            snapshot.epoch = self.epoch_of(snapshot)
        self.store.save(st.drone_id, snapshot)
        st.dirty = False
        st.counters["saves"] += 1

    def save_all(self) -> int:
        """Save every changed map (atomically); returns how many were written."""
        self._last_save = time.monotonic()
        if self.store is None:
            return 0
        n = 0
        for drone, st in list(self.core.drones.items()):
            with st.lock:
                if not st.dirty or st.map is None:
                    continue
                snapshot = st.map.copy()
                snapshot.epoch = self.epoch_of(snapshot)
                st.dirty = False
            try:
                self.store.save(drone, snapshot)
            except OSError as e:
                st.dirty = True
                log.error("saving the map of %s failed: %r", drone, e)
                continue
            st.counters["saves"] += 1
            n += 1
        self._sync_counters()
        return n

    # ------------------------------------------------------------------------------ status
    def _sync_counters(self) -> None:
        """Mirror the core's counters into the bus Status (as increments: bus counters only grow)."""
        with self._sync_lock:
            now = self.core.counters()
            for name, value in now.items():
                delta = value - self._synced.get(name, 0)
                if delta > 0:
                    self.bus.count(name, delta)
            self._synced = now


def load_prior_factory(files: dict[str, Path], prior_weight: float):
    """``map_factory`` for :class:`MapperCore`: a drone's prior file (``"*"`` for every drone), read once."""
    cache: dict[Path, GridMap] = {}

    def factory(drone_id: str, near: tuple[float, float]) -> GridMap | None:
        path = files.get(drone_id, files.get("*"))
        if path is None:
            return None
        if path not in cache:
            cache[path] = load_prior_file(path, prior_weight)
        return cache[path].copy()

    return factory
