"""The mapper service's typed config (``vgf-mapper --help`` lists every field)."""

from __future__ import annotations

import math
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
class BatchConfig:
    """How the mapper's worker runs several drones' pending moments through the model in one call.

    Measured with ``python bench/mapper_batch.py`` (shipped lite model, a 2-core machine shared with
    other work, 8 drones, whole moments in-process, four runs): with ``--threads 2`` batches of 2 / 4 / 8
    ran 1.08-1.14x / 1.14-1.25x / 1.14-1.32x the moments per second of one call per moment; with
    ``--threads 1`` (the default) 0.98-1.09x: one thread gains nothing from a batch, the gain is the
    second thread put to use. A batch's tiles are all published once the batch is done, so a batch
    adds the others' time to each moment's frame-to-tile latency.
    """

    max_size: int = 4
    """Most moments (of different drones) in one model call; 1 = one moment at a time. 4: at 2 threads
    most of the throughput of 8 (above), while the mean time to a drone's tile in a round of 8 drones
    stays near that of one at a time (33-39 ms against 31-34; 41-52 ms in batches of 8); at 1 thread
    it costs no throughput."""
    max_wait_ms: float = 0.0
    """How long (milliseconds) the worker may wait for more drones' pairs once one is ready, while
    fewer than max_size are and it holds more drones, before it runs a partial batch: the bound on how
    long a ready pair waits for others. 0 = never wait: a busy worker finds the pairs that arrived
    during its last batch without waiting, and an idle one would buy at most one moment's share of a
    batch (about 1.5 ms of model time with the lite model at 2 threads) with a wait that is longer
    whenever the next drone's pair is not already on its way."""

    def __post_init__(self) -> None:
        if isinstance(self.max_size, bool) or not isinstance(self.max_size, int) or self.max_size < 1:
            raise ValueError(f"BatchConfig.max_size must be an int >= 1, got {self.max_size!r}")
        w = self.max_wait_ms
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0:
            raise ValueError(f"BatchConfig.max_wait_ms must be a finite number >= 0, got {w!r}")


@dataclass
class MapperConfig:
    """VGF-Net height mapper: fuses camera frames and SLAM keypoints into one global map per drone."""

    runtime: RuntimeConfig = field(default_factory=lambda: RuntimeConfig(service="mapper"))
    """How to join Zenoh."""
    fleet: FleetConfig = field(default_factory=FleetConfig)
    """How several mapper instances share the drones (--fleet.shard: rendezvous hashing over the live
    mappers; a drone's map moves with it to its new owner)."""
    batch: BatchConfig = field(default_factory=BatchConfig)
    """How several drones' pending moments share one model call (--batch.max-size, --batch.max-wait-ms)."""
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
        if not isinstance(self.batch, BatchConfig):
            raise ValueError(f"MapperConfig.batch: expected BatchConfig, got {type(self.batch).__name__}")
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
