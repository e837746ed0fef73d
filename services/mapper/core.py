"""The mapper's transport-free logic: drones, frame/keypoint pairing, priors, queries, counters.

The node (``services/mapper/node.py``) feeds decoded messages in and publishes what comes out;
everything here takes and returns plain data, so it is unit-tested without Zenoh.

Pairing: frames and keypoints of one drone arrive on different keys, in either order, and are
paired by ``seq`` in a bounded cache (:class:`PairCache`); a pair is made only when the keypoints'
``stamp`` (and ``session``) equal the frame's, so keypoints "from another time" that happen to carry
a matching seq are dropped (``keypoints_mismatched``). Restarts and seq jumps are the runtime's one
epoch rule (:mod:`services.runtime.epochs`), applied by the node: a new epoch clears the cache. The
worker always takes the *newest* complete pair; older complete pairs are dropped then and counted
(``dropped_superseded``), so a mapper slower than the camera keeps up with the present instead of
falling behind.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.window import UnsupportedResolution, check_map_res
from proto.keys import validate_drone_id
from services.mapper.backends import Backend
from services.mapper.fusion import Fuser, FusionParams, Prepared, StepResult, infer_batch
from services.mapper.gridmap import GridMap
from services.mapper.raycast import CameraView

log = logging.getLogger("vgf.mapper")

COUNTER_NAMES: tuple[str, ...] = (
    "frames",
    "keypoints",
    "pairs",
    "processed",
    "dropped_superseded",
    "dropped_stale",
    "evicted_unpaired",
    "unpaired_no_keypoints",
    "no_map",
    "step_errors",
    "priors",
    "priors_ignored_same",
    "queries",
    "bad_queries",
    "saves",
    "epochs",
    "keypoints_mismatched",
    "priors_replaced",
    "priors_rejected",
    "moments_unchanged",
    "frames_missing",
    "frames_unpaired_dropped",
    "keypoints_stale",
)
"""Per-drone counters (the node adds the service-wide ones: rejected drone ids, bad messages).

Every frame that reaches a drone's state ends in exactly one of: a moment run (``processed``, or
``no_map`` / ``step_errors`` when it could not be), ``dropped_superseded`` (a newer pair went first),
``dropped_stale`` (at or below the newest seq handed out), or ``frames_unpaired_dropped`` (dropped
before its keypoints came: the cache was full, a newer pair was handed out, a new epoch, a handover).
``frames_missing`` counts the seqs a drone skipped within an epoch (frames lost on the way, or never
sent). The counters of a drone that leaves (evicted, handed over) stay in the service's sums."""


