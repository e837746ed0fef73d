"""Navigation success rates (the paper's Table 3) on the held-out test styles.

::

    python -m pipeline.navigate --out runs/table3 --json runs/table3/table3.json        # the full table
    python -m pipeline.navigate --quick --out runs/table3_quick                          # under a minute

For every test style (:data:`sim.city.TEST_STYLES`) at each outdoor flight altitude (10-30 m), and
for the indoor style at 0.5 m, ``--episodes`` episodes (:mod:`pipeline.episodes`) are drawn over
``--cities`` generated cities per style; every mapping method flies the *same* episodes (same city,
prior, start and goal). Output, in ``--out``:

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
"""

from __future__ import annotations

import argparse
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
from dataclasses import asdict
from pathlib import Path

from pipeline import episodes as E
from pipeline import live as L
from services.mapper.fusion import BLENDS, FusionParams
from services.planner.costmap import CostmapConfig
from sim import city as simcity

DEFAULT_FUSION = FusionParams()

log = logging.getLogger("vgf.sim.navigate")

OUTDOOR_ALTITUDES = (10.0, 20.0, 30.0)
INDOOR_ALTITUDE = 0.5
CITY_SEED_BASE = 9000
"""Seeds of the evaluation cities (the dataset's training cities use other styles, and other seeds)."""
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


def _get_city(style: str, seed: int, size_m: float | None) -> simcity.City:
    key = (style, seed, size_m)
    if key not in _CITY:
        _CITY.clear()
        _CITY[key] = simcity.generate(style, seed, size_m=None if style in simcity.INDOOR_STYLES else size_m)
    return _CITY[key]


def _get_method(name: str, opts: dict) -> E.MappingMethod:
    if name not in _METHODS:
        model = opts.get("model_rgbd") if name == "vgf_rgbd" else opts.get("model_rgb")
        _METHODS[name] = E.make_method(
            name, models_dir=opts["models_dir"], model=model, fusion=opts["fusion"]
        )
    return _METHODS[name]


def _episode(city, task: tuple[str, int, float, int], opts: dict) -> E.Episode:
    """The episode of ``task`` (style, city seed, altitude, seed) in ``city`` with the run's options."""
    _style, _city_seed, alt, seed = task
    return E.make_episode(
        city,
        seed,
        alt,
        disturb_share=opts["disturb"],
        dist_m=opts.get("dist_m"),
        standoff_m=opts["standoff"],
        costmap=opts["costmap"],
    )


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


def run_task(task: tuple[str, int, float, int], methods: list[str], opts: dict) -> list[dict]:
    """Fly one episode with every method; returns one row per method (or one ``error`` row)."""
    style, city_seed, alt, seed = task
    city = _get_city(style, city_seed, opts["size_m"])
    try:
        ep = _episode(city, task, opts)
    except E.EpisodeError as e:
        log.warning("skipping %s: %s", task, e)
        return _skipped(task, methods, str(e))
    cfg = E.RunConfig(keypoints=opts["keypoints"], sub=opts["sub"])
    rows = []
    for m in methods:
        r = E.run_episode(city, ep, _get_method(m, opts), cfg)
        row = r.row()
        row.update(city_seed=city_seed, prior_share=round(ep.prior_share, 4), wall_s=round(r.wall_s, 2))
        rows.append(row)
    return rows


# --- aggregation ----------------------------------------------------------------------------------------


