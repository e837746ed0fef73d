"""``vgf-eval``: the paper's Table 2 (and its sensitivity curve) on a dataset's test split.

Example::

    vgf-eval --data data/ds_v1 --model full=runs/lite_full/final.pt \\
             --model fusion=runs/lite_fusion/final.pt \\
             --onnx shipped=models/vgfnet_lite.onnx --out runs/eval --json runs/eval/table2.json --sensitivity

For every model given (torch checkpoint or ONNX file) and two baselines it reports, per test style and
over all styles, the average L1 error (m) and the accuracy within 3 / 5 / 10 m of the refined map,
over *all* ``T`` moments of each sequence with the memory carried and the offsets fed back, like
inference. Baselines:

* ``prior``: the disturbed prior window as it is (unknown cells read 0 m).
* ``kp-raster``: non-learned fusion. Every window cell holding at least one valid keypoint gets the
  median height of those keypoints (clipped at 0 m); the other cells keep the prior.

Writes ``OUT/table2.md``, ``OUT/table2.csv`` and, with ``--json PATH``, ``{"rows": [...],
"config": {...}}`` (every row: method, style, samples = window cells, sequences, moments).
With ``--sensitivity`` also ``OUT/sensitivity.csv`` / ``.png``: L1 against the share of disturbed
cells (0-80 %), the priors being re-disturbed (see :func:`redisturb_sequence`).

ONNX models and the baselines need no torch (the runtime install of ``make demo`` evaluates them): the
shards are read and rolled out in NumPy (:mod:`pipeline.shardinputs`) and the models run in
onnxruntime; only ``--model`` (a torch checkpoint) imports torch, the optional ``train`` extra.
"""

from __future__ import annotations

import csv
import json
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib
import numpy as np
import onnxruntime as ort
from scipy import ndimage

from common import shards
from common.configcli import parse_config
from common.window import WindowSpec, cut_window, cut_window_any, window_cell_centers, window_footprint
from pipeline import shardinputs as D
from pipeline.dataset import register_from_manifest
from services.mapper.model_config import PAPER_ROW, ModelConfig
from sim import city as C
from sim.disturb import disturb_city

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the headless backend)

THRESHOLDS = (3.0, 5.0, 10.0)
KEEP_TOL_M = 3.0
"""``kept_3m``: of the cells whose prior was within this of the truth, the share the method keeps within
it (the harm a refinement does where there was nothing to repair)."""
WRONG_CELL_M = 1.0
"""A prior cell counts as disturbed when it differs from the truth by more than this (metres)."""


# ------------------------------------------------------------------------------------------------
# step functions: one moment of a model (NumPy contract inputs in, ``(height_out, offset_out)`` out),
# torch or onnxruntime


class TorchStep:
    """A ``vgf-train`` checkpoint in torch (the optional ``train`` extra)."""

    def __init__(self, path: str | Path, threads: int | None = None) -> None:
        import torch  # deferred: torch is the train extra (only --model checkpoints need it)

        from services.mapper.model import load_model  # deferred: torch is the train extra (it is torch)

        self.torch = torch
        if threads is not None:
            torch.set_num_threads(threads)
        self.model, self.cfg = load_model(path)

    def __call__(self, x: dict) -> tuple[np.ndarray, np.ndarray]:
        t = self.torch
        with t.no_grad():
            ho, _, off = self.model(
                *(
                    t.from_numpy(x[k])
                    for k in ("image", "height_map", "known", "keypoints", "kp_valid", "offset_in")
                ),
                depth=t.from_numpy(x["depth"]) if "depth" in x else None,
            )
        return ho.numpy(), off.numpy()


class OnnxStep:
    """An exported model (``vgf-export``) in onnxruntime; its config comes from the file's ``vgf_config``
    metadata."""

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        self.sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        meta = self.sess.get_modelmeta().custom_metadata_map
        if "vgf_config" not in meta:
            raise ValueError(f"{path}: no vgf_config metadata (not written by vgf-export)")
        self.cfg = ModelConfig.from_dict(json.loads(meta["vgf_config"]))
        self.names = [i.name for i in self.sess.get_inputs()]

    def __call__(self, x: dict) -> tuple[np.ndarray, np.ndarray]:
        ho, _, off = self.sess.run(None, {n: np.asarray(x[n], np.float32) for n in self.names})
        return ho, off


