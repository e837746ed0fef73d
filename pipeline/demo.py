"""``make demo``: one closed-loop episode over Zenoh with the shipped model, and a picture of it.

::

    python -m pipeline.demo                     # what `make demo` runs
    python -m pipeline.demo --style midrise_trees --altitude 15 --out runs/demo2 [--rerun FILE.rrd|spawn]
    python -m pipeline.demo --help                # every option (also from a file: --config demo.toml)

Everything runs on this machine, nothing else is needed: the launcher (:mod:`services.launcher`) starts
a Zenoh router and the SLAM, mapper (with ``models/vgfnet_lite.onnx``) and planner services as separate
processes; the simulated drone (:mod:`pipeline.drone`) flies through a city of a held-out test style that the
model never saw, from a start to a goal, on a prior map with a share of wrong buildings. The episode is
chosen so that the prior alone would crash (flying on it blindly hits a building the prior lacks).

It prints whether the drone reached the goal and the map error near its track (prior and refined
against the truth), and writes ``<out>/demo.png``: the prior, the refined map (queried from the mapper
over ``vgf/<drone>/map/height``), the true map, and the planned and flown trajectories. With
``--rerun runs/demo/flight.rrd`` the flight is also logged live with ``vgf view`` (:mod:`services.view`:
camera, keypoints, the map as it is refined, poses, paths; plus the true map), to the file or, with
``--rerun spawn``, to a Rerun viewer (needs rerun-sdk: ``pip install -e '.[view]'``).

Without the trained model the demo says so and runs the mapper with a pass-through stand-in model
(the map stays the prior), so the rest of the loop can still be seen.
"""

from __future__ import annotations

import json
import logging
import socket
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.configcli import parse_config
from pipeline.drone import LiveDrone, LiveDroneConfig, drone_runtime
from pipeline.episodes import Episode, EpisodeError, make_episode
from pipeline.methods import PriorMethod, TrueMapMethod
from pipeline.runner import run_episode, track_l1
from services.launcher import Launcher, LauncherConfig, LaunchError
from services.mapper.config import DEFAULT_MODEL
from services.maptools import query_map
from sim import city as simcity

log = logging.getLogger("vgf.demo")
ROOT = Path(__file__).resolve().parents[1]

EXIT_HELP = (
    "exit status: 0 the drone reached the goal; 1 it did not, or the refined map could not be queried; "
    "2 the services did not start or the demo could not be set up"
)


@dataclass
class DemoConfig:
    """``python -m pipeline.demo``: one closed-loop episode over Zenoh with the shipped model."""

    style: str = "sprawl_blocks"
    """City style, one of the outdoor styles (sim.city.OUTDOOR_STYLES)."""
    city_seed: int = 9003
    """Seed of the generated city."""
    altitude: float = 20.0
    """Flight altitude, metres (10-30)."""
    disturb: float = 0.3
    """Share of wrong cells in the prior."""
    model: str = str(DEFAULT_MODEL)
    """ONNX model of the mapper; a missing file runs a pass-through stand-in (the map stays the prior)."""
    out: str = "runs/demo"
    """Folder for demo.png, demo.json and the services' logs."""
    rate_hz: float = 10.0
    """Frames per second of the simulated drone."""
    rerun: str = ""
    """Log the flight live to Rerun with vgf view (services.view, needs rerun-sdk): an .rrd file to
    write, or "spawn" to open a viewer; empty: none."""
    log_level: str = "WARNING"
    """Python logging level."""

    def __post_init__(self) -> None:
        if self.rerun and self.rerun != "spawn" and not self.rerun.endswith(".rrd"):
            raise ValueError(f"rerun: an .rrd file or 'spawn', got {self.rerun!r}")
        if self.style not in simcity.OUTDOOR_STYLES:
            raise ValueError(f"style: {self.style!r} is not one of {list(simcity.OUTDOOR_STYLES)}")


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def pick_episode(city, altitude: float, disturb: float, seeds=range(40), dist_m=(120.0, 200.0)):
    """The first episode whose prior alone collides while the true map succeeds (else the first one)."""
    first = None
    for seed in seeds:
        try:
            ep = make_episode(city, seed, altitude, disturb, dist_m=dist_m)
        except EpisodeError:
            continue
        first = first or ep
        if run_episode(city, ep, PriorMethod()).outcome == "collision":
            if run_episode(city, ep, TrueMapMethod()).outcome == "success":
                return ep, True
    if first is None:
        raise EpisodeError("no episode found")
    return first, False


