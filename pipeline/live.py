"""Navigation episodes flown live: the real services as processes over Zenoh, and the simulated drone.

:func:`fly_live` flies the same :class:`pipeline.episodes.Episode` s as the in-process run
(:func:`pipeline.runner.run_episode`), but through what users run: a Zenoh router, the SLAM service, the
mapper with an ONNX model and the planner, each its own process (started by
:class:`services.launcher.Launcher` as ``vgf up`` does), and :class:`pipeline.drone.LiveDrone` rendering
JPEG frames at a set rate and following the published paths. ``python -m pipeline.navigate --live`` uses it.

How the processes are shared between episodes (measured on the 2-core dev machine: router + mapper +
planner start in about 4.6 s, one SLAM process in about 0.4 s):

* The planner's flight altitude is per process (``--costmap.flight-altitude``; a Goal's ``z`` does not
  set it), so the episodes are grouped by altitude (and indoor / outdoor mode) and each group gets its
  own stack: router, mapper and planner (groups of more than ``LiveConfig.drones_per_stack`` episodes
  are split, since a mapper keeps every drone's map and serves at most ``--max-drones``).
* The SLAM service serves one drone id per process (``--runtime.drone-id``), and every episode flies
  with its own drone id (``e<index>``, the episode's index in the list), so each episode starts its
  own SLAM process on the group's router and stops it afterwards (a fresh tracker, no state carried
  over; cheaper than a stack per episode).

The keypoints are the SLAM service's (``RunConfig(keypoints="slam")`` is the in-process counterpart),
and the mapper fuses every frame pair it keeps up with, not one moment every ``RunConfig.sub`` frames.

Outcomes: the drone's (``success``, ``collision``, ``timeout``, ``no_path`` when no path ever arrived),
plus ``no_path`` when the planner's newest plan has been ``no-path`` for ``LiveConfig.no_path_frames``
frames (the in-process rule, ``RunConfig.no_path_patience`` moments of ``sub`` frames: the flight is
stopped then instead of hovering to the step budget), and ``error`` when the services or the drone
failed (the reason says what; such an episode counts as flown and not successful).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.configcli import run_command
from pipeline.demo import stand_in_model
from pipeline.drone import LiveDrone, LiveDroneConfig, drone_runtime
from pipeline.episodes import Episode
from pipeline.methods import find_model
from pipeline.runner import OUTCOMES, track_l1
from services.launcher import Launcher, LauncherConfig, LaunchError
from services.mapper.fusion import FusionParams
from services.maptools import query_map

log = logging.getLogger("vgf.pipeline.live")

LIVE_METHODS = ("vgf_rgb", "vgf_rgbd", "prior")
"""Methods of :data:`pipeline.methods.METHODS` that fly live: the shipped RGB and RGB-D models, and
``prior`` as the mapper with a pass-through model (:func:`pipeline.demo.stand_in_model`)."""
KEYPOINTS = "slam service"
"""What the ``keypoints`` column of a live row says."""


def live_name(method: str) -> str:
    """The table name of a live method: ``vgf_rgb (live)``. ``prior`` flies with the pass-through model,
    but the mapper still carves free space along the SLAM keypoints' rays and raises cells to the
    keypoint floor, so it is not the prior alone: ``prior+carve (live)``."""
    return ("prior+carve" if method == "prior" else method) + " (live)"


@dataclass
class LiveConfig:
    """How :func:`fly_live` runs the services and the drone."""

    method: str = "vgf_rgb"
    """One of :data:`LIVE_METHODS`."""
    model: str = ""
    """ONNX file for the mapper; empty = the shipped model of the method in ``models_dir``
    (``prior``: a pass-through model written to ``out_dir``)."""
    models_dir: str = "models"
    out_dir: str = "runs/live"
    """Logs of every process go to ``<out_dir>/logs/`` (one file per service, appended)."""
    rate_hz: float = 10.0
    """Frames (and drone steps) per second of the simulated drone."""
    costmap: dict = field(default_factory=dict)
    """Overrides of :class:`services.planner.costmap.CostmapConfig` fields, as in-process (navigate's
    ``--costmap``); passed to the planner as ``--costmap.<field>``."""
    standoff_m: float | None = None
    """The planner's standoff band (None: its default), as ``make_episode(standoff_m=...)``."""
    fusion: FusionParams = field(default_factory=FusionParams)
    """The mapper's fusion, as in-process (passed as ``--fusion.<field>``; the window is the model's)."""
    mapper_args: list[str] = field(default_factory=list)
    """Extra ``vgf mapper`` options."""
    slam_args: list[str] = field(default_factory=list)
    """Extra ``vgf slam`` options."""
    planner_args: list[str] = field(default_factory=list)
    """Extra ``vgf planner`` options."""
    ready_timeout_s: float = 120.0
    """How long to wait for each process to come alive."""
    wait_s: float = 60.0
    """How long the drone waits for subscribers and for the first path."""
    no_path_frames: int = 96
    """Stop a flight as ``no_path`` when the newest plan has been no-path this many frames (the
    in-process patience: 12 moments of 8 frames); 0 = hover until the step budget."""
    drones_per_stack: int = 48
    """Most episodes flown on one stack (a mapper keeps the map of every drone it has seen)."""
    map_radius_m: float = 40.0
    """Cells within this distance of the flown track count for ``map_l1_m`` (the in-process runs use
    the model window's side, 20 cells of 2 m)."""

    def __post_init__(self) -> None:
        if self.method not in LIVE_METHODS:
            raise ValueError(f"LiveConfig.method: {self.method!r} does not fly live; one of {LIVE_METHODS}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"LiveConfig.rate_hz must be > 0, got {self.rate_hz}")
        if self.drones_per_stack < 1:
            raise ValueError(f"LiveConfig.drones_per_stack must be >= 1, got {self.drones_per_stack}")


# --- commands ----------------------------------------------------------------------------------------


def _dotted(group: str, name: str, value: object) -> list[str]:
    """``value`` as the dotted option of a nested config field (``--costmap.margin-m 1.5``; a bool is
    ``--group.name`` / ``--no-group.name``)."""
    opt = f"{group}.{name.replace('_', '-')}"
    if isinstance(value, bool):
        return [f"--{opt}" if value else f"--no-{opt}"]
    return [f"--{opt}", str(value)]


def mapper_options(cfg: LiveConfig, model: Path) -> list[str]:
    """``vgf mapper`` options: the model and the fusion fields away from their defaults
    (``--fusion.<field>``; the window is the model's)."""
    default = FusionParams()
    argv = ["--model", str(model)]
    for f in sorted(dataclasses.fields(FusionParams), key=lambda f: f.name):
        k, v = f.name, getattr(cfg.fusion, f.name)
        if k != "window" and v != getattr(default, k):
            argv += _dotted("fusion", k, v)
    return argv + list(cfg.mapper_args)


def planner_options(cfg: LiveConfig, altitude: float, indoor: bool) -> list[str]:
    """``vgf planner`` options: mode, flight altitude, standoff and the cost map overrides."""
    argv = ["--costmap.mode", "indoor" if indoor else "outdoor", "--costmap.flight-altitude", f"{altitude:g}"]
    if cfg.standoff_m is not None:
        argv += ["--costmap.standoff-m", f"{cfg.standoff_m:g}"]
    for k, v in sorted(cfg.costmap.items()):
        argv += _dotted("costmap", k, v)
    return argv + list(cfg.planner_args)


def resolve_model(cfg: LiveConfig) -> Path:
    """The mapper's ONNX file for ``cfg.method`` (FileNotFoundError when it is missing)."""
    if cfg.method == "prior":
        if cfg.model:
            return Path(cfg.model)
        return stand_in_model(Path(cfg.out_dir) / "pass_through.onnx")
    path = Path(cfg.model) if cfg.model else find_model(cfg.models_dir, depth=cfg.method == "vgf_rgbd")
    if path is None or not path.is_file():
        raise FileNotFoundError(f"{cfg.method}: no ONNX model ({cfg.model or cfg.models_dir})")
    return path


def free_endpoint() -> str:
    """``tcp/127.0.0.1:<port>`` of a port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def groups_of(episodes: list[Episode], per_stack: int) -> list[list[int]]:
    """Indices of the episodes, grouped by (indoor, altitude) and split into at most ``per_stack`` each;
    in a group the episodes of one city come together."""
    by: dict[tuple[bool, float], list[int]] = {}
    for i, ep in enumerate(episodes):
        by.setdefault((bool(ep.indoor), float(ep.altitude)), []).append(i)
    out = []
    for key in sorted(by):
        idx = sorted(by[key], key=lambda i: (episodes[i].style, episodes[i].city_seed, i))
        out += [idx[k : k + per_stack] for k in range(0, len(idx), per_stack)]
    return out


# --- one episode -------------------------------------------------------------------------------------


class _NoPathWatch:
    """Sets ``stop`` when the drone's newest Path has not been ``ok`` for ``frames`` frames (a Path with
    status ``unchanged`` says the previous one still holds). Reads ``LiveDrone.path_log``, whose entries
    are ``(arrival, plan_seq, map_version, status, ...)``."""

    def __init__(self, drone, frames: int) -> None:
        self.drone = drone
        self.frames = frames
        self.stop = threading.Event()
        self.fired = False
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="live-no-path-watch", daemon=True)

    def __enter__(self) -> _NoPathWatch:
        if self.frames > 0:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def _loop(self) -> None:
        seen, since = 0, None
        while not self._done.wait(0.05):
            try:
                with self.drone._lock:
                    plans = list(self.drone.path_log[seen:])
                frames = int(self.drone.counters["frames"])
            except (AttributeError, KeyError, TypeError):
                return  # a LiveDrone without these: no watch
            for entry in plans:
                seen += 1
                status = entry[3] if isinstance(entry, tuple) and len(entry) > 3 else "ok"
                if status == "ok":
                    since = None
                elif status != "unchanged" and since is None:  # "unchanged": the last plan holds
                    since = frames  # no-path (or replanning): the drone hovers
            if since is not None and frames - since >= self.frames:
                self.fired = True
                self.stop.set()
                return


def _track_l1(grid: np.ndarray, ep: Episode, traj: np.ndarray, radius_m: float) -> float:
    return track_l1(grid, ep.true_map, traj, ep.origin, ep.res, radius_m)


def episode_row(method: str, ep: Episode) -> dict:
    """The keys every row of an episode has (navigate's row format), before the flight."""
    return {
        "method": live_name(method),
        "style": ep.style,
        "altitude": ep.altitude,
        "seed": ep.seed,
        "outcome": "error",
        "reason": "",
        "frames": 0,
        "flown_m": 0.0,
        "shortest_m": ep.shortest_m,
        "map_l1_m": 0.0,
        "prior_l1_m": 0.0,
        "city_seed": ep.city_seed,
        "prior_share": round(ep.prior_share, 4),
        "wall_s": 0.0,
        "keypoints": KEYPOINTS,
    }


def fly_one(launcher, endpoint: str, drone_id: str, city, ep: Episode, cfg: LiveConfig) -> dict:
    """Fly one episode on a running router + mapper + planner, with its own SLAM process."""
    row = episode_row(cfg.method, ep)
    row["drone"] = drone_id
    t0 = time.perf_counter()
    slam = Launcher(
        LauncherConfig(
            router=False,
            endpoint=endpoint,
            drone=drone_id,
            services=["slam"],
            slam=list(cfg.slam_args),
            log_dir=str(Path(cfg.out_dir) / "logs"),
            ready_timeout_s=cfg.ready_timeout_s,
        )
    )
    try:
        slam.start()
        # the liveliness token comes before the subscription: wait for the node's "ready" line
        ready = f"ready vgf/status/slam/slam-{drone_id}"
        deadline = time.monotonic() + 10.0
        while ready not in slam.children["slam"].log_tail(4000) and time.monotonic() < deadline:
            time.sleep(0.02)
        dcfg = LiveDroneConfig(
            runtime=drone_runtime(drone_id, endpoint),
            style=ep.style,
            city_seed=ep.city_seed,
            episode_seed=ep.seed,
            altitude=ep.altitude,
            rate_hz=cfg.rate_hz,
            send_depth=cfg.method == "vgf_rgbd",
            wait_s=cfg.wait_s,
        )
        row["setup_s"] = round(time.perf_counter() - t0, 2)
        t1 = time.perf_counter()
        with LiveDrone(dcfg, city=city, episode=ep) as drone:
            with _NoPathWatch(drone, cfg.no_path_frames) as watch:
                result = drone.fly(stop=watch.stop)
            traj = np.asarray(getattr(drone, "trajectory", []), np.float64).reshape(-1, 3)
            row["wall_s"] = round(time.perf_counter() - t1, 2)
            try:
                refined = query_map(launcher.session, drone_id).heights
                row["map_l1_m"] = _track_l1(refined, ep, traj, cfg.map_radius_m)
            except (LookupError, ValueError) as e:
                log.warning("%s: no refined map: %s", drone_id, e)
                row["map_l1_m"] = float("nan")
            row["prior_l1_m"] = _track_l1(ep.prior, ep, traj, cfg.map_radius_m)
        outcome, reason = result["outcome"], result.get("reason", "")
        if outcome == "stopped" and watch.fired:
            outcome, reason = "no_path", f"no path for {cfg.no_path_frames} frames"
        elif outcome not in OUTCOMES:
            outcome, reason = "error", f"{outcome}: {reason}"
        row.update(
            outcome=outcome,
            reason=reason,
            frames=int(result.get("frames", 0)),
            flown_m=float(result.get("flown_m", 0.0)),
            shortest_m=float(result.get("shortest_m", ep.shortest_m)),
        )
        c = result.get("counters", {})
        for k in ("paths", "paths_no_path", "tiles", "overruns", "goals_sent", "priors_sent", "bad_messages"):
            if k in c:
                row[k] = c[k]
    except Exception as e:  # noqa: BLE001 - one failed episode is a row, not the end of the run
        log.exception("%s: episode failed", drone_id)
        row.update(outcome="error", reason=f"{type(e).__name__}: {e}")
        row["wall_s"] = round(time.perf_counter() - t0, 2)
    finally:
        # a service the launcher restarted (``vgf up`` supervises) shows here, not as a hidden retry
        row["restarts"] = sum(
            int(getattr(ch, "restarts", 0) or 0) for la in (launcher, slam) for ch in la.children.values()
        )
        slam.stop()
    return row


# --- the run -----------------------------------------------------------------------------------------


def fly_live(
    episodes: Iterable[Episode],
    city_for: Callable[[Episode], object],
    cfg: LiveConfig | None = None,
    on_row: Callable[[dict], None] | None = None,
    stop: threading.Event | None = None,
) -> list[dict]:
    """Fly every episode live (see the module docstring); one row per episode, in the given order.

    Args:
        episodes: the episodes (:func:`pipeline.episodes.make_episode`).
        city_for: the episode's city (``sim.city.City``), called once per episode.
        cfg: services, model and drone settings.
        on_row: called with each row as soon as its episode is flown (partial results of long runs).
        stop: set it to end the run after the current episode (the rows flown so far are returned).

    Returns:
        Rows in navigate's format (``method`` is ``live_name(cfg.method)``; ``keypoints`` is
        ``"slam service"``), plus ``drone``, ``setup_s``, the drone's counters and ``restarts`` (service
        restarts by the launcher's supervisor so far in the episode's stack).
    """
    cfg = cfg or LiveConfig()
    eps = list(episodes)
    rows: list[dict | None] = [None] * len(eps)
    model = resolve_model(cfg)
    mapper = mapper_options(cfg, model)
    logs = Path(cfg.out_dir) / "logs"
    for group in groups_of(eps, cfg.drones_per_stack):
        if stop is not None and stop.is_set():
            break
        first = eps[group[0]]
        endpoint = free_endpoint()
        t0 = time.perf_counter()
        lcfg = LauncherConfig(
            endpoint=endpoint,
            drone=f"e{group[0]}",
            services=["mapper", "planner"],
            mapper=mapper + ["--max-drones", str(max(len(group), 1))],
            planner=planner_options(cfg, first.altitude, first.indoor),
            log_dir=str(logs),
            ready_timeout_s=cfg.ready_timeout_s,
        )
        with Launcher(lcfg) as launcher:
            try:
                launcher.start()
            except LaunchError as e:
                log.error("the services did not start at %g m: %s", first.altitude, e)
                for i in group:
                    rows[i] = episode_row(cfg.method, eps[i]) | {"reason": f"services: {e}"[:500]}
                    if on_row:
                        on_row(rows[i])
                continue
            log.info(
                "stack up on %s for %d episodes at %g m (%.1f s)",
                endpoint,
                len(group),
                first.altitude,
                time.perf_counter() - t0,
            )
            for i in group:
                if stop is not None and stop.is_set():
                    break
                ep = eps[i]
                row = fly_one(launcher, endpoint, f"e{i}", city_for(ep), ep, cfg)
                rows[i] = row
                log.info(
                    "e%d %s %s seed %d at %g m: %s %s (%d frames, %.0f s)",
                    i,
                    ep.style,
                    ep.city_seed,
                    ep.seed,
                    ep.altitude,
                    row["outcome"],
                    row["reason"],
                    row["frames"],
                    row["wall_s"],
                )
                if on_row:
                    on_row(row)
            try:
                log.info("status at the end of the %g m group:\n%s", first.altitude, launcher.status_table())
            except Exception as e:  # noqa: BLE001 - a report only
                log.warning("no status table: %s", e)
    return [r for r in rows if r is not None]


# --- comparison --------------------------------------------------------------------------------------


def episode_key(row: dict) -> tuple:
    """What identifies an episode across methods: (style, city seed, altitude, episode seed)."""
    return (row["style"], int(row["city_seed"]), float(row["altitude"]), int(row["seed"]))


_COUNTS = ("episodes", "inproc_success", "live_success", "both", "only_inproc", "only_live")


def compare(inproc: list[dict], live: list[dict]) -> dict:
    """Pairs each live row with the in-process row of the same episode (and base method).

    Returns ``{"pairs": [(in-process row, live row)], "unpaired": [live rows], "by_altitude":
    {altitude: {"episodes", "inproc_success", "live_success", "both", "only_inproc", "only_live"}}}``.
    """
    base = {live_name(m): m for m in LIVE_METHODS}
    by_key = {(r["method"], *episode_key(r)): r for r in inproc if r.get("outcome") != "skipped"}
    pairs, unpaired = [], []
    for lr in live:
        if lr.get("outcome") == "skipped":
            continue
        ir = by_key.get((base.get(lr["method"], lr["method"]), *episode_key(lr)))
        (pairs.append((ir, lr)) if ir is not None else unpaired.append(lr))
    stats: dict = {}
    for ir, lr in pairs:
        for alt in (float(lr["altitude"]), "all"):
            s = stats.setdefault(alt, dict.fromkeys(_COUNTS, 0))
            a, b = ir["outcome"] == "success", lr["outcome"] == "success"
            s["episodes"] += 1
            s["inproc_success"] += a
            s["live_success"] += b
            s["both"] += a and b
            s["only_inproc"] += a and not b
            s["only_live"] += b and not a
    return {"pairs": pairs, "unpaired": unpaired, "by_altitude": stats}


def compare_markdown(inproc: list[dict], live: list[dict]) -> str:
    """Per altitude: in-process against live successes on the same episodes."""
    c = compare(inproc, live)
    if not c["pairs"]:
        return ""
    lines = [
        "| altitude | episodes | in-process success | live success | both | only in-process | only live |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    keys = sorted(k for k in c["by_altitude"] if k != "all") + ["all"]
    for k in keys:
        s = c["by_altitude"][k]
        name = "all" if k == "all" else f"{k:g} m"
        lines.append(
            f"| {name} | {s['episodes']} | {s['inproc_success']} | {s['live_success']} | {s['both']} | "
            f"{s['only_inproc']} | {s['only_live']} |"
        )
    return "\n".join(lines) + "\n"


__all__ = [
    "KEYPOINTS",
    "LIVE_METHODS",
    "LiveConfig",
    "compare",
    "compare_markdown",
    "episode_key",
    "fly_live",
    "groups_of",
    "live_name",
    "read_rows",
]


def read_rows(path: str | Path) -> list[dict]:
    """Episode rows from navigate's ``episodes.csv`` or ``episodes.live.jsonl``."""
    p = Path(path)
    if p.suffix == ".jsonl":
        return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    with open(p, newline="") as f:
        return list(csv.DictReader(f))


@dataclass
class CompareCommand:
    """``python -m pipeline.live compare INPROC LIVE``: in-process against live successes on the same
    episodes (the per-altitude table of two navigate runs, and the episodes whose outcomes differ)."""

    inproc: str = field(metadata={"positional": True})
    """episodes.csv of the in-process run."""
    live: str = field(metadata={"positional": True})
    """episodes.csv or episodes.live.jsonl of the live run."""


def compare_runs(args: CompareCommand) -> int:
    live_names = {live_name(m) for m in LIVE_METHODS}
    inproc = [r for r in read_rows(args.inproc) if r["method"] not in live_names]
    live = [r for r in read_rows(args.live) if r["method"] in live_names]
    print(compare_markdown(inproc, live) or "no episode in both runs")
    res = compare(inproc, live)
    diff = [(a, b) for a, b in res["pairs"] if a["outcome"] != b["outcome"]]
    if diff:
        print("| episode (style, city, altitude, seed) | in-process | live |\n|---|---|---|")
        for a, b in diff:
            why = [f"{r['outcome']} {r.get('reason', '')}".strip() for r in (a, b)]
            print(f"| {episode_key(b)} | {why[0]} | {why[1]} |")
    if res["unpaired"]:
        print(f"{len(res['unpaired'])} live episodes have no in-process row")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.live compare INPROC LIVE`` (:class:`CompareCommand`)."""
    return run_command(
        {"compare": (CompareCommand, compare_runs)}, argv, "python -m pipeline.live", __doc__ or ""
    )


if __name__ == "__main__":
    raise SystemExit(main())
