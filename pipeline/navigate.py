"""Navigation success rates (the paper's Table 3) on the held-out test styles.

::

    python -m pipeline.navigate --out runs/table3 --json runs/table3/table3.json        # the full table
    python -m pipeline.navigate --quick --out runs/table3_quick                          # under a minute
    python -m pipeline.navigate --city mytown=scan.laz --city-load.res 2 --out runs/table3_mytown

For every test style (:data:`sim.city.TEST_STYLES`) at each outdoor flight altitude (10-30 m), and
for the indoor style at 0.5 m, or for the user's cities (``--city NAME=PATH``, any file
:func:`common.cityio.load_city` reads; :mod:`pipeline.cities`), ``--episodes`` episodes
(:mod:`pipeline.episodes`) are drawn over ``--cities`` generated cities per style; every mapping
method flies the *same* episodes (same city, prior, start and goal). Output, in ``--out``:

* ``table3.md``: success rate per method and style (outdoor altitudes pooled, then per altitude),
* ``table3.csv``: one row per (method, style, altitude) with the counts,
* ``episodes.csv``: one row per flown episode (outcome, reason, flown and shortest length, map error),
* with ``--json PATH``: ``{"rows": [...], "config": {...}}``; every row has ``method, style,
  altitude, episodes, success, collisions, timeouts, no_path`` (plus ``success_rate``, the mean map
  error near the track ``map_l1_m`` and the prior's ``prior_l1_m`` there).

With ``--live`` the methods fly through the real services instead (:mod:`pipeline.live`: a Zenoh router,
the SLAM service, the mapper with the method's ONNX model and the planner as processes, and the
simulated drone :class:`pipeline.drone.LiveDrone` at ``--live-rate-hz`` in real time), on the same
episodes; their rows are named ``vgf_rgb (live)`` and use the SLAM service's keypoints. Only
:data:`pipeline.live.LIVE_METHODS` fly live. ``--with-inprocess`` also flies the methods in-process first
(use ``--keypoints slam`` for the same keypoint source), and ``table3.md`` then compares the two per
altitude. A live run writes each episode to ``episodes.live.jsonl`` as soon as it is flown, and
SIGTERM ends it after the current episode with every output written for the episodes flown.

::

    python -m pipeline.navigate --styles sprawl_blocks --altitudes 20 --episodes 2 --cities 1 \
        --methods vgf_rgb --keypoints slam --live --with-inprocess --out runs/live_small

The learned methods need the shipped ONNX models (``models/*.onnx``; ``--model-rgb`` / ``--model-rgbd``
pick files); a method whose model is missing is skipped with a warning and listed in
``config.skipped``.

The options are the fields of :class:`NavigateConfig` (``--help``; the same from ``--config FILE``,
JSON or TOML). The learned methods' fusion (:class:`services.mapper.fusion.FusionParams`) and the
planner's cost map (:class:`services.planner.costmap.CostmapConfig`) are nested, as dotted options:
``--fusion.blend mean``, ``--no-fusion.carve``, ``--costmap.margin-m 2``, ``--costmap.standoff-m 4``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import os
import signal
import sys
import threading
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

from common.configcli import parse_config
from common.window import WindowSpec
from pipeline import live as L
from pipeline import methods as M
from pipeline.cities import CityLoad, describe, register_cities
from pipeline.episodes import Episode, EpisodeError, costmap_for, make_episode
from pipeline.live import LiveConfig
from pipeline.runner import RunConfig, run_episode
from services.mapper.fusion import FusionParams
from services.planner.costmap import INDOOR_ALTITUDE, CostmapConfig
from sim import city as simcity
from sim.disturb import SCALES

log = logging.getLogger("vgf.pipeline.navigate")

OUTDOOR_ALTITUDES = (10.0, 20.0, 30.0)
CITY_SEED_BASE = 9000
"""Seeds of the evaluation cities (the dataset's training cities use other styles, and other seeds)."""
INDOOR_ALL = "indoor_all"
"""Style of the rows pooled over the indoor styles of a run that flies more than one."""
ROW_KEYS = ("method", "style", "altitude", "episodes", "success", "collisions", "timeouts", "no_path")


def plan_tasks(
    styles, altitudes, episodes: int, cities: int, indoor: bool, city_seed_base: int = CITY_SEED_BASE
) -> list[tuple[str, int, float, int]]:
    """``(style, city_seed, altitude, episode_seed)`` for every episode of the table."""
    tasks = []
    for style in styles:
        alts = (INDOOR_ALTITUDE,) if style in simcity.INDOOR_STYLES else altitudes
        for alt in alts:
            for e in range(episodes):
                tasks.append((style, city_seed_base + e % max(cities, 1), float(alt), e))
    if indoor and "indoor" not in styles:
        for e in range(episodes):
            tasks.append(("indoor", city_seed_base + e % max(cities, 1), INDOOR_ALTITUDE, e))
    return tasks


# --- worker -------------------------------------------------------------------------------------------
_CITY: dict = {}
_METHODS: dict = {}


def _get_city(style: str, seed: int, size_m: float | None, cfg: NavigateConfig | None = None) -> simcity.City:
    key = (style, seed, size_m)
    if key not in _CITY:
        if cfg is not None:  # a spawned worker has no registry of the user's cities yet
            register_cities(cfg.city, cfg.city_load)
        _CITY.clear()
        _CITY[key] = simcity.generate(style, seed, size_m=None if style in simcity.INDOOR_STYLES else size_m)
    return _CITY[key]


def _get_method(name: str, cfg: NavigateConfig) -> M.MappingMethod:
    if name not in _METHODS:
        _METHODS[name] = M.make_method(
            name, models_dir=cfg.models_dir, model=cfg.model_for(name), fusion=cfg.fusion, cell=cfg.model_cell
        )
    return _METHODS[name]


def _episode(city, task: tuple[str, int, float, int], cfg: NavigateConfig) -> Episode:
    """The episode of ``task`` (style, city seed, altitude, seed) in ``city`` with the run's options."""
    _style, _city_seed, alt, seed = task
    return make_episode(
        city,
        seed,
        alt,
        disturb_share=cfg.disturb,
        disturb_scale=cfg.disturb_scale,
        dist_m=tuple(cfg.dist_m) if cfg.dist_m else None,
        standoff_m=cfg.costmap.standoff_m,
        costmap=cfg.costmap_overrides(),
    )


def _run_config(cfg: NavigateConfig) -> RunConfig:
    return RunConfig(keypoints=cfg.keypoints, sub=cfg.sub)


def _skipped(task: tuple[str, int, float, int], names: list[str], reason: str) -> list[dict]:
    """One ``skipped`` row per method name for an episode that could not be made."""
    style, city_seed, alt, seed = task
    return [
        {
            "method": m,
            "style": style,
            "altitude": alt,
            "seed": seed,
            "city_seed": city_seed,
            "outcome": "skipped",
            "reason": reason,
        }
        for m in names
    ]


def run_task(task: tuple[str, int, float, int], methods: list[str], cfg: NavigateConfig) -> list[dict]:
    """Fly one episode with every method; returns one row per method (or one ``skipped`` row each)."""
    style, city_seed, alt, seed = task
    city = _get_city(style, city_seed, cfg.size_m, cfg)
    try:
        ep = _episode(city, task, cfg)
    except EpisodeError as e:
        log.warning("skipping %s: %s", task, e)
        return _skipped(task, methods, str(e))
    run = _run_config(cfg)
    rows = []
    for m in methods:
        r = run_episode(city, ep, _get_method(m, cfg), run)
        row = r.row()
        row.update(city_seed=city_seed, prior_share=round(ep.prior_share, 4), wall_s=round(r.wall_s, 2))
        rows.append(row)
    return rows


# --- aggregation ----------------------------------------------------------------------------------------


def aggregate(ep_rows: list[dict], methods: list[str]) -> list[dict]:
    """One row per (method, style, altitude), plus pooled ``outdoor`` rows per (method, altitude) and
    per method over all outdoor altitudes (``altitude`` = ``"10-30"``), and pooled :data:`INDOOR_ALL` rows
    when the episodes fly more than one indoor style."""
    indoor = {r["style"] for r in ep_rows if r["style"] in simcity.INDOOR_STYLES}
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in ep_rows:
        if r["outcome"] == "skipped":
            continue
        groups[(r["method"], r["style"], r["altitude"])].append(r)
        if r["style"] not in simcity.INDOOR_STYLES:
            groups[(r["method"], "outdoor", r["altitude"])].append(r)
            groups[(r["method"], "outdoor", "10-30")].append(r)
        elif len(indoor) > 1:
            groups[(r["method"], INDOOR_ALL, r["altitude"])].append(r)
    order = {m: i for i, m in enumerate(methods)}
    out = []
    for (m, style, alt), rs in groups.items():
        n = len(rs)
        cnt = defaultdict(int)
        for r in rs:
            cnt[r["outcome"]] += 1
        out.append(
            {
                "method": m,
                "style": style,
                "altitude": alt,
                "episodes": n,
                "success": cnt["success"],
                "collisions": cnt["collision"],
                "timeouts": cnt["timeout"],
                "no_path": cnt["no_path"],
                "success_rate": round(cnt["success"] / n, 4) if n else 0.0,
                "map_l1_m": round(sum(r["map_l1_m"] for r in rs) / n, 3),
                "prior_l1_m": round(sum(r["prior_l1_m"] for r in rs) / n, 3),
            }
        )
    out.sort(
        key=lambda r: (order.get(r["method"], 99), r["style"] == "outdoor", r["style"], str(r["altitude"]))
    )
    return out


def markdown(
    rows: list[dict], methods: list[str], styles: list[str], keypoints: dict[str, str] | None = None
) -> str:
    """Table 3: success rate (%) and episodes per method, per style, outdoor pooled and indoor; with
    ``keypoints`` (method -> where its keypoints come from) a column that says so."""
    by = {(r["method"], r["style"], str(r["altitude"])): r for r in rows}
    outdoor = [s for s in styles if s not in simcity.INDOOR_STYLES]
    alts = sorted({r["altitude"] for r in rows if r["style"] == "outdoor" and r["altitude"] != "10-30"})
    cols = [(s, "10-30", s) for s in outdoor] + [("outdoor", "10-30", "outdoor all")]
    cols += [("outdoor", str(a), f"outdoor {a:g} m") for a in alts]
    present = {r["style"] for r in rows}
    for s in dict.fromkeys([*styles, "indoor"]):
        if s in simcity.INDOOR_STYLES and s in present:
            cols.append((s, str(INDOOR_ALTITUDE), "indoor 0.5 m" if s == "indoor" else f"{s} 0.5 m"))
    if INDOOR_ALL in present:
        cols.append((INDOOR_ALL, str(INDOOR_ALTITUDE), "indoor all 0.5 m"))
    pooled = {}
    for r in rows:  # per style pooled over altitudes
        if r["style"] in outdoor:
            k = (r["method"], r["style"])
            p = pooled.setdefault(k, [0, 0])
            p[0] += r["success"]
            p[1] += r["episodes"]
    kcol = ["keypoints"] if keypoints else []
    head = "| method | " + " | ".join(kcol + [c[2] for c in cols]) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1 + len(kcol))]
    for m in methods:
        cells = []
        for style, alt, _ in cols:
            if style in outdoor:
                s, n = pooled.get((m, style), (0, 0))
            else:
                r = by.get((m, style, alt))
                s, n = (r["success"], r["episodes"]) if r else (0, 0)
            cells.append(f"{100.0 * s / n:.0f}% (n={n})" if n else "-")
        if keypoints:
            cells.insert(0, keypoints.get(m, ""))
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_csv(path: Path, rows: list[dict]) -> None:
    keys: list[str] = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