def rollout(step, batch: dict) -> np.ndarray:
    """All ``T`` moments with memory carried (``carry_idx``) and offsets fed back: ``(B, T, 1, W, W)``."""
    cfg = step.cfg
    B, T = batch["image"].shape[:2]
    offset = np.zeros((B, 3), np.float32)
    prev, outs = None, []
    for t in range(T):
        hm, kn = batch["prior"][:, t], batch["known"][:, t]
        if cfg.memory and prev is not None:
            hm, kn = D.carry_memory(prev, batch["carry_idx"][:, t], hm, kn)
        x = {
            "image": batch["image"][:, t],
            "height_map": hm,
            "known": kn,
            "keypoints": batch["keypoints"][:, t],
            "kp_valid": batch["kp_valid"][:, t],
            "offset_in": offset,
        }
        if cfg.depth:
            x["depth"] = batch["depth"][:, t]
        prev, offset = step(x)
        outs.append(prev)
    return np.stack(outs, 1)


def keypoint_raster(prior: np.ndarray, keypoints: np.ndarray, kp_valid: np.ndarray) -> np.ndarray:
    """Non-learned fusion: cells with keypoints get their median keypoint height (>= 0), others the prior.

    prior ``(..., 1, W, W)`` metres; keypoints ``(..., N, 3)`` window (u, v, h); kp_valid ``(..., N)``.
    """
    W = prior.shape[-1]
    o = np.array(prior, np.float32).reshape(-1, W, W)
    kp = np.asarray(keypoints).reshape(-1, keypoints.shape[-2], 3)
    ok = np.asarray(kp_valid).reshape(-1, kp_valid.shape[-1]) > 0.5
    for b in range(o.shape[0]):
        k = kp[b][ok[b]]
        j, i = np.floor(k[:, 0]).astype(int), np.floor(k[:, 1]).astype(int)
        inside = (i >= 0) & (i < W) & (j >= 0) & (j < W)
        cells = defaultdict(list)
        for ii, jj, hh in zip(i[inside], j[inside], k[inside, 2]):
            cells[(ii, jj)].append(hh)
        for (ii, jj), hs in cells.items():
            o[b, ii, jj] = max(float(np.median(hs)), 0.0)
    return o.reshape(prior.shape)


# ------------------------------------------------------------------------------------------------
# re-disturbing priors for the sensitivity curve


def _local_grid(
    poses: np.ndarray, windows: np.ndarray, spec: WindowSpec, fine: int = 2
) -> tuple[np.ndarray, tuple, float, np.ndarray]:
    """Paste the true windows of one sequence into a local north-up grid of ``cell / fine`` metres.

    Returns ``(grid, origin, res, covered)``; every grid cell whose centre lies in some window takes
    that window cell's height (``window_footprint``), the rest is 0 and not ``covered``.
    """
    res = spec.cell / fine
    centres = np.concatenate([window_cell_centers(p[:2], float(p[2]), spec).reshape(-1, 2) for p in poses])
    lo = centres.min(0) - 2 * spec.cell
    hi = centres.max(0) + 2 * spec.cell
    shape = (int(np.ceil((hi[1] - lo[1]) / res)), int(np.ceil((hi[0] - lo[0]) / res)))
    grid = np.zeros(shape, np.float32)
    covered = np.zeros(shape, bool)
    for p, w in zip(poses, windows):
        r, c, i, j = window_footprint(shape, tuple(lo), res, p[:2], float(p[2]), spec)
        grid[r, c] = w[i, j]
        covered[r, c] = True
    return grid, tuple(lo), res, covered


