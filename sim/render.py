"""A pinhole camera that ray-casts a :class:`~sim.scene.City` height field: RGB (uint8) + metric depth.

Camera model (docs/CONTRACTS.md): OpenCV pinhole, x right, y down, z forward; intrinsics
``(fx, fy, cx, cy)``; pixel ``(u, v)`` (integer column, row) looks along
``R @ [(u - cx) / fx, (v - cy) / fy, 1]`` where ``world_T_camera = [[R, t], [0, 1]]`` maps camera to
world. :func:`camera_intrinsics` puts the principal point at the image centre, ``((W - 1) / 2, (H - 1) / 2)``.

Depth is the z-depth along the optical axis (metres, float32), ``inf`` for sky. Casting walks the
grid per ray, compiled with numba (a hard dependency), in three levels: super blocks of
``SUPER_BLOCK x SUPER_BLOCK`` fine cells and blocks of ``BLOCK x BLOCK`` cells (per-block max-height
maps) let a ray skip every block it passes above, and inside a block the ray visits each fine cell
it crosses; a cell is a vertical column of its height, so a hit is either its side (the ray enters
the column below its top) or its top. The depth is therefore exact against the grid (up to float64
rounding). Shading (per pixel, compiled too): facade colours with window grids per material, shop
fronts, road markings, sidewalk tiles, noisy vegetation, sky gradient, Lambert sun shading, cast
shadows from :attr:`City.shadow_height`, distance fog; indoors a ceiling with light panels and
pictures on walls.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from sim import scene as C

FACE_TOP, FACE_XWALL, FACE_YWALL, FACE_OUTSIDE, FACE_SKY, FACE_CEILING = 0, 1, 2, 3, 4, 5
"""Hit kinds: a cell top, a column side crossed along x / y, flat ground outside the map, sky, ceiling."""

DEFAULT_HFOV_DEG = 90.0
OUTDOOR_FOG_M = 900.0
"""Distance (metres) over which fog takes 63% of a colour."""
INDOOR_FOG_M = 200.0


def camera_intrinsics(width: int = 224, height: int = 224, hfov_deg: float = DEFAULT_HFOV_DEG) -> np.ndarray:
    """float32 ``(4,)`` ``fx, fy, cx, cy`` with square pixels and the principal point at the centre."""
    fx = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return np.array([fx, fx, (width - 1) / 2.0, (height - 1) / 2.0], dtype=np.float32)


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``world_T_camera`` (float64 4x4) of a camera at ``eye`` looking at ``target`` (OpenCV axes)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def camera_pose(x: float, y: float, z: float, yaw: float, pitch: float) -> np.ndarray:
    """``world_T_camera`` of a camera at ``(x, y, z)``, heading ``yaw`` (CCW from east), pitched down."""
    cp, sp, cy, sy = np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    zc = np.array([cp * cy, cp * sy, -sp])
    xc = np.array([sy, -cy, 0.0])
    yc = np.cross(zc, xc)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = xc, yc, zc, (x, y, z)
    return T


def ray_directions(world_T_camera: np.ndarray, intrinsics, width: int, height: int) -> np.ndarray:
    """float64 ``(H*W, 3)`` world directions scaled so that the camera-z component is 1 (t = z-depth)."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    R = np.asarray(world_T_camera, dtype=np.float64)[:3, :3]
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    k = np.stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy, np.ones(u.size)], axis=1)
    return k[:, 0:1] * R[:, 0] + k[:, 1:2] * R[:, 1] + k[:, 2:3] * R[:, 2]


# =====================================================================================================
# Casting: the per-ray walk
# =====================================================================================================


def _scene_args(city: C.City) -> tuple:
    zmax = float(city.block_max.max()) + 1.0
    ceil = -1.0
    if city.ceiling is not None:
        ceil = float(city.ceiling)
        zmax = max(ceil, float(city.block_max.max()))
    return (
        city.heights,
        city.block_max,
        float(city.origin[0]),
        float(city.origin[1]),
        float(city.res),
        zmax,
        ceil,
        C.BLOCK,
    )