# --- live ------------------------------------------------------------------------------------------------


def run_live(cfg: NavigateConfig, tasks, methods: list[str], out: Path) -> tuple[list[dict], dict]:
    """Fly ``tasks`` live with every method (:func:`pipeline.live.fly_live`); returns the rows and a summary
    for the JSON config. Rows are appended to ``<out>/episodes.live.jsonl`` as they come; SIGTERM or
    Ctrl-C ends the run after the current episode."""
    episodes, rows = [], []
    for task in tasks:
        city = _get_city(task[0], task[1], cfg.size_m)
        try:
            episodes.append(_episode(city, task, cfg))
        except EpisodeError as e:
            log.warning("skipping %s: %s", task, e)
            rows += _skipped(task, [L.live_name(m) for m in methods], str(e))
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        if stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: now
        log.warning("signal %d: the live run ends after the current episode", signum)
        stop.set()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    jsonl = out / "episodes.live.jsonl"
    info: dict = {"methods": [L.live_name(m) for m in methods], "rate_hz": cfg.live_rate_hz}
    try:
        with open(jsonl, "a") as f:

            def on_row(row: dict) -> None:
                f.write(json.dumps(row, default=float) + "\n")
                f.flush()

            for m in methods:
                if stop.is_set():
                    break
                live_cfg = LiveConfig(
                    method=m,
                    model=cfg.model_for(m) or "",
                    models_dir=cfg.models_dir,
                    out_dir=str(out / "live"),
                    rate_hz=cfg.live_rate_hz,
                    costmap=cfg.costmap_overrides(),
                    standoff_m=cfg.costmap.standoff_m,
                    fusion=cfg.fusion,
                    wait_s=cfg.live_wait_s,
                    no_path_frames=cfg.live_no_path_frames,
                )
                got = L.fly_live(
                    episodes,
                    lambda ep: _get_city(ep.style, ep.city_seed, cfg.size_m),
                    live_cfg,
                    on_row=on_row,
                    stop=stop,
                )
                rows += got
                info.setdefault("flown", {})[L.live_name(m)] = len(got)
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
    info.update(
        episodes=len(episodes),
        stopped_early=stop.is_set(),
        logs=str(out / "live" / "logs"),
        keypoints=L.KEYPOINTS,
    )
    if stop.is_set():
        log.warning("live run stopped early: %s", info.get("flown"))
    return rows, info


