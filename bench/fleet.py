"""Fleet benchmark: N simulated drones replaying pre-rendered frames through 1 or 2 mappers (issue 20).

    python bench/fleet.py [--quick] [--json PATH] [--drones 1,2,4,8,16] [--instances 1,2] [--seconds 20]
        [--no-saturation] [--log-dir runs/bench_fleet]

A full run takes about 6 minutes on the 2-core machine (``--quick`` about 1.5). What it does:

* **Pre-rendering** (before any timing): one procedural city (``downtown_mixed``, seed 9002, 1024 m at
  2 m cells) cut into 256 m regions, one per drone. Each drone flies a circle of 50 m radius at 30 m
  over the centre of its region (camera 30 degrees down, heading along the circle); ``--frames-per-drone``
  views (24; quick 12) are rendered once (224 x 224, :func:`sim.render.render`), JPEG-encoded once
  (quality 90) and given simulated SLAM keypoints (:class:`pipeline.keypoints.SimKeypoints`, 50 points
  from the true depth with triangulation-like error, as the in-process episodes make them). Each drone's
  prior is its region of the city's disturbed prior (30% wrong cells), a 128 x 128 HeightMap.
* **Replay**: this process is the whole fleet, one Zenoh client session and one publishing thread for all
  drones (measured: the ``lag p95`` column is how late a put was against its schedule, ``bench CPU`` this
  process's CPU time over the wall time; both stay small, so the publisher is not the bottleneck). A put
  is a Keypoints message and then its Frame, built from the pre-encoded image with a fresh ``seq`` and
  ``stamp`` (about 55 us for both; the images are never encoded again). Views are replayed in a loop;
  ``seq`` keeps growing per drone for the whole run. Drone ``i`` is offset by ``i / N`` of a period, so
  the puts are spread.
* **Services**: a ``vgf router`` on a free 127.0.0.1 port and ``vgf mapper`` processes in client mode
  (multicast scouting off by the runtime's default config; no state dir). With 2 instances each gets
  ``--fleet.shard`` and its own ``--runtime.instance`` (``fleet-a``, ``fleet-b``); the two rows run only
  when the mapper says it shares a fleet (its Status carries ``drones``), otherwise they are skipped
  with the reason. The 2-mapper rows run twice: with ``--fleet.subscribe all`` (every mapper receives
  every drone's frames and refuses the others' on arrival) and ``owned`` (each subscribes to its own
  drones' keys: Zenoh forwards a frame to its owner only); ``fan-out`` = samples the mappers received
  together per sample put (2.0 and 1.0 expected). Priors are put once per drone when a stack starts,
  and confirmed by the whole-map tile. The tiles of ``vgf/*/map/update`` come back to this process:
  ``frame -> tile`` is the tile's arrival minus the frame's stamp (one clock).
* **Fleet rows**: for each instance count, N = 1, 2, 4, 8, 16 drones at 2 Hz each with the mapper's
  default settings (``--threads 1``, ``--batch.max-size`` left at its default), ``--warmup-s`` (2 s;
  the first row of a stack 4 s) and then
  ``--seconds`` (20; quick 6) measured. ``moments/s`` = tiles that arrived in the measured window per
  second; the latencies are those of the frames put in the measured window.
* **Saturation rows**: one mapper with ``--threads 2`` and 8 drones offering more frames than it can
  map (``--sat-rate-hz``: 30 Hz each with the lite model, 8 Hz each with the paper model), with
  ``--batch.max-size 1`` (one moment per model call) and ``--batch.max-size 8`` in the same run, each
  for ``--sat-seconds`` (15; quick 6) after the warm-up. ``batch_speedup_8`` = moments/s batched /
  unbatched for the shipped lite model, ``batch_speedup_8_paper`` for the ``paper`` config (ResNet-18,
  exported here with random weights: timing does not depend on the weights). A row is marked saturated
  when at least 30% of its frames were superseded, i.e. the mapper always had a newer frame waiting.
  The rates are about 1.5 times what the batched mapper maps, the lowest that keep both rows saturated:
  every frame offered costs the mapper's own threads (decoding, pairing) and the router CPU on these 2
  cores, so a higher rate lowers both rows (lite, one at a time: 115 moments/s at 240 frames/s offered,
  88 at 320, 83 at 640). The phase is skipped, with the reason, while ``vgf mapper --help`` has no
  ``--batch.max-size``.

Accounting (every row; the mapper's Status counters, summed over its instances, taken before and after
the row once every tile has come back): every frame put ends as exactly one of

* a **tile** received for its ``seq`` (counted here, per frame);
* **superseded**: the frame subscription's latest-only queue dropped it for a newer one (``superseded``;
  that counter is service-wide and also counts superseded priors, which is why priors are put only when
  a stack starts, outside the rows), or its pair was dropped for a newer pair of the same drone
  (``dropped_superseded``);
* **dropped** with a reason the mapper counts: ``no_map``, ``step_errors``, ``bad_messages``,
  ``decode_errors``, ``dropped_too_many_keys``, ``rejected_drone_id``, ``frames_unpaired_dropped``
  (filed, then dropped before its keypoints came), ``dropped_stale`` (at or below a seq already mapped),
  and ``frames_missing`` (seqs the mapper never received: Zenoh dropped them on the way, frames being
  put with congestion control DROP; counted by the gap at the drone's next frame).

``unaccounted`` = put - tiles - superseded - dropped; it must be 0 in every row (``unaccounted_frames``
is the sum of its absolute values over all rows). A frame lost on the way after the last frame of a row
is counted only at the next frame of its drone: the rows end with a drain, so it shows here as
unaccounted.

JSON keys: ``moments_per_s_16``, ``frame_to_tile_p95_ms_16`` (one mapper, 16 drones; ``*_x2`` for two),
``batch_speedup_8``, ``batch_speedup_8_paper``, ``unaccounted_frames``, ``rows`` (every row with its
accounting and counter deltas), the configuration and the load average.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script from anywhere: python bench/fleet.py
    sys.path.insert(0, str(REPO))

from common.window import WindowSpec  # noqa: E402
from pipeline.episodes import Observation, city_disturb  # noqa: E402
from pipeline.keypoints import SimKeypoints  # noqa: E402
from proto import (  # noqa: E402
    Frame,
    HeightMap,
    HeightMapTile,
    Image,
    Intrinsics,
    Keypoints,
    Status,
    decode,
    encode,
    encode_image,
    keys,
)
from services.runtime.config import RuntimeConfig, open_session  # noqa: E402
from services.runtime.delivery import declare_publisher  # noqa: E402
from services.runtime.service import get_messages  # noqa: E402
from sim import city as simcity  # noqa: E402
from sim import render  # noqa: E402

SHIPPED_LITE = REPO / "models" / "vgfnet_lite.onnx"
CITY_STYLE, CITY_SEED = "downtown_mixed", 9002
REGION_M = 256.0
"""Side of each drone's region (its prior is this square of the city's prior)."""
RADIUS_M, ALTITUDE_M, PITCH = 50.0, 30.0, math.radians(30.0)
"""The circle each drone flies over its region's centre (the window ahead stays inside the region)."""
IMAGE = 224
RATE_HZ = 2.0
"""Frames per second per drone in the fleet rows (the issue's rate)."""
SAT_DRONES = 8
SAT_RATE_HZ = {"lite": 30.0, "paper": 8.0}
"""Frames per second per drone offered in the saturation rows: 2-3 times what a batched mapper maps."""
SATURATED_SHARE = 0.3
"""A saturation row whose superseded share is below this did not keep the mapper busy (flagged)."""
INSTANCE_NAMES = ("fleet-a", "fleet-b")
DROP_REASONS = (
    "no_map",
    "step_errors",
    "bad_messages",
    "decode_errors",
    "dropped_too_many_keys",
    "rejected_drone_id",
    "frames_unpaired_dropped",
    "dropped_stale",
    "frames_missing",
)
"""Mapper counters that each stand for one frame (or its pair) dropped, with that reason."""
SHOWN_COUNTERS = (
    "received",
    "not_owned",
    "frames",
    "keypoints",
    "pairs",
    "processed",
    "superseded",
    "dropped",
    "dropped_superseded",
    "evicted_unpaired",
    "keypoints_mismatched",
    "moments_unchanged",
    *DROP_REASONS,
)
"""Counter deltas kept in each JSON row."""