def _setup(o, d, H, W, x0, y0, res, zmax):
    """Vectorised entry into the map box: (t_enter, t_exit, entry_axis, invdx, invdy)."""
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    ox, oy, oz = o
    with np.errstate(divide="ignore", invalid="ignore"):
        invdx = np.where(dx != 0, 1.0 / np.where(dx != 0, dx, 1.0), np.inf)
        invdy = np.where(dy != 0, 1.0 / np.where(dy != 0, dy, 1.0), np.inf)
    X1, Y1 = x0 + W * res, y0 + H * res
    n = d.shape[0]
    inf = np.full(n, np.inf)
    tx0 = np.where(dx != 0, (x0 - ox) * invdx, np.where((ox >= x0) & (ox < X1), -np.inf, np.inf))
    tx1 = np.where(dx != 0, (X1 - ox) * invdx, np.where((ox >= x0) & (ox < X1), np.inf, -np.inf))
    ty0 = np.where(dy != 0, (y0 - oy) * invdy, np.where((oy >= y0) & (oy < Y1), -np.inf, np.inf))
    ty1 = np.where(dy != 0, (Y1 - oy) * invdy, np.where((oy >= y0) & (oy < Y1), np.inf, -np.inf))
    txa, txb = np.minimum(tx0, tx1), np.maximum(tx0, tx1)
    tya, tyb = np.minimum(ty0, ty1), np.maximum(ty0, ty1)
    with np.errstate(divide="ignore", invalid="ignore"):
        tz = np.where(dz != 0, (zmax - oz) / np.where(dz != 0, dz, 1.0), inf)
    tza = np.where(dz < 0, tz, np.where(oz <= zmax, -np.inf, np.inf))
    tzb = np.where(dz > 0, tz, np.where((dz < 0) | (oz <= zmax), np.inf, -np.inf))
    t_enter = np.maximum(np.maximum(np.maximum(txa, tya), tza), 0.0)
    t_exit = np.minimum(np.minimum(txb, tyb), tzb)
    axis = np.where((txa >= tya) & (txa >= tza) & (txa > 0), 0, np.where((tya >= tza) & (tya > 0), 1, -1))
    return t_enter, t_exit, axis.astype(np.int64), invdx, invdy


def _finish_miss(o, d, t, face, miss, ceil):
    """Rays that left the map: the ceiling (indoors), the ground plane outside the map, or the sky."""
    dz = d[:, 2]
    up = miss & (dz > 0)
    down = miss & (dz < 0)
    flat = miss & (dz == 0)
    if ceil > 0:
        t[up] = (ceil - o[2]) / dz[up]
        face[up] = FACE_CEILING
    else:
        t[up] = np.inf
        face[up] = FACE_SKY
    t[down] = -o[2] / dz[down]
    face[down] = FACE_OUTSIDE
    t[flat] = np.inf
    face[flat] = FACE_SKY