# --- CLI -------------------------------------------------------------------------------------------------

FIXED_COSTMAP = ("mode", "flight_altitude", "standoff_m")
"""CostmapConfig fields not taken as overrides: each episode sets its mode and altitude, and the standoff
band goes to ``make_episode(standoff_m=...)`` apart."""


@dataclass
class NavigateConfig:
    """Navigation success rates (the paper's Table 3) on the held-out test styles."""

    styles: list[str] = field(default_factory=lambda: [*simcity.TEST_STYLES, "indoor"])
    """City styles (sim.city.STYLES or a --city NAME; default: the test styles and indoor, or the --city
    cities alone when any is given)."""
    city: list[str] = field(default_factory=list)
    """NAME=PATH: your own city (LAS/LAZ, CityJSON, CityGML file or folder, HAG or DSM GeoTIFF) as the
    style NAME (repeatable; pipeline.cities); the whole city is the scene (the seed picks colours only)."""
    city_load: CityLoad = field(default_factory=CityLoad)
    """How every --city file is imported: --city-load.res M, .dtm DTM.tif, .footprints F.geojson."""
    altitudes: list[float] = field(default_factory=lambda: list(OUTDOOR_ALTITUDES))
    """Outdoor flight altitudes in metres (10-30); indoor styles fly at 0.5 m."""
    episodes: int = 10
    """Episodes per style and altitude."""
    cities: int = 5
    """Generated cities per style."""
    city_seed_base: int = CITY_SEED_BASE
    """Seed of the first city of each style (seeds base .. base + cities - 1); another base gives episodes
    in cities no earlier run looked at."""
    methods: list[str] = field(default_factory=lambda: list(M.METHODS))
    """Mapping methods (pipeline.methods.METHODS), in table order."""
    disturb: float = 0.3
    """Target share of wrong prior cells."""
    disturb_scale: str = "paper"
    """How added and raised buildings are sized: ``paper`` (10-60 m, whatever the city) or ``city``
    (drawn from the city's own buildings; sim.disturb)."""
    size_m: float | None = None
    """Side of the outdoor cities, metres (default 1024 m)."""
    dist_m: list[float] = field(default_factory=list)
    """Start-goal distance of the episodes, LO HI metres (default 120-240 outdoors, 8-20 indoors)."""
    keypoints: Literal["sim", "slam"] = "sim"
    """Simulated SLAM keypoints (fast) or the real SLAM core on every frame (slow)."""
    sub: int = RunConfig.sub
    """Frames per mapping moment (RunConfig.sub: the mapping method and the planner run each moment)."""
    fusion: FusionParams = field(default_factory=FusionParams)
    """The mapper fusion of the learned methods (services.mapper.fusion; the window comes from the model)."""
    costmap: CostmapConfig = field(default_factory=CostmapConfig)
    """The planner's cost map (services.planner.costmap; each episode sets the mode and flight altitude,
    ``standoff_m`` unset = 6 m outdoors, 0 indoors)."""
    models_dir: str = "models"
    """Where the shipped ONNX models of the learned methods are found."""
    model_rgb: str | None = None
    """ONNX file for vgf_rgb (default: found in --models-dir)."""
    model_rgbd: str | None = None
    """ONNX file for vgf_rgbd (default: found in --models-dir)."""
    model_cell: float | None = None
    """Window cell (m) of the learned methods' models (default 2 m, the outdoor models'; 0.25 with the
    indoor models, models/vgfnet_lite_indoor*.onnx)."""
    workers: int = 1
    """Worker processes (in-process episodes)."""
    live: bool = False
    """Fly the methods through the real services over Zenoh with the simulated drone (pipeline.live;
    methods of pipeline.live.LIVE_METHODS; SLAM service keypoints; real time)."""
    with_inprocess: bool = False
    """With --live: also fly the same methods in-process first (same episodes), and compare."""
    live_rate_hz: float = 10.0
    """Frames per second of the live drone."""
    live_wait_s: float = 60.0
    """How long the live drone waits for the services and the first path, seconds."""
    live_no_path_frames: int = LiveConfig.no_path_frames
    """Stop a live flight as no_path after this many frames on a no-path plan (0 = never)."""
    out: str = "runs/table3"
    """Folder for table3.md, table3.csv, episodes.csv."""
    json: str | None = None
    """Also write {rows, config} JSON here."""
    quick: bool = False
    """Tiny run for tests: one test style at 20 m and indoor, at most 2 episodes, 1 city, 384 m cities."""
    log_level: str = "INFO"
    """Python logging level."""

    def __post_init__(self) -> None:
        if self.disturb_scale not in SCALES:
            raise ValueError(f"disturb_scale must be one of {SCALES}, got {self.disturb_scale!r}")
        names = list(register_cities(self.city, self.city_load))
        if names and self.styles == [*simcity.TEST_STYLES, "indoor"]:
            self.styles = list(names)
        bad = [s for s in self.styles if not simcity.is_style(s)]
        if bad:
            raise ValueError(f"styles: unknown {bad}; choose from {list(simcity.STYLES)} or a --city NAME")
        if self.quick:
            self.styles = list(names) or [simcity.TEST_STYLES[0], "indoor"]
            self.altitudes = [20.0]
            self.episodes = min(self.episodes, 2)
            self.cities = 1
            self.size_m = self.size_m or 384.0
        bad = [m for m in self.methods if m not in M.METHODS]
        if bad:
            raise ValueError(f"methods: unknown {bad}; choose from {list(M.METHODS)}")
        if self.live:
            bad = [m for m in self.methods if m not in L.LIVE_METHODS]
            if bad:
                raise ValueError(f"live: {bad} do not fly live; choose from {list(L.LIVE_METHODS)}")
        if len(self.dist_m) not in (0, 2):
            raise ValueError(f"dist_m: expected LO HI, got {self.dist_m}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        for name in ("mode", "flight_altitude"):
            if getattr(self.costmap, name) != getattr(CostmapConfig(), name):
                raise ValueError(f"costmap.{name}: set per episode (by its style and --altitudes), not here")
        if self.fusion.window != WindowSpec():
            raise ValueError("fusion.window: the learned methods take their window from the model")

    def costmap_overrides(self) -> dict:
        """The cost map fields set away from their defaults (``make_episode(costmap=...)``), but
        :data:`FIXED_COSTMAP`."""
        default = CostmapConfig()
        return {
            f.name: getattr(self.costmap, f.name)
            for f in dataclasses.fields(CostmapConfig)
            if f.name not in FIXED_COSTMAP and getattr(self.costmap, f.name) != getattr(default, f.name)
        }

    def fusion_fields(self) -> dict:
        """The learned methods' fusion as plain data (every FusionParams field but the window)."""
        return {k: v for k, v in dataclasses.asdict(self.fusion).items() if k != "window"}

    def model_for(self, method: str) -> str | None:
        """The ONNX file given for a learned method (None: found in ``models_dir``)."""
        return self.model_rgbd if method == "vgf_rgbd" else self.model_rgb


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(NavigateConfig, argv, prog="python -m pipeline.navigate")
    logging.basicConfig(level=cfg.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    methods, skipped = [], {}
    for m in cfg.methods:
        if m in M.LEARNED:
            try:
                _get_method(m, cfg)
            except (FileNotFoundError, OSError, ValueError) as e:
                log.warning("skipping %s: %s", m, e)
                skipped[m] = str(e)
                continue
        methods.append(m)
    if cfg.live and cfg.with_inprocess and cfg.keypoints != "slam":
        log.warning("--live flies with the SLAM service's keypoints; --keypoints slam would match them")
    costmap = cfg.costmap_overrides()
    standoff = cfg.costmap.standoff_m
    inproc = methods if (not cfg.live or cfg.with_inprocess) else []
    lives = list(methods) if cfg.live else []
    all_methods = inproc + [L.live_name(m) for m in lives]
    keypoints_of = {m: f"{cfg.keypoints} (in-process)" for m in inproc}
    keypoints_of.update({L.live_name(m): L.KEYPOINTS for m in lives})
    tasks = plan_tasks(
        cfg.styles,
        cfg.altitudes,
        cfg.episodes,
        cfg.cities,
        indoor=False,
        city_seed_base=cfg.city_seed_base,
    )
    log.info("%d episodes x %d methods (%s)", len(tasks), len(all_methods), ", ".join(all_methods) or "none")
    t0 = time.perf_counter()
    ep_rows: list[dict] = []
    done = 0
    if inproc and cfg.workers > 1:
        with ProcessPoolExecutor(cfg.workers) as ex:
            futs = [ex.submit(run_task, t, inproc, cfg) for t in tasks]
            for f in as_completed(futs):
                ep_rows.extend(f.result())
                done += 1
                log.info("%d/%d episodes (%.0f s)", done, len(tasks), time.perf_counter() - t0)
    elif inproc:
        for t in tasks:
            ep_rows.extend(run_task(t, inproc, cfg))
            done += 1
            log.info(
                "%d/%d episodes (%.0f s) %s",
                done,
                len(tasks),
                time.perf_counter() - t0,
                " ".join(f"{r['method']}={r['outcome']}" for r in ep_rows[-len(inproc) :]),
            )
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    live_info: dict = {}
    if lives:
        t_live = time.perf_counter()
        live_rows, live_info = run_live(cfg, tasks, lives, out)
        ep_rows.extend(live_rows)
        live_info["wall_s"] = round(time.perf_counter() - t_live, 1)
    ep_rows.sort(key=lambda r: (r["style"], r["altitude"], r["seed"], all_methods.index(r["method"])))
    rows = aggregate(ep_rows, all_methods)
    md = markdown(rows, all_methods, cfg.styles, keypoints=keypoints_of if lives else None)
    if lives and inproc:
        md += (
            "\nThe same episodes in-process and live (successes; a live row pairs with the in-process row "
            "of its method):\n\n"
            + L.compare_markdown(
                [r for r in ep_rows if r["method"] in inproc],
                [r for r in ep_rows if r["method"] not in inproc],
            )
        )
    config = {
        "styles": cfg.styles,
        "altitudes": cfg.altitudes,
        "indoor_altitude": INDOOR_ALTITUDE,
        "episodes_per_style_altitude": cfg.episodes,
        "cities_per_style": cfg.cities,
        "city_seed_base": cfg.city_seed_base,
        "disturb_share": cfg.disturb,
        "disturb_scale": cfg.disturb_scale,
        "size_m": cfg.size_m,
        **(
            {"cities": {n: describe(n) for n in cfg.styles if n in simcity.EXTERNAL_STYLES}}
            if cfg.city
            else {}
        ),
        "keypoints": cfg.keypoints,
        "fusion": cfg.fusion_fields(),
        "standoff_m": {
            "outdoor": costmap_for(False, 20.0, standoff).standoff,
            "indoor": costmap_for(True, INDOOR_ALTITUDE, standoff).standoff,
        },
        **{
            name: {
                "outdoor": getattr(costmap_for(False, 20.0, standoff, **costmap), prop),
                "indoor": getattr(costmap_for(True, INDOOR_ALTITUDE, standoff, **costmap), prop),
            }
            for name, prop in (
                ("margin_m", "margin"),
                ("escape_m", "escape"),
                ("goal_tolerance_m", "goal_tolerance"),
            )
        },
        "costmap": costmap,
        "methods": all_methods,
        "skipped": skipped,
        "dist_m": list(cfg.dist_m) or None,
        "live": live_info or None,
        "models": {m: str(getattr(_METHODS.get(m), "path", "")) for m in methods if m in M.LEARNED},
        "run": asdict(_run_config(cfg)) if inproc else None,
        "quick": bool(cfg.quick),
        "wall_s": round(time.perf_counter() - t0, 1),
        "command": " ".join(["python -m pipeline.navigate", *(argv or sys.argv[1:])]),
        "cpu_count": os.cpu_count(),
    }
    (out / "table3.md").write_text(
        f"Navigation success (Table 3), disturbed share {cfg.disturb:.0%}, {cfg.episodes} episodes "
        f"per style and altitude"
        + ("; `(live)` rows flew through the services over Zenoh (SLAM service keypoints)" if lives else "")
        + f".\n\n{md}"
    )
    write_csv(out / "table3.csv", rows)
    write_csv(out / "episodes.csv", ep_rows)
    if cfg.json:
        Path(cfg.json).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.json).write_text(json.dumps({"rows": rows, "config": config}, indent=2) + "\n")
    print(md)
    for m, why in skipped.items():
        print(f"skipped {m}: {why}")
    print(
        f"wrote {out / 'table3.md'}, {out / 'table3.csv'}, {out / 'episodes.csv'}"
        + (f", {cfg.json}" if cfg.json else "")
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