# ---------------------------------------------------------------------------------------------- scene
@dataclass(frozen=True)
class View:
    """One pre-rendered frame of a drone, ready to put (only seq and stamp change)."""

    image: Image
    """JPEG, encoded once."""
    world_T_camera: np.ndarray
    """float64 (4, 4)."""
    drone_pose: np.ndarray
    """float64 (4,) x, y, z metres, yaw radians."""
    points: np.ndarray
    """float32 (M, 3) simulated keypoints, world metres."""
    sigma: np.ndarray
    """float32 (M,) their 1-sigma error, metres."""


@dataclass
class Track:
    """A drone: its id, region prior and the views it replays."""

    drone: str
    origin: tuple[float, float]
    prior: np.ndarray
    """float32 (H, W) metres, the region of the disturbed prior."""
    views: list[View]


def prerender(n_drones: int, frames_per_drone: int, spec: WindowSpec) -> list[Track]:
    """Render every drone's views once (module docstring)."""
    side = max(1, math.ceil(math.sqrt(n_drones)))
    city = simcity.generate(CITY_STYLE, CITY_SEED, size_m=side * REGION_M if side > 4 else None)
    prior = city_disturb(city, 0.3, 0).prior.astype(np.float32)
    res = city.nav_res
    cells = int(round(REGION_M / res))
    intr = render.camera_intrinsics(IMAGE, IMAGE)
    simkp = SimKeypoints()
    tracks = []
    for i in range(n_drones):
        r, c = divmod(i, side)
        x0, y0 = city.origin[0] + c * REGION_M, city.origin[1] + r * REGION_M
        cx, cy = x0 + REGION_M / 2, y0 + REGION_M / 2
        rng = np.random.default_rng(1000 + i)
        views = []
        for k in range(frames_per_drone):
            a = 2 * math.pi * (k / frames_per_drone + i / max(n_drones, 1))
            x, y, yaw = cx + RADIUS_M * math.cos(a), cy + RADIUS_M * math.sin(a), a + math.pi / 2
            T = render.camera_pose(x, y, ALTITUDE_M, yaw, PITCH)
            rgb, depth = render.render(city, T, intr, IMAGE, IMAGE)
            obs = Observation(
                frame=k, moment=k, pose=(x, y, yaw), altitude=ALTITUDE_M, world_T_camera=T, intrinsics=intr
            )
            pts, sig = simkp.sample(obs, depth, spec, rng)
            views.append(
                View(
                    image=encode_image(rgb, "jpeg", jpeg_quality=90),
                    world_T_camera=T.astype(np.float64),
                    drone_pose=np.array([x, y, ALTITUDE_M, yaw], np.float64),
                    points=pts,
                    sigma=sig,
                )
            )
        region = prior[r * cells : (r + 1) * cells, c * cells : (c + 1) * cells].copy()
        tracks.append(Track(f"fleet{i:02d}", (x0, y0), region, views))
    return tracks


