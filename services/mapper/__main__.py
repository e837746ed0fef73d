"""``vgf-mapper``: the VGF-Net height-mapping service.

::

    vgf-mapper --model models/vgfnet_lite.onnx --state-dir runs/mapper_state \\
        --prior d1=maps/d1_prior.npz --runtime.connect tcp/127.0.0.1:7447 --fusion.blend raise \\
        --threads 2 --batch.max-size 4 --batch.max-wait-ms 0

Prints ``ready <status key>`` once it serves; SIGINT / SIGTERM save every map and exit 0.
"""

from __future__ import annotations

import dataclasses
import logging
import sys

from common.configcli import parse_config
from common.window import WindowSpec
from services.mapper.backends import Backend, BackendError, load_backend
from services.mapper.config import MapperConfig
from services.mapper.core import EmptyMapSpec, MapperCore
from services.mapper.node import MapperNode, load_prior_factory
from services.mapper.persist import MapStore, load_prior_file
from services.runtime.service import Service

log = logging.getLogger("vgf.mapper")


def build_backend(cfg: MapperConfig) -> Backend:
    """The inference engine the config asks for (raises ``BackendError`` with the reason)."""
    onnx_path = cfg.model_path()
    checkpoint = cfg.checkpoint or None
    if cfg.backend == "ort" and onnx_path is None:
        raise BackendError("no ONNX model: pass --model (models/vgfnet_lite.onnx is not there)")
    return load_backend(cfg.backend, onnx_path=onnx_path, checkpoint=checkpoint, threads=cfg.threads)


def build_core(cfg: MapperConfig, backend: Backend) -> MapperCore:
    """The core for a config, checked against the model's window and keypoint count."""
    window = backend.window or cfg.window
    if not window:
        raise ValueError("the model does not say its window size: pass --window")
    if cfg.window and backend.window and cfg.window != backend.window:
        raise ValueError(f"--window {cfg.window} does not match the model's window {backend.window}")
    n = backend.n_keypoints or cfg.n_keypoints
    if not n:
        raise ValueError("the model does not say its keypoint count: pass --n-keypoints")
    if cfg.n_keypoints and backend.n_keypoints and cfg.n_keypoints != backend.n_keypoints:
        raise ValueError(f"--n-keypoints {cfg.n_keypoints} does not match the model's {backend.n_keypoints}")
    params = dataclasses.replace(cfg.fusion, window=WindowSpec(size=int(window), cell=cfg.cell))
    empty = None
    if cfg.empty_rows:
        origin = (cfg.empty_origin[0], cfg.empty_origin[1]) if cfg.empty_origin else None
        empty = EmptyMapSpec((cfg.empty_rows, cfg.empty_cols or cfg.empty_rows), cfg.empty_res, origin)
    files = cfg.prior_files()
    factory = load_prior_factory(files, params.prior_weight) if files else None
    return MapperCore(
        params,
        n_keypoints=int(n),
        uses_depth=backend.uses_depth,
        cache_capacity=cfg.cache_size,
        empty_map=empty,
        unpaired_after_s=cfg.unpaired_after_s or None,
        max_drones=cfg.max_drones,
        map_factory=factory,
    )


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(MapperConfig, argv, prog="vgf-mapper")
    try:
        backend = build_backend(cfg)
        core = build_core(cfg, backend)
    except (BackendError, ValueError) as e:
        print(f"vgf-mapper: {e}", file=sys.stderr)
        return 2
    store = None
    if cfg.state_dir:
        store = MapStore(cfg.state_dir, cfg.fusion.weight_cap, max_maps=cfg.max_saved_maps)
    allowed = set(cfg.drones) if cfg.drones else None
    with Service(cfg.runtime, configure_logging=True, handle_signals=True) as svc:
        node = MapperNode(
            svc, core, backend, store, cfg.save_interval_s, allowed, batch=cfg.batch, fleet=cfg.fleet
        )
        n = node.restore()
        # Explicit per-drone prior files; a saved map that started from the same prior is kept.
        for drone, path in cfg.prior_files().items():
            if drone != "*":
                core.set_map(drone, load_prior_file(path, cfg.fusion.prior_weight))
        log.info("backend %s, %d saved map(s) restored", backend.describe(), n)
        svc.set_metric("restored_maps", float(n))
        node.start()
        print(f"ready {svc.status_key}", flush=True)
        try:
            svc.run()
        finally:
            node.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