def disturb_grid(
    h: np.ndarray,
    share: float,
    rng: np.random.Generator,
    mask: np.ndarray | None = None,
    step_m: float = 10.0,
    px: int = 1,
    max_ops: int = 3000,
) -> np.ndarray:
    """The paper's five manipulations until ``share`` of the (masked) cells are wrong by > 1 m.

    Translation (an object moves 1-3 window cells), height increase/decrease by ``step_m``, dilation /
    contraction by one window cell, creation of a box (2-6 window cells a side), deletion of an object.
    ``px`` is the number of grid cells per window cell. This is the evaluation's own disturber, used
    when ``sim.disturb`` is not available.
    """
    out = h.copy()
    mask = np.ones(h.shape, bool) if mask is None else mask
    n_cells = max(int(mask.sum()), 1)
    H, W = h.shape
    for _ in range(max_ops):
        wrong = (np.abs(out - h)[mask] > WRONG_CELL_M).sum() / n_cells
        if wrong >= share:
            break
        lab, n = ndimage.label(out > WRONG_CELL_M)
        # creation is the only manipulation that can reach a large share on open ground
        op = 4 if (n == 0 or rng.random() < 0.3 + 0.5 * share) else rng.integers(6)
        if op == 4:
            hh, ww = rng.integers(2 * px, 6 * px + 1, 2)
            r, c = rng.integers(0, max(H - hh, 1)), rng.integers(0, max(W - ww, 1))
            out[r : r + hh, c : c + ww] = rng.uniform(step_m, 4 * step_m)
            continue
        obj = lab == rng.integers(1, n + 1)
        top = float(out[obj].max())
        if op == 0:
            dr, dc = rng.integers(1, 4, 2) * px * rng.choice([-1, 1], 2)
            out[obj] = 0.0
            out[np.roll(np.roll(obj, dr, 0), dc, 1)] = top
        elif op == 1:
            out[obj] = top + step_m
        elif op == 2:
            out[obj] = max(top - step_m, 0.0)
        elif op == 3:
            if rng.random() < 0.5:
                out[ndimage.binary_dilation(obj, iterations=px) & ~obj] = top
            else:
                out[obj & ~ndimage.binary_erosion(obj, iterations=px)] = 0.0
        else:
            out[obj] = 0.0
    return out


_CITY: dict = {}


def _register_external_styles(data) -> None:
    """Register the dataset's external styles (imported GeoTIFF cities) so that ``sim.city.generate``
    rebuilds them; when the raster is missing or changed, the sensitivity falls back to the mapper's own
    disturber (with a warning)."""
    try:
        register_from_manifest(str(data))
    except (OSError, ValueError) as e:
        print(
            f"warning: external styles of {data} not registered ({e}); sensitivity uses mapper-fallback",
            file=sys.stderr,
        )


def sim_priors(
    shard: dict,
    share: float,
    seed: int,
    spec: WindowSpec,
    size_m: float | None = None,
    seqs: list[int] | None = None,
) -> np.ndarray | None:
    """Priors ``(S, T, W, W)`` re-disturbed by the simulator, or None when a sequence's style is not a
    simulator style (e.g. synthetic test shards).

    Each sequence's city is regenerated (``sim.city.generate(style, city_seed)``), disturbed once per
    city with ``sim.disturb.disturb_city(city, share, seed)`` (the dataset's own disturber) and cut at
    every drone pose, exactly like ``vgf-sim dataset`` cuts ``prior_window``.
    """
    S, T, W = shard["gt_window"].shape[:3]
    out = np.zeros((S, T, W, W), np.float32)
    for si in seqs if seqs is not None else range(S):
        key = (str(shard["style"][si]), int(shard["city_seed"][si]), size_m)
        if key not in _CITY:
            _CITY.clear()
            try:
                _CITY[key] = {"city": C.generate(key[0], key[1], size_m=size_m)}
            except (KeyError, ValueError):  # not a simulator style (e.g. synthetic test shards)
                return None
        ent = _CITY[key]
        city = ent["city"]
        if share not in ent:
            ent[share] = disturb_city(city, share, seed).prior if share > 0 else city.height_map()
        for t in range(T):
            x, y, yaw = (float(v) for v in shard["drone_pose"][si, t])
            out[si, t] = cut_window_any(ent[share], city.origin, city.nav_res, (x, y), yaw, spec)
    return out


def redisturb_sequence(shard: dict, s: int, share: float, seed: int, spec: WindowSpec) -> np.ndarray:
    """Fallback without the simulator: new priors ``(T, W, W)`` for sequence ``s``.

    The true windows of the sequence are pasted into a local grid, disturbed once with
    :func:`disturb_grid` (so that moments agree with each other, like a disturbed global map), and
    cut out again at every pose.
    """
    poses = shard["drone_pose"][s]
    grid, origin, res, covered = _local_grid(poses, np.nan_to_num(shard["gt_window"][s]), spec)
    rng = np.random.default_rng([seed, s, int(share * 1000)])
    out = disturb_grid(grid, share, rng, covered, px=int(round(spec.cell / res))) if share > 0 else grid
    pri = np.stack([cut_window(out, origin, res, p[:2], float(p[2]), spec, fill=0.0) for p in poses])
    return pri.astype(np.float32)


