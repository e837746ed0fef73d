"""The mapper service's typed config (``vgf-mapper --help`` lists every field)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from common.window import DEFAULT_WINDOW, WindowSpec
from services.mapper.fusion import FusionParams
from services.runtime.config import FleetConfig, RuntimeConfig

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_MODEL = REPO_ROOT / "models" / "vgfnet_lite.onnx"
"""The shipped lite model (issue 6)."""


@dataclass
class MapperConfig:
    """VGF-Net height mapper: fuses camera frames and SLAM keypoints into one global map per drone."""

    runtime: RuntimeConfig = field(default_factory=lambda: RuntimeConfig(service="mapper"))
    """How to join Zenoh."""
    fleet: FleetConfig = field(default_factory=FleetConfig)
    """How several mapper instances share the drones (--fleet.shard: rendezvous hashing over the live
    mappers; a drone's map moves with it to its new owner)."""
    model: str = ""
    """ONNX model file; empty = the shipped models/vgfnet_lite.onnx."""
    checkpoint: str = ""
    """torch checkpoint (vgf-train) for the torch backend, also the fallback when onnxruntime is missing."""
    backend: Literal["auto", "ort", "torch"] = "auto"
    """Inference engine: auto (onnxruntime when it imports, else torch), ort or torch."""
    threads: int = 1
    """Compute threads of the inference engine."""
    cell: float = DEFAULT_WINDOW.cell
    """Window cell size, metres (the window side W comes from the model)."""
    window: int = 0
    """Window side W in cells; 0 = read it from the model (must match the model when set)."""
    n_keypoints: int = 0
    """Keypoints per moment N; 0 = read it from the model."""
    fusion: FusionParams = field(default_factory=FusionParams)
    """How model windows are blended into each drone's map (docs/CONTRACTS.md): weights, blending rule,
    keypoint floor, view mask, free-space carving. Its ``window`` is left at the default here: the
    mapper takes the window from the model and --cell / --window."""
    state_dir: str = ""
    """Folder where each drone's map is saved (<drone>.npz) and reloaded at start; empty = no persistence."""
    save_interval_s: float = 5.0
    """Seconds between saves of changed maps (a crash loses at most this much)."""
    cache_size: int = 16
    """Unpaired frames (and keypoint messages) held per drone while waiting for their partner."""
    unpaired_after_s: float = 0.0
    """Process a frame without keypoints once it waited this long (seconds); 0 = never."""
    empty_rows: int = 0
    """Rows of the unknown map a drone without any prior starts with; 0 = wait for a prior."""
    empty_cols: int = 0
    """Columns of that unknown map (0 = same as rows)."""
    empty_res: float = 2.0
    """Cell size of that unknown map, metres."""
    empty_origin: list[float] = field(default_factory=list)
    """x0, y0 of that unknown map, metres; empty = centred on the drone's first pose."""
    prior: list[str] = field(default_factory=list)
    """Prior map files (.npz or GeoTIFF): PATH for every drone, or DRONE=PATH for one."""
    drones: list[str] = field(default_factory=list)
    """Serve only these drone ids; empty = every valid id."""
    max_drones: int = 64
    """Most drones served at once; a new drone beyond it takes the place of the least recently active
    drone without pending work (counted as drones_evicted)."""
    max_saved_maps: int = 64
    """Most maps kept in state_dir; saving one more deletes the oldest file, and only the newest this
    many are reloaded at start."""

    def __post_init__(self) -> None:
        if not isinstance(self.fusion, FusionParams):
            raise ValueError(f"MapperConfig.fusion: expected FusionParams, got {type(self.fusion).__name__}")
        if self.fusion.window != WindowSpec():
            raise ValueError(
                "MapperConfig.fusion.window is not set in the mapper: the window side comes from the model "
                "(or --window) and the cell size from --cell"
            )
        if self.threads < 1:
            raise ValueError(f"MapperConfig.threads must be >= 1, got {self.threads}")
        if self.save_interval_s <= 0:
            raise ValueError(f"MapperConfig.save_interval_s must be > 0, got {self.save_interval_s}")
        if self.cache_size < 1:
            raise ValueError(f"MapperConfig.cache_size must be >= 1, got {self.cache_size}")
        if self.unpaired_after_s < 0:
            raise ValueError(f"MapperConfig.unpaired_after_s must be >= 0, got {self.unpaired_after_s}")
        if self.empty_rows < 0 or self.empty_cols < 0:
            raise ValueError("MapperConfig.empty_rows / empty_cols must be >= 0")
        if self.empty_origin and len(self.empty_origin) != 2:
            raise ValueError(f"MapperConfig.empty_origin must be [x0, y0], got {self.empty_origin}")
        if self.max_drones < 1:
            raise ValueError(f"MapperConfig.max_drones must be >= 1, got {self.max_drones}")
        if self.max_saved_maps < 1:
            raise ValueError(f"MapperConfig.max_saved_maps must be >= 1, got {self.max_saved_maps}")
        for p in self.prior:
            drone, sep, path = p.partition("=")
            if (sep and (not drone or not path)) or not p:
                raise ValueError(f"MapperConfig.prior entries are PATH or DRONE=PATH, got {p!r}")

    def model_path(self) -> Path | None:
        """The ONNX file to use, or None when there is none (then the torch checkpoint is needed)."""
        if self.model:
            return Path(self.model)
        return DEFAULT_MODEL if DEFAULT_MODEL.is_file() else None

    def prior_files(self) -> dict[str, Path]:
        """``{drone_id or "*": path}`` from :attr:`prior`."""
        out: dict[str, Path] = {}
        for p in self.prior:
            drone, sep, path = p.partition("=")
            if sep and "/" not in drone:
                out[drone] = Path(path)
            else:
                out["*"] = Path(p)
        return out