def stand_in_model(path: Path) -> Path:
    """A pass-through ONNX with the model contract (height_out = height_map): the map stays the prior."""
    import onnx  # deferred: optional (the demo says so and stops when it is missing)
    from onnx import TensorProto, helper  # deferred: as above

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


def draw(
    path: Path, ep: Episode, refined: np.ndarray, traj: np.ndarray, plans: list, result: dict, title: str
) -> None:
    import matplotlib  # deferred: heavy, and only the picture needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: after the Agg backend is chosen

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


def start_view(cfg: DemoConfig, endpoint: str):
    """``vgf view d1`` on the demo's router (:class:`services.view.LiveView`) for ``--rerun``, or None
    (no ``--rerun``, no rerun-sdk, or a view that could not start: said, the demo goes on)."""
    if not cfg.rerun:
        return None
    try:
        from services.view import LiveView, ViewConfig  # deferred: rerun-sdk is optional, only with --rerun
    except ImportError as e:
        print(f"--rerun: {e} (pip install -e '.[view]'); the flight is not logged to Rerun")
        return None
    spawn = cfg.rerun == "spawn"
    view = LiveView(ViewConfig(drone="d1", connect=endpoint, spawn=spawn, save="" if spawn else cfg.rerun))
    try:
        view.start()
    except Exception as e:  # noqa: BLE001 - no viewer to spawn, an unwritable file: the demo goes on
        print(f"--rerun: the view did not start ({type(e).__name__}: {e}); the flight is not logged")
        view.stop()
        return None
    print(f"logging the flight to Rerun: {cfg.rerun}", flush=True)
    return view


def stop_view(view, ep: Episode, rerun: str) -> None:
    """Add the true map (static, ``world/true_map``) for comparison, close the recording, say so."""
    from services.view.live import summary  # deferred: rerun-sdk is optional, only with --rerun

    try:
        view.log_height_map("world/true_map", ep.true_map, ep.origin, ep.res)
    except Exception as e:  # noqa: BLE001 - the recording is for the reader, not the verdict
        print(f"--rerun: the true map was not logged: {type(e).__name__}: {e}")
    print(summary("d1", view.stop(), "" if rerun == "spawn" else rerun), flush=True)


EXIT_SUCCESS = 0
"""The drone reached the goal and the refined map was queried from the mapper."""
EXIT_FAILED = 1
"""The run failed: the drone did not reach the goal (collision, timeout, no path, an error in the
flight), or it did but the refined map could not be queried from the mapper at the end."""
EXIT_SETUP = 2
"""The services did not start, or the demo could not be set up (no model, no episode, no subscribers)."""

SETUP_OUTCOMES = frozenset({"not_started", "no_services"})
"""Outcomes that mean the loop never ran: ``not_started`` (the demo could not start the services or
set itself up) and ``no_services`` (:meth:`pipeline.drone.LiveDrone.fly`: no subscriber for its frames,
priors or goals)."""


def exit_code(outcome: str, map_ok: bool = True) -> int:
    """The exit status of ``python -m pipeline.demo`` for a flight ``outcome`` and the map query.

    ``success`` with the map queried is :data:`EXIT_SUCCESS`; an outcome in :data:`SETUP_OUTCOMES` is
    :data:`EXIT_SETUP`; everything else (``collision``, ``timeout``, ``no_path``, ``stopped``, ``error``,
    an unknown outcome, or ``success`` without the refined map) is :data:`EXIT_FAILED`.
    """
    if outcome in SETUP_OUTCOMES:
        return EXIT_SETUP
    if outcome == "success" and map_ok:
        return EXIT_SUCCESS
    return EXIT_FAILED


def verdict(outcome: str, reason: str, map_error: str | None) -> str:
    """The last line of the demo: the outcome, why, and whether the run counts as a failure."""
    rc = exit_code(outcome, map_error is None)
    if rc == EXIT_SUCCESS:
        return "demo: SUCCESS, the drone reached the goal (exit 0)"
    why = []
    if outcome != "success":
        why.append(f"the drone did not reach the goal: {outcome}" + (f" ({reason})" if reason else ""))
    if map_error is not None:
        why.append(f"the refined map could not be queried: {map_error}")
    kind = "setup failed" if rc == EXIT_SETUP else "FAILED"
    return f"demo: {kind}, {'; '.join(why)} (exit {rc})"


