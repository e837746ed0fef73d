"""A georeferenced prior end to end over real Zenoh: ``vgf map prior`` sends a GeoTIFF in UTM 33N
(EPSG:32633) to the real mapper process, frames are mapped into part of it, and ``vgf map get --tif``
writes a GeoTIFF of the refined map with the prior's CRS and bounds: heights equal to the prior
within 1e-4 where nothing was mapped, different where the drone flew."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
import rasterio

from common.geotiff import write_geotiff
from proto import Frame, HeightMapTile, Intrinsics, decode, encode, encode_image, keys
from services.launcher import Launcher, LauncherConfig
from services.runtime.delivery import declare_publisher
from tests.conftest import get_free_port
from tests.integration.models import identity_vgf_onnx

pytestmark = [pytest.mark.integration, pytest.mark.slow]

D = "geo1"
CRS = "EPSG:32633"
X0, Y0, RES = 500000.0, 5500000.0, 2.0
"""The prior's south-west corner in UTM 33N metres, and its cell size."""
ROWS, COLS = 60, 80
RAISE_M = 5.0
"""What the stand-in model adds to every window it sees: mapped cells leave the prior."""
FLIGHT_Y_CELL = 30
"""The drone flies east along the centre row (heading east: the window lies ahead of it)."""
FLIGHT_COLS = (10.0, 30.0)
"""First and last column of the frames: the window (20 x 20 cells of 2 m from the drone forward,
10 to each side) reaches columns 10-51 and rows 20-40; the rest of the map is never mapped."""


@pytest.fixture
def mapper_stack(tmp_path):
    """A router and the real mapper process (the stand-in model, frames mapped without keypoints)."""
    model = identity_vgf_onnx(tmp_path / "raise.onnx", raise_m=RAISE_M)
    cfg = LauncherConfig(
        endpoint=f"tcp/127.0.0.1:{get_free_port()}",
        services=["mapper"],
        log_dir=str(tmp_path / "logs"),
        mapper=["--model", str(model), "--fusion.kp-floor", "0", "--unpaired-after-s", "0.2"],
        ready_timeout_s=90.0,
        restart=False,
    )
    launcher = Launcher(cfg)
    try:
        launcher.start()
        yield launcher
    finally:
        launcher.stop()


def vgf_map(*args: str, timeout: float = 90.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", "map", *args], capture_output=True, text=True, timeout=timeout
    )


def city_prior() -> np.ndarray:
    """float32 (ROWS, COLS) heights, rows growing north: blocks of 3-30 m on a 0 m ground, a NaN hole."""
    rng = np.random.default_rng(19)
    h = np.zeros((ROWS, COLS), np.float32)
    for _ in range(25):
        r, c = rng.integers(0, ROWS - 6), rng.integers(0, COLS - 6)
        h[r : r + 5, c : c + 5] = rng.uniform(3.0, 30.0)
    h[2:5, 70:75] = np.nan  # unknown in the prior: stays unknown (NaN) where nothing is mapped
    return h


def camera_down(x: float, y: float, z: float = 40.0) -> np.ndarray:
    """Camera above (x, y) looking straight down (image x east, image y south)."""
    T = np.eye(4)
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    T[:3, 3] = [x, y, z]
    return T


