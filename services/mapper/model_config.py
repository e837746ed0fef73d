"""Configs of the VGF-Net model: two sizes (``lite``, ``paper``) times five fusion strategies.

The strategies are the paper's Table 2 rows (Sec. "Different Strategies of Information Fusion"):

========================== ===================== ==========================================================
variant                    paper row             what is switched off
========================== ===================== ==========================================================
``visual_only``            w/o fusion            no map input, no keypoints: the map is decoded from ``V``
``fusion``                 w/ fusion             ``M^c = F^c(V, G)`` directly (no residual), no memory
``fusion_memory``          w/ fusion and memory  residual update and memory, no VG representation
``fusion_memory_exchange`` ... and exchange      VG representation, but no DAM (mean over directions,
                                                 no ``G^c U^T`` product, no max)
``full``                   full strategy         everything
========================== ===================== ==========================================================
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from common.window import DEFAULT_WINDOW

VARIANTS = ("visual_only", "fusion", "fusion_memory", "fusion_memory_exchange", "full")
SIZES = ("lite", "paper")
PAPER_ROW = {
    "visual_only": "w/o fusion",
    "fusion": "w/ fusion",
    "fusion_memory": "w/ fusion and memory",
    "fusion_memory_exchange": "w/ fusion, memory and exchange",
    "full": "full strategy",
}


@dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of one VGF-Net model."""

    size: str = "lite"
    """``lite`` (small CNN, CPU) or ``paper`` (ResNet-18 image and map encoders)."""
    variant: str = "full"
    """Fusion strategy, one of :data:`VARIANTS`."""
    window: int = DEFAULT_WINDOW.size
    """W: window cells per side."""
    n_keypoints: int = 50
    """N: keypoints per moment (padded with ``kp_valid = 0``)."""
    n_directions: int = 16
    """K: directions of the VG representation."""
    depth: bool = False
    """RGB-D: the depth image is a fourth input channel of ``F^v``; nothing else changes."""
    image_size: int = 224
    """Side of the input image (contract: 224)."""
    image_pool: int = 2
    """The image is average-pooled by this factor before ``F^v`` (1 = full resolution)."""
    channels: int = 32
    """C: channels of ``V``, ``G`` and ``G^c``."""
    enc_width: int = 32
    """Base width of the small image CNN (lite) / of the map encoder."""
    vg_dim: int = 8
    """Channels of each direction's VG vector ``U_{i,k}`` (the paper's scalar is ``vg_dim = 1``)."""
    dam_channels: int = 8
    """Channels of ``G^c`` entering the DAM product ``G^c_j U_i^T``."""
    height_scale: float = 20.0
    """Metres per unit inside the network (inputs are divided by it, residuals multiplied)."""
    depth_max: float = 150.0
    """Depth beyond this (and inf) is clipped (metres)."""
    tau: float = 1.0
    """Height (m) above which a cell of ``M^c`` counts as an object for the directional distances."""
    temp: float = 0.5
    """Temperature (m) of the soft occupancy."""
    ray_step: float = 0.5
    """Sample spacing along a ray (cells)."""
    ray_max: float = 0.0
    """Ray length (cells); 0 = the window diagonal."""
    weight_scale: float = 2.0
    """Distance scale (cells) in ``W_{i,k} = mean_k' exp(-|d_k - d_k'| / scale)``."""
    cone_kappa: float = 4.0
    """Angular concentration of a direction's propagation cone (von Mises)."""
    cone_margin: float = 1.5
    """The cone reaches this many cells beyond the hit distance."""
    cone_sharpness: float = 0.75
    """Softness (cells) of the cone's radial edge."""
    cone_core: float = 1.0
    """Radius (cells) of the isotropic core around a keypoint."""
    offset_max: float = 2.0
    """Keypoint offsets are squashed to ``offset_max * tanh(x / offset_max)`` (window units)."""

    def __post_init__(self) -> None:
        if self.size not in SIZES:
            raise ValueError(f"ModelConfig.size must be one of {SIZES}, got {self.size!r}")
        if self.variant not in VARIANTS:
            raise ValueError(f"ModelConfig.variant must be one of {VARIANTS}, got {self.variant!r}")
        for name in ("window", "n_keypoints", "n_directions", "channels", "vg_dim", "dam_channels"):
            if getattr(self, name) < 1:
                raise ValueError(f"ModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.image_size % (16 * self.image_pool) != 0:
            raise ValueError(
                f"ModelConfig.image_size ({self.image_size}) must be a multiple of "
                f"16 * image_pool ({16 * self.image_pool})"
            )
        for name in ("temp", "ray_step", "weight_scale", "cone_sharpness", "cone_core", "height_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ModelConfig.{name} must be > 0, got {getattr(self, name)}")

    # what the variant uses ------------------------------------------------------------------
    @property
    def uses_map(self) -> bool:
        return self.variant != "visual_only"

    @property
    def residual(self) -> bool:
        """Residual update ``M^c = M + R^c`` and memory carried across moments."""
        return self.variant in ("fusion_memory", "fusion_memory_exchange", "full")

    @property
    def memory(self) -> bool:
        return self.residual

    @property
    def uses_vg(self) -> bool:
        return self.variant in ("fusion_memory_exchange", "full")

    @property
    def uses_dam(self) -> bool:
        return self.variant == "full"

    @property
    def ray_length(self) -> float:
        return self.ray_max if self.ray_max > 0 else self.window * math.sqrt(2.0)

    # io -------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown ModelConfig fields: {sorted(unknown)}")
        return cls(**d)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> ModelConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))


def make_config(size: str = "lite", variant: str = "full", **overrides) -> ModelConfig:
    """The named size preset with ``variant`` and any field overridden."""
    if size == "lite":
        base = ModelConfig(
            size="lite", variant=variant, image_pool=2, channels=32, enc_width=24, vg_dim=8, dam_channels=8
        )
    elif size == "paper":
        base = ModelConfig(
            size="paper", variant=variant, image_pool=1, channels=64, enc_width=64, vg_dim=16, dam_channels=16
        )
    else:
        raise ValueError(f"size must be one of {SIZES}, got {size!r}")
    return replace(base, **overrides)
