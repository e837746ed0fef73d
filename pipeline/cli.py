"""``vgf-sim``: cities, previews and datasets from the command line.

    vgf-sim city --style highrise_grid --seed 1 --out map.npz
    vgf-sim preview --style highrise_grid --seed 1 --out city.png
    vgf-sim dataset --out data/ds --train-seqs 300 --val-seqs 60 --test-seqs 90 \\
        --train-disturb 0.1 0.6 --disturb 0.3 --workers 2
    vgf-sim dataset --out data/real_alex --train-seqs 0 --val-seqs 0 --test-seqs 20 \\
        --geotiff alexandria=../shared/data/real/alexandria_ndsm/hag.tif --test-disturb 0.3

Each sub-command is one typed config (``--help`` of each lists its options; ``--config FILE`` holds
them): ``city`` :class:`CityCommand`, ``preview`` :class:`PreviewCommand`, ``dataset``
:class:`pipeline.dataset.DatasetConfig`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass

from common.configcli import run_command
from pipeline.dataset import DatasetConfig, build
from sim.city import STYLES, generate, height_stats
from sim.preview import preview


@dataclass
class CityCommand:
    """``vgf-sim city``: generate a city and save its true map (npz: heights, origin, res, fine layers)."""

    style: str
    """City style (sim.city.STYLES)."""
    out: str
    """Output .npz."""
    seed: int = 0
    size_m: float | None = None
    """Side of the scene, metres (default 1024 outdoors, 32 indoors)."""

    def __post_init__(self) -> None:
        if self.style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}, got {self.style!r}")


@dataclass
class PreviewCommand(CityCommand):
    """``vgf-sim preview``: a PNG of a city's height map and a few rendered frames."""

    frames: int = 4
    """Rendered frames along one flight."""


def _city(a: CityCommand) -> int:
    city = generate(a.style, a.seed, size_m=a.size_m)
    city.to_npz(a.out)
    hm = city.height_map()
    print(f"{a.style} seed {a.seed}: {hm.shape[0]}x{hm.shape[1]} cells at {city.nav_res} m -> {a.out}")
    print(json.dumps(height_stats(city)))
    return 0


def _preview(a: PreviewCommand) -> int:
    preview(a.style, a.seed, a.out, n_frames=a.frames, size_m=a.size_m)
    print(f"wrote {a.out}")
    return 0


def _dataset(cfg: DatasetConfig) -> int:
    t0 = time.time()
    man = build(cfg, progress=cfg.progress)
    n = sum(s["n_sequences"] for s in man["splits"].values())
    print(f"wrote {n} sequences to {cfg.out} in {time.time() - t0:.1f} s")
    for split, s in man["splits"].items():
        print(
            f"  {split}: {s['n_sequences']} sequences, {s['n_shards']} shards, styles {s['styles']}, "
            f"achieved share {s['disturb_share_achieved']}"
        )
    return 0


COMMANDS: dict[str, tuple[type, Callable]] = {
    "city": (CityCommand, _city),
    "preview": (PreviewCommand, _preview),
    "dataset": (DatasetConfig, _dataset),
}


def main(argv: list[str] | None = None) -> int:
    return run_command(COMMANDS, argv, "vgf-sim", __doc__ or "")


if __name__ == "__main__":
    raise SystemExit(main())