# ------------------------------------------------------------------------------------------------


def acc_key(th: float) -> str:
    """The row key of the accuracy within ``th`` metres: ``acc_3m``, ``acc_0.5m``."""
    return f"acc_{th:g}m"


class Acc:
    """Accumulates L1 and accuracies (within each of ``thresholds`` metres) per style."""

    def __init__(self, thresholds: tuple[float, ...] = THRESHOLDS) -> None:
        self.thresholds = tuple(float(t) for t in thresholds)
        self.d: dict = defaultdict(lambda: np.zeros(6 + len(self.thresholds)))

    def add(self, pred: np.ndarray, batch: dict) -> None:
        err = np.abs(pred - batch["gt"])
        right = np.abs(batch["prior"] - batch["gt"]) <= KEEP_TOL_M  # the prior's cells that were right
        ok = batch["gt_valid"]
        T = pred.shape[1]
        for b, style in enumerate(batch["style"]):
            e, v = err[b], ok[b] > 0.5
            ev = e[v]
            rv = right[b][v]
            row = [ev.sum(), v.sum(), 1, T, rv.sum(), (rv & (ev <= KEEP_TOL_M)).sum()]
            row += [(ev <= th).sum() for th in self.thresholds]
            for key in (style, "all"):
                self.d[key] += np.array(row, dtype=np.float64)

    def rows(self, method: str) -> list[dict]:
        out = []
        for style in sorted(self.d, key=lambda s: (s == "all", s)):
            a = self.d[style]
            n = max(a[1], 1.0)
            r = {
                "method": method,
                "style": style,
                "samples": int(a[1]),
                "sequences": int(a[2]),
                "moments": int(a[3]),
                "l1_m": a[0] / n,
                "kept_3m": a[5] / max(a[4], 1.0),
            }
            for th, c in zip(self.thresholds, a[6:]):
                r[acc_key(th)] = c / n
            out.append(r)
        return out


def _parse_models(items: list[str], kind: str) -> list[tuple[str, str, str]]:
    out = []
    for it in items or []:
        name, _, path = it.partition("=")
        if not path:
            name, path = Path(it).parent.name or Path(it).stem, it
        out.append((name, path, kind))
    return out


def evaluate(
    data: str,
    models: list[tuple[str, str, str]],
    keypoints: str = "auto",
    max_seqs: int = 0,
    batch_size: int = 4,
    split: str = "test",
    baselines: bool = True,
    prior_override: dict | None = None,
    threads: int = 1,
    thresholds: tuple[float, ...] = THRESHOLDS,
) -> tuple[list[dict], dict]:
    """Table 2 rows for every model and the baselines; ``prior_override[(shard, s)] = (T, W, W)``;
    accuracies within each of ``thresholds`` metres (keys :func:`acc_key`).

    ``models``: ``(name, path, kind)`` with kind ``onnx`` (onnxruntime) or ``torch`` (imports torch)."""
    paths = shards.list_shards(data, split)
    if not paths:
        raise FileNotFoundError(f"no shards in {data}/{split}")
    steps = []
    for name, path, kind in models:
        step = OnnxStep(path, threads) if kind == "onnx" else TorchStep(path, threads)
        steps.append((name, step))
    n_kp = max([s.cfg.n_keypoints for _, s in steps] + [50])
    with_depth = any(s.cfg.depth for _, s in steps)
    accs = {name: Acc(thresholds) for name, _ in steps}
    if baselines:
        accs["prior"], accs["kp-raster"] = Acc(thresholds), Acc(thresholds)
    kp_sources = set()
    done = 0
    for pi, p in enumerate(paths):
        shard = D.load_shard(p, n_kp, keypoints)
        kp_sources.add(shard["kp_source"])
        S = shard["gt_window"].shape[0]
        for b0 in range(0, S, batch_size):
            if max_seqs and done >= max_seqs:
                break
            idx = list(range(b0, min(b0 + batch_size, S)))
            if max_seqs:
                idx = idx[: max_seqs - done]
            batch = D.sequence_arrays(shard, idx, with_depth)
            if prior_override is not None:
                pr = np.stack([prior_override[(pi, s)] for s in idx]).astype(np.float32)[:, :, None]
                batch["prior"], batch["known"] = pr, np.ones_like(pr)
            done += len(idx)
            for name, step in steps:
                accs[name].add(rollout(step, batch), batch)
            if baselines:
                accs["prior"].add(batch["prior"], batch)
                accs["kp-raster"].add(
                    keypoint_raster(batch["prior"], batch["keypoints"], batch["kp_valid"]), batch
                )
        if max_seqs and done >= max_seqs:
            break
    rows = []
    labels = {name: PAPER_ROW.get(s.cfg.variant, s.cfg.variant) for name, s in steps}
    for name, acc in accs.items():
        for r in acc.rows(name):
            r["paper_row"] = labels.get(name, "baseline")
            rows.append(r)
    info = {
        "kp_source": sorted(kp_sources),
        "sequences": done,
        "shards": len(paths),
        "models": {
            name: {"path": path, "kind": kind, "config": s.cfg.to_dict()}
            for (name, path, kind), (_, s) in zip(models, steps)
        },
    }
    return rows, info