# ---------------------------------------------------------------------------------------------- services
def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def mapper_help() -> str:
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "mapper", "--help"], cwd=REPO, capture_output=True, text=True
    )
    return out.stdout


class Proc:
    """A child process logging to a file; :meth:`wait_line` waits for its ready line."""

    def __init__(self, name: str, argv: list[str], log_path: Path, env: dict[str, str]) -> None:
        self.name, self.log_path = name, log_path
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        self.popen = subprocess.Popen(argv, cwd=REPO, env=env, stdout=self._log, stderr=subprocess.STDOUT)

    def wait_line(self, prefix: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            text = self.log_path.read_text(errors="replace")
            if any(line.startswith(prefix) for line in text.splitlines()):
                return
            if self.popen.poll() is not None:
                break
            time.sleep(0.05)
        raise RuntimeError(
            f"{self.name} not ready (rc={self.popen.poll()}); log {self.log_path}:\n"
            + self.log_path.read_text(errors="replace")[-3000:]
        )

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)
        self._log.close()


class Stack:
    """A ``vgf router`` and ``len(instances)`` ``vgf mapper`` processes on a free loopback port."""

    def __init__(self, log_dir: Path, tag: str, model: Path, instances: Sequence[str], extra: list[str]):
        self.log_dir, self.tag, self.model = log_dir, tag, model
        self.instances, self.extra = list(instances), list(extra)
        self.endpoint = free_endpoint()
        self.procs: list[Proc] = []

    def __enter__(self) -> Stack:
        env = {**os.environ}
        env.pop("ZENOH_CONFIG", None)
        py = [sys.executable, "-m", "services.cli"]
        try:
            router = Proc(
                "router",
                [*py, "router", "--listen", self.endpoint, "--log-level", "WARNING"],
                self.log_dir / f"{self.tag}-router.log",
                env,
            )
            self.procs.append(router)
            router.wait_line("router ready")
            threads = self.extra[self.extra.index("--threads") + 1] if "--threads" in self.extra else "1"
            for inst in self.instances:
                argv = [*py, "mapper", "--model", str(self.model), "--runtime.mode", "client"]
                argv += ["--runtime.connect", self.endpoint, "--runtime.instance", inst]
                argv += ["--runtime.log-level", "WARNING", *self.extra]
                log_path = self.log_dir / f"{self.tag}-{inst}.log"
                self.procs.append(Proc(inst, argv, log_path, {**env, "OMP_NUM_THREADS": threads}))
            for p in self.procs[1:]:
                p.wait_line("ready ")
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        for p in reversed(self.procs):
            p.stop()
        self.procs.clear()


