"""The label rule for height rasters without footprints (common.cityio.labels)."""

import json
import os

import numpy as np
import pytest
import rasterio
import rasterio.features
import rasterio.warp

from common.cityio import BUILDING, GROUND, VEGETATION
from common.cityio.labels import label_heights, segments

ALEX = os.path.normpath(
    os.path.join(
        os.path.dirname(__file__), "..", "..", "..", "..", "shared", "data", "real", "alexandria_ndsm"
    )
)


def _box_and_tree(seed=0):
    """A 40 x 40 raster at 1 m: an 8 m box (walls straight down to 0), beside it a lower 5 m box
    sharing a wall (a row of two houses), and a noisy dome (a tree crown)."""
    rng = np.random.default_rng(seed)
    h = np.zeros((40, 40), np.float32)
    h[5:17, 5:15] = 8.0
    h[5:17, 15:24] = 5.0
    yy, xx = np.mgrid[0:40, 0:40]
    r = np.hypot(yy - 30, xx - 30)
    dome = np.clip(9.0 - 0.09 * r**2, 0, None) + rng.normal(0, 1.0, h.shape) * (r < 9)
    h = np.maximum(h, np.where(r < 9, dome, 0)).astype(np.float32)
    return h, r < 9


def test_walls_are_building_and_the_noisy_blob_vegetation():
    h, crown = _box_and_tree()
    labels, bid = label_heights(h, 1.0)
    box = np.zeros_like(crown)
    box[5:17, 5:24] = True
    assert (labels[box] == BUILDING).all()  # the wall cells at the box's edge included
    high_crown = crown & (h >= 2.5)
    assert (labels[high_crown] == VEGETATION).mean() > 0.9
    assert (labels[h < 0.5] == GROUND).all()
    # two houses in the row: the 3 m height step separates them
    assert len(np.unique(bid[5:17, 5:15])) == 1 and len(np.unique(bid[5:17, 15:24])) == 1
    assert bid[10, 10] != bid[10, 20] and bid[10, 10] > 0 and bid[10, 20] > 0
    assert (bid > 0).sum() == (labels == BUILDING).sum()


def test_segments_do_not_cross_a_step():
    h = np.array([[1.0, 1.2, 5.0], [1.1, 1.0, 5.1]])
    seg = segments(h, np.ones_like(h, bool), 0.5)
    assert seg.max() == 2 and seg[0, 0] == seg[1, 1] and seg[0, 2] == seg[1, 2] != seg[0, 0]


def test_nan_is_ground():
    h = np.full((10, 10), np.nan, np.float32)
    labels, bid = label_heights(h, 1.0)
    assert (labels == GROUND).all() and bid.max() == 0


@pytest.mark.skipif(not os.path.isdir(ALEX), reason=f"shared Alexandria nDSM not present ({ALEX})")
def test_alexandria_footprints_are_buildings():
    """Of the 6402 cells inside the 84 footprints, >= 90% are building (measured: 90.3%; the old
    3x3-roughness rule of sim.realcity: 80.6%). Of the high cells outside footprints (many are
    buildings without a footprint, the rest trees) 69% are building."""
    with rasterio.open(os.path.join(ALEX, "hag.tif")) as ds:
        h = ds.read(1).astype(np.float32)
        h[h == ds.nodata] = np.nan
        transform, crs = ds.transform, ds.crs
    with open(os.path.join(ALEX, "buildings.geojson")) as f:
        fc = json.load(f)
    shapes = [
        (rasterio.warp.transform_geom("OGC:CRS84", crs, ft["geometry"]), i + 1)
        for i, ft in enumerate(fc["features"])
    ]
    fid = rasterio.features.rasterize(shapes, out_shape=h.shape, transform=transform, dtype="int32")
    labels, bid = label_heights(h, 2.0)
    fp = fid > 0
    bld = labels == BUILDING
    assert fp.sum() == 6402
    assert (bld & fp).sum() / fp.sum() >= 0.90
    high_out = (h >= 2.5) & ~fp
    assert 0.5 < (bld & high_out).sum() / high_out.sum() < 0.8