def aggregate(ep_rows: list[dict], methods: list[str]) -> list[dict]:
    """One row per (method, style, altitude), plus pooled ``outdoor`` rows per (method, altitude) and
    per method over all outdoor altitudes (``altitude`` = ``"10-30"``)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in ep_rows:
        if r["outcome"] == "skipped":
            continue
        groups[(r["method"], r["style"], r["altitude"])].append(r)
        if r["style"] not in simcity.INDOOR_STYLES:
            groups[(r["method"], "outdoor", r["altitude"])].append(r)
            groups[(r["method"], "outdoor", "10-30")].append(r)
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
    if any(r["style"] == "indoor" for r in rows):
        cols.append(("indoor", str(INDOOR_ALTITUDE), "indoor 0.5 m"))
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


def run_live(args, tasks, methods: list[str], opts: dict, out: Path) -> tuple[list[dict], dict]:
    """Fly ``tasks`` live with every method (:func:`pipeline.live.fly_live`); returns the rows and a summary
    for the JSON config. Rows are appended to ``<out>/episodes.live.jsonl`` as they come; SIGTERM or
    Ctrl-C ends the run after the current episode."""
    episodes, rows = [], []
    for task in tasks:
        city = _get_city(task[0], task[1], opts["size_m"])
        try:
            episodes.append(_episode(city, task, opts))
        except E.EpisodeError as e:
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
    info: dict = {"methods": [L.live_name(m) for m in methods], "rate_hz": args.live_rate_hz}
    try:
        with open(jsonl, "a") as f:

            def on_row(row: dict) -> None:
                f.write(json.dumps(row, default=float) + "\n")
                f.flush()

            for m in methods:
                if stop.is_set():
                    break
                cfg = L.LiveConfig(
                    method=m,
                    model=(opts.get("model_rgbd") if m == "vgf_rgbd" else opts.get("model_rgb")) or "",
                    models_dir=opts["models_dir"],
                    out_dir=str(out / "live"),
                    rate_hz=args.live_rate_hz,
                    costmap=opts["costmap"],
                    standoff_m=opts["standoff"],
                    fusion=opts["fusion"],
                    wait_s=args.live_wait_s,
                    no_path_frames=args.live_no_path_frames,
                )
                got = L.fly_live(
                    episodes,
                    lambda ep: _get_city(ep.style, ep.city_seed, opts["size_m"]),
                    cfg,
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


def field_overrides(items: list[str], default, skip: tuple[str, ...] = ()) -> dict:
    """``KEY=VALUE`` strings to overrides of the dataclass instance ``default``'s fields, each value
    parsed as the type of the field's value in ``default`` (a None default takes a float)."""
    names = {f.name for f in dataclasses.fields(default)} - set(skip)
    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or key not in names:
            raise ValueError(f"{item!r}: expected KEY=VALUE with KEY one of {sorted(names)}")
        value = getattr(default, key)
        kind = float if value is None else type(value)
        if kind is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"{item!r}: {key} takes true or false")
            out[key] = text.lower() in ("true", "1")
        else:
            out[key] = kind(text)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m pipeline.navigate", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--styles",
        nargs="+",
        default=[*simcity.TEST_STYLES, "indoor"],
        help="city styles (default: the test styles and indoor)",
    )
    p.add_argument(
        "--altitudes",
        nargs="+",
        type=float,
        default=list(OUTDOOR_ALTITUDES),
        help="outdoor flight altitudes in metres (10-30)",
    )
    p.add_argument("--episodes", type=int, default=10, help="episodes per style and altitude")
    p.add_argument("--cities", type=int, default=5, help="generated cities per style")
    p.add_argument(
        "--city-seed-base",
        type=int,
        default=CITY_SEED_BASE,
        help="seed of the first city of each style (seeds base .. base + cities - 1); another base gives\n"
        "episodes in cities no earlier run looked at",
    )
    p.add_argument("--methods", nargs="+", default=list(E.METHODS), choices=E.METHODS)
    p.add_argument("--disturb", type=float, default=0.3, help="target share of wrong prior cells")
    p.add_argument("--size-m", type=float, default=None, help="side of the outdoor cities (default 1024 m)")
    p.add_argument(
        "--dist-m",
        nargs=2,
        type=float,
        default=None,
        metavar=("LO", "HI"),
        help="start-goal distance of the episodes, metres (default 120-240 outdoors, 8-20 indoors)",
    )
    p.add_argument(
        "--keypoints",
        choices=("sim", "slam"),
        default="sim",
        help="simulated SLAM keypoints (fast) or the real SLAM core on every frame (slow)",
    )
    p.add_argument(
        "--sub",
        type=int,
        default=E.RunConfig.sub,
        help="frames per mapping moment (RunConfig.sub: the mapping method and the planner run each moment)",
    )
    p.add_argument(
        "--blend",
        choices=BLENDS,
        default=DEFAULT_FUSION.blend,
        help="how the learned methods blend model windows into the map (services.mapper.fusion)",
    )
    p.add_argument(
        "--kp-floor",
        type=float,
        default=DEFAULT_FUSION.kp_floor,
        help="keypoint floor of the learned methods in keypoint sigmas (FusionParams.kp_floor; 0 = off)",
    )
    p.add_argument(
        "--carve-sigma",
        type=float,
        default=DEFAULT_FUSION.carve_sigma,
        help="free-space carving of the learned methods: a keypoint's ray counts as free up to this many "
        "sigmas short of the point (FusionParams.carve_sigma)",
    )
    p.add_argument(
        "--no-view-mask",
        action="store_true",
        help="the learned methods write every window cell, seen or not (FusionParams.view_mask = False)",
    )
    p.add_argument(
        "--no-carve",
        action="store_true",
        help="no free-space carving in the learned methods (FusionParams.carve = False)",
    )
    p.add_argument(
        "--standoff",
        type=float,
        default=None,
        metavar="M",
        help="the planner's standoff band, metres (CostmapConfig.standoff_m; default 6 outdoors, 0 indoors)",
    )
    p.add_argument(
        "--fusion",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any other FusionParams field of the learned methods, e.g. --fusion weight_cap=4 (repeatable)",
    )
    p.add_argument(
        "--costmap",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any other CostmapConfig field of the planner, e.g. --costmap margin_m=2 (repeatable)",
    )
    p.add_argument("--models-dir", default="models")
    p.add_argument("--model-rgb", default=None, help="ONNX file for vgf_rgb (default: found in --models-dir)")
    p.add_argument("--model-rgbd", default=None, help="ONNX file for vgf_rgbd")
    p.add_argument("--workers", type=int, default=1, help="worker processes (in-process episodes)")
    p.add_argument(
        "--live",
        action="store_true",
        help="fly the methods through the real services over Zenoh with the simulated drone (pipeline.live; "
        f"methods {', '.join(L.LIVE_METHODS)}; SLAM service keypoints; real time)",
    )
    p.add_argument(
        "--with-inprocess",
        action="store_true",
        help="with --live: also fly the same methods in-process first (same episodes), and compare",
    )
    p.add_argument("--live-rate-hz", type=float, default=10.0, help="frames per second of the live drone")
    p.add_argument(
        "--live-wait-s", type=float, default=60.0, help="how long the live drone waits for services, path"
    )
    p.add_argument(
        "--live-no-path-frames",
        type=int,
        default=L.LiveConfig.no_path_frames,
        help="stop a live flight as no_path after this many frames on a no-path plan (0 = never)",
    )
    p.add_argument("--out", default="runs/table3", help="folder for table3.md, table3.csv, episodes.csv")
    p.add_argument("--json", default=None, metavar="PATH", help="also write {rows, config} JSON here")
    p.add_argument(
        "--quick",
        action="store_true",
        help="tiny run for tests: one test style at 20 m and indoor, 2 episodes, 384 m cities",
    )
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.quick:
        args.styles = [simcity.TEST_STYLES[0], "indoor"]
        args.altitudes = [20.0]
        args.episodes = min(args.episodes, 2)
        args.cities = 1
        args.size_m = args.size_m or 384.0
    for s in args.styles:
        if s not in simcity.STYLES:
            print(f"unknown style {s!r}; choose from {simcity.STYLES}", file=sys.stderr)
            return 2
    methods, skipped = [], {}
    fusion = {
        "blend": args.blend,
        "kp_floor": args.kp_floor,
        "view_mask": not args.no_view_mask,
        "carve": not args.no_carve,
        "carve_sigma": args.carve_sigma,
    }
    try:
        fusion.update(field_overrides(args.fusion, DEFAULT_FUSION, skip=("window",)))
        fixed = ("mode", "flight_altitude", "standoff_m")
        costmap = field_overrides(args.costmap, CostmapConfig(), skip=fixed)
    except ValueError as e:
        print(f"--fusion/--costmap: {e}", file=sys.stderr)
        return 2
    opts = {
        "models_dir": args.models_dir,
        "model_rgb": args.model_rgb,
        "model_rgbd": args.model_rgbd,
        "size_m": args.size_m,
        "disturb": args.disturb,
        "keypoints": args.keypoints,
        "fusion": fusion,
        "standoff": args.standoff,
        "costmap": costmap,
        "sub": args.sub,
    }
    for m in args.methods:
        if m in E.LEARNED:
            try:
                _get_method(m, opts)
            except (FileNotFoundError, OSError, ValueError) as e:
                log.warning("skipping %s: %s", m, e)
                skipped[m] = str(e)
                continue
        methods.append(m)
    if args.live:
        bad = [m for m in methods if m not in L.LIVE_METHODS]
        if bad:
            print(f"--live: {bad} do not fly live; choose from {list(L.LIVE_METHODS)}", file=sys.stderr)
            return 2
        if args.with_inprocess and args.keypoints != "slam":
            log.warning("--live flies with the SLAM service's keypoints; --keypoints slam would match them")
    if args.dist_m is not None:
        opts["dist_m"] = tuple(args.dist_m)
    inproc = methods if (not args.live or args.with_inprocess) else []
    lives = list(methods) if args.live else []
    all_methods = inproc + [L.live_name(m) for m in lives]
    keypoints_of = {m: f"{args.keypoints} (in-process)" for m in inproc}
    keypoints_of.update({L.live_name(m): L.KEYPOINTS for m in lives})
    tasks = plan_tasks(
        args.styles,
        args.altitudes,
        args.episodes,
        args.cities,
        indoor=False,
        city_seed_base=args.city_seed_base,
    )
    log.info("%d episodes x %d methods (%s)", len(tasks), len(all_methods), ", ".join(all_methods) or "none")
    t0 = time.perf_counter()
    ep_rows: list[dict] = []
    done = 0
    if inproc and args.workers > 1:
        with ProcessPoolExecutor(args.workers) as ex:
            futs = [ex.submit(run_task, t, inproc, opts) for t in tasks]
            for f in as_completed(futs):
                ep_rows.extend(f.result())
                done += 1
                log.info("%d/%d episodes (%.0f s)", done, len(tasks), time.perf_counter() - t0)
    elif inproc:
        for t in tasks:
            ep_rows.extend(run_task(t, inproc, opts))
            done += 1
            log.info(
                "%d/%d episodes (%.0f s) %s",
                done,
                len(tasks),
                time.perf_counter() - t0,
                " ".join(f"{r['method']}={r['outcome']}" for r in ep_rows[-len(inproc) :]),
            )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    live_info: dict = {}
    if lives:
        t_live = time.perf_counter()
        live_rows, live_info = run_live(args, tasks, lives, opts, out)
        ep_rows.extend(live_rows)
        live_info["wall_s"] = round(time.perf_counter() - t_live, 1)
    ep_rows.sort(key=lambda r: (r["style"], r["altitude"], r["seed"], all_methods.index(r["method"])))
    rows = aggregate(ep_rows, all_methods)
    md = markdown(rows, all_methods, args.styles, keypoints=keypoints_of if lives else None)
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
        "styles": args.styles,
        "altitudes": args.altitudes,
        "indoor_altitude": INDOOR_ALTITUDE,
        "episodes_per_style_altitude": args.episodes,
        "cities_per_style": args.cities,
        "city_seed_base": args.city_seed_base,
        "disturb_share": args.disturb,
        "size_m": args.size_m,
        "keypoints": args.keypoints,
        "fusion": fusion,
        "standoff_m": {
            "outdoor": E.costmap_for(False, 20.0, args.standoff).standoff,
            "indoor": E.costmap_for(True, INDOOR_ALTITUDE, args.standoff).standoff,
        },
        **{
            name: {
                "outdoor": getattr(E.costmap_for(False, 20.0, args.standoff, **costmap), prop),
                "indoor": getattr(E.costmap_for(True, INDOOR_ALTITUDE, args.standoff, **costmap), prop),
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
        "dist_m": list(args.dist_m) if args.dist_m else None,
        "live": live_info or None,
        "models": {m: str(getattr(_METHODS.get(m), "path", "")) for m in methods if m in E.LEARNED},
        "run": asdict(E.RunConfig(keypoints=args.keypoints, sub=args.sub)) if inproc else None,
        "quick": bool(args.quick),
        "wall_s": round(time.perf_counter() - t0, 1),
        "command": " ".join(["python -m pipeline.navigate", *(argv or sys.argv[1:])]),
        "cpu_count": os.cpu_count(),
    }
    (out / "table3.md").write_text(
        f"Navigation success (Table 3), disturbed share {args.disturb:.0%}, {args.episodes} episodes "
        f"per style and altitude"
        + ("; `(live)` rows flew through the services over Zenoh (SLAM service keypoints)" if lives else "")
        + f".\n\n{md}"
    )
    write_csv(out / "table3.csv", rows)
    write_csv(out / "episodes.csv", ep_rows)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"rows": rows, "config": config}, indent=2) + "\n")
    print(md)
    for m, why in skipped.items():
        print(f"skipped {m}: {why}")
    print(
        f"wrote {out / 'table3.md'}, {out / 'table3.csv'}, {out / 'episodes.csv'}"
        + (f", {args.json}" if args.json else "")
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
