"""``vgf-export``: VGF-Net checkpoint to ONNX (opset 17, fixed N and K, dynamic batch), checked.

Example::

    vgf-export --checkpoint runs/lite_full/final.pt --out models/vgfnet_lite.onnx [--data data/ds_v1]
    vgf-export --model-config models/config_lite_full.json --out /tmp/lite.onnx --time  # untrained

Inputs and outputs are named as in docs/CONTRACTS.md. After writing, the file is run with
onnxruntime and compared with torch on random inputs and, with ``--data``, on real moments of the
test split; the export fails when the largest absolute difference on ``height_out``,
``height_coarse`` or ``offset_out`` exceeds ``--tol`` (default 1e-3 m). A JSON sidecar
``<out>.json`` records the config, the input/output names and the measured differences.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
import torch.nn as nn

from common.configcli import parse_config
from pipeline import data as D
from pipeline.train import carry_memory
from services.mapper.model import OUTPUT_NAMES, VGFNet, build_model, dummy_inputs, input_names, load_model
from services.mapper.model_config import ModelConfig

OPSET = 17


class OnnxWrapper(nn.Module):
    """Positional inputs in contract order (``depth`` only for RGB-D models)."""

    def __init__(self, model: VGFNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, *xs: torch.Tensor):
        names = input_names(self.model.cfg)
        d = dict(zip(names, xs))
        return self.model(
            d["image"],
            d["height_map"],
            d["known"],
            d["keypoints"],
            d["kp_valid"],
            d["offset_in"],
            depth=d.get("depth"),
        )


def export_onnx(model: VGFNet, path: str | Path, batch: int = 2) -> Path:
    """Write ``model`` (put in eval mode) as ONNX; returns the path."""
    model = model.eval()
    cfg: ModelConfig = model.cfg
    names = input_names(cfg)
    x = dummy_inputs(cfg, batch, torch.Generator().manual_seed(0))
    args = tuple(x[n] for n in names)
    dyn = {n: {0: "batch"} for n in list(names) + list(OUTPUT_NAMES)}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter (no onnxscript here)
        torch.onnx.export(
            OnnxWrapper(model).eval(),  # the exporter restores the wrapper's mode: eval, as the model is
            args,
            str(path),
            input_names=names,
            output_names=list(OUTPUT_NAMES),
            dynamic_axes=dyn,
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )
    m = onnx.load(str(path))
    meta = m.metadata_props.add()
    meta.key, meta.value = "vgf_config", json.dumps(cfg.to_dict())
    onnx.save(m, str(path))
    return path


def onnx_session(path: str | Path, threads: int = 1):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def compare(model: VGFNet, sess, inputs: dict) -> dict:
    """Max abs difference torch vs onnxruntime per output, for one batch of contract inputs."""
    names = input_names(model.cfg)
    with torch.no_grad():
        ref = model.eval()(
            inputs["image"],
            inputs["height_map"],
            inputs["known"],
            inputs["keypoints"],
            inputs["kp_valid"],
            inputs["offset_in"],
            depth=inputs.get("depth"),
        )
    got = sess.run(list(OUTPUT_NAMES), {n: inputs[n].numpy().astype(np.float32) for n in names})
    return {n: float(np.abs(r.numpy() - g).max()) for n, r, g in zip(OUTPUT_NAMES, ref, got)}


def real_inputs(model: VGFNet, data_root: str | Path, n_seq: int = 2, keypoints: str = "auto") -> list[dict]:
    """Contract inputs of real moments (first test shard): every moment of ``n_seq`` sequences,
    with memory carried and offsets fed back like inference."""
    cfg = model.cfg
    paths = D.list_shards(data_root, "test") or D.list_shards(data_root, "val")
    shard = D.load_shard(paths[0], cfg.n_keypoints, keypoints)
    b = D.sequence_tensors(shard, list(range(min(n_seq, shard["gt_window"].shape[0]))), cfg.depth)
    out, prev = [], None
    offset = torch.zeros(b["image"].shape[0], 3)
    with torch.no_grad():
        for t in range(b["image"].shape[1]):
            hm, kn = b["prior"][:, t], b["known"][:, t]
            if cfg.memory and prev is not None:
                hm, kn = carry_memory(prev, b["carry_idx"][:, t], hm, kn)
            x = {
                "image": b["image"][:, t],
                "height_map": hm,
                "known": kn,
                "keypoints": b["keypoints"][:, t],
                "kp_valid": b["kp_valid"][:, t],
                "offset_in": offset,
            }
            if cfg.depth:
                x["depth"] = b["depth"][:, t]
            out.append(x)
            prev, _, offset = model(**{k: v for k, v in x.items() if k != "depth"}, depth=x.get("depth"))
    return out


def check_export(
    model: VGFNet,
    path: str | Path,
    data_root: str | Path | None = None,
    n_random: int = 3,
    keypoints: str = "auto",
) -> dict:
    """Largest differences (per output) on random and, if given, real inputs."""
    sess = onnx_session(path)
    worst = {"random": dict.fromkeys(OUTPUT_NAMES, 0.0)}
    g = torch.Generator().manual_seed(123)
    for i in range(n_random):
        d = compare(model, sess, dummy_inputs(model.cfg, 1 + i, g))
        worst["random"] = {k: max(worst["random"][k], d[k]) for k in d}
    if data_root is not None:
        worst["real"] = dict.fromkeys(OUTPUT_NAMES, 0.0)
        for x in real_inputs(model, data_root, keypoints=keypoints):
            d = compare(model, sess, x)
            worst["real"] = {k: max(worst["real"][k], d[k]) for k in d}
    return worst


def time_inference(model: VGFNet, path: str | Path, runs: int = 20, warmup: int = 3) -> dict:
    """Median latency (ms) of one moment at batch 1, torch (eval) and onnxruntime, on the current threads."""
    x = dummy_inputs(model.cfg, 1, torch.Generator().manual_seed(5))
    names = input_names(model.cfg)
    sess = onnx_session(path, threads=torch.get_num_threads())
    feed = {n: x[n].numpy() for n in names}
    out = {}
    with torch.no_grad():
        for key, fn in (
            ("torch_ms", lambda: model.eval()(**x)),
            ("onnxruntime_ms", lambda: sess.run(None, feed)),
        ):
            for _ in range(warmup):
                fn()
            ts = []
            for _ in range(runs):
                t0 = time.perf_counter()
                fn()
                ts.append(1e3 * (time.perf_counter() - t0))
            out[key] = float(np.median(ts))
    out.update(batch=1, threads=torch.get_num_threads(), runs=runs)
    return out


@dataclass
class ExportConfig:
    """VGF-Net checkpoint to ONNX (opset 17, fixed N and K, dynamic batch), checked against torch."""

    out: str
    """ONNX file to write (and ``<out>.json`` beside it)."""
    checkpoint: str = ""
    """final.pt / last.pt written by vgf-train."""
    model_config: str = ""
    """Export an untrained model of this model config JSON instead of a checkpoint."""
    data: str = ""
    """Dataset folder: also compare on real moments of its test split; empty = random inputs only."""
    keypoints: str = "auto"
    """Keypoint source of the real-input check (``pipeline.data.KP_SOURCES``)."""
    tol: float = 1e-3
    """Largest absolute difference allowed (m on the maps, window units on the offsets)."""
    time: bool = False
    """Also time one moment at batch 1 (torch, onnxruntime)."""
    threads: int = 1
    """torch (and timing) threads."""

    def __post_init__(self) -> None:
        if not self.checkpoint and not self.model_config:
            raise ValueError("ExportConfig: give --checkpoint or --model-config")
        if self.keypoints not in D.KP_SOURCES:
            raise ValueError(f"ExportConfig.keypoints must be one of {D.KP_SOURCES}, got {self.keypoints!r}")
        if self.threads < 1:
            raise ValueError(f"ExportConfig.threads must be >= 1, got {self.threads}")


def main(argv: list[str] | None = None) -> int:
    args = parse_config(ExportConfig, argv, prog="vgf-export", description=__doc__.split("\n")[0])
    torch.set_num_threads(args.threads)
    if args.model_config:
        model = build_model(ModelConfig.load(args.model_config)).eval()
    else:
        model, _ = load_model(args.checkpoint)
    path = export_onnx(model, args.out)
    worst = check_export(model, path, args.data or None, keypoints=args.keypoints)
    ok = all(v <= args.tol for part in worst.values() for v in part.values())
    meta = {
        "config": model.cfg.to_dict(),
        "inputs": input_names(model.cfg),
        "outputs": list(OUTPUT_NAMES),
        "opset": OPSET,
        "checkpoint": str(args.checkpoint or None),
        "max_abs_diff": worst,
        "tol": args.tol,
        "parity_ok": ok,
        "size_bytes": Path(path).stat().st_size,
    }
    if args.time:
        meta["timing"] = time_inference(model, path)
        t = meta["timing"]
        print(
            f"batch 1, {args.threads} thread(s): torch {t['torch_ms']:.1f} ms, "
            f"onnxruntime {t['onnxruntime_ms']:.1f} ms"
        )
    Path(str(path) + ".json").write_text(json.dumps(meta, indent=2) + "\n")
    for part, d in worst.items():
        print(f"{part:6s} max |torch - onnxruntime|: " + ", ".join(f"{k} {v:.2e}" for k, v in d.items()))
    print(f"wrote {path} ({meta['size_bytes'] / 1e6:.2f} MB), parity {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
