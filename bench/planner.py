"""Planner benchmark: D* Lite initial plan and replans against A* from scratch (issue 4).

    python bench/planner.py [--quick] [--json PATH] [--reps N] [--sizes 512 1024]

On 512x512 and 1024x1024 city maps (``sim.city.generate`` at 2 m cells when importable, random
rectangular blocks otherwise), outdoor costmap at 20 m: the initial D* Lite plan corner to corner;
then, with the drone moved along the path, a 7x7 and a 31x31 block of new obstacles on the path
ahead of it and the D* Lite replan (move + update + repair + path extraction); and A* from scratch
from the drone to the goal on the changed map, built from the same numba heap, neighbour and cost
code. ``replan_speedup_vs_astar`` = A* scratch time / 7x7 replan time. ``core_replan_goal_*``: the
planner core's tile + replan with the goal cell free and roofed over (the path then ends at the nearest
reachable free cell, ``CostmapConfig.goal_tolerance_m``). ``pyastar2d`` (a C++ A*
that cuts corners, so not an oracle) is timed on the same changed map when it is installed.

Every figure is a median over ``--reps`` repetitions, each at a different spot along the path, in
milliseconds. The replans are checked against the A* cost (they must be equal).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from services.planner.core import PlannerCore
from services.planner.costmap import CostmapConfig, build_weights
from services.planner.dstar import AStar, DStarLite, warm_up
from services.planner.grid import BLOCKED, UNIT_WEIGHT
from sim.city import generate

RES = 2.0
CFG = CostmapConfig(mode="outdoor", flight_altitude=20.0, safety_clearance=2.0, drone_radius=1.0)
AHEAD = 10
"""Path cells from the drone to the near edge of the new obstacles: 20 m at 2 m cells, the middle of the
40 m x 40 m VGF-Net window ahead of the drone where the mapper's corrections land (``--ahead``)."""


def city_heights(n: int, seed: int) -> tuple[np.ndarray, str]:
    """Heights float32 (n, n) metres of a ``downtown_mixed`` simulator city, and its name."""
    city = generate("downtown_mixed", seed, size_m=n * RES, render_res=RES)
    heights = np.asarray(city.height_map(RES), dtype=np.float32)
    if heights.shape != (n, n):
        raise ValueError(f"the city's map is {heights.shape}, not ({n}, {n})")
    return heights, "sim.city downtown_mixed"


def nearest_free(weights: np.ndarray, r: int, c: int) -> tuple[int, int]:
    free = np.argwhere(weights != BLOCKED)
    k = int(np.argmin((free[:, 0] - r) ** 2 + (free[:, 1] - c) ** 2))
    return int(free[k, 0]), int(free[k, 1])


def ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def bench_size(n: int, reps: int, seed: int, pyastar, ahead: int = AHEAD) -> dict[str, float]:  # type: ignore[no-untyped-def]
    heights, source = city_heights(n, seed)
    weights = build_weights(heights, RES, CFG)
    start = nearest_free(weights, int(0.04 * n), int(0.04 * n))
    goal = nearest_free(weights, int(0.96 * n), int(0.96 * n))
    print(f"\n{n}x{n} ({source}), blocked {np.mean(weights == BLOCKED):.1%}, start {start}, goal {goal}")

    initial, expansions = [], 0
    for _ in range(reps):
        t0 = time.perf_counter()
        d = DStarLite(weights, start, goal)
        d.plan()
        base_path = d.path()
        initial.append(ms(t0))
        expansions = d.last_expansions
    if len(base_path) < 3 * ahead + 31:
        raise SystemExit(f"the path ({len(base_path)} cells) is too short for the benchmark")
    print(f"  initial plan: cost {d.cost_cells:.1f} cells, {len(base_path)} cells, {expansions} expansions")

    out: dict[str, float] = {f"initial_plan_ms_{n}": statistics.median(initial)}
    astar = AStar(weights)
    for size in (7, 31):
        replans, scratch, py_times, exp_r, exp_a = [], [], [], [], []
        for rep in range(reps):
            d = DStarLite(weights, start, goal)  # fresh search per repetition (not timed)
            d.plan()
            path = d.path()
            k = int((0.1 + 0.6 * rep / max(1, reps - 1)) * (len(path) - 2 * ahead - size))
            drone = (int(path[k, 0]), int(path[k, 1]))
            cr, cc = (int(x) for x in path[k + ahead + size // 2])
            r0 = min(max(0, cr - size // 2), n - size)
            c0 = min(max(0, cc - size // 2), n - size)
            block = np.full((size, size), BLOCKED, dtype=np.int32)
            changed = weights.copy()
            changed[r0 : r0 + size, c0 : c0 + size] = block
            changed[goal] = weights[goal]
            if changed[drone] == BLOCKED:
                raise SystemExit("the new block covers the drone")
            block = changed[r0 : r0 + size, c0 : c0 + size].copy()

            t0 = time.perf_counter()
            d.move_start(drone)
            d.update_region(r0, c0, block)
            d.plan()
            new_path = d.path()
            replans.append(ms(t0))
            exp_r.append(d.last_expansions)

            astar.set_weights(changed)
            t0 = time.perf_counter()
            cost_a = astar.search(drone, goal)
            astar.path()
            scratch.append(ms(t0))
            exp_a.append(astar.last_expansions)
            if cost_a != d.cost or len(new_path) == 0:
                raise SystemExit(f"replan cost {d.cost} != A* cost {cost_a}: a bug, not a benchmark")

            if pyastar is not None and size == 7:
                grid = np.where(changed == BLOCKED, np.inf, changed / UNIT_WEIGHT).astype(np.float32)
                t0 = time.perf_counter()
                pyastar.astar_path(grid, drone, goal, allow_diagonal=True)
                py_times.append(ms(t0))
        out[f"replan_{size}x{size}_ms_{n}"] = statistics.median(replans)
        print(
            f"  {size}x{size} change {ahead} cells ahead: replan {statistics.median(replans):.2f} ms "
            f"({int(statistics.median(exp_r))} expansions), A* scratch {statistics.median(scratch):.2f} ms "
            f"({int(statistics.median(exp_a))} expansions)"
        )
        print(f"    replan per repetition (ms): {' '.join(f'{t:.2f}' for t in replans)}")
        print(f"    expansions per repetition: {' '.join(str(e) for e in exp_r)}")
        if size == 7:
            out[f"astar_scratch_ms_{n}"] = statistics.median(scratch)
            if py_times:
                out[f"pyastar2d_ms_{n}"] = statistics.median(py_times)
    return out


class _Grid:
    """The map or a tile as ``PlannerCore`` reads them (heights, origin 0, ``RES``)."""

    def __init__(self, heights: np.ndarray, version: int, row0: int = 0, col0: int = 0, shape=None) -> None:  # type: ignore[no-untyped-def]
        self.heights, self.version, self.row0, self.col0 = heights, version, row0, col0
        self.x0 = self.y0 = 0.0
        self.res = RES
        self.grid_rows, self.grid_cols = shape or heights.shape


def bench_blocked_goal(n: int, reps: int, seed: int, ahead: int = AHEAD) -> dict[str, float]:
    """``PlannerCore`` replans after a 7x7 tile ahead of the drone, with the goal cell free and with a
    roof over it (the plan then ends at the nearest reachable free cell, whose search labels the free
    components once per weight change). Same tiles, same drone positions."""
    heights, _ = city_heights(n, seed)
    weights = build_weights(heights, RES, CFG)
    start = nearest_free(weights, int(0.04 * n), int(0.04 * n))
    goal = nearest_free(weights, int(0.96 * n), int(0.96 * n))
    times: dict[str, list[float]] = {"free": [], "roofed": []}
    for case in times:
        h = heights.copy()
        if case == "roofed":
            h[goal[0] - 1 : goal[0] + 2, goal[1] - 1 : goal[1] + 2] = 100.0
        core = PlannerCore(CFG)
        core.set_map(_Grid(h, 1))
        core.set_goal((goal[1] + 0.5) * RES, (goal[0] + 0.5) * RES)
        core.set_pose((start[1] + 0.5) * RES, (start[0] + 0.5) * RES)
        first = core.plan()
        if first is None or first.status != "ok" or first.near_goal != (case == "roofed"):
            raise SystemExit(f"no plan to benchmark ({case} goal): {first}")
        path = first.cells
        for rep in range(reps):
            k = int((0.1 + 0.6 * rep / max(1, reps - 1)) * (len(path) - 2 * ahead - 7))
            cr, cc = (int(x) for x in path[k + ahead + 3])
            core.set_pose((path[k, 1] + 0.5) * RES, (path[k, 0] + 0.5) * RES)
            core.plan()
            tile = _Grid(np.full((7, 7), 100.0, np.float32), 2 + rep, cr - 3, cc - 3, (n, n))
            t0 = time.perf_counter()
            core.apply_tile(tile)
            result = core.plan()
            times[case].append(ms(t0))
            if result is None or result.status != "ok":
                raise SystemExit(f"the tile left no path ({case} goal)")
            core.apply_tile(
                _Grid(h[cr - 3 : cr + 4, cc - 3 : cc + 4].copy(), 100 + rep, cr - 3, cc - 3, (n, n))
            )
    free, roofed = statistics.median(times["free"]), statistics.median(times["roofed"])
    print(
        f"  PlannerCore tile + replan: goal free {free:.2f} ms, roofed {roofed:.2f} ms ({roofed / free:.1f}x)"
    )
    return {f"core_replan_goal_free_ms_{n}": free, f"core_replan_goal_roofed_ms_{n}": roofed}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (under a minute)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures to this JSON file")
    parser.add_argument("--reps", type=int, default=None, help="repetitions per figure (default 11, quick 5)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ahead", type=int, default=AHEAD, help="path cells from the drone to the change")
    args = parser.parse_args(argv)
    reps = args.reps or (5 if args.quick else 11)
    try:
        import pyastar2d  # type: ignore[import-not-found]  # deferred: the optional bench extra
    except ImportError:
        pyastar2d = None
        print("pyastar2d not installed: pyastar2d_ms_512 is left out", file=sys.stderr)

    warm_up()  # numba compile / cache load is not timed

    results: dict[str, float] = {}
    for n in args.sizes:
        results.update(bench_size(n, reps, args.seed, pyastar2d, args.ahead))
        results.update(bench_blocked_goal(n, reps, args.seed, args.ahead))
        if f"replan_7x7_ms_{n}" in results:
            suffix = "" if n == 512 else f"_{n}"
            results[f"replan_speedup_vs_astar{suffix}"] = (
                results[f"astar_scratch_ms_{n}"] / results[f"replan_7x7_ms_{n}"]
            )

    print(f"\n{'figure':<32}{'value':>12}")
    for key, value in results.items():
        unit = "x" if "speedup" in key else "ms"
        print(f"{key:<32}{value:>10.3f} {unit}")
    if "replan_speedup_vs_astar" in results:
        ok_speed = results["replan_speedup_vs_astar"] >= 10
        ok_time = results["replan_7x7_ms_512"] < 5
        yes = {True: "yes", False: "NO"}
        print(f"targets: speedup >= 10: {yes[ok_speed]}; replan_7x7_ms_512 < 5: {yes[ok_time]}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        config = {"reps": reps, "ahead_cells": args.ahead, "seed": args.seed}
        args.json.write_text(json.dumps({**results, "config": config}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
