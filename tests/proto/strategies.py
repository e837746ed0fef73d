"""Hypothesis strategies producing valid instances of every wire message."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from proto import (
    Frame,
    Goal,
    HeightMap,
    HeightMapTile,
    Image,
    Intrinsics,
    Keypoints,
    MapInfo,
    Path,
    Pose,
    Status,
)
from proto.image import encode_image

ID_ALPHABET = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-"

ids = st.builds(
    lambda first, rest: first + rest,
    st.sampled_from("abcdefghijklmnopqrstuvwxyz0123456789"),
    st.text(ID_ALPHABET, max_size=20),
).filter(lambda s: s not in ("status", "alive"))
seqs = st.integers(0, 2**63 - 1)
stamps = st.floats(0, 4e9, allow_nan=False)
coords = st.floats(-1e6, 1e6, allow_nan=False)
pos = st.floats(1e-3, 1e4, allow_nan=False)
resolutions = st.floats(0.01, 1000.0, allow_nan=False)
sessions = st.none() | st.integers(0, 2**63 - 1)
crss = (
    st.none()
    | st.builds(lambda code: f"EPSG:{code}", st.integers(2000, 32767))
    | st.builds(
        lambda name: f'LOCAL_CS["{name}",UNIT["metre",1]]',
        st.text(st.characters(exclude_categories=("Cc", "Cs"), exclude_characters='"'), max_size=30),
    )
)
"""Optional CRS texts: an authority code or a small WKT with any (unquoted-quote-free) name."""


def f32(shape, nan: bool = False, lo: float = -1e4, hi: float = 1e4):
    elems = st.floats(lo, hi, width=32, allow_nan=False)
    if nan:
        elems = st.one_of(elems, st.just(float("nan")))
    return hnp.arrays(np.float32, shape, elements=elems)


@st.composite
def rigid(draw) -> np.ndarray:
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    w, x, y, z = q / np.linalg.norm(q)
    T = np.eye(4)
    T[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    T[:3, 3] = draw(st.lists(coords, min_size=3, max_size=3))
    return T


intrinsics = st.builds(Intrinsics, fx=pos, fy=pos, cx=coords, cy=coords)


@st.composite
def images(draw, h: int | None = None, w: int | None = None) -> Image:
    h = h or draw(st.integers(1, 12))
    w = w or draw(st.integers(1, 12))
    rgb = draw(hnp.arrays(np.uint8, (h, w, 3)))
    return encode_image(rgb, draw(st.sampled_from(["rgb8", "png", "jpeg"])))


@st.composite
def frames(draw) -> Frame:
    h, w = draw(st.integers(1, 10)), draw(st.integers(1, 10))
    depth = draw(
        st.none()
        | hnp.arrays(
            np.float32, (h, w), elements=st.one_of(st.floats(0, 1e3, width=32), st.just(float("inf")))
        )
    )
    with_slam = draw(st.booleans())
    return Frame(
        drone_id=draw(ids),
        seq=draw(seqs),
        stamp=draw(stamps),
        image=draw(images(h, w)),
        intrinsics=draw(intrinsics),
        world_T_camera=draw(rigid()),
        depth=depth,
        slam_image=draw(images()) if with_slam else None,
        slam_intrinsics=draw(intrinsics) if with_slam else None,
        drone_pose=draw(st.none() | hnp.arrays(np.float64, (4,), elements=coords)),
        session=draw(sessions),
    )


poses = st.builds(
    Pose, drone_id=ids, seq=seqs, stamp=stamps, x=coords, y=coords, z=coords, yaw=coords, session=sessions
)


@st.composite
def keypoints(draw) -> Keypoints:
    n = draw(st.integers(0, 30))
    return Keypoints(
        drone_id=draw(ids),
        frame_seq=draw(seqs),
        stamp=draw(stamps),
        points=draw(f32((n, 3))),
        track_ids=draw(hnp.arrays(np.int64, (n,))),
        obs_counts=draw(hnp.arrays(np.int32, (n,), elements=st.integers(1, 2**31 - 1))),
        sigma=draw(f32((n,), lo=0.0)),
    )


@st.composite
def height_maps(draw) -> HeightMap:
    h, w = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    return HeightMap(
        drone_id=draw(ids),
        version=draw(seqs),
        stamp=draw(stamps),
        x0=draw(coords),
        y0=draw(coords),
        res=draw(resolutions),
        heights=draw(f32((h, w), nan=True, lo=-1000.0)),
        confidence=draw(f32((h, w), lo=0.0, hi=1.0)),
        prior_id=draw(sessions),
        epoch=draw(st.none() | seqs),
        crs=draw(crss),
    )


@st.composite
def tiles(draw) -> HeightMapTile:
    h, w = draw(st.integers(0, 8)), draw(st.integers(0, 8))
    rows, cols = draw(st.integers(max(h, 1), 5000)), draw(st.integers(max(w, 1), 5000))
    return HeightMapTile(
        drone_id=draw(ids),
        version=draw(seqs),
        stamp=draw(stamps),
        x0=draw(coords),
        y0=draw(coords),
        res=draw(resolutions),
        grid_rows=rows,
        grid_cols=cols,
        row0=draw(st.integers(0, rows - h)),
        col0=draw(st.integers(0, cols - w)),
        heights=draw(f32((h, w), nan=True, lo=-1000.0)),
        confidence=draw(f32((h, w), lo=0.0, hi=1.0)),
        epoch=draw(seqs),
        frame_seq=draw(st.none() | seqs),
        frame_stamp=draw(st.none() | stamps),
        prior_id=draw(sessions),
        crs=draw(crss),
    )


goals = st.builds(Goal, drone_id=ids, goal_id=seqs, stamp=stamps, x=coords, y=coords, z=coords)


@st.composite
def paths(draw) -> Path:
    status = draw(st.sampled_from(["ok", "no-path", "replanning", "unchanged"]))
    m = draw(st.integers(1 if status == "ok" else 0, 20))
    cost = draw(st.floats(0, 1e7)) if status == "ok" else draw(st.floats(0, 1e7) | st.just(float("inf")))
    return Path(
        drone_id=draw(ids),
        goal_id=draw(seqs),
        plan_seq=draw(seqs),
        stamp=draw(stamps),
        status=status,
        waypoints=draw(hnp.arrays(np.float64, (m, 3), elements=coords)),
        cost=cost,
        replan_ms=draw(st.floats(0, 1e5)),
        map_version=draw(seqs),
        map_epoch=draw(seqs),
        frame_seq=draw(st.none() | seqs),
        frame_stamp=draw(st.none() | stamps),
        reason=draw(st.text(max_size=40)),
    )


map_infos = st.builds(
    MapInfo,
    drone_id=ids,
    stamp=stamps,
    state=st.sampled_from(["mapping", "no-map"]),
    epoch=seqs,
    version=seqs,
    prior_id=sessions,
    grid_rows=st.integers(0, 5000),
    grid_cols=st.integers(0, 5000),
    res=resolutions,
    x0=coords,
    y0=coords,
    last_frame_seq=st.none() | seqs,
)


statuses = st.builds(
    Status,
    service=ids,
    instance=ids,
    drone_id=st.none() | ids,
    stamp=stamps,
    state=st.sampled_from(["ok", "degraded", "error"]),
    uptime_s=st.floats(0, 1e9),
    counters=st.dictionaries(ids, st.integers(0, 2**63 - 1), max_size=8),
    latency_p50_ms=st.floats(0, 1e6),
    latency_p95_ms=st.floats(0, 1e6),
    metrics=st.dictionaries(ids, coords, max_size=8),
)

ALL = {
    "Frame": frames(),
    "Pose": poses,
    "Keypoints": keypoints(),
    "HeightMap": height_maps(),
    "HeightMapTile": tiles(),
    "Goal": goals,
    "Path": paths(),
    "Status": statuses,
    "MapInfo": map_infos,
}