def sensitivity(
    data: str,
    models: list[tuple[str, str, str]],
    shares: list[float],
    keypoints: str,
    max_seqs: int,
    batch_size: int,
    seed: int,
    use_sim: bool = True,
    threads: int = 1,
) -> tuple[list[dict], str]:
    """L1 (all styles) against the share of disturbed cells, for every model and the baselines.

    Returns the rows and the disturber used (``sim.disturb`` or ``mapper-fallback``).
    """
    paths = shards.list_shards(data, "test")
    manifest = shards.read_manifest(data)
    size_m = manifest.get("config", {}).get("size_m")
    if use_sim:
        _register_external_styles(data)
    rows, source = [], "sim.disturb.disturb_city" if use_sim else "mapper-fallback"
    for share in shares:
        override, done = {}, 0
        for pi, p in enumerate(paths):
            if max_seqs and done >= max_seqs:
                break
            shard = shards.load_shard(p, ("drone_pose", "gt_window", "style"), optional=("city_seed",))
            S = shard["gt_window"].shape[0]
            seqs = list(range(S if not max_seqs else min(S, max_seqs - done)))
            spec = shards.window_spec_from_manifest(manifest, shard["gt_window"].shape[-1])
            pri = (
                sim_priors(shard, share, seed, spec, size_m, seqs)
                if use_sim and "city_seed" in shard
                else None
            )
            if pri is None:
                source = "mapper-fallback"
            for s in seqs:
                override[(pi, s)] = (
                    pri[s] if pri is not None else redisturb_sequence(shard, s, share, seed, spec)
                )
            done += len(seqs)
        res, _ = evaluate(data, models, keypoints, max_seqs, batch_size, "test", True, override, threads)
        for r in res:
            if r["style"] == "all":
                rows.append(
                    {
                        "share": share,
                        "method": r["method"],
                        "l1_m": r["l1_m"],
                        "acc_3m": r["acc_3m"],
                        "samples": r["samples"],
                    }
                )
    return rows, source


