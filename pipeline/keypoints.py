"""What the drone senses in the in-process episodes: rendered views and SLAM keypoints.

:class:`Sensor` renders the drone's camera from the city (:mod:`sim.render`) and fills an
:class:`pipeline.episodes.Observation` with what a mapping method needs: the RGB image, the true
depth, and keypoints, either :class:`SimKeypoints` (true surface points with triangulation-like error,
fast) or the SLAM core's (:class:`services.slam.core.SlamCore` on every rendered frame, slow).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from common.window import WindowSpec, world_to_window
from pipeline.episodes import Episode, Observation, rng_for
from services.slam.config import TrackerConfig
from services.slam.core import SlamCore
from sim import city as simcity
from sim import render


@dataclass(frozen=True)
class SimKeypoints:
    """Simulated SLAM keypoints: true surface points seen in the image, with triangulation-like error.

    Triangulation from a moving camera is worst along the viewing ray and grows with the square of the
    range: the error along the ray has the standard deviation ``sigma_a + sigma_b * range**2`` (metres).
    Points are drawn at random among the pixels whose hit lies inside the local window ahead.
    """

    n: int = 50
    sigma_a: float = 0.3
    """Range-independent error (metres); 0.3 outdoors, 0.02 indoors."""
    sigma_b: float = 0.0015
    """Range-squared error factor (1/metres); 0.0015 outdoors (2.7 m at 40 m), 0.01 indoors."""
    stride: int = 4
    ceiling: float = np.inf
    """Points at or above this height (an indoor ceiling) are not part of the 2.5D map: dropped."""

    @classmethod
    def indoor(cls, ceiling: float | None) -> SimKeypoints:
        return cls(sigma_a=0.02, sigma_b=0.01, ceiling=(ceiling - 0.05) if ceiling is not None else np.inf)

    def sample(self, obs: Observation, depth: np.ndarray, spec: WindowSpec, rng: np.random.Generator):
        """``(points float32 (M, 3) world metres, sigma float32 (M,) metres)``, M <= n."""
        s = self.stride
        h, w = depth.shape
        fx, fy, cx, cy = (float(v) for v in obs.intrinsics)
        T = np.asarray(obs.world_T_camera, dtype=np.float64)
        vv, uu = np.mgrid[s // 2 : h : s, s // 2 : w : s]
        k = np.stack([(uu.ravel() - cx) / fx, (vv.ravel() - cy) / fy, np.ones(uu.size)], axis=1)
        d = k @ T[:3, :3].T
        t = depth[vv.ravel(), uu.ravel()].astype(np.float64)
        fin = np.isfinite(t) & (t > 0)
        d, t = d[fin], t[fin]
        P = T[:3, 3][None] + t[:, None] * d
        uvh = world_to_window(P, obs.pose[:2], obs.pose[2], spec)
        inside = (uvh[:, 0] >= 0) & (uvh[:, 0] < spec.size) & (uvh[:, 1] >= 0) & (uvh[:, 1] < spec.size)
        inside &= P[:, 2] < self.ceiling
        idx = np.flatnonzero(inside)
        if idx.size == 0:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
        idx = rng.choice(idx, min(self.n, idx.size), replace=False)
        dn = np.linalg.norm(d[idx], axis=1)
        rng_m = t[idx] * dn
        sig = self.sigma_a + self.sigma_b * rng_m**2
        noisy = rng_m + rng.normal(0.0, 1.0, idx.size) * sig
        P = T[:3, 3][None] + (noisy / dn)[:, None] * d[idx]
        return P.astype(np.float32), sig.astype(np.float32)


class Sensor:
    """Renders what the drone sees and makes the keypoints, for one episode."""

    def __init__(
        self,
        city: simcity.City,
        episode: Episode,
        spec: WindowSpec,
        image_size: int = 224,
        hfov_deg: float = render.DEFAULT_HFOV_DEG,
        keypoints: Literal["sim", "slam"] = "sim",
    ) -> None:
        """``spec``: the local window the keypoints are drawn in; ``image_size`` (pixels, square) and
        ``hfov_deg``: the camera; ``keypoints``: ``sim`` (:class:`SimKeypoints`) or ``slam`` (the SLAM
        core on every rendered frame)."""
        if keypoints not in ("sim", "slam"):
            raise ValueError(f"Sensor keypoints must be 'sim' or 'slam', got {keypoints!r}")
        self.city = city
        self.image_size = int(image_size)
        self.spec = spec
        self.intr = render.camera_intrinsics(self.image_size, self.image_size, hfov_deg)
        self.rng = rng_for("keypoints", episode.style, episode.city_seed, episode.seed, episode.altitude)
        self.simkp = SimKeypoints.indoor(episode.ceiling) if episode.indoor else SimKeypoints()
        self._slam: SlamCore | None = None
        if keypoints == "slam":
            self._slam = SlamCore(TrackerConfig(window=spec))
        self._last_kp: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def every_frame(self) -> bool:
        """SLAM runs on every frame (so every frame is rendered)."""
        return self._slam is not None

    def frame(self, T: np.ndarray, pose, needs: frozenset) -> tuple[np.ndarray | None, np.ndarray]:
        """``(rgb or None, depth)`` of one view; RGB is shaded only when needed (SLAM or ``rgb``)."""
        n = self.image_size
        if "rgb" in needs or self._slam is not None:
            rgb, depth = render.render(self.city, T, self.intr, n, n)
        else:
            t = render.cast(self.city, T, self.intr, n, n)[0]
            rgb, depth = None, t.astype(np.float32).reshape(n, n)
        if self._slam is not None and "keypoints" in needs:
            ks = self._slam.process(rgb, self.intr, T, pose)
            self._last_kp = (ks.world[ks.valid], ks.sigma[ks.valid])
        return rgb, depth

    def observe(self, obs: Observation, needs: frozenset, rendered=None) -> Observation:
        """Fill ``obs`` with what ``needs`` names (renders unless ``rendered`` is given)."""
        if not needs:
            return obs
        rgb, depth = rendered if rendered is not None else self.frame(obs.world_T_camera, obs.pose, needs)
        if "rgb" in needs:
            obs.rgb = rgb
        if "depth" in needs:
            obs.depth = depth
        if "keypoints" in needs:
            if self._slam is not None:
                obs.kp_world, obs.kp_sigma = self._last_kp if self._last_kp is not None else (None, None)
            else:
                obs.kp_world, obs.kp_sigma = self.simkp.sample(obs, depth, self.spec, self.rng)
        return obs


__all__ = ["Sensor", "SimKeypoints"]
