"""Drone flights through a :class:`~sim.city.City`: smooth street-following paths at a flight altitude.

A flight is a sequence of frames at the SLAM frame rate. Each frame has the drone pose
``(x, y, yaw)`` (yaw counter-clockwise from east, the heading of travel) and the camera pose
``world_T_camera`` (OpenCV axes, camera to world): the camera sits at the drone's position and
altitude, looks along the heading and is pitched down by ``pitch``. Moments (where the mapper runs)
are every ``sub`` frames: moment ``t`` is frame ``t * sub + sub - 1`` (docs/CONTRACTS.md).

Paths follow the city's street graph (corridor graph indoors): a random walk from edge to edge that
prefers going straight, offset sideways a little from the centre line, with rounded corners. A
flight is accepted only if every frame is in free space at its altitude: the max-pooled navigation
map within ``clearance`` metres of the drone is at least ``margin`` metres below the altitude.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d, maximum_filter

from sim.city import City
from sim.render import camera_pose

OUTDOOR_ALTITUDE = (10.0, 30.0)
OUTDOOR_PITCH_DEG = (20.0, 40.0)
OUTDOOR_SPEED = 5.0  # m/s
INDOOR_ALTITUDE = (0.5, 0.5)
INDOOR_PITCH_DEG = (0.0, 10.0)
INDOOR_SPEED = 0.8
FPS = 10.0
SUB = 8  # frames per moment: 4 m between moments outdoors at 5 m/s and 10 Hz


@dataclass
class Flight:
    """One flight: ``F`` frames at ``fps``."""

    drone_poses: np.ndarray
    """float64 (F, 3): x, y (metres), yaw (radians, CCW from east)."""
    frame_poses: np.ndarray
    """float64 (F, 4, 4): camera-to-world pose of every frame."""
    altitude: float
    pitch: float
    """Camera pitch below the horizon (radians)."""
    fps: float
    sub: int

    @property
    def n_frames(self) -> int:
        return self.drone_poses.shape[0]

    @property
    def moment_frames(self) -> np.ndarray:
        """int64 (T,): frame index of each moment, ``t * sub + sub - 1``."""
        return np.arange(self.n_frames // self.sub) * self.sub + self.sub - 1

    @property
    def timestamps(self) -> np.ndarray:
        return np.arange(self.n_frames) / self.fps


class FlightError(RuntimeError):
    """No free flight could be found (e.g. the city is too dense for the altitude)."""


def free_space_max(city: City, clearance: float) -> tuple[np.ndarray, float]:
    """Max-pooled nav map dilated by ``clearance`` metres: ``(heights (H, W), res)``."""
    hm = city.height_map()
    k = 2 * int(np.ceil(clearance / city.nav_res)) + 1
    return maximum_filter(hm, size=k, mode="nearest"), city.nav_res


def _lattice_graph(city: City, altitude: float, step: float, clearance: float, margin: float):
    """Fallback graph for imported maps: a lattice of free points, edges along free straight lines."""
    hm, res = free_space_max(city, clearance)
    W, H = city.size_m
    xs = np.arange(city.origin[0] + step / 2, city.origin[0] + W, step)
    ys = np.arange(city.origin[1] + step / 2, city.origin[1] + H, step)
    idx = {}
    nodes = []
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            c, r = int((x - city.origin[0]) / res), int((y - city.origin[1]) / res)
            if hm[r, c] < altitude - margin:
                idx[(i, j)] = len(nodes)
                nodes.append((x, y))
    edges = []
    for (i, j), a in idx.items():
        for di, dj in ((1, 0), (0, 1)):
            b = idx.get((i + di, j + dj))
            if b is None:
                continue
            p, q = np.array(nodes[a]), np.array(nodes[b])
            s = np.linspace(0, 1, int(step / res) * 2 + 2)[:, None]
            pts = p + s * (q - p)
            cc = ((pts[:, 0] - city.origin[0]) / res).astype(int)
            rr = ((pts[:, 1] - city.origin[1]) / res).astype(int)
            if np.all(hm[rr, cc] < altitude - margin):
                edges.append((a, b))
    return np.array(nodes, dtype=np.float64).reshape(-1, 2), np.array(edges, dtype=np.int64).reshape(-1, 2)


def _random_route(
    nodes: np.ndarray, edges: np.ndarray, length: float, rng: np.random.Generator, allowed: np.ndarray
) -> np.ndarray | None:
    """Polyline (K, 2) of a random walk on the graph, starting part-way along a random edge."""
    ok = allowed[edges[:, 0]] & allowed[edges[:, 1]]
    E = edges[ok]
    if len(E) == 0:
        return None
    adj: dict[int, list[int]] = {}
    for a, b in E:
        adj.setdefault(int(a), []).append(int(b))
        adj.setdefault(int(b), []).append(int(a))
    a, b = E[rng.integers(len(E))]
    if rng.random() < 0.5:
        a, b = b, a
    f = rng.uniform(0.0, 0.8)
    start = nodes[a] + f * (nodes[b] - nodes[a])
    pts = [start, nodes[b]]
    total = float(np.linalg.norm(nodes[b] - start))
    prev, cur = int(a), int(b)
    for _ in range(200):
        if total >= length:
            break
        nbr = [n for n in adj.get(cur, []) if n != prev] or adj.get(cur, [])
        if not nbr:
            break
        heading = nodes[cur] - nodes[prev]
        heading = heading / (np.linalg.norm(heading) + 1e-9)
        straight = [
            n
            for n in nbr
            if np.dot((nodes[n] - nodes[cur]) / (np.linalg.norm(nodes[n] - nodes[cur]) + 1e-9), heading) > 0.9
        ]
        nxt = straight[0] if straight and rng.random() < 0.6 else nbr[int(rng.integers(len(nbr)))]
        pts.append(nodes[nxt])
        total += float(np.linalg.norm(nodes[nxt] - nodes[cur]))
        prev, cur = cur, nxt
    if total < length:
        return None
    return np.array(pts)


def _resample(poly: np.ndarray, ds: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    poly = poly[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    q = np.arange(0.0, s[-1], ds)
    return np.stack([np.interp(q, s, poly[:, 0]), np.interp(q, s, poly[:, 1])], axis=1)


def fly(
    city: City,
    seed: int,
    n_frames: int,
    sub: int = SUB,
    fps: float = FPS,
    altitude: float | None = None,
    pitch_deg: float | None = None,
    speed: float | None = None,
    margin_m: float | None = None,
    clearance: float | None = None,
    max_tries: int = 60,
) -> Flight:
    """A random free flight of ``n_frames`` frames, deterministic in ``(city, seed)``.

    Args:
        altitude: metres above ground (default uniform 10-30 m outdoors, 0.5 m indoors).
        pitch_deg: camera pitch below the horizon (default uniform 20-40 outdoors, 0-10 indoors).
        speed: metres per second (default 5 outdoors, 0.8 indoors).
        margin_m: keep the whole flight this far from the map border (default 60 m outdoors, 1.5 m
            indoors), so that the window ahead of the drone stays on the map.
        clearance: horizontal safety radius around the drone in metres (default 2 m / 0.25 m).
    """
    rng = np.random.default_rng(
        [int(seed) & 0xFFFFFFFF, zlib.crc32(city.style.encode()), int(city.seed) & 0xFFFFFFFF, 0xF11647]
    )
    indoor = city.indoor
    alt_rng = INDOOR_ALTITUDE if indoor else OUTDOOR_ALTITUDE
    pitch_rng = INDOOR_PITCH_DEG if indoor else OUTDOOR_PITCH_DEG
    speed = (INDOOR_SPEED if indoor else OUTDOOR_SPEED) if speed is None else float(speed)
    margin_m = (1.5 if indoor else 60.0) if margin_m is None else float(margin_m)
    clearance = (0.25 if indoor else 2.0) if clearance is None else float(clearance)
    v_margin = 0.05 if indoor else 2.0  # vertical margin below the altitude
    smooth_m = 0.4 if indoor else 6.0
    lateral = 0.0 if indoor else 3.0
    hmax, res = free_space_max(city, clearance)
    W, H = city.size_m
    x0, y0 = city.origin
    ds = speed / fps
    length = ds * n_frames + 4 * smooth_m + 2 * ds
    nodes, edges = city.graph_nodes, city.graph_edges
    lattice_alt = None
    for attempt in range(max_tries):
        alt = float(rng.uniform(*alt_rng)) if altitude is None else float(altitude)
        pitch = np.deg2rad(float(rng.uniform(*pitch_rng)) if pitch_deg is None else float(pitch_deg))
        if len(edges) == 0 or (lattice_alt is not None):
            if lattice_alt is None or abs(lattice_alt - alt) > 5.0:
                nodes, edges = _lattice_graph(city, alt, 40.0 if not indoor else 1.0, clearance, v_margin)
                lattice_alt = alt
        allowed = (
            (nodes[:, 0] > x0 + margin_m)
            & (nodes[:, 0] < x0 + W - margin_m)
            & (nodes[:, 1] > y0 + margin_m)
            & (nodes[:, 1] < y0 + H - margin_m)
        )
        route = _random_route(nodes, edges, length, rng, allowed)
        if route is None:
            if attempt > 5 and len(city.graph_edges) and lattice_alt is None:
                nodes, edges = _lattice_graph(city, alt, 40.0 if not indoor else 1.0, clearance, v_margin)
                lattice_alt = alt
            continue
        # lateral offset from the centre line, then smooth corners
        off = float(rng.uniform(-lateral, lateral))
        dense = _resample(route, min(0.25, ds / 2))
        tang = np.gradient(dense, axis=0)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True) + 1e-12
        normal = np.stack([tang[:, 1], -tang[:, 0]], axis=1)
        dense = dense + off * normal
        sig = smooth_m / min(0.25, ds / 2)
        dense = np.stack(
            [
                gaussian_filter1d(dense[:, 0], sig, mode="nearest"),
                gaussian_filter1d(dense[:, 1], sig, mode="nearest"),
            ],
            axis=1,
        )
        path = _resample(dense, ds)
        if len(path) < n_frames + 1:
            continue
        path = path[: n_frames + 1]
        xy = path[:n_frames]
        dxy = path[1:] - path[:-1]
        yaw = np.unwrap(np.arctan2(dxy[:, 1], dxy[:, 0]))
        yaw = gaussian_filter1d(yaw, max(1.0, 0.5 * smooth_m / ds), mode="nearest")
        c = np.floor((xy[:, 0] - x0) / res).astype(int)
        r = np.floor((xy[:, 1] - y0) / res).astype(int)
        if (c < 0).any() or (r < 0).any() or (c >= hmax.shape[1]).any() or (r >= hmax.shape[0]).any():
            continue
        if np.any(hmax[r, c] > alt - v_margin):
            if altitude is None and not indoor:  # try flying higher over this route
                need = float(hmax[r, c].max()) + v_margin + 0.5
                if need <= alt_rng[1]:
                    alt = need
                else:
                    continue
            else:
                continue
        yaw = np.mod(yaw + np.pi, 2 * np.pi) - np.pi
        drone = np.stack([xy[:, 0], xy[:, 1], yaw], axis=1)
        poses = np.stack([camera_pose(x, y, alt, a, pitch) for x, y, a in drone])
        return Flight(
            drone_poses=drone, frame_poses=poses, altitude=alt, pitch=float(pitch), fps=fps, sub=sub
        )
    raise FlightError(
        f"no free flight of {n_frames} frames found in {city.style} seed {city.seed} after {max_tries} tries"
    )


def sequence(city: City, seed: int, T: int = 8, sub: int = SUB, **kwargs) -> Flight:
    """A flight of ``T`` moments (``T * sub`` frames); see :func:`fly`."""
    return fly(city, seed, T * sub, sub=sub, **kwargs)


def is_free(city: City, flight: Flight, clearance: float = 0.0, v_margin: float = 0.0) -> bool:
    """True if every frame's position is at least ``v_margin`` above the map within ``clearance``."""
    hm, res = free_space_max(city, clearance) if clearance > 0 else (city.height_map(), city.nav_res)
    c = np.floor((flight.drone_poses[:, 0] - city.origin[0]) / res).astype(int)
    r = np.floor((flight.drone_poses[:, 1] - city.origin[1]) / res).astype(int)
    return bool(np.all(hm[r, c] <= flight.altitude - v_margin))