class PairCache:
    """Frames and keypoints of one drone, paired by seq.

    Args:
        capacity: most frames and most keypoint messages held unpaired (each); the oldest go first.
        match: ``(frame, keypoints) -> bool``: whether the two belong together beyond their seq (the
            node checks stamp and session); a mismatching keypoints message is dropped
            (``keypoints_mismatched``) and the frame waits on. None: the seq alone decides.
    """

    def __init__(self, capacity: int = 16, match: Callable[[Any, Any], bool] | None = None) -> None:
        if capacity < 1:
            raise ValueError(f"PairCache capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.match = match
        self._frames: OrderedDict[int, tuple[float, Any]] = OrderedDict()
        self._kps: OrderedDict[int, Any] = OrderedDict()
        self._ready: dict[int, tuple[Any, Any]] = {}
        self.last_seq: int | None = None
        """Seq of the newest pair handed out; anything at or below it is stale."""

    def __len__(self) -> int:
        return len(self._frames) + len(self._kps) + len(self._ready)

    def _stale(self, seq: int, counters: dict[str, int], name: str = "dropped_stale") -> bool:
        if self.last_seq is None or seq > self.last_seq:
            return False
        counters[name] = counters.get(name, 0) + 1
        return True

    def clear(self) -> None:
        self._frames.clear()
        self._kps.clear()
        self._ready.clear()
        self.last_seq = None

    def _trim(self, od: OrderedDict, counters: dict[str, int]) -> None:
        while len(od) > self.capacity:
            od.popitem(last=False)
            counters["evicted_unpaired"] = counters.get("evicted_unpaired", 0) + 1
            if od is self._frames:
                counters["frames_unpaired_dropped"] = counters.get("frames_unpaired_dropped", 0) + 1

    def drop_all(self, counters: dict[str, int]) -> None:
        """:meth:`clear`, counting the unpaired and ready frames it drops (``frames_unpaired_dropped``,
        ``dropped_superseded``)."""
        counters["frames_unpaired_dropped"] = counters.get("frames_unpaired_dropped", 0) + len(self._frames)
        counters["dropped_superseded"] = counters.get("dropped_superseded", 0) + len(self._ready)
        self.clear()

    def add_frame(self, seq: int, frame: Any, now: float, counters: dict[str, int]) -> bool:
        """Hold a frame; True when it completed a pair."""
        if self._stale(seq, counters):
            return False
        if seq in self._kps and not self._matches(frame, self._kps[seq], counters):
            del self._kps[seq]
        if seq in self._kps:
            self._ready[seq] = (frame, self._kps.pop(seq))
            counters["pairs"] = counters.get("pairs", 0) + 1
            return True
        self._frames[seq] = (now, frame)
        self._frames.move_to_end(seq)
        self._trim(self._frames, counters)
        return False

    def add_keypoints(self, seq: int, kp: Any, counters: dict[str, int]) -> bool:
        """Hold keypoints; True when they completed a pair."""
        if self._stale(seq, counters, "keypoints_stale"):
            return False
        if seq in self._frames and not self._matches(self._frames[seq][1], kp, counters):
            return False
        if seq in self._frames:
            self._ready[seq] = (self._frames.pop(seq)[1], kp)
            counters["pairs"] = counters.get("pairs", 0) + 1
            return True
        self._kps[seq] = kp
        self._kps.move_to_end(seq)
        self._trim(self._kps, counters)
        return False

    def _matches(self, frame: Any, kp: Any, counters: dict[str, int]) -> bool:
        if self.match is None or self.match(frame, kp):
            return True
        counters["keypoints_mismatched"] = counters.get("keypoints_mismatched", 0) + 1
        return False

    def has_ready(self, now: float | None = None, unpaired_after_s: float | None = None) -> bool:
        if self._ready:
            return True
        if unpaired_after_s is not None and now is not None and self._frames:
            return any(now - t >= unpaired_after_s for t, _ in self._frames.values())
        return False

    def pop_newest(
        self, counters: dict[str, int], now: float | None = None, unpaired_after_s: float | None = None
    ) -> tuple[int, Any, Any] | None:
        """The newest complete pair ``(seq, frame, keypoints)``, or None.

        Older complete pairs are dropped (``dropped_superseded``); unpaired frames and keypoints at or
        below the returned seq can never be used any more and are dropped too. With
        ``unpaired_after_s``, a frame that waited that long for its keypoints is handed out with
        ``keypoints = None`` (``unpaired_no_keypoints``).
        """
        cand: tuple[int, Any, Any] | None = None
        if self._ready:
            seq = max(self._ready)
            frame, kp = self._ready.pop(seq)
            cand = (seq, frame, kp)
        if unpaired_after_s is not None and now is not None:
            waited = [s for s, (t, _) in self._frames.items() if now - t >= unpaired_after_s]
            if waited and (cand is None or max(waited) > cand[0]):
                if cand is not None:
                    counters["dropped_superseded"] = counters.get("dropped_superseded", 0) + 1
                seq = max(waited)
                cand = (seq, self._frames.pop(seq)[1], None)
                counters["unpaired_no_keypoints"] = counters.get("unpaired_no_keypoints", 0) + 1
        if cand is None:
            return None
        seq = cand[0]
        # Every other complete pair is older than the one handed out: superseded.
        counters["dropped_superseded"] = counters.get("dropped_superseded", 0) + len(self._ready)
        self._ready.clear()
        for od in (self._frames, self._kps):
            gone = [s for s in od if s <= seq]
            for s in gone:
                del od[s]
            if od is self._frames and gone:
                counters["frames_unpaired_dropped"] = counters.get("frames_unpaired_dropped", 0) + len(gone)
        self.last_seq = seq
        return cand


@dataclass
class Moment:
    """One paired frame + keypoints as plain data (the node decodes the messages into it)."""

    seq: int
    pose: tuple[float, float, float]
    """Drone (x, y, yaw) metres, radians."""
    image: np.ndarray
    """uint8 (H, W, 3) RGB."""
    kp_world: np.ndarray | None = None
    """float (M, 3) SLAM keypoints in the world, metres (None: no keypoints)."""
    kp_sigma: np.ndarray | None = None
    """float (M,) their 1-sigma uncertainty, metres."""
    depth: np.ndarray | None = None
    """float (H, W) metres, RGB-D models only."""
    stamp: float = 0.0
    """Capture time of the frame, seconds."""
    view: CameraView | None = None
    """The frame's camera (pose, intrinsics, image size): view mask and carving (None: neither)."""


@dataclass
class DroneState:
    """Everything the mapper holds for one drone."""

    drone_id: str
    fuser: Fuser | None
    """None until the drone has a map (a prior, a saved map or the configured empty map)."""
    cache: PairCache
    counters: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTER_NAMES, 0))
    lock: threading.RLock = field(default_factory=threading.RLock, repr=False)
    """Held while the map is read or changed (the node's worker, query and prior threads)."""
    cache_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    """Held while the pairing cache is used, so filing frames never waits for a running model."""
    dirty: bool = False
    """Changed since it was last saved."""
    last_active: float = 0.0
    """``time.monotonic()`` of the drone's last message (:meth:`MapperCore.drone`), for eviction."""
    released: bool = False
    """Handed over to another instance (a shared fleet): no moment runs on it any more."""

    @property
    def map(self) -> GridMap | None:
        return self.fuser.map if self.fuser is not None else None


