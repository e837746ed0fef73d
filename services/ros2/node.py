"""The bridge node: :class:`services.ros2.core.BridgeCore` wired to Zenoh on both sides.

The project side goes through the runtime's :class:`~services.runtime.service.Service` (status,
counters, liveliness ``vgf/alive/ros2/<instance>``, per-subscription worker threads). The ROS side is
declared on the same Zenoh session with the rmw_zenoh conventions (:mod:`common.ros2.rmw`):

* one ROS node token ``@ros2_lv/<domain>/<zid>/0/0/NN/%/<ns>/<node>``;
* per output topic an ``MP`` token and a publisher on ``<domain>/<topic>/<type>/<hash>`` whose samples
  carry the rmw_zenoh attachment (sequence number, source timestamp, gid). The map topics are
  transient-local (``latched_maps``): a Zenoh advanced publisher keeps the last map for late
  subscribers and sends sporadic heartbeats for their sample-miss recovery, as rmw_zenoh does;
* per input topic an ``MS`` token and a subscription on ``<domain>/<topic>/<type>/*`` (any type hash,
  so a publisher of another distro's hash is still heard).

Bad input is refused, counted and logged (at most once a second per topic), and the node keeps
running: ``decode_errors`` (not CDR of the topic's type), ``rejected`` plus the reason's own counter
(``wrong_frame``, ``frames_without_camera_info``, ``frames_without_pose``, ``bad_messages`` for a ROS
message that makes no valid project message, ...). ``ros_received`` / ``ros_published`` count ROS
samples.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh
import zenoh.ext

from common.ros2 import rmw
from common.ros2 import types as rt
from common.ros2.msgs import RosConversionError
from proto import HeightMap, HeightMapTile, Keypoints, Path, ProtoError, keys
from services.ros2 import core as C
from services.ros2.config import Ros2Config
from services.runtime.bus import Outputs
from services.runtime.log import RateLimitedLog
from services.runtime.service import Service

NODE_ID = 0
"""rmw_zenoh numbers a context's node and entities from one counter; the bridge's node is the first."""
LATCHED = rmw.Qos(durability="transient_local", depth=1)
"""QoS of the map topics with ``latched_maps`` (as nav2's map_server: transient local, depth 1)."""
DEFAULT_QOS = rmw.Qos()
"""Reliable, volatile, keep last 10 (rclcpp's default)."""
MISS_HEARTBEAT_S = 0.5
"""Sporadic heartbeat of the transient-local publishers, seconds: rmw_zenoh gives a RELIABLE +
TRANSIENT_LOCAL publisher sample-miss detection with a 500 ms sporadic heartbeat, which its
subscribers' last-sample recovery expects (``rmw_publisher_data.cpp``)."""
GOAL_RESEND_S = 1.0
"""A goal is put again this often until a Path names it."""


@dataclass
class _RosPublisher:
    key: str
    token: str
    gid: bytes
    pub: Any
    seq: int = 1


class RosSide:
    """The bridge's ROS 2 graph presence: node token, publishers with attachments, subscriptions."""

    def __init__(self, svc: Service, cfg: Ros2Config) -> None:
        self.svc = svc
        self.cfg = cfg
        self.zid = str(svc.session.zid())
        self._next_entity = NODE_ID + 1
        self._lock = threading.Lock()
        self.tokens: list[Any] = []
        self.publishers: dict[str, _RosPublisher] = {}
        self.node_token = rmw.node_token(cfg.domain_id, self.zid, NODE_ID, cfg.node_name, cfg.namespace)
        self._declare_token(self.node_token)

    def _declare_token(self, token: str) -> None:
        self.tokens.append(self.svc.session.liveliness().declare_token(token))

    def _entity_id(self) -> int:
        eid = self._next_entity
        self._next_entity += 1
        return eid

    def _token(self, kind: str, topic: str, typename: str, qos: rmw.Qos) -> str:
        c = self.cfg
        return rmw.entity_token(
            kind,
            c.domain_id,
            self.zid,
            NODE_ID,
            self._entity_id(),
            c.node_name,
            topic,
            typename,
            qos,
            c.namespace,
        )

    def advertise(self, topic: str, typename: str, latched: bool = False) -> None:
        """Declare a ROS publisher of ``typename`` on the fully qualified ``topic``."""
        qos = LATCHED if latched else DEFAULT_QOS
        key = rmw.topic_key(self.cfg.domain_id, topic, typename)
        token = self._token("MP", topic, typename, qos)
        session = self.svc.session
        block = zenoh.CongestionControl.BLOCK
        pub: Any
        if latched:
            pub = zenoh.ext.declare_advanced_publisher(
                session, key, congestion_control=block, cache=zenoh.ext.CacheConfig(max_samples=qos.depth),
                publisher_detection=True,
                sample_miss_detection=zenoh.ext.MissDetectionConfig(
                    heartbeat=None, sporadic_heartbeat=MISS_HEARTBEAT_S
                ),
            )  # fmt: skip
        else:
            pub = session.declare_publisher(key, congestion_control=block)
        self.publishers[topic] = _RosPublisher(key, token, rmw.entity_gid(token), pub)
        self._declare_token(token)

    def publish(self, topic: str, typename: str, msg: Any) -> None:
        """CDR-encode ``msg`` and put it on ``topic`` with the rmw_zenoh attachment."""
        p = self.publishers[topic]
        payload = rt.to_cdr(msg, typename)
        with self._lock:
            att = rmw.attachment(p.seq, time.time_ns(), p.gid)
            p.seq += 1
        try:
            p.pub.put(payload, attachment=att)
        except (zenoh.ZError, RuntimeError):
            if not self.svc.stopping:
                raise
            self.svc.count("unpublished_at_close")
            return
        self.svc.count("ros_published")

    def subscribe(
        self, topic: str, typename: str, handler: Callable[[Any], Outputs], latest_only: bool
    ) -> None:
        """Take ``typename`` samples on ``topic`` (any type hash): decode CDR, run ``handler``."""
        key = rmw.topic_key(self.cfg.domain_id, topic, typename, hash_="*")
        self._declare_token(self._token("MS", topic, typename, DEFAULT_QOS))
        log = RateLimitedLog(self.svc.log)

        def on_payload(payload: bytes) -> Outputs:
            self.svc.count("ros_received")
            try:
                msg = rt.from_cdr(payload, typename)
            except ValueError as e:
                self.svc.count("decode_errors")
                log.warning(f"decode:{topic}", "dropped a sample on %s that is no %s: %s", topic, typename, e)
                return None
            try:
                return handler(msg)
            except C.Refused as e:
                self.svc.count("rejected")
                self.svc.count(e.counter)
                log.warning(
                    f"refused:{topic}:{e.counter}", "refused a %s on %s: %s", typename, topic, e.reason
                )
            except (RosConversionError, ProtoError, ValueError) as e:
                self.svc.count("rejected")
                self.svc.count("bad_messages")
                log.warning(f"bad:{topic}", "refused a %s on %s: %s", typename, topic, e)
            return None

        self.svc.subscribe(key, None, on_payload, latest_only=latest_only, per_key=False)

    def close(self) -> None:
        """Undeclare the tokens and publishers (the ROS graph sees the node leave at once)."""
        for entity in [*self.tokens, *(p.pub for p in self.publishers.values())]:
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closed already
                pass
        self.tokens.clear()


class Ros2Node:
    """The bridge for one drone: ROS inputs -> project messages, project outputs -> ROS messages."""

    def __init__(self, svc: Service, cfg: Ros2Config) -> None:
        self.svc = svc
        self.cfg = cfg
        self.core = C.BridgeCore(cfg)
        self.drone = self.core.drone
        self._lock = threading.Lock()
        self._flush_lock = threading.Lock()
        """Held from taking a map to putting it, so that an older map is never put after a newer one."""
        self._last_map_put = -math.inf
        self._warned_distortion = False
        self._reported: dict[str, int] = {}
        self.ros = RosSide(svc, cfg)
        t = cfg.topics
        for topic, typename, latched in (
            (t.grid_map, C.T_GRID_MAP, cfg.latched_maps),
            (t.occupancy, C.T_OCCUPANCY, cfg.latched_maps),
            (t.path, C.T_PATH, False),
            (t.keypoints, C.T_POINTS, False),
        ):
            if topic:
                self.ros.advertise(cfg.resolve(topic), typename, latched)
        for topic, typename, fn, latest in (
            (t.camera_info, C.T_CAMERA_INFO, self.core.on_camera_info, True),
            (t.pose, C.T_POSE, self.core.on_pose, False),
            (t.odometry, C.T_ODOMETRY, self.core.on_pose, False),
            (t.image, C.T_IMAGE, self.core.on_image, True),
            (t.compressed_image, C.T_COMPRESSED, self.core.on_image, True),
            (t.goal, C.T_POSE, self.core.on_goal, False),
        ):
            if topic:
                self.ros.subscribe(cfg.resolve(topic), typename, self._locked(fn), latest_only=latest)
        d = self.drone
        svc.subscribe(keys.update_key(d), HeightMapTile, self._on_tile)
        svc.subscribe(keys.path_key(d), Path, self._on_path)
        svc.subscribe(keys.keypoints_key(d), Keypoints, self._on_keypoints, latest_only=True)
        svc.every(cfg.map_period_s, self.flush_maps, name="maps")
        if cfg.map_query_s > 0:
            svc.every(cfg.map_query_s, self.query_map, name="map-query")
        svc.every(GOAL_RESEND_S, self.resend_goal, name="goal-resend")

    def _locked(self, fn: Callable[[Any], Outputs]) -> Callable[[Any], Outputs]:
        def run(msg: Any) -> Outputs:
            with self._lock:
                try:
                    out = fn(msg)
                finally:
                    self._sync_counts()
                if self.core.distorted and not self._warned_distortion:
                    self._warned_distortion = True
                    self.svc.log.warning(
                        "CameraInfo has distortion; it is not applied: send rectified images"
                    )
                return out

        return run

    def _sync_counts(self) -> None:
        for name, n in self.core.counts.items():
            if n > self._reported.get(name, 0):
                self.svc.count(name, n - self._reported.get(name, 0))
                self._reported[name] = n

    def _put_ros(self, outs: list[C.RosOut]) -> None:
        for topic, typename, msg in outs:
            self.ros.publish(topic, typename, msg)

    # ------------------------------------------------------------------------- project -> ROS
    def _on_tile(self, tile: HeightMapTile) -> Outputs:
        with self._lock:
            self.core.on_tile(tile)
            self._sync_counts()
        if time.monotonic() - self._last_map_put >= self.cfg.map_period_s:
            self.flush_maps()
        return None

    def flush_maps(self) -> None:
        """Publish the GridMap and OccupancyGrid if the map changed since the last time."""
        with self._flush_lock:
            with self._lock:
                outs = self.core.map_outputs()
            if outs:
                self._last_map_put = time.monotonic()
                self._put_ros(outs)

    def query_map(self) -> None:
        """While there is no map, ask the mapper for the whole current one."""
        if self.core.map is not None:
            return
        for hm in self.svc.query(keys.height_key(self.drone), HeightMap, timeout=1.0):
            with self._lock:
                self.core.on_map(hm)
                self._sync_counts()
        self.flush_maps()

    def _on_path(self, path: Path) -> Outputs:
        with self._lock:
            outs = self.core.on_path(path)
        self._put_ros(outs)
        return None

    def _on_keypoints(self, kp: Keypoints) -> Outputs:
        with self._lock:
            outs = self.core.on_keypoints(kp)
        self._put_ros(outs)
        return None

    def resend_goal(self) -> None:
        """Put the pending goal again until the planner answers it with a Path."""
        with self._lock:
            goal = self.core.pending_goal
        if goal is not None:
            self.svc.publish(keys.goal_key(self.drone), goal)
            self.svc.count("goals_resent")

    def close(self) -> None:
        self.ros.close()