def test_a_geotiff_prior_keeps_its_crs_and_bounds_through_the_mapper(mapper_stack, tmp_path):
    prior = city_prior()
    prior_tif = tmp_path / "city.tif"
    write_geotiff(prior_tif, prior, (X0, Y0), RES, crs=CRS)
    endpoint = ["--connect", mapper_stack.cfg.endpoint]

    sent = vgf_map("prior", D, str(prior_tif), "--prior-id", "19", *endpoint)
    assert sent.returncode == 0, sent.stderr
    assert f"prior 19 held by the mapper: {ROWS}x{COLS} at 2 m" in sent.stdout and CRS in sent.stdout

    # fly east along the centre row over the middle of the map: 8 frames, each one mapping moment
    s = mapper_stack.session
    tiles: list[HeightMapTile] = []
    sub = s.declare_subscriber(keys.update_key(D), lambda smp: tiles.append(decode(smp.payload.to_bytes())))
    pub = declare_publisher(s, keys.frame_key(D))
    rgb = np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8)
    image = encode_image(rgb, "jpeg")
    intr = Intrinsics(fx=112.0, fy=112.0, cx=112.0, cy=112.0)
    y = Y0 + (FLIGHT_Y_CELL + 0.5) * RES
    xs = X0 + RES * (np.linspace(*FLIGHT_COLS, 8) + 0.5)
    try:
        deadline = time.monotonic() + 60.0
        while not pub.matching_status.matching:
            assert time.monotonic() < deadline, "the mapper never subscribed to the frames"
            time.sleep(0.05)
        for seq, x in enumerate(xs, start=1):
            frame = Frame(
                drone_id=D, seq=seq, stamp=time.time(), image=image, intrinsics=intr,
                world_T_camera=camera_down(float(x), y), drone_pose=np.array([x, y, 40.0, 0.0]),
            )  # fmt: skip
            pub.put(encode(frame))
            time.sleep(0.4)
        deadline = time.monotonic() + 60.0
        while not any(t.frame_seq is not None and t.heights.size for t in tiles):
            assert time.monotonic() < deadline, f"no mapping moment changed the map ({len(tiles)} tiles)"
            time.sleep(0.1)
    finally:
        sub.undeclare()
    assert tiles and all(t.crs == CRS for t in tiles)  # every tile carries the prior's CRS

    out_tif = tmp_path / "refined.tif"
    got = vgf_map("get", D, "--tif", str(out_tif), *endpoint)
    assert got.returncode == 0, got.stderr
    assert f"CRS {CRS}" in got.stdout

    with rasterio.open(out_tif) as ds, rasterio.open(prior_tif) as src:
        assert ds.crs == src.crs and ds.crs.to_epsg() == 32633
        assert tuple(ds.bounds) == tuple(src.bounds) == (X0, Y0, X0 + COLS * RES, Y0 + ROWS * RES)
        assert ds.transform == src.transform and ds.shape == (ROWS, COLS)
        assert ds.count == 2 and ds.descriptions == ("height", "confidence")
        heights = ds.read(1)[::-1]  # north-up file: back to rows growing north
        confidence = ds.read(2)[::-1]
    known = np.isfinite(prior)
    changed = known & ~np.isclose(heights, prior, atol=1e-4, rtol=0.0)
    rows, cols = np.nonzero(changed)
    assert changed.sum() >= 20, "the refined map should differ from the prior where the drone flew"
    # a mapped cell lies in the window of some frame (ahead of it, 10 cells to each side, one cell of
    # slack for the window's sampling); every other cell is the prior's, to 1e-4
    reach = np.zeros_like(known)
    reach[FLIGHT_Y_CELL - 11 : FLIGHT_Y_CELL + 12, int(FLIGHT_COLS[0]) - 1 : int(FLIGHT_COLS[1]) + 22] = True
    far = ~reach
    assert not changed[far].any(), f"cells outside every window changed: rows {rows}, cols {cols}"
    np.testing.assert_allclose(heights[known & ~changed], prior[known & ~changed], atol=1e-4, rtol=0)
    np.testing.assert_allclose(heights[far & known], prior[far & known], atol=1e-4, rtol=0)
    assert np.isnan(heights[2:5, 70:75]).all()  # the prior's hole is still unknown
    assert (0.0 <= confidence).all() and (confidence <= 1.0).all()
    rise = heights[changed] - prior[changed]  # each moment whose window holds the cell raises it
    assert (rise > 0).all() and rise.max() <= len(xs) * RAISE_M + 1e-3, (rise.min(), rise.max())
