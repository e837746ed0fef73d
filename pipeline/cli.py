"""``vgf-sim``: cities, previews and datasets from the command line.

    vgf-sim city --style highrise_grid --seed 1 --out map.npz
    vgf-sim preview --style highrise_grid --seed 1 --out city.png
    vgf-sim city --file scan.laz --city-load.res 2 --out mytown.npz        # your own city (any kind)
    vgf-sim preview --file model.city.json --out mytown.png
    vgf-sim dataset --out data/ds --train-seqs 300 --val-seqs 60 --test-seqs 90 \\
        --train-disturb 0.1 0.6 --disturb 0.3 --workers 2
    vgf-sim dataset --out data/real_alex --train-seqs 0 --val-seqs 0 --test-seqs 20 \\
        --city alexandria=../shared/data/real/alexandria_ndsm/hag.tif --test-disturb 0.3

Each sub-command is one typed config (``--help`` of each lists its options; ``--config FILE`` holds
them): ``city`` :class:`CityCommand`, ``preview`` :class:`PreviewCommand`, ``dataset``
:class:`pipeline.dataset.DatasetConfig`.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from common.cityio import CityImportError
from common.configcli import run_command
from pipeline.cities import CityLoad, register_cities, style_name
from pipeline.dataset import DatasetConfig, build
from sim.city import STYLES, generate, height_stats
from sim.preview import preview


@dataclass
class CityCommand:
    """``vgf-sim city``: generate a city (a style, or your own city file) and save its true map (npz:
    heights, origin, res, fine layers)."""

    out: str
    """Output .npz."""
    style: str = ""
    """City style (sim.city.STYLES); or --file."""
    file: str = ""
    """Your own city instead of a style: a LAS/LAZ point cloud, a CityJSON or CityGML file (or a folder of
    CityGML tiles), or a height-above-ground / DSM GeoTIFF (common.cityio.load_city, with --city-load.*);
    the map keeps the city's own cells (origin (0, 0) at its south-west corner)."""
    city_load: CityLoad = field(default_factory=CityLoad)
    """How --file is imported: --city-load.res M, --city-load.dtm DTM.tif (for a DSM),
    --city-load.footprints F.geojson, --city-load.allow-no-crs."""
    seed: int = 0
    """City seed (for --file: only the facade colours)."""
    size_m: float | None = None
    """Side of the scene, metres (default 1024 outdoors, 32 indoors; not for --file)."""

    def __post_init__(self) -> None:
        if bool(self.style) == bool(self.file):
            raise ValueError("give one of --style (sim.city.STYLES) or --file (a city file)")
        if self.style and self.style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}, got {self.style!r}")

    def city_style(self) -> str:
        """The style to generate: ``style``, or ``--file`` registered as the external style named after
        the file (:func:`pipeline.cities.style_name`)."""
        if not self.file:
            return self.style
        name = style_name(self.file)
        register_cities([f"{name}={self.file}"], self.city_load)
        return name


@dataclass
class PreviewCommand(CityCommand):
    """``vgf-sim preview``: a PNG of a city's height map and a few rendered frames."""

    frames: int = 4
    """Rendered frames along one flight."""


def _city(a: CityCommand) -> int:
    style = a.city_style()
    city = generate(style, a.seed, size_m=a.size_m)
    city.to_npz(a.out)
    hm = city.height_map()
    print(f"{style} seed {a.seed}: {hm.shape[0]}x{hm.shape[1]} cells at {city.nav_res} m -> {a.out}")
    print(json.dumps(height_stats(city)))
    return 0


def _preview(a: PreviewCommand) -> int:
    preview(a.city_style(), a.seed, a.out, n_frames=a.frames, size_m=a.size_m)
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
    try:
        return run_command(COMMANDS, argv, "vgf-sim", __doc__ or "")
    except CityImportError as e:  # the user's city file: say what is wrong with it, no traceback
        print(f"vgf-sim: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