def _no_flight(outcome: str, reason: str) -> dict:
    """A ``LiveDrone.fly``-shaped result for a run that did not fly."""
    return {"outcome": outcome, "reason": reason, "frames": 0, "flown_m": 0.0, "counters": {}}


def query_refined(session, ep: Episode) -> tuple[np.ndarray | None, str | None]:
    """The mapper's map of ``d1`` (``vgf/d1/map/height``) as ``(heights, None)``, or ``(None, why not)``."""
    try:
        hm = query_map(session, "d1")
    except Exception as e:  # noqa: BLE001 - LookupError (no reply) or anything else: the map is not there
        return None, str(e) if isinstance(e, LookupError) else f"{type(e).__name__}: {e}"
    if hm.heights.shape != ep.prior.shape:
        return None, f"the mapper's map is {hm.heights.shape}, the prior {ep.prior.shape}"
    return hm.heights, None


def fly_live(cfg: DemoConfig, city, ep: Episode, model: Path, out: Path, t0: float):
    """Start the services, fly the episode, query the refined map.

    Returns ``(result, trajectory, plans, refined or None, map_error or None, status table)``; never
    raises for a failure of the services or of the flight (that is in ``result``), only for Ctrl-C.
    """
    endpoint = free_endpoint()
    launch = LauncherConfig(
        endpoint=endpoint,
        log_dir=str(out / "logs"),
        drone="d1",
        mapper=["--model", str(model)],
        planner=["--costmap.flight-altitude", f"{ep.altitude:g}"],
    )
    traj: list = []
    plans: list = []
    refined = None
    map_error: str | None = None
    status = ""
    with Launcher(launch) as launcher:
        try:
            launcher.start()
        except LaunchError as e:
            print(f"demo: the services did not start: {e}", file=sys.stderr)
            return _no_flight("not_started", f"the services did not start: {e}"), traj, plans, None, None, ""
        print(
            f"services up on {endpoint} ({time.perf_counter() - t0:.0f} s); logs in {out / 'logs'}/",
            flush=True,
        )
        dcfg = LiveDroneConfig(
            runtime=drone_runtime("d1", endpoint), altitude=ep.altitude, rate_hz=cfg.rate_hz, send_depth=False
        )
        drone = None
        view = start_view(cfg, endpoint)
        try:
            try:
                with LiveDrone(dcfg, city=city, episode=ep) as drone:
                    try:
                        result = drone.fly()
                    finally:
                        traj = list(drone.trajectory)
                        plans = list(drone.paths)
            except Exception as e:  # noqa: BLE001 - a crash of the flight is an outcome, with its traceback
                traceback.print_exc()
                counters = dict(drone.counters) if drone is not None else {}
                result = _no_flight("error", f"{type(e).__name__}: {e}")
                result |= {"frames": counters.get("frames", 0), "counters": counters}
            if result["outcome"] in SETUP_OUTCOMES:
                map_error = None  # the loop never ran: the setup failure says it all
            else:
                refined, map_error = query_refined(launcher.session, ep)
        finally:
            if view is not None:  # (also on Ctrl-C: the recording is closed complete)
                stop_view(view, ep, cfg.rerun)
        try:
            status = launcher.status_table()
        except Exception as e:  # noqa: BLE001 - the status is for the reader, not the verdict
            status = f"(no status table: {type(e).__name__}: {e})"
    return result, traj, plans, refined, map_error, status


