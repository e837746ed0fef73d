"""``vgf-sim``: cities, previews and datasets from the command line.

    vgf-sim city --style highrise_grid --seed 1 --out map.npz
    vgf-sim preview --style highrise_grid --seed 1 --out city.png
    vgf-sim dataset --out data/ds --train-seqs 300 --val-seqs 60 --test-seqs 90 \\
        --train-disturb 0.1-0.6 --disturb 0.3 --workers 2
    vgf-sim dataset --out data/real_alex --train-seqs 0 --val-seqs 0 --test-seqs 20 \
        --geotiff alexandria=../shared/data/real/alexandria_ndsm/hag.tif --test-disturb 0.3
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from pipeline.dataset import DatasetConfig, build
from sim.city import STYLES, generate, height_stats
from sim.preview import preview


def _share(text: str) -> tuple[float, float]:
    """``"0.3"`` -> (0.3, 0.3); ``"0.1-0.6"`` or ``"0.1:0.6"`` -> (0.1, 0.6)."""
    for sep in ("-", ":", ","):
        if sep in text.strip()[1:]:
            a, b = text.split(sep, 1)
            return float(a), float(b)
    v = float(text)
    return v, v


def _cmd_city(a) -> int:
    city = generate(a.style, a.seed, size_m=a.size_m)
    city.to_npz(a.out)
    hm = city.height_map()
    print(f"{a.style} seed {a.seed}: {hm.shape[0]}x{hm.shape[1]} cells at {city.nav_res} m -> {a.out}")
    print(json.dumps(height_stats(city)))
    return 0


def _cmd_preview(a) -> int:
    preview(a.style, a.seed, a.out, n_frames=a.frames, size_m=a.size_m)
    print(f"wrote {a.out}")
    return 0


def _cmd_dataset(a) -> int:
    kw = {}
    if a.disturb is not None:
        kw = {
            "train_disturb": _share(a.disturb),
            "val_disturb": _share(a.disturb),
            "test_disturb": _share(a.disturb),
        }
    for split in ("train", "val", "test"):
        v = getattr(a, f"{split}_disturb")
        if v is not None:
            kw[f"{split}_disturb"] = _share(v)
    if a.geotiff:
        ext = {}
        for item in a.geotiff:
            name, sep, path = item.partition("=")
            if not sep or not name or not path:
                raise SystemExit(f"--geotiff wants NAME=PATH, got {item!r}")
            ext[name] = path
        kw["external"] = ext
        kw["test_styles"] = tuple(ext)  # the named external cities are the test split's styles
    cfg = DatasetConfig(
        out=a.out,
        train_seqs=a.train_seqs,
        val_seqs=a.val_seqs,
        test_seqs=a.test_seqs,
        T=a.T,
        sub=a.sub,
        seqs_per_shard=a.seqs_per_shard,
        mission_share=a.mission_share,
        width=a.width,
        height=a.height,
        window_size=a.window_size,
        window_cell=a.window_cell,
        seed=a.seed,
        size_m=a.size_m,
        workers=a.workers,
        **kw,
    )
    t0 = time.time()
    man = build(cfg, progress=not a.no_progress)
    n = sum(s["n_sequences"] for s in man["splits"].values())
    print(f"wrote {n} sequences to {a.out} in {time.time() - t0:.1f} s")
    for split, s in man["splits"].items():
        print(
            f"  {split}: {s['n_sequences']} sequences, {s['n_shards']} shards, styles {s['styles']}, "
            f"achieved share {s['disturb_share_achieved']}"
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vgf-sim", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    sub = p.add_subparsers(dest="cmd", required=True)

    c = sub.add_parser("city", help="generate a city and save its true map (npz)")
    c.add_argument("--style", choices=STYLES, required=True)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument(
        "--size-m", type=float, default=None, help="side of the scene (default 1024 m, indoor 32 m)"
    )
    c.add_argument("--out", required=True, help="output .npz (heights, origin, res, fine layers)")
    c.set_defaults(fn=_cmd_city)

    v = sub.add_parser("preview", help="PNG of a city's height map and a few rendered frames")
    v.add_argument("--style", choices=STYLES, required=True)
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--size-m", type=float, default=None)
    v.add_argument("--frames", type=int, default=4, help="rendered frames along one flight")
    v.add_argument("--out", required=True)
    v.set_defaults(fn=_cmd_preview)

    d = sub.add_parser("dataset", help="write train/val/test shards (docs/CONTRACTS.md)")
    d.add_argument("--out", required=True)
    d.add_argument("--train-seqs", type=int, default=300)
    d.add_argument("--val-seqs", type=int, default=60)
    d.add_argument("--test-seqs", type=int, default=90)
    d.add_argument("--T", type=int, default=8, help="moments per sequence")
    d.add_argument("--sub", type=int, default=8, help="frames per moment")
    d.add_argument("--seqs-per-shard", type=int, default=10)
    d.add_argument(
        "--disturb", default=None, help="share of wrong prior cells for every split: 0.3 or 0.1-0.6"
    )
    d.add_argument("--train-disturb", default="0.1-0.6", help="training share (default uniform 0.1-0.6)")
    d.add_argument("--val-disturb", default=None, help="validation share (default 0.3)")
    d.add_argument("--test-disturb", default=None, help="test share (default 0.3)")
    d.add_argument("--width", type=int, default=224)
    d.add_argument("--height", type=int, default=224)
    d.add_argument("--window-size", type=int, default=20)
    d.add_argument("--window-cell", type=float, default=2.0)
    d.add_argument("--size-m", type=float, default=None, help="city side in metres (default 1024)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--workers", type=int, default=2, help="worker processes (1: in-process)")
    d.add_argument(
        "--mission-share",
        type=float,
        default=0.0,
        help="share of training sequences flown as missions (pipeline.missions: the prior's planned path,\n"
        "up to an obstacle the prior lacks) instead of street flights",
    )
    d.add_argument("--no-progress", action="store_true")
    d.add_argument(
        "--geotiff",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="an imported height-above-ground GeoTIFF as external style NAME (repeatable); the named\n"
        "cities become the test split's only styles (recorded in manifest.json with their sha256)",
    )
    d.set_defaults(fn=_cmd_dataset)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.cmd == "dataset" and args.disturb is not None and "--train-disturb" not in (argv or sys.argv):
        args.train_disturb = None
    return int(args.fn(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