@numba.njit(parallel=False, cache=True)
def _cast_kernel(
    ox, oy, oz, d, t_enter, t_exit, axis0, invdx, invdy, heights, bmax, smax, x0, y0, res, B, SB
):
    """Walk each ray from its map entry: skip super blocks and blocks it passes above, test fine cells.

    Returns ``(t, r, c, face)`` per ray; ``face`` is -1 where the ray left the map without a hit.
    """
    H, W = heights.shape
    n = d.shape[0]
    t_all = np.full(n, np.inf)
    face = np.full(n, -1, dtype=np.int8)  # -1: missed the map (finished in NumPy)
    r_all = np.zeros(n, dtype=np.int32)
    c_all = np.zeros(n, dtype=np.int32)
    nbc = bmax.shape[1]
    nsc = smax.shape[1]
    for k in range(n):
        te = t_exit[k]
        t_in = t_enter[k]
        if not (t_in < te):
            continue
        dx, dy, dz = d[k, 0], d[k, 1], d[k, 2]
        ivx, ivy = invdx[k], invdy[k]
        c = int(min(max(math.floor((ox + dx * t_in - x0) / res), 0), W - 1))
        r = int(min(max(math.floor((oy + dy * t_in - y0) / res), 0), H - 1))
        ax = axis0[k]
        sx = 1 if dx > 0 else -1
        sy = 1 if dy > 0 else -1
        px = 1 if dx > 0 else 0
        py = 1 if dy > 0 else 0
        known_sb = -1  # flat index of the super block known not to be skippable along this ray
        known_b = -1  # same for the block
        while True:
            if r < 0 or r >= H or c < 0 or c >= W or not (t_in < te):
                break
            br = r // B
            bc = c // B
            if br * nbc + bc != known_b:
                # level 1: super blocks of SB x SB cells
                sbr = r // SB
                sbc = c // SB
                if sbr * nsc + sbc != known_sb:
                    tsx = (x0 + ((sbc + px) * SB) * res - ox) * ivx if dx != 0 else np.inf
                    tsy = (y0 + ((sbr + py) * SB) * res - oy) * ivy if dy != 0 else np.inf
                    tsb = min(min(tsx, tsy), te)
                    if oz + dz * (tsb if dz < 0 else t_in) > smax[sbr, sbc]:
                        if tsb >= te:
                            break
                        if tsx <= tsy:
                            yv = oy + dy * tsx
                            c = (sbc + 1) * SB if sx > 0 else sbc * SB - 1
                            r = int(
                                min(max(math.floor((yv - y0) / res), sbr * SB), min(sbr * SB + SB, H) - 1)
                            )
                            ax = 0
                            t_in = tsx
                        else:
                            xv = ox + dx * tsy
                            r = (sbr + 1) * SB if sy > 0 else sbr * SB - 1
                            c = int(
                                min(max(math.floor((xv - x0) / res), sbc * SB), min(sbc * SB + SB, W) - 1)
                            )
                            ax = 1
                            t_in = tsy
                        continue
                    known_sb = sbr * nsc + sbc
                # level 2: blocks of B x B cells
                tbx = (x0 + ((bc + px) * B) * res - ox) * ivx if dx != 0 else np.inf
                tby = (y0 + ((br + py) * B) * res - oy) * ivy if dy != 0 else np.inf
                tb = min(min(tbx, tby), te)
                if oz + dz * (tb if dz < 0 else t_in) > bmax[br, bc]:
                    if tb >= te:
                        break
                    if tbx <= tby:
                        yv = oy + dy * tbx
                        c = (bc + 1) * B if sx > 0 else bc * B - 1
                        r = int(min(max(math.floor((yv - y0) / res), br * B), min(br * B + B, H) - 1))
                        ax = 0
                        t_in = tbx
                    else:
                        xv = ox + dx * tby
                        r = (br + 1) * B if sy > 0 else br * B - 1
                        c = int(min(max(math.floor((xv - x0) / res), bc * B), min(bc * B + B, W) - 1))
                        ax = 1
                        t_in = tby
                    continue
                known_b = br * nbc + bc
            # level 3: the fine cell
            h = np.float64(heights[r, c])
            z_in = oz + dz * t_in
            if z_in <= h:
                t_all[k] = t_in
                face[k] = FACE_XWALL if ax == 0 else (FACE_YWALL if ax == 1 else FACE_TOP)
                r_all[k] = r
                c_all[k] = c
                break
            tnx = (x0 + (c + px) * res - ox) * ivx if dx != 0 else np.inf
            tny = (y0 + (r + py) * res - oy) * ivy if dy != 0 else np.inf
            t_o = min(min(tnx, tny), te)
            z_out = oz + dz * t_o
            if z_out <= h:
                t_all[k] = (h - oz) / dz
                face[k] = FACE_TOP
                r_all[k] = r
                c_all[k] = c
                break
            if t_o >= te:
                break
            if tnx <= tny:
                c += sx
                ax = 0
                t_in = tnx
            else:
                r += sy
                ax = 1
                t_in = tny
    return t_all, r_all, c_all, face


