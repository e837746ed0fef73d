"""Mapper batching benchmark: several drones' moments in one model call against one call each (issue 20).

    python bench/mapper_batch.py [--quick] [--paper] [--json PATH]

* ``model``: onnxruntime alone on contract-shaped inputs, milliseconds per moment (median call time /
  batch size; and the process CPU time per moment, all threads together) for batch sizes 1, 2, 4, 8
  and 16, with 1 and 2 intra-op threads, on the shipped lite model (``--paper``: also the ``paper``
  config, exported here with random weights by ``bench/mapper.py``'s ``model_for``; it needs torch).
* ``moment``: whole mapping moments (window cut and inputs, the model, view mask, write-back, carving,
  keypoint floor) of 8 drones, each on its own 256 x 256 map flying its own path, in-process: a round
  runs every drone once, one :meth:`Fuser.step` each (batch 1) or :func:`step_batch` of 2, 4 or all 8;
  the sizes take turns round by round so that a load change on a shared machine hits them alike.
  Figures: milliseconds per moment (the round's wall time / 8), moments per second, the speed-up over
  batch 1, and the mean time from the round's start to a drone's tile (a batch's tiles all once the
  batch is done, as the node publishes them): the latency a batch costs the drones in it.

Medians of wall-clock times; on a loaded machine rerun and compare within one run only.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script from anywhere: python bench/mapper_batch.py
    sys.path.insert(0, str(REPO))

from common.window import WindowSpec  # noqa: E402
from services.mapper.backends import OrtBackend, dummy_inputs  # noqa: E402
from services.mapper.fusion import Fuser, FusionParams, step_batch  # noqa: E402
from services.mapper.raycast import CameraView  # noqa: E402
from sim.render import camera_pose  # noqa: E402

SHIPPED_LITE = REPO / "models" / "vgfnet_lite.onnx"
RES = 2.0
BATCHES = (1, 2, 4, 8, 16)


def model_per_moment(path: Path, threads: int, calls: int) -> dict[str, dict[int, float]]:
    """``{"wall": {batch: median ms per moment}, "cpu": {batch: process CPU ms per moment}}`` of
    onnxruntime alone (CPU: all threads together, the mean over the calls). Each batch size runs in
    blocks of consecutive calls (warm caches, as in a mapper whose batches keep their size), and the
    blocks take turns, three rounds, so that a load change on a shared machine hits the sizes alike."""
    be = OrtBackend(path, threads=threads)
    n, w = be.n_keypoints or 50, be.window or 20
    feeds = {b: dummy_inputs(n, w, batch=b, depth=be.uses_depth) for b in BATCHES}
    wall: dict[int, list[float]] = {b: [] for b in BATCHES}
    cpu: dict[int, float] = dict.fromkeys(BATCHES, 0.0)
    for r in range(3):
        for b, x in feeds.items() if r % 2 == 0 else reversed(feeds.items()):
            for k in range(2 + max(3, calls // (3 * b))):
                c, t = time.process_time(), time.perf_counter()
                be.step(x)
                if k >= 2:  # two warm-up calls per block
                    wall[b].append((time.perf_counter() - t) * 1e3 / b)
                    cpu[b] += (time.process_time() - c) * 1e3 / b
    be.close()
    return {
        "wall": {b: float(np.median(v)) for b, v in wall.items()},
        "cpu": {b: cpu[b] / len(wall[b]) for b in BATCHES},
    }


def drones(n_drones: int, n_keypoints: int, window: int, steps: int):
    """Per drone: a fuser on its own map and its flight (``(pose, image, keypoints, sigmas, view)``)."""
    from mapper import INTR, flight, scene  # deferred: bench/mapper.py, the scene of the mapper bench

    out = []
    for d in range(n_drones):
        gmap, image, rng = scene(d)
        fuser = Fuser(gmap, FusionParams(window=WindowSpec(window, RES)), n_keypoints)
        moments = []
        for pose, pts, sig in flight(rng, steps):
            view = CameraView(camera_pose(pose[0], pose[1], 20.0, pose[2], np.deg2rad(30.0)), INTR, 224, 224)
            moments.append((pose, image, pts, sig, view))
        out.append((fuser, moments))
    return out


def whole_moments(path: Path, threads: int, rounds: int, n_drones: int = 8) -> dict[int, dict[str, float]]:
    """8 drones' moments in batches of 1 (one :meth:`Fuser.step` each), 2, 4 and 8 (module docstring):
    ``{batch: figures}``."""
    be = OrtBackend(path, threads=threads)
    n, w = be.n_keypoints or 50, be.window or 20
    sizes = (1, 2, 4, 8)
    fleets = {k: drones(n_drones, n, w, rounds + 2) for k in sizes}
    per: dict[int, list[float]] = {k: [] for k in sizes}
    lat: dict[int, list[float]] = {k: [] for k in sizes}
    for r in range(rounds + 2):
        for k in sizes if r % 2 == 0 else reversed(sizes):
            t = time.perf_counter()
            done: list[float] = []
            fleet = fleets[k]
            for j in range(0, n_drones, k):
                chunk = fleet[j : j + k]
                if k == 1:
                    fuser, ms = chunk[0]
                    pose, image, pts, sig, view = ms[r]
                    fuser.step(be, pose, image, pts, sig, view=view)
                else:
                    preps = []
                    for fuser, ms in chunk:
                        pose, image, pts, sig, view = ms[r]
                        preps.append(fuser.begin(pose, image, pts, sig, view=view))
                    step_batch(be, preps)
                # the node publishes a batch's tiles once the batch is done
                done += [(time.perf_counter() - t) * 1e3] * len(chunk)
            if r >= 2:
                per[k].append(done[-1] / n_drones)
                lat[k].append(float(np.mean(done)))
    be.close()
    out = {}
    for k in sizes:
        ms = float(np.median(per[k]))
        out[k] = {
            "ms_per_moment": ms,
            "moments_per_s": 1e3 / ms,
            "speedup": float(np.median(per[1])) / ms,
            "mean_to_tile_ms": float(np.median(lat[k])),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer calls (well under a minute)")
    parser.add_argument("--paper", action="store_true", help="also the paper config (exported here; torch)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures to this JSON file")
    args = parser.parse_args(argv)
    calls, rounds = (64, 10) if args.quick else (320, 30)
    res: dict[str, dict] = {"model": {}, "moment": {}}
    models = {"lite": SHIPPED_LITE}
    tmp = tempfile.TemporaryDirectory()
    if args.paper:
        from mapper import model_for  # deferred: bench/mapper.py (imports torch)

        models["paper"] = model_for("paper", Path(tmp.name))[1]
    for name, path in models.items():
        for threads in (1, 2):
            per = model_per_moment(path, threads, calls if name == "lite" else calls // 4)
            res["model"][f"{name}_t{threads}"] = per
            print(
                f"model {name} threads {threads}, ms/moment wall (cpu): "
                + ", ".join(f"b{b} {v:.2f} ({per['cpu'][b]:.2f})" for b, v in per["wall"].items())
            )
    for threads in (1, 2):
        m = whole_moments(SHIPPED_LITE, threads, rounds)
        res["moment"][f"lite_t{threads}"] = m
        for k, f in m.items():
            print(
                f"moment lite threads {threads}, 8 drones in batches of {k}: "
                f"{f['ms_per_moment']:.2f} ms/moment ({f['moments_per_s']:.0f}/s, x{f['speedup']:.2f}), "
                f"mean round start to tile {f['mean_to_tile_ms']:.1f} ms"
            )
    tmp.cleanup()
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