def write_table(rows: list[dict], out: Path, thresholds: tuple[float, ...] = THRESHOLDS) -> str:
    accs = [acc_key(th) for th in thresholds]
    keys = ["method", "paper_row", "style", "sequences", "moments", "samples", "l1_m", *accs, "kept_3m"]
    with (out / "table2.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    heads = " | ".join(f"<{th:g} m" for th in thresholds)
    lines = [
        f"| method | paper row | style | seqs | cells | L1 (m) | {heads} | right kept |",
        "|---|---|---|---:|---:|---:|" + "---:|" * len(thresholds) + "---:|",
    ]
    for r in rows:
        cells = " | ".join(f"{100 * r[k]:.1f}%" for k in accs)
        lines.append(
            f"| {r['method']} | {r['paper_row']} | {r['style']} | {r['sequences']} | {r['samples']} | "
            f"{r['l1_m']:.2f} | {cells} | {100 * r['kept_3m']:.1f}% |"
        )
    md = "\n".join(lines) + "\n"
    (out / "table2.md").write_text(md)
    return md


def plot_sensitivity(rows: list[dict], png: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in dict.fromkeys(r["method"] for r in rows):
        rs = [r for r in rows if r["method"] == m]
        ax.plot([100 * r["share"] for r in rs], [r["l1_m"] for r in rs], "o-", label=m)
    ax.set_xlabel("disturbed cells (%)")
    ax.set_ylabel("average L1 error (m)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


@dataclass
class EvalConfig:
    """``vgf-eval``: the paper's Table 2 (and its sensitivity curve) on a dataset's split."""

    data: str
    """Dataset folder (``vgf-sim dataset``; ``vgf-annotate`` for SLAM keypoints)."""
    out: str
    """Folder for table2.md / table2.csv (and sensitivity.csv / .png)."""
    model: list[str] = field(default_factory=list)
    """NAME=checkpoint.pt, one per torch model (repeat the option or give several)."""
    onnx: list[str] = field(default_factory=list)
    """NAME=model.onnx, one per exported model (repeat the option or give several)."""
    json: str = ""
    """Also write ``{'rows': [...], 'config': {...}}`` here (empty = no)."""
    split: str = "test"
    """The split to evaluate."""
    keypoints: str = "auto"
    """Keypoint source: auto (the SLAM sidecar when the shard has one), slam, depth-sim."""
    max_seqs: int = 0
    """Sequences to evaluate (0 = all)."""
    batch_size: int = 8
    threads: int = 1
    """Compute threads of torch and onnxruntime."""
    sensitivity: bool = False
    """Also the L1-vs-disturbance curve."""
    shares: str = "0,0.1,0.2,0.3,0.4,0.5,0.6,0.7,0.8"
    """Comma-separated shares of disturbed prior cells for the curve."""
    sens_seqs: int = 32
    """Sequences per point of the curve."""
    sim_disturb: bool = True
    """Disturb with the simulator's own disturber (``--no-sim-disturb``: always the mapper's)."""
    seed: int = 0
    thresholds: list[float] = field(default_factory=lambda: list(THRESHOLDS))
    """Accuracy thresholds in metres (Table 2's "within"; indoors ``--thresholds 0.5 1 2``)."""

    def __post_init__(self) -> None:
        if not self.thresholds or not all(t > 0 for t in self.thresholds):
            raise ValueError(f"thresholds must be positive metres, got {self.thresholds}")
        if self.keypoints not in D.KP_SOURCES:
            raise ValueError(f"keypoints must be one of {D.KP_SOURCES}, got {self.keypoints!r}")
        for name in ("max_seqs", "sens_seqs"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")
        if self.batch_size < 1 or self.threads < 1:
            raise ValueError("batch_size and threads must be >= 1")


def main(argv: list[str] | None = None) -> int:
    args = parse_config(EvalConfig, argv, prog="vgf-eval", description=__doc__.split("\n")[0])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    models = _parse_models(args.model, "torch") + _parse_models(args.onnx, "onnx")
    rows, info = evaluate(
        args.data,
        models,
        args.keypoints,
        args.max_seqs,
        args.batch_size,
        args.split,
        threads=args.threads,
        thresholds=tuple(args.thresholds),
    )
    print(write_table(rows, out, tuple(args.thresholds)))
    config = {
        "data": args.data,
        "split": args.split,
        "keypoints": args.keypoints,
        "max_seqs": args.max_seqs,
        "thresholds_m": list(args.thresholds),
        "command": " ".join(["vgf-eval"] + (argv or sys.argv[1:])),
        **info,
    }
    if args.sensitivity:
        shares = [float(s) for s in args.shares.split(",")]
        srows, source = sensitivity(
            args.data,
            models,
            shares,
            args.keypoints,
            args.sens_seqs,
            args.batch_size,
            args.seed,
            args.sim_disturb,
            args.threads,
        )
        with (out / "sensitivity.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["share", "method", "l1_m", "acc_3m", "samples"])
            w.writeheader()
            w.writerows(srows)
        plot_sensitivity(srows, out / "sensitivity.png")
        config["sensitivity"] = {
            "disturber": source,
            "shares": shares,
            "sequences": args.sens_seqs,
            "rows": srows,
        }
        print(f"sensitivity ({source}):")
        for r in srows:
            print(f"  {100 * r['share']:4.0f}%  {r['method']:>14s}  L1 {r['l1_m']:.2f} m")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"rows": rows, "config": config}, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