def _cast_rays(o: np.ndarray, d: np.ndarray, scene: tuple, smax: np.ndarray):
    """Enter the map box (vectorised), walk every ray (compiled), finish the misses (vectorised)."""
    heights, bmax, x0, y0, res, zmax, ceil, B = scene
    H, W = heights.shape
    t_enter, t_exit, axis0, invdx, invdy = _setup(o, d, H, W, x0, y0, res, zmax)
    t, r, c, face = _cast_kernel(
        float(o[0]),
        float(o[1]),
        float(o[2]),
        np.ascontiguousarray(d),
        t_enter,
        t_exit,
        axis0,
        invdx,
        invdy,
        heights,
        bmax,
        smax,
        x0,
        y0,
        res,
        B,
        C.SUPER_BLOCK,
    )
    miss = face < 0
    _finish_miss(o, d, t, face, miss, ceil)
    return t, r, c, face


def cast(
    city: C.City,
    world_T_camera: np.ndarray,
    intrinsics=None,
    width: int = 224,
    height: int = 224,
    backend: str = "auto",
):
    """Cast one ray per pixel. Returns ``(t, r, c, face, d)``: z-depth (float64, inf = sky), hit cell,
    hit kind (``FACE_*``) as flat ``(H*W,)`` arrays, and the ray directions ``(H*W, 3)``.

    ``backend`` is kept for callers: ``"auto"`` or ``"numba"`` (the same compiled walk), else ValueError.
    """
    intrinsics = camera_intrinsics(width, height) if intrinsics is None else intrinsics
    T = np.asarray(world_T_camera, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"world_T_camera must be a finite 4x4 matrix, got shape {T.shape}")
    d = ray_directions(T, intrinsics, width, height)
    o = T[:3, 3].copy()
    scene = _scene_args(city)
    _check_backend(backend)
    t, r, c, face = _cast_rays(o, d, scene, city.super_max)
    return t, r, c, face, d


BACKENDS = ("auto", "numba")
"""Accepted ``backend`` arguments: both mean the compiled (numba) renderer, the only one."""


def _check_backend(backend: str) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS} (numba is a dependency), got {backend!r}")