# ---------------------------------------------------------------------------------------------- the fleet
class Fleet:
    """This process's side: one client session putting every drone's frames and collecting the tiles."""

    def __init__(self, endpoint: str, tracks: list[Track]) -> None:
        self.tracks = tracks
        self.session = open_session(
            RuntimeConfig(service="bench", instance="fleet", mode="client", connect=[endpoint])
        )
        self.session_id = int(time.time() * 1000)
        self.seq = [0] * len(tracks)
        """The last seq put per drone (never reset: one epoch per drone for the whole stack)."""
        self.put_at: dict[tuple[int, int], float] = {}
        """(drone index, seq) -> stamp of every frame put."""
        self.tile_at: dict[tuple[int, int], float] = {}
        """(drone index, seq) -> arrival of its first tile."""
        self.duplicates = 0
        """Tiles for a frame that already had one (two mappers serving one drone)."""
        self.prior_tiles: set[int] = set()
        self.bad_tiles = 0
        self.last_tile = time.monotonic()
        self._index = {t.drone: i for i, t in enumerate(tracks)}
        self._lock = threading.Lock()
        self._pub_frame = [declare_publisher(self.session, keys.frame_key(t.drone)) for t in tracks]
        self._pub_kp = [declare_publisher(self.session, keys.keypoints_key(t.drone)) for t in tracks]
        self._pub_prior = [declare_publisher(self.session, keys.prior_key(t.drone)) for t in tracks]
        self._sub = self.session.declare_subscriber(keys.any_drone("update"), self._on_tile)

    def _on_tile(self, sample) -> None:  # Zenoh thread
        t = time.time()
        try:
            msg = decode(sample.payload.to_bytes(), HeightMapTile)
        except Exception:  # noqa: BLE001 - counted, never raised into Zenoh
            self.bad_tiles += 1
            return
        i = self._index.get(msg.drone_id)
        if i is None:
            return
        with self._lock:
            self.last_tile = time.monotonic()
            if msg.frame_seq is None:
                self.prior_tiles.add(i)
            elif (i, msg.frame_seq) in self.tile_at:
                self.duplicates += 1
            else:
                self.tile_at[(i, msg.frame_seq)] = t

    def close(self) -> None:
        try:
            self._sub.undeclare()
        finally:
            self.session.close()

    def wait_matching(self, drones: Iterable[int] | None = None, timeout: float = 30.0) -> None:
        """Wait until the mappers subscribe to the priors and (for ``drones``, default the first) the
        frames and keypoints (with ``--fleet.subscribe owned`` only once they have a drone's prior)."""
        deadline = time.monotonic() + timeout
        ids = [0] if drones is None else list(drones)
        pubs = [self._pub_prior[0], *(self._pub_frame[i] for i in ids), *(self._pub_kp[i] for i in ids)]
        while not all(getattr(p.matching_status, "matching", False) for p in pubs):
            if time.monotonic() > deadline:
                raise RuntimeError("the mapper never subscribed to frames, keypoints and priors")
            time.sleep(0.02)

    def send_priors(self, drones: Iterable[int], timeout: float = 60.0) -> None:
        """Put each drone's prior (BLOCK) until its whole-map tile comes back."""
        todo = set(drones)
        with self._lock:
            self.prior_tiles -= todo
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                todo -= self.prior_tiles
            if not todo:
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"priors not confirmed for {sorted(self.tracks[i].drone for i in todo)}")
            for i in sorted(todo):
                t = self.tracks[i]
                msg = HeightMap(
                    drone_id=t.drone, version=0, x0=t.origin[0], y0=t.origin[1], res=2.0, heights=t.prior,
                    confidence=np.ones_like(t.prior), prior_id=1000 + i,
                )  # fmt: skip
                self._pub_prior[i].put(encode(msg))
            wait_until = time.monotonic() + 3.0
            while time.monotonic() < wait_until:
                with self._lock:
                    if not (todo - self.prior_tiles):
                        break
                time.sleep(0.02)

    def put(self, i: int) -> None:
        """Put drone ``i``'s next keypoints and frame with a fresh seq and stamp."""
        t = self.tracks[i]
        self.seq[i] += 1
        seq = self.seq[i]
        v = t.views[seq % len(t.views)]
        stamp = time.time()
        kp = Keypoints(
            drone_id=t.drone, frame_seq=seq, points=v.points, track_ids=np.arange(len(v.points)),
            obs_counts=np.ones(len(v.points), np.int32), sigma=v.sigma, stamp=stamp, session=self.session_id,
        )  # fmt: skip
        fr = Frame(
            drone_id=t.drone, seq=seq, stamp=stamp, image=v.image, intrinsics=INTRINSICS,
            world_T_camera=v.world_T_camera, drone_pose=v.drone_pose, session=self.session_id,
        )  # fmt: skip
        kp_data, fr_data = encode(kp), encode(fr)
        self._pub_kp[i].put(kp_data)
        self._pub_frame[i].put(fr_data)
        with self._lock:
            self.put_at[(i, seq)] = stamp

    def counters(self, instances: Sequence[str]) -> tuple[dict[str, int], dict[str, Status]]:
        """The mappers' counters summed over ``instances``, and each one's Status."""
        total: dict[str, int] = {}
        each: dict[str, Status] = {}
        for inst in instances:
            got, errors = get_messages(self.session, keys.status_key("mapper", inst), Status, timeout=3.0)
            if not got:
                raise RuntimeError(f"mapper {inst} did not answer its status query: {errors}")
            each[inst] = got[0]
            for k, v in got[0].counters.items():
                total[k] = total.get(k, 0) + int(v)
        return total, each

    def drain(self, instances: Sequence[str], quiet_s: float = 1.0, timeout: float = 20.0) -> dict[str, int]:
        """Wait until no tile came for ``quiet_s`` and the counters stand still; returns them."""
        deadline = time.monotonic() + timeout
        last, _ = self.counters(instances)
        while time.monotonic() < deadline:
            time.sleep(quiet_s / 2)
            now, _ = self.counters(instances)
            with self._lock:
                quiet = time.monotonic() - self.last_tile >= quiet_s
            if quiet and now == last:
                return now
            last = now
        return last