@dataclass(frozen=True)
class EmptyMapSpec:
    """The unknown map a drone starts with when no prior and no saved map exist."""

    shape: tuple[int, int] = (256, 256)
    """(rows, cols) cells."""
    res: float = 2.0
    """Cell size, metres."""
    origin: tuple[float, float] | None = None
    """(x0, y0) metres; None centres the map on the drone's first pose."""

    def __post_init__(self) -> None:
        if len(self.shape) != 2 or min(self.shape) < 1:
            raise ValueError(f"EmptyMapSpec.shape must be two positive ints, got {self.shape}")
        if not self.res > 0:
            raise ValueError(f"EmptyMapSpec.res must be > 0, got {self.res}")

    def build(self, near: tuple[float, float]) -> GridMap:
        H, W = int(self.shape[0]), int(self.shape[1])
        if self.origin is not None:
            origin = self.origin
        else:
            origin = (near[0] - W * self.res / 2, near[1] - H * self.res / 2)
        return GridMap.empty((H, W), origin, self.res)


class MapperCore:
    """All drones of one mapper.

    Args:
        params: fusion parameters shared by every drone.
        n_keypoints: the model's N.
        uses_depth: whether the model takes depth.
        validate_id: ``drone_id -> None`` raising ``ValueError`` for an id that fails validation
            (default: ``proto.keys.validate_drone_id``).
        cache_capacity: :class:`PairCache` capacity per drone.
        empty_map: the map a drone without prior starts with (None: frames wait for a prior and
            are counted as ``no_map``).
        unpaired_after_s: hand out a frame without keypoints after waiting this long (None: never).
        max_drones: most drones served at once (a new one beyond evicts the least recently active idle one).
        map_factory: ``(drone_id, (x, y)) -> map or None``, asked first for a drone that has no map
            when its first moment comes (e.g. a prior file for every drone); then ``empty_map``.
        pair_match: ``(frame, keypoints) -> bool`` for :class:`PairCache` (None: seq alone).
        on_evict: called with a drone's state before a drone with unsaved changes is evicted (the node
            saves its map there; it clears ``dirty`` when it did).
    """

    def __init__(
        self,
        params: FusionParams,
        n_keypoints: int,
        uses_depth: bool = False,
        validate_id: Callable[[str], None] | None = None,
        cache_capacity: int = 16,
        empty_map: EmptyMapSpec | None = None,
        unpaired_after_s: float | None = None,
        max_drones: int = 64,
        map_factory: Callable[[str, tuple[float, float]], GridMap | None] | None = None,
        pair_match: Callable[[Any, Any], bool] | None = None,
        on_evict: Callable[[DroneState], None] | None = None,
    ) -> None:
        self.params = params
        self.n_keypoints = int(n_keypoints)
        self.uses_depth = uses_depth
        self.validate_id = validate_id or default_validate_id
        self.cache_capacity = cache_capacity
        if empty_map is not None:  # refused once, at start, not at every moment
            check_map_res(empty_map.res, self.params.window)
        self.empty_map = empty_map
        self.unpaired_after_s = unpaired_after_s
        self.max_drones = max_drones
        self.map_factory = map_factory
        self.pair_match = pair_match
        self.on_evict = on_evict
        self.drones: dict[str, DroneState] = {}
        self.service_counters: dict[str, int] = {
            "rejected_drone_id": 0,
            "drones_evicted": 0,
            "drone_mismatch": 0,
            "bad_messages": 0,
            "batches": 0,
            "batch_fallbacks": 0,
        }
        self._lock = threading.Lock()
        self._rr = 0
        self.last_error = ""
        self._retired: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        """Counters of drones no longer held (evicted, handed over)."""

    # --- drones ---------------------------------------------------------------------------------

    def drone(self, drone_id: str) -> DroneState | None:
        """The state of a valid drone id (created on first use), or None (counted) for a bad id.

        When ``max_drones`` drones are served, a new one takes the place of the least recently active
        drone that has no pending work (no complete pair waiting, its map not in use), preferring one
        that loses nothing: without a map first, then one whose map is saved (not dirty). Counted as
        ``drones_evicted`` and logged. Only when every drone is busy is the new one refused
        (``rejected_drone_id``), until one is idle.
        """
        st = self.drones.get(drone_id)
        if st is not None:
            st.last_active = time.monotonic()
            return st
        try:
            self.validate_id(drone_id)
        except ValueError:
            with self._lock:
                self.service_counters["rejected_drone_id"] += 1
            return None
        with self._lock:
            st = self.drones.get(drone_id)
            if st is None:
                if len(self.drones) >= self.max_drones:
                    idle = []
                    for other in self.drones.values():
                        if not other.cache_lock.acquire(blocking=False):
                            continue
                        try:
                            if other.cache.has_ready() or not other.lock.acquire(blocking=False):
                                continue
                            other.lock.release()
                        finally:
                            other.cache_lock.release()
                        idle.append(other)
                    if not idle:
                        self.service_counters["rejected_drone_id"] += 1
                        return None
                    gone = min(idle, key=lambda o: (o.fuser is not None, o.dirty, o.last_active))
                    if gone.dirty and self.on_evict is not None:
                        try:
                            self.on_evict(gone)  # the node saves its map
                        except Exception as e:  # noqa: BLE001 - evict anyway, but say so
                            log.error("saving the map of evicted drone %s failed: %r", gone.drone_id, e)
                    del self.drones[gone.drone_id]
                    for name in COUNTER_NAMES:  # its counters stay in the sums (under self._lock here)
                        self._retired[name] += gone.counters[name]
                    self.service_counters["drones_evicted"] += 1
                    log.warning(
                        "drone %s evicted (least recently active, idle %.1f s%s) to serve new drone %s: "
                        "%d drones at most",
                        gone.drone_id,
                        time.monotonic() - gone.last_active,
                        ", its unsaved changes lost" if gone.dirty else "",
                        drone_id,
                        self.max_drones,
                    )
                st = DroneState(drone_id, None, PairCache(self.cache_capacity, self.pair_match))
                self.drones[drone_id] = st
        st.last_active = time.monotonic()
        return st

    def _make_fuser(self, gmap: GridMap) -> Fuser:
        return Fuser(gmap, self.params, self.n_keypoints, self.uses_depth)

    def _refuses_res(self, st: DroneState, gmap: GridMap) -> bool:
        """True (counted ``priors_rejected``, logged, ``last_error``) when the model's window cannot be
        cut from a map of ``gmap``'s cell size (:func:`common.window.check_map_res`: 0.5-5 m, or the
        window's own cell); the drone keeps the map it has."""
        try:
            check_map_res(gmap.res, self.params.window)
        except UnsupportedResolution as e:
            st.counters["priors_rejected"] += 1
            self.last_error = f"{st.drone_id}: {e}"
            log.warning("map for %s refused (the map it has is kept): %s", st.drone_id, e)
            return True
        return False

    def set_map(self, drone_id: str, gmap: GridMap, is_prior: bool = True) -> bool:
        """Install a map for a drone (a received prior, a prior file or a saved map).

        A prior identical to the one the current map started from (same digest: the same ``prior_id``
        when the client gives one, else the same content; a client that sends its prior again after a
        mapper restart) is ignored, so the fused map survives. Any other prior replaces the map
        (``priors_replaced``), with a version above the old one, and resets the carried state. A map of a
        cell size the model's window is not cut from (outside 0.5-5 m) is refused (``priors_rejected``).

        Returns:
            True when the map was installed.
        """
        st = self.drone(drone_id)
        if st is None:
            return False
        with st.lock:
            old = st.map
            if is_prior:
                st.counters["priors"] += 1
            if self._refuses_res(st, gmap):
                return False
            if is_prior and old is not None and gmap.prior_digest and old.prior_digest == gmap.prior_digest:
                st.counters["priors_ignored_same"] += 1
                return False
            if old is not None:
                gmap.version = max(gmap.version, old.version + 1)
                gmap.epoch = max(gmap.epoch, old.epoch)  # (epoch, version) never goes back
                if is_prior:
                    st.counters["priors_replaced"] += 1
            if st.fuser is None:
                st.fuser = self._make_fuser(gmap)
            else:
                st.fuser.set_map(gmap)
            st.dirty = True
        return True

    def release(self, drone_id: str) -> DroneState | None:
        """Drop a drone handed over to another instance (a shared fleet): no moment runs on it after this
        returns (a moment in flight finishes first: the drone's lock). Returns its state, or None."""
        with self._lock:
            st = self.drones.pop(drone_id, None)
        if st is None:
            return None
        with st.lock:
            st.released = True
        with st.cache_lock:
            st.cache.drop_all(st.counters)
        self._retire(st)
        return st

    def _retire(self, st: DroneState) -> None:
        """Keep the counters of a drone that leaves in the service's sums."""
        with self._lock:
            for name in COUNTER_NAMES:
                self._retired[name] += st.counters[name]

    # --- messages -------------------------------------------------------------------------------

    def new_epoch(self, drone_id: str) -> None:
        """The drone's frames opened a new epoch (:mod:`services.runtime.epochs`): forget the pairing."""
        st = self.drone(drone_id)
        if st is None:
            return
        with st.cache_lock:
            st.counters["epochs"] += 1
            st.cache.drop_all(st.counters)

    def on_frame(self, drone_id: str, seq: int, frame: Any, now: float) -> bool:
        """A camera frame arrived; True when it completed a pair."""
        st = self.drone(drone_id)
        if st is None:
            return False
        with st.cache_lock:
            st.counters["frames"] += 1
            return st.cache.add_frame(int(seq), frame, now, st.counters)

    def on_keypoints(self, drone_id: str, seq: int, kp: Any) -> bool:
        """A keypoints message arrived (``seq`` = its frame's seq); True when it completed a pair."""
        st = self.drone(drone_id)
        if st is None:
            return False
        with st.cache_lock:
            st.counters["keypoints"] += 1
            return st.cache.add_keypoints(int(seq), kp, st.counters)

    def has_work(self, now: float | None = None) -> bool:
        for st in list(self.drones.values()):
            with st.cache_lock:
                if st.cache.has_ready(now, self.unpaired_after_s):
                    return True
        return False

    def ready_drones(self, now: float | None = None) -> int:
        """How many drones have a pair ready (the node's worker decides from it whether to wait)."""
        n = 0
        for st in list(self.drones.values()):
            with st.cache_lock:
                n += st.cache.has_ready(now, self.unpaired_after_s)
        return n

    def next_pair(self, now: float | None = None) -> tuple[DroneState, int, Any, Any] | None:
        """The newest pair of the next drone with work, round robin over drones (fair under load)."""
        got = self.next_pairs(now, 1)
        return got[0] if got else None

    def next_pairs(self, now: float | None = None, max_n: int = 1) -> list[tuple[DroneState, int, Any, Any]]:
        """The newest pair of each of up to ``max_n`` different drones with work, ``(state, seq, frame,
        keypoints)``, round robin: the scan starts after the drone taken last, so under load the N
        drones are served in turn, each once in any N pairs handed out in a row, whatever ``max_n``
        (:meth:`next_pair` is ``max_n = 1``)."""
        if max_n < 1:
            raise ValueError(f"next_pairs max_n must be >= 1, got {max_n}")
        states = list(self.drones.values())
        n = len(states)
        out: list[tuple[DroneState, int, Any, Any]] = []
        for k in range(n):
            st = states[(self._rr + k) % n]
            with st.cache_lock:
                got = st.cache.pop_newest(st.counters, now, self.unpaired_after_s)
            if got is not None:
                out.append((st, got[0], got[1], got[2]))
                if len(out) == max_n:
                    self._rr = (self._rr + k + 1) % n
                    return out
        if out:  # fewer than max_n had work: every one with work was taken, start after the last
            last = next(i for i, s in enumerate(states) if s is out[-1][0])
            self._rr = (last + 1) % n
        return out

    def ensure_map(self, st: DroneState, pose: tuple[float, float, float]) -> bool:
        """Give a drone without map one from ``map_factory`` or ``empty_map``; False (``no_map``) if none."""
        if st.fuser is not None:
            return True
        gmap = self.map_factory(st.drone_id, (pose[0], pose[1])) if self.map_factory is not None else None
        if gmap is None and self.empty_map is not None:
            gmap = self.empty_map.build((pose[0], pose[1]))
        if gmap is None or self._refuses_res(st, gmap):
            st.counters["no_map"] += 1
            return False
        st.fuser = self._make_fuser(gmap)
        st.dirty = True
        return True

    def run(self, st: DroneState, moment: Moment, backend: Backend) -> StepResult | None:
        """One mapping moment of one drone (:meth:`services.mapper.fusion.Fuser.step`).

        Returns None (counted) when the drone has no map or the step failed; the drone's map is left
        as it was before a failed step.
        """
        with st.lock:
            if st.released or not self.ensure_map(st, moment.pose):
                return None
            assert st.fuser is not None
            try:
                res = st.fuser.step(
                    backend,
                    moment.pose,
                    moment.image,
                    moment.kp_world,
                    moment.kp_sigma,
                    moment.depth,
                    view=moment.view,
                )
            except (ValueError, RuntimeError) as e:
                st.counters["step_errors"] += 1
                self.last_error = f"{st.drone_id} seq {moment.seq}: {e}"
                return None
            st.counters["processed"] += 1
            st.dirty = True
            return res

    def run_batch(
        self, items: Sequence[tuple[DroneState, Moment]], backend: Backend
    ) -> list[StepResult | None]:
        """Mapping moments of several drones with one model call (:func:`services.mapper.fusion.infer_batch`).

        The same per moment as :meth:`run`: the drone's lock held (here every drone's of the batch,
        taken in drone-id order, for the whole batch), a drone without map is ``no_map``, a moment that
        fails ``step_errors`` with its map left as it was, one that ran ``processed``. A moment whose
        inputs cannot be made (a pose that is not finite, no depth for a depth model) fails alone; the
        others run. When the batched model call itself fails, each moment is run on its own
        (``batch_fallbacks``), so a moment the engine refuses fails alone too. ``batches`` counts the
        batched model calls (one per call of this with a moment to run, whatever its size).

        Args:
            items: ``(drone state, moment)``, at most one per drone (:meth:`next_pairs` gives that).

        Returns:
            One result per item, in order; None where the moment did not run. A result's ``model_ms`` is
            its share of the model call (call time / ``batch_size``).
        """
        if len({id(st) for st, _ in items}) < len(items):
            raise ValueError("run_batch takes at most one moment per drone")
        results: list[StepResult | None] = [None] * len(items)
        with contextlib.ExitStack() as held:
            for st in sorted((st for st, _ in items), key=lambda s: s.drone_id):
                held.enter_context(st.lock)
            todo: list[tuple[int, Prepared]] = []
            for i, (st, moment) in enumerate(items):
                if st.released:  # handed over while the moment waited for the lock: the new owner maps it
                    continue
                if not self.ensure_map(st, moment.pose):
                    continue
                assert st.fuser is not None
                m = moment
                try:
                    prep = st.fuser.begin(m.pose, m.image, m.kp_world, m.kp_sigma, m.depth, m.view)
                except (ValueError, RuntimeError) as e:
                    self._step_failed(st, moment, e)
                    continue
                todo.append((i, prep))
            if not todo:
                return results
            self.count_service("batches")
            ran = self._infer(todo, items, backend)
            for (i, prep), got in zip(todo, ran):
                if got is None:
                    continue
                st, moment = items[i]
                out, model_ms, size = got
                try:
                    res = prep.fuser.finish(prep, out, model_ms, batch_size=size)
                except (ValueError, RuntimeError) as e:
                    self._step_failed(st, moment, e)
                    continue
                st.counters["processed"] += 1
                st.dirty = True
                results[i] = res
        return results

    def _infer(
        self,
        todo: Sequence[tuple[int, Prepared]],
        items: Sequence[tuple[DroneState, Moment]],
        backend: Backend,
    ) -> list[tuple[dict[str, np.ndarray], float, int] | None]:
        """The model outputs of ``todo`` (``(outputs, model_ms share, batch size)``, None for a moment
        that failed, counted): one call for all, or one per moment when that call fails."""
        preps = [p for _, p in todo]
        n = len(preps)
        try:
            outs, ms = infer_batch(backend, preps)
            return [(o, ms / n, n) for o in outs]
        except (ValueError, RuntimeError) as e:
            if n == 1:
                self._step_failed(*items[todo[0][0]], e)
                return [None]
            self.count_service("batch_fallbacks")
            log.warning("batched model call of %d moments failed (%r): one call per moment", n, e)
        got: list[tuple[dict[str, np.ndarray], float, int] | None] = []
        for i, prep in todo:
            try:
                one, ms = infer_batch(backend, [prep])
                got.append((one[0], ms, 1))
            except (ValueError, RuntimeError) as e:
                self._step_failed(*items[i], e)
                got.append(None)
        return got

    def _step_failed(self, st: DroneState, moment: Moment, e: Exception) -> None:
        """A moment that did not run: counted (``step_errors``) and kept as ``last_error``."""
        st.counters["step_errors"] += 1
        self.last_error = f"{st.drone_id} seq {moment.seq}: {e}"

    # --- status ------------------------------------------------------------------------------

    def count_service(self, name: str, n: int = 1) -> None:
        """Bump a service-wide counter (thread-safe)."""
        with self._lock:
            self.service_counters[name] = self.service_counters.get(name, 0) + n

    def counters(self) -> dict[str, int]:
        """Flat counters for the status message: service-wide ones, per-drone sums, drone count."""
        out = dict(self.service_counters)
        out["drones"] = len(self.drones)
        for name in COUNTER_NAMES:
            out[name] = self._retired[name] + sum(st.counters[name] for st in list(self.drones.values()))
        return out

    def drone_counters(self) -> dict[str, dict[str, int]]:
        return {d: dict(st.counters) for d, st in list(self.drones.items())}


