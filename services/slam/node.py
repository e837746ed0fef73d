"""The SLAM node: ``vgf/<drone>/camera/frame`` in, ``vgf/<drone>/slam/keypoints`` out.

A thin wiring of :class:`services.slam.core.SlamCore` to the service runtime (any bus with
``subscribe`` / ``count`` / ``set_metric``: :class:`services.runtime.service.Service` or the
``FakeBus`` of the tests). Frames are taken latest-only: when the core falls behind, older frames are
dropped by the runtime and counted as ``dropped``.

The frame goes through the runtime's per-drone dispatcher (:class:`services.runtime.drones.Drones`,
which refuses a key of another drone) to the drone's tracker. Per frame (:meth:`SlamNode.handle`):

* the drone's epoch rule (:mod:`services.runtime.epochs`, the same in every service): a ``seq`` at or
  just below the last one handled is dropped (``stale_frames``); a new session, a restarted seq or a
  jump beyond the rule's gap opens a new epoch and restarts tracking (``epochs``, ``tracking_resets``);
* within an epoch, a gap of more than ``max_seq_gap_reset`` frames restarts tracking
  (``tracking_resets``); smaller gaps are simply tracked across (the poses gate the matches);
* the image (``slam_image`` with ``slam_intrinsics`` when present, else ``image``) is decoded; a frame
  that does not decode, or whose intrinsics or pose the core rejects, is dropped with its reason
  logged (``rejected_frames``);
* the valid keypoints are published as :class:`proto.messages.Keypoints` with the frame's ``seq``.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from proto import ProtoError, keys
from proto.image import decode_image
from proto.messages import Frame, Keypoints
from services.runtime.drones import Drones
from services.runtime.epochs import NEW_EPOCH, STALE, EpochTracker
from services.runtime.log import RateLimitedLog
from services.slam.config import SlamNodeConfig
from services.slam.core import FrameRejected, SlamCore

log = logging.getLogger("vgf.slam")


class SlamNode:
    """Subscribes the drone's frames on ``bus`` and answers each with its keypoints."""

    def __init__(self, bus, config: SlamNodeConfig, core: SlamCore | None = None) -> None:
        self.bus = bus
        self.config = config
        self.drone = config.runtime.drone_id
        self.drones: Drones[SlamCore] = Drones(
            lambda drone: core or SlamCore(config.tracker), count=bus.count, log=log, only=self.drone
        )
        """The one drone this node serves (``runtime.drone_id``) and its tracker."""
        self.core = self.drones.get(self.drone)
        self.epochs = EpochTracker()
        self._warn = RateLimitedLog(log, 1.0)
        bus.subscribe(
            keys.frame_key(self.drone), Frame, self.drones.route(self.handle), latest_only=True, with_key=True
        )

    def _reject(self, frame: Frame, topic: str, reason: str) -> None:
        """Count and log (rate-limited per ``topic``) a dropped frame."""
        self.bus.count("rejected_frames")
        self._warn.warning(topic, "frame seq %d of %s rejected: %s", frame.seq, frame.drone_id, reason)

    def handle(self, drone: str, core: SlamCore, frame: Frame) -> list[tuple[str, Keypoints]] | None:
        """Process one frame of ``drone`` on its tracker; returns what to publish (nothing for a dropped
        frame)."""
        use_slam = self.config.use_slam_image and frame.slam_image is not None
        if use_slam and frame.slam_intrinsics is None:
            self._reject(frame, "image", "slam_image without slam_intrinsics")
            return None
        img_msg = frame.slam_image if use_slam else frame.image
        intr_msg = frame.slam_intrinsics if use_slam else frame.intrinsics
        try:
            rgb = decode_image(img_msg)
        except (ProtoError, ValueError) as e:
            self._reject(frame, "image", f"image does not decode: {e}")
            return None
        intr = np.array([intr_msg.fx, intr_msg.fy, intr_msg.cx, intr_msg.cy], dtype=np.float64)
        drone_pose = None
        if frame.drone_pose is not None:
            dp = np.asarray(frame.drone_pose, dtype=np.float64)
            drone_pose = (float(dp[0]), float(dp[1]), float(dp[3]))
        verdict = self.epochs.observe(drone, frame.seq, frame.session)
        if verdict.action == STALE:
            self.bus.count("stale_frames")
            self._warn.warning("stale", "frame of %s dropped: %s (stale or repeated)", drone, verdict.reason)
            return None
        if verdict.action == NEW_EPOCH:
            self.bus.count("epochs")
            if verdict.epoch > 1:
                self.bus.count("tracking_resets")
                log.warning(
                    "drone %s epoch %d: %s; restarting tracking", drone, verdict.epoch, verdict.reason
                )
                core.reset()
        elif verdict.gap + 1 > self.config.max_seq_gap_reset:
            self.bus.count("tracking_resets")
            log.info(
                "seq jumped by %d frames (> %d): restarting tracking",
                verdict.gap + 1,
                self.config.max_seq_gap_reset,
            )
            core.reset()
        elif verdict.gap:
            self.bus.count("missed_frames", verdict.gap)
        t0 = time.perf_counter()
        try:
            out = core.process(rgb, intr, np.asarray(frame.world_T_camera, dtype=np.float64), drone_pose)
        except FrameRejected as e:
            self._reject(frame, "core", str(e))
            return None
        self.bus.set_metric("core_ms", 1000.0 * (time.perf_counter() - t0))
        self.bus.set_metric("map_points", float(core.n_points))
        v = out.valid
        msg = Keypoints(
            drone_id=drone,
            frame_seq=frame.seq,
            points=out.world[v].astype(np.float32),
            track_ids=out.track[v].astype(np.int64),
            obs_counts=np.maximum(out.n_obs[v], 1).astype(np.int32),
            sigma=out.sigma[v].astype(np.float32),
            stamp=frame.stamp,
            session=frame.session,
        )
        self.bus.count("keypoints_published", int(v.sum()))
        return [(keys.keypoints_key(drone), msg)]