INTRINSICS = Intrinsics(
    **dict(zip(("fx", "fy", "cx", "cy"), (float(v) for v in render.camera_intrinsics(IMAGE, IMAGE))))
)


# ---------------------------------------------------------------------------------------------- rows
@dataclass
class Row:
    phase: str
    """``fleet`` or ``saturation``."""
    label: str
    instances: int
    drones: int
    rate_hz: float
    seconds: float
    model: str = "lite"
    batch: int | None = None
    put: int = 0
    tiles: int = 0
    superseded: int = 0
    dropped: int = 0
    dropped_reasons: dict[str, int] = field(default_factory=dict)
    unaccounted: int = 0
    duplicates: int = 0
    zenoh_lost: int = 0
    """Frames and keypoints put that reached no mapper's subscriber (``received``): a hint for unaccounted
    frames (with two mappers subscribing to all, every instance receives every frame and the key filter
    refuses it after; with ``--fleet.subscribe owned`` only the owner receives it)."""
    subscribe: str = "all"
    """The mappers' ``--fleet.subscribe`` (2-mapper rows)."""
    received_per_put: float = 0.0
    """Samples (frames and keypoints) the mappers received together per sample put: the fan-out."""
    offered_per_s: float = 0.0
    moments_per_s: float = 0.0
    frame_to_tile_p50_ms: float | None = None
    frame_to_tile_p95_ms: float | None = None
    frame_to_tile_max_ms: float | None = None
    measured_frames: int = 0
    put_lag_p95_ms: float = 0.0
    bench_cpu_share: float = 0.0
    per_instance_processed: dict[str, int] = field(default_factory=dict)
    mapper_metrics: dict[str, float] = field(default_factory=dict)
    """The mapper's own figures at the end of the row (recent moments, mean over instances):
    ``batch_size_mean``, ``step_ms_p50`` and ``model_ms_p50`` (a moment's share of its batch)."""
    counters: dict[str, int] = field(default_factory=dict)
    failure: str = ""

    @property
    def superseded_share(self) -> float:
        return self.superseded / self.put if self.put else 0.0


def account(put: int, tiles: int, delta: dict[str, int]) -> tuple[int, int, dict[str, int], int]:
    """``(superseded, dropped, dropped_reasons, unaccounted)`` of a row (module docstring, Accounting)."""
    superseded = delta.get("superseded", 0) + delta.get("dropped_superseded", 0)
    reasons = {r: delta.get(r, 0) for r in DROP_REASONS}
    reasons = {k: v for k, v in reasons.items() if v}
    dropped = sum(reasons.values())
    return superseded, dropped, reasons, put - tiles - superseded - dropped


def run_row(
    fleet: Fleet, row: Row, drone_ids: Sequence[int], instances: Sequence[str], warmup_s: float
) -> Row:
    """Put frames of ``drone_ids`` at ``row.rate_hz`` each for ``warmup_s + row.seconds``, drain, account."""
    before, st_before = fleet.counters(instances)
    dup0 = fleet.duplicates
    n = len(drone_ids)
    period = 1.0 / row.rate_hz
    first_seq = {i: fleet.seq[i] + 1 for i in drone_ids}
    t_start = time.monotonic() + 0.05
    t_meas, t_end = t_start + warmup_s, t_start + warmup_s + row.seconds
    w_meas0 = time.time() + (t_meas - time.monotonic())
    cpu0, wall0 = time.process_time(), time.monotonic()
    lags: list[float] = []
    measured: list[tuple[int, int]] = []
    k = 0
    while True:
        done = False
        for j, i in enumerate(drone_ids):
            due = t_start + (k + j / n) * period
            if due >= t_end:
                done = True
                break
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            lags.append(max(0.0, time.monotonic() - due) * 1e3)
            fleet.put(i)
            if due >= t_meas:
                measured.append((i, fleet.seq[i]))
        if done:
            break
        k += 1
    row.bench_cpu_share = (time.process_time() - cpu0) / max(1e-9, time.monotonic() - wall0)
    w_meas1 = w_meas0 + row.seconds
    after = fleet.drain(instances)
    _, st_after = fleet.counters(instances)
    delta = {k: after.get(k, 0) - before.get(k, 0) for k in set(after) | set(before)}
    frames = [(i, s) for i in drone_ids for s in range(first_seq[i], fleet.seq[i] + 1)]
    with fleet._lock:
        tiles = [fr for fr in frames if fr in fleet.tile_at]
        arrivals = [fleet.tile_at[fr] for fr in tiles]
        lat = [(fleet.tile_at[fr] - fleet.put_at[fr]) * 1e3 for fr in measured if fr in fleet.tile_at]
        row.duplicates = fleet.duplicates - dup0
    row.put, row.tiles = len(frames), len(tiles)
    row.superseded, row.dropped, row.dropped_reasons, row.unaccounted = account(row.put, row.tiles, delta)
    row.measured_frames = len(measured)
    row.offered_per_s = len(measured) / row.seconds
    row.moments_per_s = sum(1 for t in arrivals if w_meas0 <= t < w_meas1) / row.seconds
    if lat:
        row.frame_to_tile_p50_ms = float(np.percentile(lat, 50))
        row.frame_to_tile_p95_ms = float(np.percentile(lat, 95))
        row.frame_to_tile_max_ms = float(np.max(lat))
    else:
        row.failure = "no tile came back for any measured frame"
    row.put_lag_p95_ms = float(np.percentile(lags, 95)) if lags else 0.0
    row.per_instance_processed = {
        inst: int(st_after[inst].counters.get("processed", 0))
        - int(st_before[inst].counters.get("processed", 0))
        for inst in instances
    }
    row.counters = {k: delta.get(k, 0) for k in SHOWN_COUNTERS if delta.get(k, 0)}
    fan_out = len(instances) if row.subscribe == "all" else 1
    row.zenoh_lost = 2 * row.put * fan_out - delta.get("received", 0)
    row.received_per_put = delta.get("received", 0) / (2 * row.put) if row.put else 0.0
    for name in ("batch_size_mean", "step_ms_p50", "model_ms_p50"):
        got = [st.metrics[name] for st in st_after.values() if name in st.metrics]
        if got:
            row.mapper_metrics[name] = round(float(np.mean(got)), 2)
    return row