def default_validate_id(drone_id: str) -> None:
    """The wire contract's drone-id check (``proto.keys.validate_drone_id``); raises ``ValueError``."""
    validate_drone_id(drone_id)  # ProtoError is a ValueError


def parse_region(params: Mapping[str, str], gmap: GridMap) -> tuple[int, int, int, int] | None:
    """The cells a ``map/height`` query asks for: ``(r0, r1, c0, c1)``, or None for the whole map.

    Accepted parameters (values are numbers):

    * ``r0, c0, h, w``: a cell region (rows ``r0:r0+h``, cols ``c0:c0+w``), clipped to the map;
    * ``x0, y0, x1, y1``: a world box in metres; the cells overlapping it, clipped to the map.

    Raises:
        ValueError: with the reason, for unknown, missing, non-numeric or empty regions.
    """
    keys = {k for k in params if params[k] != ""}
    cell_keys, world_keys = {"r0", "c0", "h", "w"}, {"x0", "y0", "x1", "y1"}
    unknown = keys - cell_keys - world_keys
    if unknown:
        raise ValueError(f"unknown query parameters {sorted(unknown)} (use r0,c0,h,w or x0,y0,x1,y1)")
    if not keys:
        return None
    if keys & cell_keys and keys & world_keys:
        raise ValueError("give either r0,c0,h,w or x0,y0,x1,y1, not both")
    H, W = gmap.shape
    if keys & cell_keys:
        if keys != cell_keys:
            raise ValueError(f"cell region needs r0, c0, h and w; missing {sorted(cell_keys - keys)}")
        try:
            r0, c0, h, w = (int(params[k]) for k in ("r0", "c0", "h", "w"))
        except ValueError as e:
            raise ValueError(f"cell region parameters must be integers: {e}") from e
        if h < 1 or w < 1:
            raise ValueError(f"cell region h and w must be >= 1, got h={h}, w={w}")
        ra, rb = max(r0, 0), min(r0 + h, H)
        ca, cb = max(c0, 0), min(c0 + w, W)
        if ra >= rb or ca >= cb:
            raise ValueError(f"cell region r0={r0} c0={c0} h={h} w={w} lies outside the {H}x{W} map")
        return ra, rb, ca, cb
    if keys != world_keys:
        raise ValueError(f"world box needs x0, y0, x1 and y1; missing {sorted(world_keys - keys)}")
    try:
        x0, y0, x1, y1 = (float(params[k]) for k in ("x0", "y0", "x1", "y1"))
    except ValueError as e:
        raise ValueError(f"world box parameters must be numbers: {e}") from e
    return gmap.cells_of_bounds(x0, y0, x1, y1)


def parse_query_params(text: str) -> dict[str, str]:
    """``"r0=1;c0=2"`` or ``"r0=1&c0=2"`` (Zenoh selector parameters) to a dict."""
    out: dict[str, str] = {}
    for part in text.replace("&", ";").split(";"):
        part = part.strip()
        if not part:
            continue
        k, _, v = part.partition("=")
        out[k.strip()] = v.strip()
    return out
