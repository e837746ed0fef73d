"""Typed configuration of the SLAM core and the SLAM node.

Pixel thresholds are given for a 640-pixel-wide image and scaled with the image width, so the same
config works for the 224x224 mapper image and a larger SLAM image.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from common.window import DEFAULT_WINDOW, WindowSpec
from services.runtime.config import RuntimeConfig

MODES = ("mapping", "vo")
WORLD_UPS = ("z", "-y")
REFERENCE_WIDTH = 640.0
"""Image width (pixels) for which the pixel thresholds below are given."""


@dataclass
class TrackerConfig:
    """Parameters of :class:`services.slam.core.SlamCore`."""

    mode: str = "mapping"
    """``mapping``: triangulate with the poses that come with the frames (GPS/IMU, the default).
    ``vo``: estimate the poses (essential-matrix initialisation, PnP tracking)."""
    world_up: str = "z"
    """The world axis that points up in the poses given with the frames. ``z``: the contract's world
    (x east, y north, z up); a given pose whose camera looks more than 30 deg above the horizon, is
    rolled past 55 deg or is upside down is rejected with a message, since a y-down world's poses look
    like that (:func:`services.slam.geometry.upright_problem`). ``-y``: a y-down world (KITTI, or the
    first camera's frame as world): given poses are turned into the z-up world ``(x, z, -y)`` on the way
    in, and all outputs (keypoints, ``world_T_camera``) are in that z-up world
    (``SlamCore.up_T_world`` maps input-world points to it)."""
    n_features: int = 1000
    """ORB features per frame (ORB-SLAM practice: 1000-2000; a 224x224 image rarely gives more than 1000)."""
    scale_factor: float = 1.2
    """ORB pyramid scale factor."""
    n_levels: int = 8
    """ORB pyramid levels."""
    fast_threshold: int = 12
    """FAST corner threshold; rendered images are less contrasted than photos, so lower than OpenCV's 20."""
    edge_threshold: int = 19
    """ORB border in pixels (also the patch size); 19 keeps more of a 224x224 image than OpenCV's 31."""
    ratio: float = 0.75
    """Lowe ratio test on Hamming kNN matches."""
    max_hamming: int = 64
    """Largest accepted descriptor distance (of 256 bits)."""
    guided: bool = True
    """Search unmatched map points in a radius around their projection (needs a pose)."""
    guided_radius_px: float = 12.0
    """Search radius of guided matching (at 640 px width, times the octave scale)."""
    guided_max_proj_px: float = 3.0
    """Guided matching only for points whose projected uncertainty ``f sigma / z`` is below this
    (pixels at 640 px width)."""
    map_gate_px: float = 12.0
    """Largest distance of a match to the projection of its (already triangulated) point."""
    epipolar_gate_px: float = 3.0
    """Largest distance of a new match to the epipolar segment of its track (at 640 px width)."""
    max_disparity_frac: float = 0.25
    """Largest image motion of an untriangulated track between two frames, as a share of the width."""
    min_depth_m: float = 0.5
    """Nearest plausible point along a viewing ray (epipolar segment start)."""
    max_depth_m: float = 400.0
    """Farthest plausible point along a viewing ray (epipolar segment end)."""
    pixel_sigma: float = 1.0
    """Keypoint position noise at pyramid level 0 (pixels, 1 sigma); level l has ``scale_factor**l``."""
    chi2_max: float = 5.991
    """Reprojection chi2 above which an observation is an outlier (95%, 2 dof)."""
    parallax_cos_max: float = 0.9998
    """A point whose widest ray angle has a cosine above this is not triangulated yet."""
    obs_slots: int = 12
    """Observations kept per track: the first one plus the latest ``obs_slots - 1``."""
    max_tracks: int = 6000
    """Capacity of the local map (tracks, triangulated or not)."""
    max_gap_candidate: int = 1
    """Frames an untriangulated track may go unseen before it is culled."""
    max_gap_point: int = 8
    """Frames a triangulated point may go unseen before it leaves the local map."""
    min_found_ratio: float = 0.25
    """ORB-SLAM culling: a point found in fewer than this share of the frames it should be seen in dies."""
    min_obs_publish: int = 3
    """Minimum track length (valid observations) of a published keypoint."""
    max_sigma_publish_m: float = 2.0
    """Largest uncertainty (metres, RMS of the 3D covariance) of a published keypoint."""
    n_keypoints: int = 50
    """N: keypoints published per frame (VGF-Net default 50)."""
    grid: tuple[int, int] = (8, 8)
    """Image buckets (cols, rows) used to spread the published keypoints."""
    window: WindowSpec = DEFAULT_WINDOW
    """Local map window the keypoints must fall in (ahead of the drone); the shared default is the
    mapper's and the shipped model's (``common.window.DEFAULT_WINDOW``)."""
    window_margin: float = 0.0
    """Cells of slack around the window when selecting keypoints."""
    vo_scale: float | None = None
    """VO: length (metres) of the initialisation baseline. None: take it from the poses of the two
    initialisation frames when the frames carry them (first GPS baseline), else 1.0."""
    vo_min_init_flow_frac: float = 0.01
    """VO: median image motion (share of the width) needed before the essential matrix is tried."""
    vo_search_radius_px: float = 30.0
    """VO: when descriptor matching alone gives under ``vo_min_inliers`` PnP inliers, map points are
    searched this far (pixels at 640 px width, times the octave scale) around their projection from
    the motion model, as ORB-SLAM tracks."""
    vo_min_inliers: int = 40
    """VO: inliers needed to initialise (essential matrix) or to track (PnP)."""
    ba: bool = True
    """VO: windowed bundle adjustment (:mod:`services.slam.ba`) of the latest ``ba_window`` frames'
    poses and their points after every ``ba_every`` tracked frames, older frames that see the points
    held fixed (gauge and scale). Needs pycolmap (the ``slam`` extra); without it the core runs without
    BA and says so once in the log."""
    ba_window: int = 8
    """VO: keyframes whose poses the bundle adjustment refines (with the current frame)."""
    ba_keyframe_gap: int = 1
    """VO: a frame is a keyframe after this many frames since the last, or when it tracks under 90% of
    the last keyframe's PnP inliers (ORB-SLAM's rule, simplified)."""
    ba_every: int = 1
    """VO: run the bundle adjustment after this many tracked frames."""
    ba_iterations: int = 5
    """Levenberg-Marquardt iterations per bundle adjustment."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"TrackerConfig.mode must be one of {MODES}, got {self.mode!r}")
        if self.ba_window < 2 or self.ba_every < 1 or self.ba_iterations < 1 or self.ba_keyframe_gap < 1:
            raise ValueError(
                "TrackerConfig.ba_window must be >= 2, ba_every, ba_iterations and ba_keyframe_gap >= 1, "
                f"got {self.ba_window}, {self.ba_every}, {self.ba_iterations}, {self.ba_keyframe_gap}"
            )
        if self.world_up not in WORLD_UPS:
            raise ValueError(f"TrackerConfig.world_up must be one of {WORLD_UPS}, got {self.world_up!r}")
        if not 100 <= self.n_features <= 20000:
            raise ValueError(f"TrackerConfig.n_features must be in [100, 20000], got {self.n_features}")
        if not 0.5 <= self.ratio <= 1.0:
            raise ValueError(f"TrackerConfig.ratio must be in [0.5, 1], got {self.ratio}")
        if self.obs_slots < 3:
            raise ValueError(f"TrackerConfig.obs_slots must be >= 3, got {self.obs_slots}")
        if self.n_keypoints < 1:
            raise ValueError(f"TrackerConfig.n_keypoints must be >= 1, got {self.n_keypoints}")
        if self.min_obs_publish < 2:
            raise ValueError(f"TrackerConfig.min_obs_publish must be >= 2, got {self.min_obs_publish}")
        if self.max_tracks < 4 * self.n_features // 3:
            raise ValueError(
                f"TrackerConfig.max_tracks ({self.max_tracks}) must hold at least 4/3 of n_features"
            )
        if isinstance(self.window, dict):
            self.window = WindowSpec(**self.window)
        self.grid = tuple(int(g) for g in self.grid)  # type: ignore[assignment]
        if len(self.grid) != 2 or min(self.grid) < 1:
            raise ValueError(f"TrackerConfig.grid must be two positive ints, got {self.grid}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["grid"] = list(self.grid)
        return d


@dataclass
class SlamNodeConfig:
    """Configuration of the SLAM node (``vgf-slam run``)."""

    runtime: RuntimeConfig = field(default_factory=lambda: RuntimeConfig(service="slam", drone_id="drone1"))
    """How to join Zenoh; ``runtime.drone_id`` picks the keys
    ``vgf/<drone>/camera/frame`` -> ``vgf/<drone>/slam/keypoints``."""
    max_seq_gap_reset: int = 50
    """A jump of more than this many frames in ``seq`` restarts tracking (the local map is stale)."""
    use_slam_image: bool = False
    """Track on the frame's ``slam_image`` when it carries one, else on the mapper image. Off by default so
    that live keypoints match the dataset annotation (224x224); turn on together with
    ``vgf-annotate --size WxH`` of the same size."""
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    """The core's parameters."""

    def __post_init__(self) -> None:
        if isinstance(self.runtime, dict):
            self.runtime = RuntimeConfig(**self.runtime)
        if not self.runtime.drone_id:
            raise ValueError("SlamNodeConfig.runtime.drone_id must be set: the node serves one drone")
        if isinstance(self.tracker, dict):
            self.tracker = TrackerConfig(**self.tracker)
        if self.max_seq_gap_reset < 1:
            raise ValueError(f"SlamNodeConfig.max_seq_gap_reset must be >= 1, got {self.max_seq_gap_reset}")