def shares_fleet(fleet: Fleet, instances: Sequence[str]) -> bool:
    """Whether every mapper instance says it shares a fleet (its Status carries ``drones``)."""
    _, each = fleet.counters(instances)
    return all(getattr(st, "drones", None) is not None for st in each.values())


# ---------------------------------------------------------------------------------------------- phases
def fleet_phase(
    args, tracks: list[Track], n_list: list[int], inst_counts: list[int], help_text: str
) -> tuple[list[Row], list[str]]:
    rows: list[Row] = []
    notes: list[str] = []
    modes = [(n, "all") for n in inst_counts]
    if 2 in inst_counts and "--fleet.subscribe" in help_text:
        modes.append((2, "owned"))
    for n_inst, subscribe in modes:
        if n_inst == 2 and "--fleet.shard" not in help_text:
            notes.append("2-mapper rows skipped: vgf mapper has no --fleet.shard yet")
            continue
        instances = INSTANCE_NAMES[:n_inst]
        extra = ["--fleet.shard", "--fleet.subscribe", subscribe] if n_inst > 1 else []
        name = f"fleet-x{n_inst}" + ("-owned" if subscribe == "owned" else "")
        with Stack(args.log_dir, name, SHIPPED_LITE, instances, extra) as stack:
            fleet = Fleet(stack.endpoint, tracks)
            try:
                fleet.wait_matching([] if subscribe == "owned" else None)
                if n_inst > 1:
                    time.sleep(1.0)  # both mappers see each other's liveliness token
                    if not shares_fleet(fleet, instances):
                        notes.append(
                            "2-mapper rows skipped: vgf mapper takes --fleet.shard but does not share "
                            "the fleet yet (its Status has no drones)"
                        )
                        continue
                fleet.send_priors(range(max(n_list)))
                fleet.wait_matching(range(max(n_list)))  # owned: each drone's owner subscribed to it
                for k, n in enumerate(n_list):
                    row = Row(
                        "fleet",
                        f"{n_inst} mapper{'s' if n_inst > 1 else ''}"
                        + (" owned" if subscribe == "owned" else ""),
                        n_inst,
                        n,
                        RATE_HZ,
                        args.seconds,
                        subscribe=subscribe,
                    )
                    warm = args.warmup_s * (2 if k == 0 else 1)
                    rows.append(run_row(fleet, row, list(range(n)), instances, warm))
                    print_row(rows[-1])
            finally:
                fleet.close()
    return rows, notes


def paper_onnx(tmp: Path) -> Path:
    """The ``paper`` config exported with random weights (timing does not depend on the weights)."""
    import torch  # deferred: the optional train extra

    from pipeline.export import export_onnx  # deferred: imports torch
    from services.mapper.model import build_model  # deferred: imports torch
    from services.mapper.model_config import make_config  # deferred: beside the torch imports

    torch.manual_seed(0)
    return export_onnx(build_model(make_config("paper")).eval(), tmp / "paper.onnx")


