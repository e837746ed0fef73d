"""The SLAM core: ORB tracks, multi-view triangulation, a culled local map, keypoints for the mapper.

Pure logic, no transport: :class:`SlamCore` takes one frame at a time (image, intrinsics, and in the
default ``mapping`` mode the camera pose that comes with it) and returns a :class:`KeypointSet`. The
live node (``services/slam/node.py``) and the offline annotator (``pipeline/annotate.py``) both
call :meth:`SlamCore.process`, so training sees the keypoints that inference sees.

Per frame:

1. ORB features (``cv2.ORB_create``, FAST + rBRIEF, 8 levels, factor 1.2).
2. Matching of the local map's tracks to the features: Hamming kNN with the ratio test, then a
   geometric gate with the frame's pose: a triangulated point must reproject near its feature, an
   untriangulated track's feature must lie on the epipolar segment of its last ray (depth range
   ``min_depth_m..max_depth_m``). Triangulated points that were missed are searched again in a radius
   around their projection (guided matching). One feature serves at most one track.
3. In ``vo`` mode the pose comes from PnP RANSAC on the 3D-2D matches of step 2 (after an
   essential-matrix initialisation, scale from the first GPS baseline or given).
4. Every track seen in two or more frames is (re)triangulated from all its kept observations (DLT +
   Gauss-Newton), with ORB-SLAM's tests: positive depth in every view, reprojection chi2 < 5.99 per
   observation (outlying observations are dropped, the point re-solved once), widest parallax cos <
   0.9998. Its uncertainty is the RMS of the first-order covariance ``(J^T Sigma^-1 J)^-1``.
5. Culling: untriangulated tracks die after ``max_gap_candidate`` unseen frames; points after
   ``max_gap_point`` unseen frames or when found in under 25% of the frames they were visible in.
6. Selection: triangulated points seen in this frame with at least ``min_obs_publish`` observations and
   sigma below ``max_sigma_publish_m``, inside the local window ahead of the drone, bucketed on an
   image grid (round robin over buckets, best sigma first), ordered best first, padded to N.

The local map's containers are in :mod:`services.slam.localmap`, VO's pose estimation (motion model,
PnP, essential matrix) in :mod:`services.slam.vo`, the camera geometry in :mod:`services.slam.geometry`.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
from scipy.spatial import cKDTree

from common.window import world_to_window
from services.slam import ba as bundle
from services.slam import geometry as geo
from services.slam import vo
from services.slam.config import REFERENCE_WIDTH, TrackerConfig
from services.slam.localmap import DESC_BYTES, Features, KeypointSet, Tracks, hamming

log = logging.getLogger(__name__)


class FrameRejected(ValueError):
    """A frame that cannot be used (bad image, intrinsics or pose, a pose of the wrong world frame); the
    message says why."""


class SlamCore:
    """Frame-by-frame SLAM front end. See the module docstring for the algorithm.

    Args:
        config: parameters; ``config.mode`` picks ``mapping`` (poses given) or ``vo``.
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        c = self.config
        self._orb = cv2.ORB_create(
            nfeatures=c.n_features,
            scaleFactor=c.scale_factor,
            nlevels=c.n_levels,
            edgeThreshold=c.edge_threshold,
            patchSize=c.edge_threshold,
            fastThreshold=c.fast_threshold,
        )
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)
        self._level_sigma = c.pixel_sigma * c.scale_factor ** np.arange(c.n_levels)
        self.up_T_world = geo.UP_T_YDOWN.copy() if c.world_up == "-y" else np.eye(4)
        """float64 (4, 4): from the world of the given poses to the z-up world of every output."""
        self.counters = {
            "frames": 0,
            "rejected": 0,
            "vo_lost": 0,
            "solver_failed": 0,
            "ba_runs": 0,
            "ba_failed": 0,
        }
        """Totals since construction: frames processed, frames rejected, VO losses, solver failures
        (OpenCV errors on degenerate input, turned into a failed initialisation), bundle adjustments
        run and failed (a failed one leaves the poses and points as they were)."""
        self.ba_enabled = c.mode == "vo" and c.ba and bundle.AVAILABLE
        """Whether VO runs the windowed bundle adjustment (``config.ba`` and pycolmap importable)."""
        if c.mode == "vo" and c.ba and not bundle.AVAILABLE:
            log.warning(
                "TrackerConfig.ba is on but pycolmap is not installed: VO runs without bundle adjustment"
            )
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget the local map (e.g. after a gap in the stream); track ids keep counting up."""
        c = self.config
        self._t = Tracks(c.max_tracks, c.obs_slots)
        self._frame = 0
        self._next_tid = getattr(self, "_next_tid", 0)
        self._vo_state = "init"
        self._vo_ref: dict | None = None
        self._motion = vo.MotionModel()  # recent estimated/used poses (VO)
        self._frames: dict[int, np.ndarray] = {}  # VO: poses of the recent tracked frames (BA)
        self._K: np.ndarray | None = None
        self._last_ba = -(10**9)
        self._last_kf = (-(10**9), 0)  # frame and PnP inliers of the last keyframe
        self._anchor_out: np.ndarray | None = None

    @property
    def n_points(self) -> int:
        """Triangulated points in the local map."""
        return int((self._t.alive & self._t.has_X).sum())

    # ------------------------------------------------------------------ public

    def process(
        self,
        image: np.ndarray,
        intrinsics: np.ndarray,
        world_T_camera: np.ndarray | None = None,
        drone_pose: tuple[float, float, float] | None = None,
    ) -> KeypointSet:
        """Track one frame and return its keypoints.

        Args:
            image: uint8 ``(H, W, 3)`` RGB or ``(H, W)`` grey.
            intrinsics: ``(fx, fy, cx, cy)`` of this image (pixels).
            world_T_camera: float ``(4, 4)`` camera-to-world pose. Required in ``mapping`` mode; in ``vo``
                mode optional (anchors the first frame and gives the initial scale).
            drone_pose: ``(x, y, yaw)`` for the window; default: from the camera pose
                (:func:`services.slam.geometry.drone_pose_from_camera`).

        Raises:
            FrameRejected: the image, intrinsics or pose cannot be used; the state is unchanged. Nothing
                else is raised for any image sequence (``tests/slam/test_robust.py``).

        Poses (given and returned) and keypoints are in the z-up world of the contract; with
        ``config.world_up == "-y"`` the given poses are in a y-down world and are turned into it first.
        """
        try:
            return self._process(image, intrinsics, world_T_camera, drone_pose)
        except FrameRejected:
            self.counters["rejected"] += 1
            raise

    def _process(self, image, intrinsics, world_T_camera, drone_pose) -> KeypointSet:
        c = self.config
        gray = self._check_image(image)
        h, w = gray.shape
        intr = _as_float(intrinsics, "intrinsics").reshape(-1)
        why = geo.intrinsics_problem(intr, w, h)
        if why:
            raise FrameRejected(why)
        if world_T_camera is not None:
            world_T_camera = _as_float(world_T_camera, "world_T_camera")
            why = geo.pose_problem(world_T_camera)
            if why:
                raise FrameRejected(why)
            world_T_camera = self.up_T_world @ world_T_camera
            why = geo.upright_problem(world_T_camera)
            if why:
                raise FrameRejected(f"world_up={c.world_up!r}: {why}")
        elif c.mode == "mapping":
            raise FrameRejected("mapping mode needs the frame's world_T_camera")
        if drone_pose is not None:
            dp = _as_float(drone_pose, "drone_pose").reshape(-1)
            if dp.shape != (3,) or not np.all(np.isfinite(dp)):
                raise FrameRejected(f"drone_pose must be 3 finite values (x, y, yaw), got {dp.tolist()}")
            drone_pose = (float(dp[0]), float(dp[1]), float(dp[2]))
        self.counters["frames"] += 1
        K = geo.camera_matrix(intr)
        feats = self._detect(gray)
        frame = self._frame
        self._frame += 1
        stats = {"features": int(len(feats.uv))}
        if c.mode == "vo":
            self._anchor_out = None
            pose = self._vo_step(feats, K, world_T_camera, (w, h), frame, stats)
            if pose is None:  # initialising; the very first frame has its anchor as pose
                return KeypointSet.empty(c.n_keypoints, self._anchor_out, drone_pose, stats)
        else:
            pose = world_T_camera
            self._map_step(feats, K, pose, (w, h), frame, stats)
        if drone_pose is None:
            drone_pose = geo.drone_pose_from_camera(pose)
        out = self._select(frame, drone_pose, (w, h), pose, stats)
        return out

    # ------------------------------------------------------------------ features

    @staticmethod
    def _check_image(image: np.ndarray) -> np.ndarray:
        if not isinstance(image, np.ndarray):
            raise FrameRejected(f"image must be a numpy array, got {type(image).__name__}")
        a = image
        if a.dtype != np.uint8:
            raise FrameRejected(f"image must be uint8, got {a.dtype}")
        if a.ndim == 3 and a.shape[2] == 3:
            a = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)
        elif a.ndim == 3 and a.shape[2] == 1:
            a = a[..., 0]
        if a.ndim != 2:
            raise FrameRejected(f"image must be (H, W) or (H, W, 3), got shape {np.shape(image)}")
        if min(a.shape) < 64 or max(a.shape) > 8192:
            raise FrameRejected(f"image size {a.shape[1]}x{a.shape[0]} outside 64..8192 pixels")
        return np.ascontiguousarray(a)

    def _detect(self, gray: np.ndarray) -> Features:
        kps, desc = self._orb.detectAndCompute(gray, None)
        if desc is None or not kps:
            return Features(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, DESC_BYTES), np.uint8))
        uv = np.array([k.pt for k in kps], dtype=np.float64)
        octave = np.array([k.octave for k in kps], dtype=np.int64) & 0xFF
        octave = np.clip(octave, 0, self.config.n_levels - 1)
        return Features(uv, octave, desc)

    def _knn(self, query: np.ndarray, train: np.ndarray, mask: np.ndarray | None = None):
        """Ratio-tested kNN matches: (query index, train index, distance) int arrays."""
        if len(query) == 0 or len(train) == 0:
            e = np.zeros(0, np.int64)
            return e, e, e
        if len(train) < 2:
            mask = None
        knn = (
            self._bf.knnMatch(query, train, k=2, mask=mask)
            if mask is not None
            else self._bf.knnMatch(query, train, k=2)
        )
        qi, ti, dd = [], [], []
        ratio, max_d = self.config.ratio, self.config.max_hamming
        for m in knn:
            if not m:
                continue
            best = m[0]
            if best.distance > max_d:
                continue
            if len(m) > 1 and best.distance >= ratio * m[1].distance:
                continue
            qi.append(best.queryIdx)
            ti.append(best.trainIdx)
            dd.append(best.distance)
        return np.array(qi, np.int64), np.array(ti, np.int64), np.array(dd, np.float64)

    # ------------------------------------------------------------------ mapping step

    def _map_step(
        self,
        feats: Features,
        K: np.ndarray,
        pose: np.ndarray,
        size: tuple[int, int],
        frame: int,
        stats: dict,
        pairs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """Match, gate, update tracks, triangulate and cull with a known pose for this frame."""
        c, T = self.config, self._t
        w, h = size
        sw = w / REFERENCE_WIDTH
        P = geo.projection_matrix(K, pose)
        Ccur = pose[:3, 3]
        alive = np.flatnonzero(T.alive)
        if pairs is None:
            cand = self._matchable(alive, P, w, h, sw)
            qi, fi, dist = self._knn(T.desc[cand], feats.desc)
            ti = cand[qi]
        else:
            ti, fi, dist = pairs
        keep = self._gate(ti, fi, feats, P, Ccur, sw, w)
        ti, fi, dist = ti[keep], fi[keep], dist[keep]

        # Visible points (for the found ratio) and guided search for the ones not matched yet.
        pts = alive[T.has_X[alive]]
        uvp, z = geo.project(P, T.X[pts])
        vis = (z > 0) & (uvp[:, 0] >= 0) & (uvp[:, 0] < w) & (uvp[:, 1] >= 0) & (uvp[:, 1] < h)
        T.n_visible[pts[vis]] += 1
        if c.guided and vis.any():
            gi, gf, gd = self._guided(pts[vis], uvp[vis], ti, fi, feats, sw, P, z[vis])
            ti, fi, dist = np.concatenate([ti, gi]), np.concatenate([fi, gf]), np.concatenate([dist, gd])

        # One feature per track, one track per feature: best distance wins.
        order = np.argsort(dist, kind="stable")
        ti, fi = ti[order], fi[order]
        _, first = np.unique(fi, return_index=True)
        ti, fi = ti[first], fi[first]
        _, first = np.unique(ti, return_index=True)
        ti, fi = ti[first], fi[first]
        stats["matched"] = int(len(ti))

        self._add_obs(ti, fi, feats, P, pose, frame)
        used = np.zeros(len(feats.uv), bool)
        used[fi] = True
        new = self._new_tracks(np.flatnonzero(~used), feats, P, pose, frame)
        stats["new_tracks"] = int(len(new))
        self._triangulate(ti, stats)
        self._cull(frame)
        stats["tracks"] = int(T.alive.sum())
        stats["points"] = self.n_points

    def _matchable(self, alive: np.ndarray, P, w: int, h: int, sw: float) -> np.ndarray:
        """The tracks a descriptor match could pass :meth:`_gate` for: every untriangulated one, and
        the points in front of the camera that project within the largest gate radius of the image.
        Leaving the others out of the brute-force kNN changes no match (the ratio test is per track):
        the same keypoints on 150 rendered frames, about 5% less time per frame."""
        T, c = self._t, self.config
        hx = T.has_X[alive]
        if not hx.any():
            return alive
        uvp, z = geo.project(P, T.X[alive[hx]])
        m = c.map_gate_px * sw * c.scale_factor ** (c.n_levels - 1)
        inside = (z > 0) & (uvp[:, 0] > -m) & (uvp[:, 0] < w + m) & (uvp[:, 1] > -m) & (uvp[:, 1] < h + m)
        keep = np.ones(len(alive), bool)
        keep[np.flatnonzero(hx)[~inside]] = False
        return alive[keep]

    def _gate(self, ti, fi, feats: Features, P, Ccur, sw: float, w: int) -> np.ndarray:
        """Geometric check of descriptor matches with the frame's pose: bool per pair."""
        c, T = self.config, self._t
        ok = np.zeros(len(ti), bool)
        if len(ti) == 0:
            return ok
        f_uv = feats.uv[fi]
        scale = c.scale_factor ** feats.octave[fi]
        hx = T.has_X[ti]
        if hx.any():
            uvp, z = geo.project(P, T.X[ti[hx]])
            err = np.linalg.norm(uvp - f_uv[hx], axis=1)
            gate = self._point_gate(ti[hx], z, P, scale[hx], c.map_gate_px * sw)
            ok[hx] = (z > 0) & (err < gate)
        nx = ~hx
        if nx.any():
            t = ti[nx]
            disp = np.linalg.norm(f_uv[nx] - T.last_uv[t], axis=1)
            d_epi = _epipolar_segment_distance(
                P, T.last_C[t], T.last_ray[t], f_uv[nx], c.min_depth_m, c.max_depth_m
            )
            ok[nx] = (disp < c.max_disparity_frac * w) & (d_epi < c.epipolar_gate_px * sw * scale[nx])
        return ok

    def _point_gate(self, pts, z, P, scale, cap_px: float) -> np.ndarray:
        """Pixel radius within which point ``pts`` may be re-observed: the chi2 gate on the feature's
        noise plus the projected uncertainty of the point (``f sigma / z``), capped at ``cap_px * scale``.
        """
        c, T = self.config, self._t
        f = float(np.linalg.norm(P[0, :3]))  # = sqrt(fx^2 + cx^2) >= fx for P = K R: conservative
        sig_px = c.pixel_sigma * scale
        proj = f * np.minimum(T.sigma[pts], 1e6) / np.maximum(z, 1e-6)
        gate = np.sqrt(c.chi2_max * (sig_px**2 + proj**2))
        return np.minimum(gate, cap_px * scale)

    def _guided(self, pts, uvp, ti, fi, feats: Features, sw: float, P=None, z=None):
        """Search triangulated points not matched yet in a radius around their projection.

        Candidate pairs come from a KD-tree over the free features; the ratio test runs over the
        candidates of each point (best against second best inside its radius).
        """
        c, T = self.config, self._t
        e = np.zeros(0, np.int64)
        todo = ~np.isin(pts, ti)
        free = np.ones(len(feats.uv), bool)
        free[fi] = False
        free_idx = np.flatnonzero(free)
        if not todo.any() or free_idx.size == 0:
            return e, e, np.zeros(0)
        # Only points whose projection is reliable: a poor point would pull in a neighbouring feature
        # and reinforce its own error.
        f = float(np.linalg.norm(P[0, :3]))
        reliable = (f * T.sigma[pts] / np.maximum(z, 1e-6) < c.guided_max_proj_px * sw) & (
            T.obs_ok[pts].sum(axis=1) >= c.min_obs_publish
        )
        todo &= reliable
        if not todo.any():
            return e, e, np.zeros(0)
        pts, uvp = pts[todo], uvp[todo]
        rad = self._point_gate(pts, z[todo], P, c.scale_factor ** T.last_oct[pts], c.guided_radius_px * sw)
        tree = cKDTree(feats.uv[free_idx])
        nbrs = tree.query_ball_point(uvp, rad)
        counts = np.fromiter((len(n) for n in nbrs), np.int64, len(nbrs))
        if counts.sum() == 0:
            return e, e, np.zeros(0)
        q = np.repeat(np.arange(len(pts)), counts)
        f = free_idx[np.fromiter((j for n in nbrs for j in n), np.int64, int(counts.sum()))]
        d = hamming(T.desc[pts[q]], feats.desc[f]).astype(np.float64)
        # Best and second best per point.
        order = np.lexsort((d, q))
        q, f, d = q[order], f[order], d[order]
        start = np.searchsorted(q, np.arange(len(pts)), side="left")
        has = counts > 0
        first = start[has]
        best_d = d[first]
        second = np.where(counts[has] > 1, d[np.minimum(first + 1, len(d) - 1)], np.inf)
        ok = (best_d <= c.max_hamming) & (best_d < c.ratio * second)
        rows = np.flatnonzero(has)[ok]
        return pts[rows], f[first[ok]], best_d[ok]

    def _add_obs(self, ti, fi, feats: Features, P, pose, frame: int) -> None:
        T, S = self._t, self._t.S
        if len(ti) == 0:
            return
        slot = np.where(T.n_added[ti] == 0, 0, 1 + (T.n_added[ti] - 1) % (S - 1))
        T.obs_P[ti, slot] = P
        T.obs_uv[ti, slot] = feats.uv[fi]
        T.obs_sig[ti, slot] = self._level_sigma[feats.octave[fi]]
        T.obs_C[ti, slot] = pose[:3, 3]
        T.obs_ok[ti, slot] = True
        T.obs_frame[ti, slot] = frame
        T.n_added[ti] += 1
        T.desc[ti] = feats.desc[fi]
        T.last_uv[ti] = feats.uv[fi]
        T.last_oct[ti] = feats.octave[fi]
        T.last_C[ti] = pose[:3, 3]
        T.last_ray[ti] = _rays(P, pose, feats.uv[fi])
        T.last_seen[ti] = frame
        T.n_found[ti] += 1

    def _new_tracks(self, fidx: np.ndarray, feats: Features, P, pose, frame: int) -> np.ndarray:
        T = self._t
        free = np.flatnonzero(~T.alive)
        if len(free) < len(fidx):
            # Evict the stalest untriangulated tracks, then the stalest points.
            need = len(fidx) - len(free)
            alive = np.flatnonzero(T.alive)
            key = np.lexsort((T.last_seen[alive], T.has_X[alive]))
            evict = alive[key[:need]]
            T.kill(evict)
            free = np.flatnonzero(~T.alive)
        fidx = fidx[: len(free)]
        slots = free[: len(fidx)]
        T.alive[slots] = True
        T.tid[slots] = np.arange(self._next_tid, self._next_tid + len(slots))
        self._next_tid += len(slots)
        T.n_added[slots] = 0
        T.obs_ok[slots] = False
        T.has_X[slots] = False
        T.sigma[slots] = np.inf
        T.n_visible[slots] = 0
        T.n_found[slots] = 0
        self._add_obs(slots, fidx, feats, P, pose, frame)
        return slots

    def _triangulate(self, ti: np.ndarray, stats: dict) -> None:
        c, T = self.config, self._t
        ti = ti[T.obs_ok[ti].sum(axis=1) >= 2]
        stats["triangulated"] = 0
        if len(ti) == 0:
            return
        P, uv, sig, Cs = T.obs_P[ti], T.obs_uv[ti], T.obs_sig[ti], T.obs_C[ti]
        mask = T.obs_ok[ti].copy()
        X = geo.refine_points(P, uv, sig, mask, geo.triangulate_dlt(P, uv, mask))
        chi2, z, cov = geo.point_residuals(P, uv, sig, mask, X)
        bad = mask & ((chi2 > c.chi2_max) | (z <= 0) | ~np.isfinite(chi2))
        redo = np.flatnonzero(bad.any(axis=1))
        if redo.size:
            mask[bad] = False
            r = redo
            X[r] = geo.refine_points(P[r], uv[r], sig[r], mask[r], geo.triangulate_dlt(P[r], uv[r], mask[r]))
            chi2[r], z[r], cov[r] = geo.point_residuals(P[r], uv[r], sig[r], mask[r], X[r])
        still_bad = (mask & ((chi2 > c.chi2_max) | (z <= 0))).any(axis=1)
        n_ok = mask.sum(axis=1)
        cosp = geo.min_parallax_cos(Cs, mask, np.nan_to_num(X))
        sigma = np.sqrt(np.clip(np.trace(cov, axis1=1, axis2=2), 0, np.inf))
        good = (n_ok >= 2) & np.all(np.isfinite(X), axis=1) & ~still_bad & (cosp < c.parallax_cos_max)
        good &= np.isfinite(sigma)
        T.obs_ok[ti] = mask
        T.has_X[ti] = good
        T.X[ti[good]] = X[good]
        T.sigma[ti] = np.where(good, sigma, np.inf)
        stats["triangulated"] = int(good.sum())
        stats["rejected_obs"] = int(bad.sum())
        stats["low_parallax"] = int(((cosp >= c.parallax_cos_max) & (n_ok >= 2)).sum())

    def _cull(self, frame: int) -> None:
        c, T = self.config, self._t
        alive = np.flatnonzero(T.alive)
        gap = frame - T.last_seen[alive]
        hx = T.has_X[alive]
        ratio_bad = (T.n_visible[alive] >= 5) & (T.n_found[alive] < c.min_found_ratio * T.n_visible[alive])
        dead = np.where(hx, (gap > c.max_gap_point) | ratio_bad, gap > c.max_gap_candidate)
        T.kill(alive[dead])

    # ------------------------------------------------------------------ selection

    def _select(self, frame: int, drone_pose, size, pose, stats) -> KeypointSet:
        c, T = self.config, self._t
        N = c.n_keypoints
        out = KeypointSet.empty(N, pose, tuple(float(v) for v in drone_pose), stats)
        idx = np.flatnonzero(T.alive & T.has_X & (T.last_seen == frame))
        if idx.size:
            n_obs = T.obs_ok[idx].sum(axis=1)
            idx = idx[(n_obs >= c.min_obs_publish) & (T.sigma[idx] <= c.max_sigma_publish_m)]
        if idx.size:
            uvh = world_to_window(T.X[idx], drone_pose[:2], drone_pose[2], c.window)
            m, W = c.window_margin, c.window.size
            inside = (uvh[:, 0] >= -m) & (uvh[:, 0] < W + m) & (uvh[:, 1] >= -m) & (uvh[:, 1] < W + m)
            idx = idx[inside]
        stats["candidates"] = int(idx.size)
        if idx.size == 0:
            return out
        w, h = size
        gx, gy = c.grid
        bx = np.clip((T.last_uv[idx, 0] / w * gx).astype(np.int64), 0, gx - 1)
        by = np.clip((T.last_uv[idx, 1] / h * gy).astype(np.int64), 0, gy - 1)
        bucket = by * gx + bx
        # Rank inside each bucket by sigma, then take rank 0 of every bucket, rank 1, ...
        order = np.lexsort((T.sigma[idx], bucket))
        b_sorted = bucket[order]
        start = np.searchsorted(b_sorted, b_sorted, side="left")
        rank = np.arange(len(order)) - start
        pick = order[np.lexsort((T.sigma[idx][order], rank))][:N]
        sel = idx[pick]
        sel = sel[np.argsort(T.sigma[sel], kind="stable")]
        n = len(sel)
        out.world[:n] = T.X[sel]
        out.window[:n] = world_to_window(T.X[sel], drone_pose[:2], drone_pose[2], c.window)
        out.valid[:n] = True
        out.sigma[:n] = T.sigma[sel]
        out.track[:n] = T.tid[sel]
        out.n_obs[:n] = T.obs_ok[sel].sum(axis=1)
        out.pixel[:n] = T.last_uv[sel]
        stats["published"] = n
        return out

    # ------------------------------------------------------------------ visual odometry

    def _vo_step(self, feats: Features, K, given_pose, size, frame: int, stats: dict) -> np.ndarray | None:
        """Estimate this frame's pose (VO mode) and run the mapping step with it; None while initialising."""
        c = self.config
        w, h = size
        sw = w / REFERENCE_WIDTH
        if self._vo_state == "init":
            return self._vo_init(feats, K, given_pose, size, frame, stats)
        T = self._t
        pred = self._motion.predict()
        # Only the tracks that could be in view of the predicted pose (see _matchable): the same
        # matches for points well inside the view, a smaller brute-force search.
        alive = self._matchable(np.flatnonzero(T.alive), geo.projection_matrix(K, pred), w, h, sw)
        qi, fi, dist = self._knn(T.desc[alive], feats.desc)
        ti = alive[qi]
        hx = T.has_X[ti]
        pose = None
        if hx.sum() >= vo.MIN_PNP_MATCHES:
            pose, inl, n_inl = vo.pnp_pose(
                T.X[ti[hx]].astype(np.float64),
                feats.uv[fi[hx]].astype(np.float64),
                K,
                pred,
                max(2.0, 3.0 * sw),
                max(c.vo_min_inliers // 2, vo.MIN_PNP_MATCHES),
            )
            stats["pnp_inliers"] = int(n_inl)
            if pose is not None:
                # Drop the PnP outliers among the point matches; keep the candidate matches.
                keep = np.ones(len(ti), bool)
                hx_idx = np.flatnonzero(hx)
                out = np.ones(len(hx_idx), bool)
                out[inl] = False
                keep[hx_idx[out]] = False
                ti, fi, dist = ti[keep], fi[keep], dist[keep]
        if stats.get("pnp_inliers", 0) < c.vo_min_inliers and self._motion.poses:
            # Weak or lost: search the map points around their projection from the motion model (as
            # ORB-SLAM tracks), and keep that pose when it has more inliers.
            g = self._pnp_from_projection(feats, K, pred, sw, ti[~T.has_X[ti]], fi[~T.has_X[ti]])
            if g is not None and g[1] > stats.get("pnp_inliers", 0):
                pose, n_g, (gt_, gf_) = g
                stats["pnp_inliers"], stats["pnp_guided"] = n_g, True
                cand = ~T.has_X[ti] & ~np.isin(fi, gf_)
                ti = np.concatenate([gt_, ti[cand]])
                fi = np.concatenate([gf_, fi[cand]])
                dist = np.concatenate([np.zeros(len(gt_)), dist[cand]])
        if pose is None:
            log.info(
                "VO lost at frame %d (%s PnP inliers); reinitialising", frame, stats.get("pnp_inliers", 0)
            )
            stats["vo_lost"] = 1
            self.counters["vo_lost"] += 1
            last = given_pose if given_pose is not None else geo.LEVEL_CAMERA
            self._start_vo_init(feats, K, pred if self._motion.poses else last, frame, given_pose)
            return None
        self._motion.push(pose)
        self._map_step(feats, K, pose, size, frame, stats, pairs=(ti, fi, dist))
        keyframe = self._is_keyframe(frame, stats)
        self._remember(frame, pose, K)
        if self.ba_enabled and frame - self._last_ba >= c.ba_every:
            pose = self._bundle_adjust(frame, size, stats)
        if not keyframe:
            self._frames.pop(frame, None)  # kept for this frame's adjustment only
        return pose

    def _pnp_from_projection(self, feats: Features, K, pred, sw: float, cand_t, cand_f):
        """PnP on map points matched by a radius search around their projection from ``pred``:
        ``(pose, inliers, (track indices, feature indices) of the inlier matches)`` or None."""
        c, T = self.config, self._t
        pts = np.flatnonzero(T.alive & T.has_X)
        if pts.size < vo.MIN_PNP_MATCHES:
            return None
        P = geo.projection_matrix(K, pred)
        uvp, z = geo.project(P, T.X[pts])
        if len(feats.uv) < vo.MIN_PNP_MATCHES:
            return None
        lo, hi = feats.uv.min(axis=0) - 1, feats.uv.max(axis=0) + 1
        vis = (z > 0) & np.all((uvp >= lo) & (uvp <= hi), axis=1)
        if vis.sum() < vo.MIN_PNP_MATCHES:
            return None
        pts, uvp = pts[vis], uvp[vis]
        rad = c.vo_search_radius_px * sw * c.scale_factor ** T.last_oct[pts]
        nbrs = cKDTree(feats.uv).query_ball_point(uvp, rad) if len(feats.uv) else []
        counts = np.fromiter((len(n) for n in nbrs), np.int64, len(nbrs))
        if counts.sum() == 0:
            return None
        q = np.repeat(np.arange(len(pts)), counts)
        f = np.fromiter((j for n in nbrs for j in n), np.int64, int(counts.sum()))
        d = hamming(T.desc[pts[q]], feats.desc[f]).astype(np.float64)
        order = np.lexsort((d, q))
        q, f, d = q[order], f[order], d[order]
        first = np.searchsorted(q, np.arange(len(pts)))[counts > 0]
        nxt = np.minimum(first + 1, len(d) - 1)
        second = np.where(counts[counts > 0] > 1, d[nxt], np.inf)
        ok = (d[first] <= c.max_hamming) & (d[first] < c.ratio * second)
        gi, gf, gd = pts[np.flatnonzero(counts > 0)[ok]], f[first[ok]], d[first[ok]]
        o = np.argsort(gd, kind="stable")  # one point per feature, best distance first
        gi, gf = gi[o], gf[o]
        _, u = np.unique(gf, return_index=True)
        gi, gf = gi[u], gf[u]
        if len(gi) < vo.MIN_PNP_MATCHES:
            return None
        pose, inl, n_inl = vo.pnp_pose(
            T.X[gi].astype(np.float64),
            feats.uv[gf].astype(np.float64),
            K,
            pred,
            max(2.0, 3.0 * sw),
            max(c.vo_min_inliers // 2, vo.MIN_PNP_MATCHES),
        )
        if pose is None:
            return None
        return pose, int(n_inl), (gi[inl], gf[inl])

    def _is_keyframe(self, frame: int, stats: dict) -> bool:
        """ORB-SLAM's rule, simplified: a frame is a keyframe when ``ba_keyframe_gap`` frames have passed
        since the last one, or when it tracks under 90% of the last keyframe's PnP inliers."""
        n = int(stats.get("pnp_inliers", 0))
        last, n_last = self._last_kf
        if frame - last >= self.config.ba_keyframe_gap or n < 0.9 * n_last:
            self._last_kf = (frame, n)
            stats["keyframe"] = True
            return True
        return False

    def _remember(self, frame: int, pose: np.ndarray, K: np.ndarray) -> None:
        """Keep the pose of a keyframe for the bundle adjustment (as many as observation slots can
        reach back)."""
        self._frames[frame] = pose
        self._K = K
        keep = sorted(self._frames)[-(self.config.ba_window + 2 * self.config.obs_slots) :]
        self._frames = {f: self._frames[f] for f in keep}

    def _bundle_adjust(self, frame: int, size, stats: dict) -> np.ndarray:
        """Windowed BA: the latest ``ba_window`` frames' poses and their points are refined, older
        frames that see those points are held (at least two are: gauge and scale). Writes the result
        back into the map (points, observation matrices, rays, the motion model); returns this frame's
        pose."""
        c, T = self.config, self._t
        self._last_ba = frame
        known = np.array(sorted(self._frames), np.int64)
        window = known[-c.ba_window :]
        pts = np.flatnonzero(T.alive & T.has_X)
        in_win = T.obs_ok[pts] & np.isin(T.obs_frame[pts], window)
        pts = pts[in_win.sum(axis=1) >= 2]
        obs = T.obs_ok[pts] & np.isin(T.obs_frame[pts], known)
        pi, si = np.nonzero(obs)
        if len(pts) < 10 or self._K is None:
            return self._frames[frame]
        used = np.unique(T.obs_frame[pts[pi], si])
        fixed = ~np.isin(used, window)
        for j in range(len(used)):  # hold at least the two oldest frames
            if fixed.sum() >= 2:
                break
            fixed[j] = True
        if fixed.all():
            return self._frames[frame]
        fidx = np.searchsorted(used, T.obs_frame[pts[pi], si])
        poses = np.stack([self._frames[int(f)] for f in used])
        res = bundle.window_ba(
            poses, self._K, size, T.X[pts], fidx, pi, T.obs_uv[pts[pi], si], fixed, c.ba_iterations
        )
        self.counters["ba_runs"] += 1
        stats["ba_frames"], stats["ba_points"], stats["ba_obs"] = int(len(used)), int(len(pts)), int(len(pi))
        if res.iterations < 0:
            self.counters["ba_failed"] += 1
            stats["ba"] = "failed"
            return self._frames[frame]
        # Poses back into the frames, the observation matrices, the rays and the motion model.
        alive = np.flatnonzero(T.alive)
        for j in np.flatnonzero(~fixed):
            f, pose = int(used[j]), res.poses[j]
            self._frames[f] = pose
            P = geo.projection_matrix(self._K, pose)
            a, b = np.nonzero(T.obs_frame[alive] == f)
            T.obs_P[alive[a], b] = P
            T.obs_C[alive[a], b] = pose[:3, 3]
            last = alive[T.last_seen[alive] == f]
            if last.size:
                T.last_C[last] = pose[:3, 3]
                T.last_ray[last] = _rays(P, pose, T.last_uv[last])
        self._motion.poses[-1] = self._frames[frame]
        # Points, with the observations the solve leaves outside the chi2 gate dropped.
        out = res.chi2 > c.chi2_max * np.square(T.obs_sig[pts[pi], si])
        T.obs_ok[pts[pi[out]], si[out]] = False
        T.X[pts] = res.points
        P, uv, sig, mask = T.obs_P[pts], T.obs_uv[pts], T.obs_sig[pts], T.obs_ok[pts]
        _, z, cov = geo.point_residuals(P, uv, sig, mask, T.X[pts])
        sigma = np.sqrt(np.clip(np.trace(cov, axis1=1, axis2=2), 0, np.inf))
        good = (mask.sum(axis=1) >= 2) & np.isfinite(sigma) & ~(mask & (z <= 0)).any(axis=1)
        T.has_X[pts] = good
        T.sigma[pts] = np.where(good, sigma, np.inf)
        stats["ba_outliers"] = int(out.sum())
        return self._frames[frame]

    def _start_vo_init(self, feats, K, ref_pose, frame, given_pose) -> None:
        self._vo_state = "init"
        self._vo_ref = {"feats": feats, "K": K, "pose": ref_pose, "frame": frame, "given": given_pose}

    def _vo_init(self, feats: Features, K, given_pose, size, frame, stats) -> np.ndarray | None:
        c = self.config
        w, h = size
        ref = self._vo_ref
        if ref is None:
            anchor = given_pose if given_pose is not None else geo.LEVEL_CAMERA
            self._start_vo_init(feats, K, anchor, frame, given_pose)
            stats["vo_init"] = "reference"
            self._anchor_out = np.array(anchor, dtype=np.float64)  # the world is defined by it
            return None
        rf: Features = ref["feats"]
        qi, fi, _ = self._knn(rf.desc, feats.desc)
        stats["init_matches"] = int(len(qi))
        if len(qi) < 2 * c.vo_min_inliers:
            self._start_vo_init(feats, K, ref["pose"], frame, given_pose)
            stats["vo_init"] = "too few matches, new reference"
            return None
        p0, p1 = rf.uv[qi], feats.uv[fi]
        flow = np.median(np.linalg.norm(p1 - p0, axis=1))
        if flow < c.vo_min_init_flow_frac * w:
            stats["vo_init"] = "waiting for parallax"
            return None
        motion = vo.essential_motion(p0, p1, K, max(1.0, 1.5 * w / REFERENCE_WIDTH))
        if isinstance(motion, str):
            stats["vo_init"] = motion
            if motion.startswith("solver failed"):
                self.counters["solver_failed"] += 1
                log.warning("VO initialisation at frame %d: %s", frame, motion)
            return None
        R, t, inl = motion
        stats["init_inliers"] = int(len(inl))
        if len(inl) < c.vo_min_inliers:
            stats["vo_init"] = "too few essential inliers"
            return None
        scale = vo.start_scale(c.vo_scale, ref["given"], given_pose, self._motion.speed, frame - ref["frame"])
        cur_T_ref = np.eye(4)
        cur_T_ref[:3, :3], cur_T_ref[:3, 3] = R, t * scale
        world_T_ref = np.asarray(ref["pose"], dtype=np.float64)
        pose = world_T_ref @ np.linalg.inv(cur_T_ref)
        # Fresh map from the two views (the old one comes back if too few points triangulate).
        old_tracks, self._t = self._t, Tracks(c.max_tracks, c.obs_slots)
        P0 = geo.projection_matrix(ref["K"], world_T_ref)
        P1 = geo.projection_matrix(K, pose)
        slots = self._new_tracks(qi[inl], rf, P0, world_T_ref, ref["frame"])
        self._add_obs(slots, fi[inl], feats, P1, pose, frame)
        used = np.zeros(len(feats.uv), bool)
        used[fi[inl]] = True
        self._new_tracks(np.flatnonzero(~used), feats, P1, pose, frame)
        self._triangulate(slots, stats)
        if stats["triangulated"] < c.vo_min_inliers // 2:
            # ORB-SLAM's check of an initialisation: enough points with parallax in front of both views.
            self._t = old_tracks
            stats["vo_init"] = f"too few triangulated points ({stats['triangulated']})"
            return None
        self._motion.restart(world_T_ref, pose, scale / max(frame - ref["frame"], 1))
        self._frames = {}
        self._remember(ref["frame"], world_T_ref, K)
        self._remember(frame, pose, K)
        self._last_kf = (frame, 0)
        self._vo_state = "tracking"
        self._vo_ref = None
        stats["vo_init"] = "initialised"
        stats["points"] = self.n_points
        return pose


def _as_float(a, name: str) -> np.ndarray:
    """``a`` as a float64 array, or FrameRejected naming the field."""
    try:
        return np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise FrameRejected(f"{name} is not numeric: {e}") from None


def _rays(P: np.ndarray, pose: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Unit world directions of the viewing rays through pixels ``uv (M, 2)``."""
    K = P[:, :3] @ pose[:3, :3]  # K R^T R = K
    d = np.linalg.solve(K, np.concatenate([uv, np.ones((len(uv), 1))], axis=1).T).T
    d = d @ pose[:3, :3].T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _epipolar_segment_distance(
    P: np.ndarray, C0: np.ndarray, ray: np.ndarray, uv: np.ndarray, dmin: float, dmax: float
) -> np.ndarray:
    """Pixel distance of ``uv (M, 2)`` to the image of the ray segments ``C0 + s ray``, s in [dmin, dmax].

    The part of a segment behind the camera is clipped off; a segment wholly behind gives inf.
    """
    z0 = C0 @ P[2, :3] + P[2, 3]
    dz = ray @ P[2, :3]
    eps = 1e-3
    lo = np.full(len(uv), dmin)
    hi = np.full(len(uv), dmax)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_cross = (eps - z0) / dz
    lo = np.where(dz > 0, np.maximum(lo, s_cross), lo)
    hi = np.where(dz < 0, np.minimum(hi, s_cross), hi)
    empty = ~(lo < hi) | ((dz == 0) & (z0 <= eps))
    A, _ = geo.project(P, C0 + lo[:, None] * ray)
    B, _ = geo.project(P, C0 + hi[:, None] * ray)
    AB = B - A
    L2 = np.sum(AB * AB, axis=1)
    s = np.clip(np.sum((uv - A) * AB, axis=1) / np.maximum(L2, 1e-12), 0.0, 1.0)
    d = np.linalg.norm(uv - (A + s[:, None] * AB), axis=1)
    return np.where(empty, np.inf, d)
