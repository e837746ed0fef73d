"""``make demo``: one closed-loop episode over Zenoh with the shipped model, and a picture of it.

::

    python -m sim.demo                     # what `make demo` runs
    python -m sim.demo --style midrise_trees --altitude 15 --out runs/demo2 [--rerun]

Everything runs on this machine, nothing else is needed: the launcher (:mod:`services.launcher`) starts
a Zenoh router and the SLAM, mapper (with ``models/vgfnet_lite.onnx``) and planner services as separate
processes; the simulated drone (:mod:`sim.drone`) flies through a city of a held-out test style that the
model never saw, from a start to a goal, on a prior map with a share of wrong buildings. The episode is
chosen so that the prior alone would crash (flying on it blindly hits a building the prior lacks).

It prints whether the drone reached the goal and the map error near its track (prior and refined
against the truth), and writes ``<out>/demo.png``: the prior, the refined map (queried from the mapper
over ``vgf/<drone>/map/height``), the true map, and the planned and flown trajectories.

Without the trained model the demo says so and runs the mapper with a pass-through stand-in model
(the map stays the prior), so the rest of the loop can still be seen.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import sys
import time
from pathlib import Path

import numpy as np

from sim import city as simcity
from sim import episodes as E

log = logging.getLogger("vgf.demo")
ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MODEL = ROOT / "models" / "vgfnet_lite.onnx"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def pick_episode(city, altitude: float, disturb: float, seeds=range(40), dist_m=(120.0, 200.0)):
    """The first episode whose prior alone collides while the true map succeeds (else the first one)."""
    first = None
    for seed in seeds:
        try:
            ep = E.make_episode(city, seed, altitude, disturb, dist_m=dist_m)
        except E.EpisodeError:
            continue
        first = first or ep
        if E.run_episode(city, ep, E.PriorMethod()).outcome == "collision":
            if E.run_episode(city, ep, E.TrueMapMethod()).outcome == "success":
                return ep, True
    if first is None:
        raise E.EpisodeError("no episode found")
    return first, False


def stand_in_model(path: Path) -> Path:
    """A pass-through ONNX with the model contract (height_out = height_map): the map stays the prior."""
    import onnx
    from onnx import TensorProto, helper

    def vi(name, *shape):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["B", *shape])

    ins = [
        vi("image", 3, 224, 224),
        vi("height_map", 1, 20, 20),
        vi("known", 1, 20, 20),
        vi("keypoints", 50, 3),
        vi("kp_valid", 50),
        vi("offset_in", 3),
    ]
    outs = [vi("height_out", 1, 20, 20), vi("height_coarse", 1, 20, 20), vi("offset_out", 3)]
    nodes = [
        helper.make_node("Identity", ["height_map"], ["height_out"]),
        helper.make_node("Identity", ["height_map"], ["height_coarse"]),
        helper.make_node("Identity", ["offset_in"], ["offset_out"]),
    ]
    model = helper.make_model(
        helper.make_graph(nodes, "stand_in", ins, outs), opset_imports=[helper.make_opsetid("", 17)]
    )
    model.ir_version = 8
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


def track_l1(a: np.ndarray, truth: np.ndarray, traj_xy: np.ndarray, origin, res, radius_m: float) -> float:
    mask = E._cells_near(traj_xy, truth.shape, origin, res, radius_m)
    return E._l1(a, truth, mask)


def draw(
    path: Path, ep: E.Episode, refined: np.ndarray, traj: np.ndarray, plans: list, result: dict, title: str
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    H, W = ep.true_map.shape
    ext = (ep.origin[0], ep.origin[0] + W * ep.res, ep.origin[1], ep.origin[1] + H * ep.res)
    vmax = float(np.nanpercentile(ep.true_map, 99.5)) or 1.0
    fig, axes = plt.subplots(1, 4, figsize=(20, 5.6), constrained_layout=True)
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.6")
    pad = 60.0
    xs, ys = traj[:, 0], traj[:, 1]
    box = (
        min(xs.min(), ep.goal[0]) - pad,
        max(xs.max(), ep.goal[0]) + pad,
        min(ys.min(), ep.goal[1]) - pad,
        max(ys.max(), ep.goal[1]) + pad,
    )
    panels = [
        ("prior (what the drone starts with)", ep.prior),
        ("refined map (mapper, after the flight)", refined),
        ("true map", ep.true_map),
        ("planned (thin) and flown (red) paths on the true map", ep.true_map),
    ]
    blocked = ep.blocked_true()
    for ax, (name, grid) in zip(axes, panels):
        im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", extent=ext, cmap=cmap, vmin=0, vmax=vmax)
        ax.set_title(name, fontsize=10)
        ax.set_xlim(box[0], box[1])
        ax.set_ylim(box[2], box[3])
        ax.plot(*ep.start, "wo", ms=7, mec="k")
        ax.plot(*ep.goal, "w*", ms=13, mec="k")
    ax = axes[3]
    ax.contour(
        np.linspace(ext[0], ext[1], W),
        np.linspace(ext[2], ext[3], H),
        blocked.astype(float),
        [0.5],
        colors="white",
        linewidths=0.6,
    )
    for i, p in enumerate(plans):
        if len(p):
            ax.plot(p[:, 0], p[:, 1], "-", color="orange", lw=0.7, alpha=0.25 if i else 0.9)
    ax.plot(xs, ys, "r-", lw=2.0)
    fig.colorbar(im, ax=axes, shrink=0.8, label="height above ground (m)")
    fig.suptitle(title, fontsize=12)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def rerun_log(ep: E.Episode, refined: np.ndarray, traj: np.ndarray, plans: list) -> bool:
    try:
        import rerun as rr
    except ImportError:
        print("--rerun: rerun-sdk is not installed (pip install rerun-sdk); skipped")
        return False
    rr.init("vgf_demo", spawn=True)
    rr.log("map/prior", rr.DepthImage(ep.prior[::-1]))
    rr.log("map/refined", rr.DepthImage(np.nan_to_num(refined)[::-1]))
    rr.log("map/true", rr.DepthImage(ep.true_map[::-1]))
    rr.log("world/flown", rr.LineStrips3D([np.c_[traj[:, :2], np.full(len(traj), ep.altitude)]]))
    if plans:
        rr.log("world/planned", rr.LineStrips3D([np.asarray(p) for p in plans[-1:]]))
    return True


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--style", default="sprawl_blocks", choices=simcity.OUTDOOR_STYLES)
    p.add_argument("--city-seed", type=int, default=9003)
    p.add_argument("--altitude", type=float, default=20.0)
    p.add_argument("--disturb", type=float, default=0.3)
    p.add_argument("--model", default=str(DEFAULT_MODEL))
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--rate-hz", type=float, default=10.0)
    p.add_argument("--rerun", action="store_true", help="also log to Rerun (needs rerun-sdk)")
    p.add_argument("--log-level", default="WARNING")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from services.launcher import Launcher, LauncherConfig, LaunchError
    from services.maptools import query_map
    from sim.drone import LiveDrone, LiveDroneConfig

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = Path(args.model)
    stand_in = False
    if not model.is_file():
        print(
            f"NOTE: the shipped model {model} is not there (see models/MODEL_CARD.md for how it is made).\n"
            "      Running the loop with a pass-through stand-in model: the mapper keeps the prior, so\n"
            "      this run shows the system working, not VGF-Net's corrections.",
            flush=True,
        )
        try:
            model = stand_in_model(out / "stand_in.onnx")
        except ImportError:
            print(
                "demo: the stand-in needs the onnx package (pip install onnx), or put the model in models/",
                file=sys.stderr,
            )
            return 2
        stand_in = True
    t0 = time.perf_counter()
    city = simcity.generate(args.style, args.city_seed)
    ep, prior_crashes = pick_episode(city, args.altitude, args.disturb)
    print(
        f"city: {args.style} (test style, seed {args.city_seed}), {ep.true_map.shape[1] * ep.res:.0f} m; "
        f"flight altitude {ep.altitude:.0f} m; prior with {ep.prior_share:.0%} wrong cells"
    )
    print(
        f"episode: ({ep.start[0]:.0f}, {ep.start[1]:.0f}) -> goal ({ep.goal[0]:.0f}, {ep.goal[1]:.0f}); "
        f"shortest safe path {ep.shortest_m:.0f} m"
        + ("; flying on the prior alone would crash" if prior_crashes else "")
    )
    endpoint = free_endpoint()
    cfg = LauncherConfig(
        endpoint=endpoint,
        log_dir=str(out / "logs"),
        drone="d1",
        mapper=["--model", str(model)],
        planner=["--costmap.flight-altitude", f"{ep.altitude:g}"],
    )
    with Launcher(cfg) as launcher:
        try:
            launcher.start()
        except LaunchError as e:
            print(f"demo: the services did not start: {e}", file=sys.stderr)
            return 1
        print(
            f"services up on {endpoint} ({time.perf_counter() - t0:.0f} s); logs in {out / 'logs'}/",
            flush=True,
        )
        dcfg = LiveDroneConfig(
            drone="d1", connect=endpoint, altitude=ep.altitude, rate_hz=args.rate_hz, send_depth=False
        )
        with LiveDrone(dcfg, city=city, episode=ep) as drone:
            result = drone.fly()
            traj = np.asarray(drone.trajectory)
            plans = list(drone.paths)
            try:
                hm = query_map(launcher.session, "d1")
                refined = hm.heights
            except LookupError as e:
                print(f"demo: could not query the refined map: {e}", file=sys.stderr)
                refined = ep.prior.copy()
        status = launcher.status_table()
    radius = 40.0
    l1_prior = track_l1(ep.prior, ep.true_map, traj[:, :2], ep.origin, ep.res, radius)
    l1_refined = track_l1(refined, ep.true_map, traj[:, :2], ep.origin, ep.res, radius)
    ok = result["outcome"] == "success"
    print(status)
    print(f"\nresult: {'SUCCESS' if ok else result['outcome'].upper()} {result['reason']}".rstrip())
    print(
        f"flown {result['flown_m']:.0f} m (shortest {ep.shortest_m:.0f} m) in {result['frames']} frames, "
        f"{result['counters']['paths']} paths and {result['counters']['tiles']} map tiles received"
    )
    print(
        f"map error near the track (cells within {radius:.0f} m): prior {l1_prior:.2f} m -> refined "
        f"{l1_refined:.2f} m (mean |height - truth|)" + ("  [stand-in model]" if stand_in else "")
    )
    title = (
        f"{args.style}, {ep.altitude:.0f} m: {'success' if ok else result['outcome']}, map L1 near the track "
        f"{l1_prior:.1f} m (prior) -> {l1_refined:.1f} m (refined)"
        + (" - STAND-IN MODEL" if stand_in else "")
    )
    draw(out / "demo.png", ep, refined, traj, plans, result, title)
    summary = {
        "outcome": result["outcome"],
        "reason": result["reason"],
        "flown_m": result["flown_m"],
        "shortest_m": ep.shortest_m,
        "map_l1_prior_m": l1_prior,
        "map_l1_refined_m": l1_refined,
        "style": args.style,
        "city_seed": args.city_seed,
        "episode_seed": ep.seed,
        "altitude": ep.altitude,
        "model": str(model),
        "stand_in_model": stand_in,
        "counters": result["counters"],
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    (out / "demo.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {out / 'demo.png'} and {out / 'demo.json'}")
    if args.rerun:
        rerun_log(ep, refined, traj, plans)
    return 0  # the demo ran; its outcome is in the output (a failed start returns 1 above)


if __name__ == "__main__":
    raise SystemExit(main())