def saturation_phase(args, tracks: list[Track], help_text: str, tmp: Path) -> tuple[list[Row], list[str]]:
    rows: list[Row] = []
    notes: list[str] = []
    if "--batch.max-size" not in help_text:
        notes.append("saturation rows skipped: vgf mapper has no --batch.max-size yet (batched vs unbatched)")
        return rows, notes
    models: dict[str, Path] = {}
    for name in args.sat_models:
        if name == "lite":
            models["lite"] = SHIPPED_LITE
            continue
        try:
            models["paper"] = paper_onnx(tmp)
        except ImportError as e:
            notes.append(f"paper saturation rows skipped: no torch to export the paper config ({e})")
    drones = list(range(SAT_DRONES))
    for name, model in models.items():
        for batch in (1, 8):
            extra = ["--threads", "2", "--batch.max-size", str(batch)]
            with Stack(args.log_dir, f"sat-{name}-b{batch}", model, INSTANCE_NAMES[:1], extra) as stack:
                fleet = Fleet(stack.endpoint, tracks)
                try:
                    fleet.wait_matching()
                    fleet.send_priors(drones)
                    rate = args.sat_rate_hz or SAT_RATE_HZ[name]
                    row = Row(
                        "saturation",
                        f"{name} batch {batch}",
                        1,
                        SAT_DRONES,
                        rate,
                        args.sat_seconds,
                        name,
                        batch,
                    )
                    rows.append(run_row(fleet, row, drones, INSTANCE_NAMES[:1], args.warmup_s * 2))
                    print_row(rows[-1])
                finally:
                    fleet.close()
    return rows, notes


# ---------------------------------------------------------------------------------------------- output
def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


HEAD = (
    f"{'phase':<10} {'config':<16} {'drones':>6} {'offer/s':>8} {'moments/s':>9} {'p50 ms':>7} {'p95 ms':>7} "
    f"{'put':>6} {'tiles':>6} {'supers':>6} {'dropped':>7} {'unacc':>5} {'lag95':>6} {'CPU':>5}"
)


def print_row(r: Row) -> None:
    print(
        f"{r.phase:<10} {r.label:<16} {r.drones:>6} {r.offered_per_s:8.1f} {r.moments_per_s:9.1f} "
        f"{_ms(r.frame_to_tile_p50_ms):>7} {_ms(r.frame_to_tile_p95_ms):>7} {r.put:>6} {r.tiles:>6} "
        f"{r.superseded:>6} {r.dropped:>7} {r.unaccounted:>5} {r.put_lag_p95_ms:6.1f} "
        f"{100 * r.bench_cpu_share:4.0f}%"
        + (f"  fan-out {r.received_per_put:.2f}" if r.phase == "fleet" and r.instances > 1 else "")
        + (f"  FAILED: {r.failure}" if r.failure else "")
        + (f"  dropped: {r.dropped_reasons}" if r.dropped_reasons else "")
        + (f"  {r.duplicates} duplicate tiles" if r.duplicates else "")
        + (f"  {r.zenoh_lost} samples never reached a mapper (no counter)" if r.zenoh_lost else "")
        + ("  NOT saturated" if r.phase == "saturation" and r.superseded_share < SATURATED_SHARE else ""),
        flush=True,
    )


def _find(rows: list[Row], **kw) -> Row | None:
    for r in rows:
        if all(getattr(r, k) == v for k, v in kw.items()):
            return r
    return None