def render(
    city: C.City,
    world_T_camera: np.ndarray,
    intrinsics=None,
    width: int = 224,
    height: int = 224,
    backend: str = "auto",
    fog_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render a view of ``city``.

    Args:
        world_T_camera: float (4, 4) camera-to-world pose (OpenCV axes).
        intrinsics: ``(fx, fy, cx, cy)`` in pixels; default :func:`camera_intrinsics` (90 deg horizontal FOV).
        width, height: image size in pixels.
        backend: ``"auto"`` or ``"numba"`` (the same compiled renderer; anything else is a ValueError).
        fog_m: fog distance (metres); default 900 m outdoors, 200 m indoors.

    Returns:
        ``(rgb, depth)``: uint8 ``(height, width, 3)`` and float32 ``(height, width)`` z-depth in metres
        (``inf`` for sky).
    """
    intrinsics = (
        camera_intrinsics(width, height) if intrinsics is None else np.asarray(intrinsics, np.float64)
    )
    t, r, c, face, d = cast(city, world_T_camera, intrinsics, width, height, backend)
    o = np.asarray(world_T_camera, dtype=np.float64)[:3, 3]
    rgb = shade(city, o, d, t, r, c, face, fog_m)
    return rgb.reshape(height, width, 3), t.astype(np.float32).reshape(height, width)


# =====================================================================================================
# Shading
# =====================================================================================================


_SEM_RGB = np.zeros((16, 3))
_SEM_RGB[C.GROUND] = (128, 120, 95)
_SEM_RGB[C.ROAD] = (72, 72, 76)
_SEM_RGB[C.MARKING] = (225, 225, 215)
_SEM_RGB[C.SIDEWALK] = (168, 163, 152)
_SEM_RGB[C.BUILDING] = (150, 150, 150)
_SEM_RGB[C.TREE] = (52, 96, 40)
_SEM_RGB[C.LIGHT] = (70, 70, 75)
_SEM_RGB[C.WATER] = (48, 86, 118)
_SEM_RGB[C.PARK] = (86, 132, 62)
_SEM_RGB[C.PLAZA] = (150, 146, 140)
_SEM_RGB[C.HILL] = (98, 138, 66)
_SEM_RGB[C.WALL] = (220, 218, 210)
_SEM_RGB[C.FURNITURE] = (140, 110, 80)
_SEM_RGB[C.FLOOR] = (172, 134, 94)
_SEM_NOISE = np.full(16, 0.12)
_SEM_NOISE[[C.TREE, C.PARK, C.HILL]] = 0.45
_SEM_NOISE[[C.ROAD, C.GROUND]] = 0.22
_SEM_NOISE[[C.MARKING, C.WATER, C.WALL]] = 0.06

# window grid per material: floor height, column spacing, window share across, window share up
_WIN = np.array(
    [[3.5, 3.0, 0.55, 0.5], [3.8, 1.6, 0.88, 0.78], [3.2, 2.6, 0.42, 0.5], [3.0, 3.2, 0.45, 0.45]]
)
_SKY_ZENITH = np.array([105.0, 148.0, 210.0])
_SKY_HORIZON = np.array([200.0, 214.0, 228.0])
_GLASS_RGB = np.array([38.0, 52.0, 68.0])
_LIT_RGB = np.array([235.0, 220.0, 160.0])
_SHOP_RGB = np.array([60.0, 62.0, 66.0])
_ROOF_RGB = np.array([120.0, 118.0, 112.0])
_FIELD_RGB = np.array([110.0, 125.0, 80.0])


def _light_dir(city: C.City) -> np.ndarray:
    """Unit vector towards the light: the sun outdoors, a fixed diffuse direction indoors."""
    if city.indoor:
        L = np.array([0.3, 0.5, 0.81])
    else:
        dc, dr, elev = city.sun
        L = np.array([dc * np.cos(elev), dr * np.cos(elev), np.hypot(dc, dr) * np.sin(elev)])
    return L / np.linalg.norm(L)


@numba.njit(cache=True, inline="always")
def _hash1(ix, iy, salt):
    """Deterministic per-integer-cell noise in [0, 1)."""
    h = (np.int64(ix) * 73856093) ^ (np.int64(iy) * 19349663) ^ (salt * 83492791)
    h = h & 0xFFFFFFFF
    h ^= h >> 13
    h = (h * 0x5BD1E995) & 0xFFFFFFFF
    h ^= h >> 15
    return np.float64(h & 0xFFFFFF) / 16777216.0


@numba.njit(parallel=False, cache=True)
def _shade_kernel(
    o,
    d,
    t,
    r,
    c,
    face,
    semantic,
    instance,
    colors,
    material,
    sh,
    sem_rgb,
    sem_noise,
    win_tab,
    L,
    indoor,
    fog_m,
    res,
    sky_h,
    sky_z,
    glass_rgb,
    lit_rgb,
    shop_rgb,
    roof_rgb,
    field_rgb,
):
    """Per-pixel shading of :func:`shade`; the colour tables and the city's layers are arguments."""
    n = d.shape[0]
    out = np.zeros((n, 3), dtype=np.uint8)
    Hh, Ww = sh.shape
    base = np.zeros(3)
    for k in range(n):
        dx, dy, dz = d[k, 0], d[k, 1], d[k, 2]
        dnorm = math.sqrt(dx * dx + dy * dy + dz * dz)
        fk = face[k]
        if fk == FACE_SKY:
            el = min(max(dz / dnorm, 0.0), 1.0)
            a = (1 - el) ** 2
            for j in range(3):
                v = sky_h[j] * a + sky_z[j] * (1 - a)
                out[k, j] = np.uint8(min(max(np.rint(v), 0.0), 255.0))
            continue
        tk = t[k]
        px, py, pz = o[0] + dx * tk, o[1] + dy * tk, o[2] + dz * tk
        rr, cc = np.int64(r[k]), np.int64(c[k])
        in_grid = fk == FACE_TOP or fk == FACE_XWALL or fk == FACE_YWALL
        sem = np.int64(semantic[rr, cc]) if in_grid else np.int64(C.GROUND)
        inst = np.int64(instance[rr, cc]) if in_grid else np.int64(0)
        wall = fk == FACE_XWALL or fk == FACE_YWALL
        top = fk == FACE_TOP
        nx, ny, nz = 0.0, 0.0, 1.0
        if fk == FACE_XWALL:
            nx, nz = (-1.0 if dx > 0 else (1.0 if dx < 0 else 0.0)), 0.0
        elif fk == FACE_YWALL:
            ny, nz = (-1.0 if dy > 0 else (1.0 if dy < 0 else 0.0)), 0.0
        elif fk == FACE_CEILING:
            nz = -1.0
        is_bld = inst > 0 and (sem == C.BUILDING or sem == C.FURNITURE or sem == C.WALL)
        for j in range(3):
            base[j] = colors[inst, j] if is_bld else sem_rgb[sem, j]
        s_face = py if fk == FACE_XWALL else px
        if wall:
            noise_cell = _hash1(math.floor(s_face / res), math.floor(pz / res), 7)
        else:
            noise_cell = _hash1(math.floor(px / res), math.floor(py / res), 1)
        amp = sem_noise[sem]
        f = 1.0 - amp / 2 + amp * noise_cell
        for j in range(3):
            base[j] *= f
        if top and (sem == C.GROUND or sem == C.PARK or sem == C.HILL or sem == C.ROAD or sem == C.PLAZA):
            f = 0.88 + 0.24 * _hash1(math.floor(px / 4.0), math.floor(py / 4.0), 3)
            for j in range(3):
                base[j] *= f
        if top and sem == C.SIDEWALK and (np.mod(px, 1.5) < 0.12 or np.mod(py, 1.5) < 0.12):
            for j in range(3):
                base[j] *= 0.78
        if top and is_bld and sem == C.BUILDING:
            for j in range(3):
                base[j] = 0.55 * base[j] + 0.45 * roof_rgb[j] * (0.8 + 0.4 * noise_cell)
        if wall and sem == C.BUILDING and inst > 0:
            m = np.int64(material[inst])
            fl, sp, wx, wz = win_tab[m, 0], win_tab[m, 1], win_tab[m, 2], win_tab[m, 3]
            iz, ixw = math.floor(pz / fl), math.floor(s_face / sp)
            u, v = s_face / sp - ixw, pz / fl - iz
            win = abs(u - 0.5) < wx / 2 and abs(v - 0.55) < wz / 2 and iz >= 1
            wn = _hash1(ixw + 31 * inst, iz, 11)
            if win:
                for j in range(3):
                    base[j] = lit_rgb[j] if wn > 0.93 else glass_rgb[j] * (0.7 + 0.9 * wn)
            if abs(v - 0.02) < 0.04 and not win:
                for j in range(3):
                    base[j] *= 0.82
            if iz == 0 and abs(u - 0.5) < 0.42 and v > 0.1 and v < 0.8:
                for j in range(3):
                    base[j] = shop_rgb[j] * (0.8 + 0.4 * wn)
        if wall and sem == C.WALL:
            if pz < 0.12:
                for j in range(3):
                    base[j] *= 0.45
            if abs(pz - 0.95) < 0.04:
                for j in range(3):
                    base[j] *= 0.7
            kk = math.floor(s_face / 1.7)
            ms = np.mod(s_face, 1.7)
            if _hash1(kk, 0.0, 5) < 0.45 and ms > 0.35 and ms < 1.35 and pz > 1.25 and pz < 1.95:
                stripe = 1.0 if (math.floor(ms * 6 + pz * 4) % 2) == 0 else 0.6
                for j in range(3):
                    base[j] = (_hash1(kk, kk, 21 + j) * 200 + 30) * stripe
        if sem == C.FURNITURE and (
            np.mod(px, 0.5) < 0.03 or np.mod(py, 0.5) < 0.03 or np.mod(pz, 0.3) < 0.03
        ):
            for j in range(3):
                base[j] *= 0.6
        if top and sem == C.FLOOR:
            plank = math.floor(px / 0.2)
            f = 0.85 + 0.3 * _hash1(plank, math.floor(py / 1.2 + 0.5 * plank), 9)
            if np.mod(px, 0.2) < 0.015:
                f2 = 0.7
            else:
                f2 = 1.0
            for j in range(3):
                base[j] = base[j] * f * f2
        if fk == FACE_OUTSIDE:
            f = 0.8 + 0.4 * _hash1(math.floor(px / 6), math.floor(py / 6), 4)
            for j in range(3):
                base[j] = field_rgb[j] * f
        if fk == FACE_CEILING:
            v = 232.0
            if np.mod(px, 1.2) < 0.05 or np.mod(py, 1.2) < 0.05:
                v = 190.0
            if abs(np.mod(px, 2.4) - 1.2) < 0.3 and abs(np.mod(py, 2.4) - 1.2) < 0.3:
                v = 255.0
            for j in range(3):
                base[j] = v
        if top and sem == C.WATER:
            fres = (1.0 - abs(dz / dnorm)) ** 3
            for j in range(3):
                base[j] = base[j] * (1 - fres) + sky_h[j] * fres
        nl = nx * L[0] + ny * L[1] + nz * L[2]
        if indoor:
            light = 0.62 + 0.38 * abs(nl)
            if wall:
                light = light * (0.75 + 0.25 * min(max(pz / 1.0, 0.0), 1.0))
        else:
            lam = min(max(nl, 0.0), 1.0)
            rq = rr - (1 if dy > 0 else -1) if fk == FACE_YWALL else rr
            cq = cc - (1 if dx > 0 else -1) if fk == FACE_XWALL else cc
            shadow = False
            if in_grid and rq >= 0 and rq < Hh and cq >= 0 and cq < Ww:
                shadow = pz < sh[rq, cq] - 0.05
            light = 0.42 + 0.7 * lam * (0.0 if shadow else 1.0)
            if wall:
                light = light * (0.78 + 0.22 * min(max(pz / 4.0, 0.0), 1.0))
        dist = tk * dnorm
        fg = 1.0 - math.exp(-dist / fog_m)
        for j in range(3):
            v = base[j] * light * (1 - fg) + sky_h[j] * fg
            out[k, j] = np.uint8(min(max(np.rint(v), 0.0), 255.0))
    return out


def shade(city: C.City, o, d, t, r, c, face, fog_m: float | None = None) -> np.ndarray:
    """Colour every ray from its hit (:func:`cast`'s outputs), compiled per pixel: uint8 ``(N, 3)``."""
    if fog_m is None:
        fog_m = INDOOR_FOG_M if city.indoor else OUTDOOR_FOG_M
    return _shade_kernel(
        np.asarray(o, np.float64),
        np.ascontiguousarray(d),
        t,
        r,
        c,
        face,
        city.semantic,
        city.instance,
        city.colors.astype(np.float64),
        city.material.astype(np.int64),
        city.shadow_height,
        _SEM_RGB,
        _SEM_NOISE,
        _WIN,
        _light_dir(city),
        bool(city.indoor),
        float(fog_m),
        float(city.res),
        _SKY_HORIZON,
        _SKY_ZENITH,
        _GLASS_RGB,
        _LIT_RGB,
        _SHOP_RGB,
        _ROOF_RGB,
        _FIELD_RGB,
    )
