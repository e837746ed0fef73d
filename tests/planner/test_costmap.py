"""Height map to weight grid: thresholds, inflation, unknown cells, windows, modes."""

from __future__ import annotations

import numpy as np
import pytest

from services.planner.costmap import CostmapConfig, build_weights, inflation_kernel, weights_window
from services.planner.grid import BLOCKED, UNIT_WEIGHT


def test_obstacle_threshold_outdoor() -> None:
    cfg = CostmapConfig(
        mode="outdoor",
        flight_altitude=20.0,
        safety_clearance=2.0,
        drone_radius=0.0,
        standoff_m=0.0,
        margin_m=0.0,
    )
    heights = np.array([[0.0, 17.9, 18.0, 25.0]], dtype=np.float32)
    assert build_weights(heights, 2.0, cfg).tolist() == [[UNIT_WEIGHT, UNIT_WEIGHT, BLOCKED, BLOCKED]]


def test_indoor_mode_blocks_anything_reaching_half_a_metre() -> None:
    cfg = CostmapConfig(mode="indoor", drone_radius=0.0)
    assert cfg.altitude == 0.5 and cfg.clearance == pytest.approx(0.1)
    heights = np.array([[0.0, 0.3, 0.4, 2.5]], dtype=np.float32)
    assert build_weights(heights, 0.1, cfg).tolist() == [[UNIT_WEIGHT, UNIT_WEIGHT, BLOCKED, BLOCKED]]


def test_inflation_by_drone_radius() -> None:
    # Radius 1.5 m on 1 m cells: side neighbours (0.5 m to the square) and diagonal ones (0.71 m) are
    # blocked, cells two away along an axis (1.5 m) are not (strictly closer than the radius blocks).
    kernel = inflation_kernel(1.5, 1.0)
    k = kernel.shape[0] // 2
    assert kernel[k, k] and kernel[k, k + 1] and kernel[k + 1, k + 1]
    assert not kernel[k, k + 2]
    assert not kernel[k + 1, k + 2]  # 1.58 m from the square
    cfg = CostmapConfig(flight_altitude=20.0, drone_radius=1.5)
    heights = np.zeros((9, 9), dtype=np.float32)
    heights[4, 4] = 30.0
    blocked = build_weights(heights, 1.0, cfg) == BLOCKED
    assert np.array_equal(blocked, np.pad(kernel, (9 - kernel.shape[0]) // 2))


def test_zero_radius_blocks_only_the_cell() -> None:
    assert inflation_kernel(0.0, 2.0).tolist() == [[True]]
    assert inflation_kernel(0.9, 2.0).shape == (3, 3)
    assert inflation_kernel(0.9, 2.0).sum() == 1  # 0.9 m < the 1 m to a neighbour's square


def test_standoff_band_costs_more_next_to_obstacles_only() -> None:
    heights = np.zeros((1, 11), dtype=np.float32)
    heights[0, 5] = 30.0
    heights[0, 0] = np.nan
    cfg = CostmapConfig(flight_altitude=20.0, drone_radius=0.0, standoff_m=4.0, standoff_cost=1.0)
    w = build_weights(heights, 2.0, cfg).tolist()[0]
    # cells whose centre is within 4 m of the obstacle's square: 1 and 3 m away (two on each side)
    assert w == [2000, 1000, 1000, 2000, 2000, BLOCKED, 2000, 2000, 1000, 1000, 1000]
    # the band starts at the inflated obstacle and multiplies the unknown cost too
    heights[0, 5], heights[0, 2] = 0.0, 30.0
    w = build_weights(heights, 2.0, CostmapConfig(flight_altitude=20.0, drone_radius=1.5, standoff_m=2.0))
    assert w.tolist()[0][:5] == [4000, BLOCKED, BLOCKED, BLOCKED, 2000]
    assert CostmapConfig().standoff == 6.0 and CostmapConfig(mode="indoor").standoff == 0.0
    with pytest.raises(ValueError, match="standoff_cost"):
        CostmapConfig(standoff_cost=-1.0)
    with pytest.raises(ValueError, match="standoff_m"):
        CostmapConfig(standoff_m=float("nan"))


def test_height_margin_costs_more_just_under_the_blocking_height() -> None:
    # at 10 m with 2 m clearance a cell blocks from 8 m; a 2 m margin costs 6-8 m cells twice
    heights = np.array([[0.0, 5.9, 6.0, 7.9, 8.0, np.nan]], dtype=np.float32)
    cfg = CostmapConfig(flight_altitude=10.0, drone_radius=0.0, standoff_m=0.0, margin_m=2.0)
    assert build_weights(heights, 2.0, cfg).tolist()[0] == [1000, 1000, 2000, 2000, BLOCKED, 2000]
    both = CostmapConfig(
        flight_altitude=10.0, drone_radius=0.0, standoff_m=2.0, margin_m=2.0, margin_cost=0.5
    )
    assert build_weights(heights, 2.0, both).tolist()[0] == [1000, 1000, 1500, 2500, BLOCKED, 4000]
    assert CostmapConfig().margin == 2.0 and CostmapConfig(mode="indoor").margin == 0.0
    with pytest.raises(ValueError, match="margin_m"):
        CostmapConfig(margin_m=-1.0)


def test_unknown_cells_cost_or_block() -> None:
    heights = np.zeros((5, 5), dtype=np.float32)
    heights[2, 2] = np.nan
    cost = build_weights(heights, 2.0, CostmapConfig(unknown_cost=2.5, drone_radius=1.5))
    assert cost[2, 2] == 2500 and (cost == BLOCKED).sum() == 0
    block = build_weights(
        heights, 2.0, CostmapConfig(unknown_is_obstacle=True, drone_radius=1.5, standoff_m=0.0)
    )
    assert block[2, 2] == BLOCKED and block[2, 3] == BLOCKED and block[0, 0] == UNIT_WEIGHT


def test_window_equals_full_build() -> None:
    rng = np.random.default_rng(0)
    heights = np.where(rng.random((60, 70)) < 0.1, 40.0, 0.0).astype(np.float32)
    heights[rng.random((60, 70)) < 0.05] = np.nan
    cfg = CostmapConfig(drone_radius=3.0)
    full = build_weights(heights, 2.0, cfg)
    for _ in range(50):
        r0, c0 = int(rng.integers(0, 59)), int(rng.integers(0, 69))
        r1, c1 = int(rng.integers(r0 + 1, 61)), int(rng.integers(c0 + 1, 71))
        assert np.array_equal(weights_window(heights, 2.0, cfg, r0, r1, c0, c1), full[r0:r1, c0:c1])


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"flight_altitude": 40.0}, "flight_altitude"),
        ({"flight_altitude": 5.0}, "flight_altitude"),
        ({"mode": "indoor", "flight_altitude": 9.0}, "flight_altitude"),
        ({"safety_clearance": -1.0}, "safety_clearance"),
        ({"drone_radius": -0.1}, "drone_radius"),
        ({"unknown_cost": 0.5}, "unknown_cost"),
        ({"mode": "space"}, "mode"),
    ],
)
def test_config_errors_name_the_field(kwargs, field) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=field):
        CostmapConfig(**kwargs)