def summarize(rows: list[Row]) -> dict[str, object]:
    res: dict[str, object] = {}
    for n_inst, sub, suffix in ((1, "all", ""), (2, "all", "_x2"), (2, "owned", "_x2_owned")):
        r16 = _find(rows, phase="fleet", instances=n_inst, drones=16, subscribe=sub)
        res[f"received_per_put_16{suffix}"] = round(r16.received_per_put, 3) if r16 else None
        res[f"moments_per_s_16{suffix}"] = round(r16.moments_per_s, 2) if r16 and not r16.failure else None
        res[f"frame_to_tile_p95_ms_16{suffix}"] = (
            round(r16.frame_to_tile_p95_ms, 1) if r16 and r16.frame_to_tile_p95_ms is not None else None
        )
        res[f"unaccounted_16{suffix}"] = r16.unaccounted if r16 else None
    for name, key in (("lite", "batch_speedup_8"), ("paper", "batch_speedup_8_paper")):
        b1 = _find(rows, phase="saturation", model=name, batch=1)
        b8 = _find(rows, phase="saturation", model=name, batch=8)
        ok = b1 and b8 and b1.moments_per_s > 0 and not b8.failure
        res[key] = round(b8.moments_per_s / b1.moments_per_s, 3) if ok else None  # type: ignore[union-attr]
        res[f"moments_per_s_sat_{name}_b1"] = round(b1.moments_per_s, 2) if b1 else None
        res[f"moments_per_s_sat_{name}_b8"] = round(b8.moments_per_s, 2) if b8 else None
    res["unaccounted_frames"] = sum(abs(r.unaccounted) for r in rows)
    res["zenoh_lost_samples"] = sum(r.zenoh_lost for r in rows)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="N = 2, 16, 6 s rows (about 2 minutes)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures to this JSON file")
    ap.add_argument(
        "--drones", default=None, help="comma-separated drone counts (default 1,2,4,8,16; quick 2,16)"
    )
    ap.add_argument("--instances", default="1,2", help="comma-separated mapper instance counts (default 1,2)")
    ap.add_argument(
        "--seconds", type=float, default=None, help="measured seconds per fleet row (20; quick 6)"
    )
    ap.add_argument("--warmup-s", type=float, default=2.0, help="warm-up seconds before each row (default 2)")
    ap.add_argument(
        "--sat-seconds", type=float, default=None, help="measured seconds per saturation row (15; quick 6)"
    )
    ap.add_argument(
        "--sat-rate-hz", type=float, default=None, help="frames/s per drone offered when saturating"
    )
    ap.add_argument("--no-saturation", action="store_true", help="skip the batched/unbatched saturation rows")
    ap.add_argument("--no-fleet", action="store_true", help="skip the 2 Hz fleet rows (saturation rows only)")
    ap.add_argument(
        "--sat-models", default="lite,paper", help="models of the saturation rows (default lite,paper)"
    )
    ap.add_argument(
        "--frames-per-drone", type=int, default=None, help="pre-rendered views per drone (24; quick 12)"
    )
    ap.add_argument("--log-dir", type=Path, default=REPO / "runs" / "bench_fleet", help="the services' logs")
    args = ap.parse_args(argv)
    n_list = [int(v) for v in (args.drones or ("2,16" if args.quick else "1,2,4,8,16")).split(",") if v]
    inst_counts = [int(v) for v in args.instances.split(",") if v]
    args.sat_models = [m for m in args.sat_models.split(",") if m]
    if any(m not in SAT_RATE_HZ for m in args.sat_models):
        ap.error(f"--sat-models: choose from {sorted(SAT_RATE_HZ)}")
    if not n_list or min(n_list) < 1 or any(c not in (1, 2) for c in inst_counts):
        ap.error("--drones needs counts >= 1 and --instances 1 and/or 2")
    args.seconds = args.seconds or (6.0 if args.quick else 20.0)
    args.sat_seconds = args.sat_seconds or (6.0 if args.quick else 15.0)
    frames_per_drone = args.frames_per_drone or (12 if args.quick else 24)
    args.log_dir.mkdir(parents=True, exist_ok=True)
    t_all = time.monotonic()
    load0 = os.getloadavg()

    help_text = mapper_help()
    n_tracks = max(0 if args.no_fleet else max(n_list), 0 if args.no_saturation else SAT_DRONES, 1)
    t = time.monotonic()
    tracks = prerender(n_tracks, frames_per_drone, WindowSpec(20, 2.0))
    render_s = time.monotonic() - t
    print(
        f"fleet bench: {n_tracks} drones x {frames_per_drone} views pre-rendered in {render_s:.1f} s; "
        f"load average {load0[0]:.2f} on {os.cpu_count()} CPUs"
    )
    print(HEAD)
    rows, notes = ([], []) if args.no_fleet else fleet_phase(args, tracks, n_list, inst_counts, help_text)
    if not args.no_saturation:
        with tempfile.TemporaryDirectory(prefix="vgf-fleet-bench-") as td:
            sat_rows, sat_notes = saturation_phase(args, tracks, help_text, Path(td))
        rows += sat_rows
        notes += sat_notes
    for note in notes:
        print(f"  note: {note}")
    res = summarize(rows)
    for name, key in (("lite", "batch_speedup_8"), ("paper", "batch_speedup_8_paper")):
        if res[key] is not None:
            print(
                f"batching at 8 drones ({name}): {res[f'moments_per_s_sat_{name}_b8']} / "
                f"{res[f'moments_per_s_sat_{name}_b1']} moments/s = {res[key]}x"
            )
    targets = [
        ("unaccounted_frames", "==", 0),
        ("unaccounted_16", "==", 0),
        ("frame_to_tile_p95_ms_16", "<=", 500.0),
        ("batch_speedup_8", ">=", 1.5),
        ("batch_speedup_8_paper", ">=", 1.5),
    ]
    for key, op, target in targets:
        v = res.get(key)
        if v is None:
            print(f"  {key:<24} {'-':>9}  target {op} {target:g}  not measured")
            continue
        fv = float(v)  # type: ignore[arg-type]
        ok = fv == target if op == "==" else fv <= target if op == "<=" else fv >= target
        print(f"  {key:<24} {fv:9.3f}  target {op} {target:g}  {'met' if ok else 'MISSED'}")
    failed = [r for r in rows if r.failure]
    total_s = time.monotonic() - t_all
    print(f"total {total_s:.0f} s; load average now {os.getloadavg()[0]:.2f}")
    res.update(
        {
            "rows": [
                {**{k: v for k, v in vars(r).items()}, "superseded_share": round(r.superseded_share, 3)}
                for r in rows
            ],
            "notes": notes,
            "rate_hz": RATE_HZ,
            "sat_drones": SAT_DRONES,
            "sat_rate_hz": {k: args.sat_rate_hz or v for k, v in SAT_RATE_HZ.items()},
            "seconds": args.seconds,
            "sat_seconds": args.sat_seconds,
            "warmup_s": args.warmup_s,
            "frames_per_drone": frames_per_drone,
            "prerender_s": round(render_s, 2),
            "total_s": round(total_s, 1),
            "quick": args.quick,
            "cpu": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "load_avg_1m_start": round(load0[0], 2),
            "load_avg_1m_end": round(os.getloadavg()[0], 2),
            "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
        }
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