def write_summary(out: Path, summary: dict) -> None:
    (out / "demo.json").write_text(json.dumps(summary, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(
        DemoConfig,
        argv,
        prog="python -m pipeline.demo",
        description=__doc__.split("\n\n")[0] + " " + EXIT_HELP,
    )
    logging.basicConfig(level=cfg.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    base = {"style": cfg.style, "city_seed": cfg.city_seed, "altitude": cfg.altitude}
    city = simcity.generate(cfg.style, cfg.city_seed)
    try:
        ep, prior_crashes = pick_episode(city, cfg.altitude, cfg.disturb)
    except EpisodeError as e:
        reason = f"no episode in {cfg.style} seed {cfg.city_seed} at {cfg.altitude:g} m: {e}"
        write_summary(out, {"outcome": "not_started", "reason": reason, **base})
        print(verdict("not_started", reason, None), file=sys.stderr)
        return EXIT_SETUP
    print(
        f"city: {cfg.style} (test style, seed {cfg.city_seed}), {ep.true_map.shape[1] * ep.res:.0f} m; "
        f"flight altitude {ep.altitude:.0f} m; prior with {ep.prior_share:.0%} wrong cells"
    )
    print(
        f"episode: ({ep.start[0]:.0f}, {ep.start[1]:.0f}) -> goal ({ep.goal[0]:.0f}, {ep.goal[1]:.0f}); "
        f"shortest safe path {ep.shortest_m:.0f} m"
        + ("; flying on the prior alone would crash" if prior_crashes else ""),
        flush=True,
    )

    model = Path(cfg.model)
    stand_in = False
    result = None
    if not model.is_file():
        print(
            f"NOTE: the shipped model {model} is not there (see models/MODEL_CARD.md for how it is made).\n"
            "      Running the loop with a pass-through stand-in model: the mapper keeps the prior, so\n"
            "      this run shows the system working, not VGF-Net's corrections.",
            flush=True,
        )
        try:
            model = stand_in_model(out / "stand_in.onnx")
            stand_in = True
        except ImportError:
            print(
                "demo: the stand-in needs the onnx package (pip install onnx), or put the model in models/",
                file=sys.stderr,
            )
            result = _no_flight("not_started", f"no model at {model} and no onnx package for the stand-in")
    traj: list = []
    plans: list = []
    refined = None
    map_error = None
    status = ""
    if result is None:
        result, traj, plans, refined, map_error, status = fly_live(cfg, city, ep, model, out, t0)

    outcome, reason = result["outcome"], result["reason"]
    counters = result.get("counters", {})
    rc = exit_code(outcome, map_error is None)
    traj_a = np.asarray(traj, dtype=np.float64)
    if traj_a.ndim != 2 or len(traj_a) == 0:  # nothing flown: the map error and the picture use the start
        traj_a = np.array([[ep.start[0], ep.start[1], 0.0]])
    radius = 40.0
    l1_prior = track_l1(ep.prior, ep.true_map, traj_a, ep.origin, ep.res, radius)
    l1_refined = (
        None if refined is None else track_l1(refined, ep.true_map, traj_a, ep.origin, ep.res, radius)
    )
    if status:
        print(status)
    print(f"\nresult: {'SUCCESS' if outcome == 'success' else outcome.upper()} {reason}".rstrip())
    print(
        f"flown {result['flown_m']:.0f} m (shortest {ep.shortest_m:.0f} m) in {result['frames']} frames, "
        f"{counters.get('paths', 0)} paths and {counters.get('tiles', 0)} map tiles received"
    )
    if l1_refined is not None:
        print(
            f"map error near the track (cells within {radius:.0f} m): prior {l1_prior:.2f} m -> refined "
            f"{l1_refined:.2f} m (mean |height - truth|)" + ("  [stand-in model]" if stand_in else "")
        )
    else:
        print(
            f"map error near the track (cells within {radius:.0f} m): prior {l1_prior:.2f} m -> refined: "
            f"none ({map_error or 'the loop did not run'}); the picture shows the prior in its place"
        )
    title = (
        f"{cfg.style}, {ep.altitude:.0f} m: {'success' if outcome == 'success' else outcome}, "
        + (
            f"map L1 near the track {l1_prior:.1f} m (prior) -> {l1_refined:.1f} m (refined)"
            if l1_refined is not None
            else "NO REFINED MAP (prior shown)"
        )
        + (" - STAND-IN MODEL" if stand_in else "")
    )
    draw(out / "demo.png", ep, ep.prior.copy() if refined is None else refined, traj_a, plans, result, title)
    summary = {
        "outcome": outcome,
        "reason": reason,
        "exit_code": rc,
        "map_queried": refined is not None,
        "map_error": map_error,
        "flown_m": result["flown_m"],
        "shortest_m": ep.shortest_m,
        "map_l1_prior_m": l1_prior,
        "map_l1_refined_m": l1_refined,
        **base,
        "episode_seed": ep.seed,
        "altitude": ep.altitude,
        "model": str(model),
        "stand_in_model": stand_in,
        "counters": counters,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    write_summary(out, summary)
    print(f"wrote {out / 'demo.png'} and {out / 'demo.json'}")
    print(verdict(outcome, reason, map_error), file=sys.stdout if rc == EXIT_SUCCESS else sys.stderr)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
