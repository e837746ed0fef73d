"""``vgf-train``: train VGF-Net on dataset shards (L1 over T moments with memory, paper schedule).

Examples::

    vgf-train --data data/ds_v1 --size lite --variant full --out runs/lite_full --optim adam --epochs 6
    vgf-train --data data/ds_v1 --out runs/lite_full --resume          # continue from runs/lite_full/last.pt
    vgf-train --config runs/train.toml --epochs 2                      # the same options from a file
    torchrun --nproc_per_node 2 -m pipeline.train --data ... --out ...  # DDP: gloo (CPU), nccl (GPU)

Defaults follow the paper (Sec. "Training Details"): SGD, momentum 0.9, lr 1e-3 for the first half of
the epochs then 1e-4, 30 epochs, L1 loss summed over the ``T = 8`` moments of a sequence, the refined
map ``M^r`` of moment ``t`` carried into moment ``t + 1`` through ``carry_idx`` (cells with -1 come
from ``prior_window``). The output folder gets ``config.json`` (model config), ``args.json`` (the
:class:`TrainConfig`), ``metrics.jsonl`` (one line per logged step and per epoch), ``loss.png``,
``last.pt`` and ``final.pt``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import matplotlib
import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn as nn
from tqdm import tqdm

from common import shards
from common.configcli import parse_config
from pipeline import data as D
from services.mapper.model import VGFNet, build_model, count_parameters, read_checkpoint
from services.mapper.model_config import SIZES, VARIANTS, ModelConfig, make_config

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the headless backend)


@dataclass
class TrainConfig:
    """Train VGF-Net on dataset shards (L1 over T moments with memory, paper schedule)."""

    data: str
    """Dataset folder (manifest.json + train/ val/ shards)."""
    out: str
    """Run folder (checkpoints, metrics, loss curve)."""
    extra_train: list[str] = field(default_factory=list)
    """More dataset folders whose train/ shards join the training set, all after one option
    (``--extra-train A B``); validation stays on --data; with --keypoints auto each shard uses its SLAM
    sidecar if it has one."""
    init: str = ""
    """Start from the weights of this checkpoint (fine-tuning; the optimiser starts afresh), or of an
    exported model (``.onnx``, e.g. the shipped ``models/vgfnet_lite.onnx``: its weights are read back by
    ``pipeline.fromonnx`` and --freeze-bn is implied); ignored when --resume finds OUT/last.pt; empty =
    fresh weights."""
    size: str = "lite"
    """Model size preset: ``lite`` or ``paper`` (``services.mapper.model_config.SIZES``)."""
    variant: str = "full"
    """Fusion strategy (the paper's Table 2 rows): visual_only, fusion, fusion_memory,
    fusion_memory_exchange or full (``services.mapper.model_config.VARIANTS``)."""
    depth: bool = False
    """RGB-D model (depth as a 4th image channel)."""
    model_config: str = ""
    """Model config JSON (overrides --size / --variant / --depth); empty = the size preset, or the
    config of an ``.onnx`` --init."""
    keypoints: str = "auto"
    """Keypoint source (``pipeline.data.KP_SOURCES``): slam (the SLAM sidecar), depth-sim (simulated from
    depth) or auto (the sidecar if present)."""
    epochs: int = 30
    """Training epochs."""
    batch_size: int = 4
    """Sequences per step (x T moments)."""
    optim: Literal["sgd", "adam"] = "sgd"
    """Optimiser."""
    lr: float = 1e-3
    """Learning rate until --lr-drop-at."""
    lr_drop: float = 0.1
    """Learning-rate factor after --lr-drop-at."""
    lr_drop_at: float = 0.5
    """Share of the epochs before the learning-rate drop."""
    momentum: float = 0.9
    """SGD momentum."""
    weight_decay: float = 0.0
    """Weight decay of either optimiser."""
    grad_clip: float = 10.0
    """Gradient norm clip; 0 = off."""
    coarse_weight: float = 0.0
    """Extra L1 weight on M^c (paper: 0)."""
    under_weight: float = 1.0
    """Weight of a cell predicted below its true height in the L1 (1 = the paper's L1; 3 trains the 0.75
    quantile: a map that errs on the side of obstacles, for navigation)."""
    freeze_bn: bool = False
    """Keep every BatchNorm in eval mode (fixed statistics, trained scale and shift): fine-tuning on a
    small dataset, and always when --init is an ``.onnx`` model (its statistics were folded away)."""
    keep_weight: float = 1.0
    """Weight of a cell whose prior was right (within 3 m of the truth) in the L1 (1 = the paper's L1; >
    1 trains a model that moves right prior cells less: the harm it does where nothing needs repair)."""
    seed: int = 0
    """Seed of the weights, the shard order and the batches."""
    threads: int = 1
    """torch CPU threads per process."""
    max_train_seqs: int = 0
    """Sequences per epoch (0 = all)."""
    max_val_seqs: int = 64
    """Validation sequences per epoch (0 = all)."""
    cache_shards: bool = False
    """Keep loaded shards in memory across epochs."""
    log_every: int = 10
    """Steps between metrics lines."""
    ckpt_every: int = 200
    """Steps between mid-epoch checkpoints; 0 = only at epoch ends."""
    resume: bool = False
    """Continue from OUT/last.pt if it exists."""
    device: str = "auto"
    """auto, cpu or cuda[:i]."""
    spawn: int = 0
    """Start this many local DDP processes (gloo on CPU) instead of using torchrun."""
    progress: bool = True
    """tqdm progress bars (--no-progress: none)."""

    def __post_init__(self) -> None:
        for name, allowed in (("size", SIZES), ("variant", VARIANTS), ("keypoints", D.KP_SOURCES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"TrainConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("epochs", "batch_size", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("max_train_seqs", "max_val_seqs", "ckpt_every", "spawn"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.keep_weight > 0:
            raise ValueError(f"TrainConfig.keep_weight must be > 0, got {self.keep_weight}")
        if self.init.endswith(".onnx"):
            self.freeze_bn = True


def parse_args(argv: list[str] | None = None) -> TrainConfig:
    """``vgf-train``'s command line (and ``--config FILE``) as a :class:`TrainConfig`."""
    return parse_config(TrainConfig, argv, prog="vgf-train", description=__doc__.split("\n")[0])


def carry_memory(
    prev: torch.Tensor, carry_idx: torch.Tensor, prior: torch.Tensor, known: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Carry ``M^r`` of the previous window into the current one.

    prev ``(B, 1, W, W)``; carry_idx int64 ``(B, W, W)`` (flat index into the previous window or -1);
    prior / known ``(B, 1, W, W)``. Returns ``(height_map, known)`` of the current moment.
    """
    B = prev.shape[0]
    idx = carry_idx.reshape(B, -1)
    carried = torch.gather(prev.reshape(B, -1), 1, idx.clamp(min=0)).reshape(prior.shape)
    has = (idx >= 0).to(prior.dtype).reshape(prior.shape)
    return has * carried + (1.0 - has) * prior, torch.maximum(has, known)


class Rollout(nn.Module):
    """The model unrolled over the ``T`` moments of a batch of sequences (one DDP forward)."""

    def __init__(self, model: VGFNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns ``(height_out, height_coarse, offsets)``: ``(B, T, 1, W, W)`` x 2 and ``(B, T, 3)``."""
        cfg = self.model.cfg
        image = batch["image"]
        B, T = image.shape[:2]
        offset = torch.zeros(B, 3, dtype=image.dtype, device=image.device)
        prev = None
        outs, coarse, offs = [], [], []
        for t in range(T):
            prior, known = batch["prior"][:, t], batch["known"][:, t]
            if cfg.memory and prev is not None:
                hm, kn = carry_memory(prev, batch["carry_idx"][:, t], prior, known)
            else:
                hm, kn = prior, known
            depth = batch["depth"][:, t] if cfg.depth else None
            ho, hc, off = self.model(
                image[:, t], hm, kn, batch["keypoints"][:, t], batch["kp_valid"][:, t], offset, depth=depth
            )
            outs.append(ho)
            coarse.append(hc)
            offs.append(off)
            prev = ho
            offset = off
        return torch.stack(outs, 1), torch.stack(coarse, 1), torch.stack(offs, 1)


def masked_l1(
    pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, under_weight: float = 1.0
) -> torch.Tensor:
    """Mean absolute error over valid cells (metres); with ``under_weight`` != 1 a cell predicted below
    its true height counts that many times (an asymmetric L1, whose minimiser is the
    ``under_weight / (1 + under_weight)`` quantile instead of the median)."""
    err = pred - gt
    a = err.abs()
    if under_weight != 1.0:
        a = torch.where(err < 0, a * under_weight, a)
    return (a * valid).sum() / valid.sum().clamp(min=1.0)  # valid may carry weights (sequence_loss)


KEEP_TOL_M = 3.0
"""A prior cell within this of the truth counts as right (``--keep-weight``; ``vgf-eval``'s ``kept_3m``)."""


def sequence_loss(
    out: torch.Tensor,
    coarse: torch.Tensor,
    batch: dict,
    coarse_weight: float,
    under_weight: float = 1.0,
    keep_weight: float = 1.0,
) -> torch.Tensor:
    """Paper's loss: L1 of ``M^r`` summed over the T moments (mean over cells and sequences).
    ``under_weight`` > 1 makes it asymmetric (:func:`masked_l1`; paper: 1); ``keep_weight`` > 1 weighs
    the cells whose prior was right (within :data:`KEEP_TOL_M` of the truth) that many times (paper: 1)."""
    T = out.shape[1]
    loss = out.new_zeros(())
    for t in range(T):
        gt, ok = batch["gt"][:, t], batch["gt_valid"][:, t]
        w = ok
        if keep_weight != 1.0:
            right = ((batch["prior"][:, t] - gt).abs() <= KEEP_TOL_M) & (batch["known"][:, t] > 0.5)
            w = ok * torch.where(right, keep_weight, 1.0)
            w = w * ok.sum().clamp(min=1.0) / w.sum().clamp(min=1e-6)  # the same total weight
        loss = loss + masked_l1(out[:, t], gt, w, under_weight)
        if coarse_weight > 0:
            loss = loss + coarse_weight * masked_l1(coarse[:, t], gt, ok)
    return loss


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def lr_at(config: TrainConfig, epoch: int) -> float:
    """Step schedule: ``lr`` until ``lr_drop_at * epochs``, then ``lr * lr_drop``."""
    return config.lr * (config.lr_drop if epoch >= math.ceil(config.lr_drop_at * config.epochs) else 1.0)


def count_sequences(paths: list[Path]) -> list[int]:
    return [shards.n_sequences(p) for p in paths]


def plot_losses(metrics_path: Path, png: Path) -> None:
    """Loss curve from ``metrics.jsonl``: training loss per logged step, validation L1 per epoch."""
    steps, losses, ep_steps, val = [], [], [], []
    for line in metrics_path.read_text().splitlines():
        r = json.loads(line)
        if r.get("kind") == "step":
            steps.append(r["step"])
            losses.append(r["train_l1"])
        elif r.get("kind") == "epoch" and r.get("val_l1") is not None:
            ep_steps.append(r["step"])
            val.append(r["val_l1"])
    fig, ax = plt.subplots(figsize=(6, 4))
    if steps:
        ax.plot(steps, losses, lw=0.8, alpha=0.6, label="train L1 (m, per moment)")
        if len(losses) >= 10:
            k = max(len(losses) // 20, 2)
            sm = np.convolve(losses, np.ones(k) / k, mode="valid")
            ax.plot(steps[k - 1 :], sm, lw=1.5, label=f"train, moving mean {k}")
    if val:
        ax.plot(ep_steps, val, "o-", label="val L1 (m)")
    ax.set_xlabel("step")
    ax.set_ylabel("L1 (m)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


@torch.no_grad()
def validate(
    model: nn.Module,
    paths: list[Path],
    config: TrainConfig,
    cfg: ModelConfig,
    device: torch.device,
    cache: dict | None,
) -> dict:
    model.eval()
    it = D.BatchIterConfig(
        batch_size=config.batch_size, shuffle=False, seed=config.seed, max_sequences=config.max_val_seqs
    )
    err = n = acc3 = 0.0
    for batch in D.iterate_batches(paths, it, 0, cfg.n_keypoints, config.keypoints, cfg.depth, cache):
        batch = to_device(batch, device)
        out, _, _ = model(batch)
        e = (out - batch["gt"]).abs() * batch["gt_valid"]
        err += float(e.sum())
        acc3 += float(((e <= 3.0) * batch["gt_valid"]).sum())
        n += float(batch["gt_valid"].sum())
    train_mode(model, config.freeze_bn)
    return {"val_l1": err / max(n, 1.0), "val_acc3": acc3 / max(n, 1.0)}


def train_mode(model: nn.Module, freeze_bn: bool) -> None:
    """``model.train()``, with every BatchNorm back in eval mode when ``freeze_bn``."""
    model.train()
    if freeze_bn:
        for m in model.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.eval()


def _model_config(config: TrainConfig) -> ModelConfig:
    if config.model_config:
        return ModelConfig.load(config.model_config)
    if config.init.endswith(".onnx"):  # fine-tuning an exported model: its own config
        from pipeline.fromonnx import config_of  # deferred: fromonnx -> export -> train

        return config_of(config.init)
    return make_config(config.size, config.variant, depth=config.depth)


def save_checkpoint(
    path: Path, model: VGFNet, opt, epoch: int, step: int, batch_in_epoch: int, config: TrainConfig
) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "model": model.state_dict(),
            "optim": opt.state_dict(),
            "epoch": epoch,
            "step": step,
            "batch_in_epoch": batch_in_epoch,
            "config": model.cfg.to_dict(),
            "args": dataclasses.asdict(config),
            "torch_rng": torch.get_rng_state(),
        },
        tmp,
    )
    os.replace(tmp, path)


def init_weights(model: VGFNet, src_cfg: ModelConfig, state: dict, name: str = "checkpoint") -> None:
    """Load ``state`` (a checkpoint of config ``src_cfg``) into ``model`` for fine-tuning.

    The configs must be equal, or differ only in ``depth``: an RGB checkpoint then starts an RGB-D model
    (every weight copied, the depth channel of the first image convolution starts at zero, so the
    RGB-D model starts as the RGB one); the other way round drops that channel.

    Raises:
        ValueError: the configs differ in anything else.
    """
    cfg = model.cfg
    if dataclasses.replace(src_cfg, depth=cfg.depth) != cfg:
        raise ValueError(f"--init {name}: its model config differs from this run's (beyond depth)")
    if src_cfg.depth == cfg.depth:
        model.load_state_dict(state)
        return
    own = model.state_dict()
    mixed = {}
    for k, v in state.items():
        w = own[k]
        if v.shape != w.shape:  # the first image convolution: (out, 3 | 4, kh, kw)
            if v.ndim != 4 or v.shape[0] != w.shape[0] or v.shape[2:] != w.shape[2:]:
                raise ValueError(f"--init {name}: cannot adapt {k} from {tuple(v.shape)} to {tuple(w.shape)}")
            n = min(v.shape[1], w.shape[1])
            v2 = torch.zeros_like(w)
            v2[:, :n] = v[:, :n]
            v = v2
        mixed[k] = v
    model.load_state_dict(mixed)


def train(config: TrainConfig, rank: int = 0, world: int = 1) -> dict:
    """Train; returns a summary (final losses). Rank 0 writes the run folder."""
    torch.set_num_threads(max(config.threads, 1))
    if config.device == "auto":
        device = torch.device(
            f"cuda:{rank % max(torch.cuda.device_count(), 1)}" if torch.cuda.is_available() else "cpu"
        )
    else:
        device = torch.device(config.device)
    seed_everything(config.seed + rank)
    cfg = _model_config(config)
    out = Path(config.out)
    main_proc = rank == 0
    if main_proc:
        out.mkdir(parents=True, exist_ok=True)
        cfg.save(out / "config.json")
        (out / "args.json").write_text(json.dumps(dataclasses.asdict(config), indent=2) + "\n")
    torch.manual_seed(config.seed)  # identical initial weights on every rank
    model = build_model(cfg).to(device)
    train_paths = D.list_shards(config.data, "train")
    for extra in config.extra_train:
        more = D.list_shards(extra, "train")
        if not more:
            raise FileNotFoundError(f"no training shards in {extra}/train")
        train_paths = train_paths + more
    val_paths = D.list_shards(config.data, "val")
    if not train_paths:
        raise FileNotFoundError(f"no training shards in {config.data}/train")
    if config.optim == "sgd":
        opt = torch.optim.SGD(
            model.parameters(), lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay
        )
    else:
        opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    start_epoch, step, skip = 0, 0, 0
    ck_path = out / "last.pt"
    init = config.init
    if init and not (config.resume and ck_path.exists()):
        if str(init).endswith(".onnx"):
            from pipeline.fromonnx import state_from_onnx  # deferred: fromonnx -> export -> train

            state, src_cfg, parity = state_from_onnx(init)
            note = f" (weights read back from ONNX, max |torch - onnxruntime| {parity:.1e})"
        else:
            state, src_cfg = read_checkpoint(init, map_location=device)
            note = ""
        init_weights(model, src_cfg, state, str(init))
        if main_proc:
            print(f"initialised from {init}{note}", flush=True)
    if config.resume and ck_path.exists():
        ck = torch.load(ck_path, map_location=device, weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        start_epoch, step, skip = ck["epoch"], ck["step"], ck["batch_in_epoch"]
        if main_proc:
            print(f"resumed from {ck_path}: epoch {start_epoch}, step {step}, batch {skip}", flush=True)
    train_mode(model, config.freeze_bn)
    runner: nn.Module = Rollout(model)
    if world > 1:
        runner = nn.parallel.DistributedDataParallel(
            runner, device_ids=[device.index] if device.type == "cuda" else None
        )
    # Equal number of steps on every rank (DDP needs it): min over ranks of the local batch count.
    counts = count_sequences(train_paths)
    cache = {} if config.cache_shards else None
    metrics = (out / "metrics.jsonl").open("a") if main_proc else None
    t0 = time.time()
    summary: dict = {"params": count_parameters(model), "config": cfg.to_dict()}
    if main_proc:
        print(
            f"VGF-Net {cfg.size}/{cfg.variant}: {summary['params']:,} parameters, "
            f"{len(train_paths)} train shards, world {world}, device {device}",
            flush=True,
        )

    def write_step(epoch: int, step: int, lr: float, train_l1: float) -> None:
        rec = {"kind": "step", "epoch": epoch, "step": step, "lr": lr, "train_l1": train_l1}
        rec.update(time_s=time.time() - t0, kp_source=kp_source)
        metrics.write(json.dumps(rec) + "\n")

    for epoch in range(start_epoch, config.epochs):
        lr = lr_at(config, epoch)
        for g in opt.param_groups:
            g["lr"] = lr
        it = D.BatchIterConfig(
            batch_size=config.batch_size,
            shuffle=True,
            seed=config.seed,
            rank=rank,
            world=world,
            max_sequences=config.max_train_seqs,
        )
        order = list(range(len(train_paths)))
        np.random.default_rng(config.seed + 1000 * epoch).shuffle(order)
        mine = order[rank::world] if world > 1 else order
        n_seq = sum(counts[i] for i in mine) or counts[order[0]]
        if config.max_train_seqs:
            n_seq = min(n_seq, config.max_train_seqs)
        n_batches = (
            sum(math.ceil(counts[i] / config.batch_size) for i in mine)
            if not config.max_train_seqs
            else math.ceil(n_seq / config.batch_size)
        )
        if world > 1:
            t = torch.tensor([n_batches], dtype=torch.int64)
            dist.all_reduce(t, op=dist.ReduceOp.MIN)
            n_batches = int(t)
        bar = tqdm(
            total=n_batches,
            desc=f"epoch {epoch + 1}/{config.epochs}",
            disable=not main_proc or not config.progress,
            file=sys.stdout,
            dynamic_ncols=True,
        )
        run_loss, run_n, kp_source = 0.0, 0, None
        for b, batch in enumerate(
            D.iterate_batches(train_paths, it, epoch, cfg.n_keypoints, config.keypoints, cfg.depth, cache)
        ):
            if b >= n_batches:
                break
            if b < skip:
                bar.update(1)
                continue
            kp_source = batch.pop("kp_source")
            batch = to_device(batch, device)
            hout, hc, _ = runner(batch)
            T = hout.shape[1]
            uw, kw = float(config.under_weight), float(config.keep_weight)
            loss = sequence_loss(hout, hc, batch, config.coarse_weight, uw, kw)
            with torch.no_grad():  # the logged train_l1 is the plain L1 whatever the training loss
                plain = uw == 1.0 and kw == 1.0
                l1 = loss if plain else sequence_loss(hout, hc, batch, config.coarse_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            opt.step()
            step += 1
            per_moment = float(l1.detach()) / T
            if not math.isfinite(per_moment):
                raise FloatingPointError(f"non-finite loss at step {step}")
            run_loss += per_moment
            run_n += 1
            bar.update(1)
            bar.set_postfix(l1=f"{per_moment:.3f}", lr=f"{lr:.0e}")
            if main_proc and step % config.log_every == 0:
                write_step(epoch, step, lr, run_loss / run_n)
                metrics.flush()
                run_loss, run_n = 0.0, 0
            if main_proc and config.ckpt_every and step % config.ckpt_every == 0:
                save_checkpoint(ck_path, model, opt, epoch, step, b + 1, config)
        bar.close()
        skip = 0
        if main_proc:
            if run_n:
                write_step(epoch, step, lr, run_loss / run_n)
            v = validate(Rollout(model), val_paths, config, cfg, device, cache) if val_paths else {}
            rec = {
                "kind": "epoch",
                "epoch": epoch + 1,
                "step": step,
                "lr": lr,
                "time_s": time.time() - t0,
                "val_l1": v.get("val_l1"),
                "val_acc3": v.get("val_acc3"),
                "kp_source": kp_source,
            }
            metrics.write(json.dumps(rec) + "\n")
            metrics.flush()
            print(
                f"epoch {epoch + 1}: val L1 {rec['val_l1']} m, acc3 {rec['val_acc3']}, {rec['time_s']:.0f} s",
                flush=True,
            )
            save_checkpoint(ck_path, model, opt, epoch + 1, step, 0, config)
            summary.update(rec)
        if world > 1:
            dist.barrier()
    if main_proc:
        torch.save(
            {
                "model": model.state_dict(),
                "config": cfg.to_dict(),
                "args": dataclasses.asdict(config),
                "step": step,
            },
            out / "final.pt",
        )
        metrics.close()
        plot_losses(out / "metrics.jsonl", out / "loss.png")
    return summary


def _ddp_worker(rank: int, world: int, port: int, config: TrainConfig) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        train(config, rank, world)
    finally:
        dist.destroy_process_group()


def main(argv: list[str] | None = None) -> int:
    config = parse_args(argv)
    if config.spawn and config.spawn > 1:
        # fork (Linux) starts the workers without re-importing torch; spawn elsewhere
        method = "fork" if sys.platform.startswith("linux") and not torch.cuda.is_available() else "spawn"
        mp.start_processes(
            _ddp_worker,
            args=(config.spawn, free_port(), config),
            nprocs=config.spawn,
            join=True,
            start_method=method,
        )
        return 0
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:  # started by torchrun
        rank = int(os.environ["RANK"])
        backend = "nccl" if torch.cuda.is_available() and config.device != "cpu" else "gloo"
        dist.init_process_group(backend)
        if backend == "nccl":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        try:
            train(config, rank, world)
        finally:
            dist.destroy_process_group()
        return 0
    train(config)
    return 0


if __name__ == "__main__":
    sys.exit(main())
