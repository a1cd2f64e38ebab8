"""The synthetic street scene: ground height field, materials, vertical boxes, vehicles and lighting.

Everything lives in the *layout* frame (the ENU frame of ``layout.py``, x east, y north, z up, metres).

Ground.  The ground is a height field H(x, y) = z_c(s) + profile(d) where (s, d) are the arc length and signed lateral
offset of (x, y) from the road centreline.  z_c, s and d are smooth, so they are sampled once per scene on a coarse
grid (``grid_res``, 0.5 m) and interpolated bilinearly; the cross-section profile is evaluated analytically, so the
curb is a true vertical step of ``curb_height`` at |d| = road half width.  Profile: carriageway with a camber of
``camber`` (down towards the curbs), curb stone (``curb_width``), sidewalk, then a verge at sidewalk level.

Vertical objects are boxes with a vertical axis (centre, yaw, half sizes, z range): buildings, walls (chains of
short boxes that follow curves), poles, parked vehicles (body + cabin) and moving vehicles (positions are a function
of time along their lane).

Lighting: a sun direction (elevation/azimuth from the seed), sun and ambient intensities, a shadow map of the static
boxes on the ground (their shadow polygons rasterised along the sun direction on a ``shadow_res`` grid), and
"dark stretches" (a tree canopy that is not modelled as geometry: shadowed ground and a lower ambient light along
an arc-length interval).  In some stretches the sidewalk is paved with the road's asphalt, so that road and
sidewalk look alike in the image and only the 0.12 m curb (seen by the LiDAR) separates them.

Material ids (``MAT_*``) are written per LiDAR point in ``groundtruth/velodyne_material``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from adi_prep.synth.layout import RoadLayout

MAT_NONE, MAT_ROAD, MAT_MARKING, MAT_CURB, MAT_SIDEWALK, MAT_VERGE = 0, 1, 2, 3, 4, 5
MAT_WALL, MAT_BUILDING, MAT_POLE, MAT_VEHICLE = 6, 7, 8, 9
MATERIAL_NAMES = ("none", "road", "marking", "curb", "sidewalk", "verge", "wall", "building", "pole", "vehicle")
# Linear RGB albedo per material (0..1) and LiDAR reflectance (KITTI's 0..1 intensity scale).
ALBEDO = np.array(
    [
        [0.0, 0.0, 0.0],
        [0.22, 0.22, 0.23],  # asphalt
        [0.85, 0.85, 0.82],  # paint
        [0.50, 0.49, 0.47],  # curb stone
        [0.42, 0.38, 0.36],  # paving stones
        [0.20, 0.30, 0.12],  # grass
        [0.55, 0.35, 0.28],  # brick wall
        [0.60, 0.58, 0.52],  # facade
        [0.45, 0.45, 0.47],  # pole
        [0.40, 0.40, 0.45],  # vehicle paint (varied per vehicle)
    ],
    dtype=np.float32,
)
REFLECTANCE = np.array([0.0, 0.22, 0.65, 0.35, 0.30, 0.12, 0.32, 0.28, 0.50, 0.45], dtype=np.float32)
ROAD_MATERIALS = (MAT_ROAD, MAT_MARKING)
MAX_GRID_CELLS = 20_000_000  # s/d/z_c grids (float64 each + a float32 copy)
MAX_SHADOW_CELLS = 150_000_000  # uint8 shadow map


@dataclass(frozen=True)
class SceneConfig:
    """Parameters of the street around the layout: cross-section, markings, objects, traffic and lighting."""

    marked: bool = True  # lane markings (False: an 'uu'-style unmarked road)
    camber: float = 0.01  # carriageway cross slope down towards the curbs (dz/d|d|)
    curb_width: float = 0.15
    marking_width: float = 0.15
    dash_length: float = 3.0
    dash_gap: float = 6.0
    edge_line_offset: float = 0.25  # solid edge lines this far inside the curbs
    grid_res: float = 0.5  # m, grid of s, d, z_c (smooth fields)
    corridor: float = 45.0  # m either side of the centreline covered by the grids
    shadow_res: float = 0.1  # m, ground shadow map
    building_prob: float = 0.55
    wall_prob: float = 0.3
    pole_spacing: tuple[float, float] = (20.0, 35.0)
    parked_prob: float = 0.35  # per ~6 m slot along the sidewalk edge
    moving_per_100m: float = 1.5  # oncoming (and, with >= 4 lanes, same-direction) vehicles
    sun_elevation_deg: tuple[float, float] = (15.0, 50.0)
    canopy_stretches: int = 2
    canopy_length: tuple[float, float] = (15.0, 35.0)
    asphalt_sidewalk_fraction: float = 0.3  # share of sidewalk stretches paved like the road
    exposure: tuple[float, float] = (0.75, 1.15)


@dataclass
class Boxes:
    """Vertical-axis boxes: centre (cx, cy), yaw, half sizes (hx along yaw, hy across), z range, material, colour."""

    cx: np.ndarray
    cy: np.ndarray
    yaw: np.ndarray
    hx: np.ndarray
    hy: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    material: np.ndarray  # int
    color: np.ndarray  # (n, 3) float32 albedo

    def __len__(self) -> int:
        return int(self.cx.shape[0])

    @staticmethod
    def empty() -> Boxes:
        """No boxes."""
        z = np.zeros(0)
        return Boxes(z, z, z, z, z, z, z, np.zeros(0, dtype=np.int64), np.zeros((0, 3), dtype=np.float32))

    @staticmethod
    def concat(parts: list[Boxes]) -> Boxes:
        """Concatenate box sets."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return Boxes.empty()
        names = ("cx", "cy", "yaw", "hx", "hy", "z0", "z1", "material", "color")
        return Boxes(*[np.concatenate([getattr(p, n) for p in parts]) for n in names])

    def corners_xy(self) -> np.ndarray:
        """(n, 4, 2) footprint corners."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        sx = np.array([1.0, -1.0, -1.0, 1.0])
        sy = np.array([1.0, 1.0, -1.0, -1.0])
        lx = sx[None, :] * self.hx[:, None]
        ly = sy[None, :] * self.hy[:, None]
        x = self.cx[:, None] + c[:, None] * lx - s[:, None] * ly
        y = self.cy[:, None] + s[:, None] * lx + c[:, None] * ly
        return np.stack([x, y], axis=-1)


@dataclass(frozen=True)
class Movers:
    """Moving vehicles: arc length at t = 0, signed speed along s (m/s), lateral offset, size, colour."""

    s0: np.ndarray
    v: np.ndarray
    d: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    color: np.ndarray


@dataclass
class Scene:
    """A built scene: layout, configuration, ground grids, static boxes, movers and lighting."""

    layout: RoadLayout
    config: SceneConfig
    grid_origin: tuple[float, float]
    grid_res: float
    zc_grid: np.ndarray  # (ny, nx) float64 centreline height at the station of each grid node
    d_grid: np.ndarray  # (ny, nx) lateral offset
    s_grid: np.ndarray  # (ny, nx) arc length
    static: Boxes
    movers: Movers
    sun: np.ndarray  # (3,) unit vector towards the sun
    sun_intensity: float
    ambient: float
    shadow_origin: tuple[float, float]
    shadow_res: float
    shadow: np.ndarray  # (ny, nx) uint8 1 = in shadow of static boxes or under a canopy
    canopies: np.ndarray  # (k, 2) arc-length intervals of the dark stretches
    asphalt_sidewalk: np.ndarray  # (k, 2) arc-length intervals where the sidewalk looks like the road
    texture: np.ndarray  # (512, 512) float32 multiplicative texture around 1
    extras: dict = field(default_factory=dict)

    @property
    def half_width(self) -> float:
        """Carriageway half width (m)."""
        return self.layout.road_half_width

    # ---- ground -------------------------------------------------------------------------------------------------
    def _bilinear(self, x: np.ndarray, y: np.ndarray, grids: tuple[np.ndarray, ...]) -> list[np.ndarray]:
        """Bilinear interpolation of same-shaped grids at world points (one gather per corner for all grids).

        The grids are packed as float32 (their values are smooth, |v| < 1e4 m: ~1e-5 m rounding), which halves
        the memory traffic of the gathers, the hot spot of the ground search.
        """
        key = tuple(id(g) for g in grids)
        packed = self.extras.get(key)
        if packed is None:
            packed = np.ascontiguousarray(np.stack([g.ravel() for g in grids], axis=-1), dtype=np.float32)
            self.extras[key] = packed
        ny, nx = self.zc_grid.shape
        inv = 1.0 / self.grid_res
        gx = np.clip((x - self.grid_origin[0]) * inv, 0.0, nx - 1.000001)
        gy = np.clip((y - self.grid_origin[1]) * inv, 0.0, ny - 1.000001)
        ix = gx.astype(np.intp)
        iy = gy.astype(np.intp)
        fx = (gx - ix).astype(np.float32)[:, None]
        fy = (gy - iy).astype(np.float32)[:, None]
        i00 = iy * nx + ix
        a = np.take(packed, i00, axis=0)
        b = np.take(packed, i00 + 1, axis=0)
        c = np.take(packed, i00 + nx, axis=0)
        d = np.take(packed, i00 + (nx + 1), axis=0)
        b -= a
        b *= fx
        a += b
        d -= c
        d *= fx
        c += d
        c -= a
        c *= fy
        a += c
        return [a[:, k].astype(np.float64) for k in range(len(grids))]

    def profile(self, d: np.ndarray) -> np.ndarray:
        """Cross-section height above the centreline at lateral offset d: camber, then the curb step (module doc)."""
        a = np.abs(d)
        hw = self.half_width
        road = -self.config.camber * a
        return np.where(a < hw, road, -self.config.camber * hw + self.layout.config.curb_height)

    def ground(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ground height H(x, y) and lateral offset d at world points (module doc)."""
        zc, d = self._bilinear(x, y, (self.zc_grid, self.d_grid))
        return zc + self.profile(d), d

    def station(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and lateral offset from the grids (bilinear)."""
        s, d = self._bilinear(x, y, (self.s_grid, self.d_grid))
        return s, d

    def ground_material(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Material id of the ground at (s, d): road, lane marking, curb, sidewalk or verge."""
        cfg = self.config
        lc = self.layout.config
        hw = self.half_width
        a = np.abs(d)
        mat = np.full(d.shape, MAT_VERGE, dtype=np.uint8)
        mat[a < hw + lc.sidewalk_width] = MAT_SIDEWALK
        mat[a < hw + cfg.curb_width] = MAT_CURB
        road = a < hw
        mat[road] = MAT_ROAD
        if cfg.marked:
            half_m = 0.5 * cfg.marking_width
            paint = np.abs(a - (hw - cfg.edge_line_offset)) < half_m  # solid edge lines
            dashed = np.mod(s, cfg.dash_length + cfg.dash_gap) < cfg.dash_length
            for k in range(1, lc.n_lanes):
                line = -hw + k * lc.lane_width
                near = np.abs(d - line) < half_m
                if 2 * k == lc.n_lanes:  # the centre line between the directions is solid
                    paint |= near
                else:
                    paint |= near & dashed
            mat[road & paint] = MAT_MARKING
        return mat

    def in_intervals(self, s: np.ndarray, intervals: np.ndarray) -> np.ndarray:
        """Boolean: arc length s lies in one of the (k, 2) intervals."""
        out = np.zeros(np.shape(s), dtype=bool)
        for a, b in intervals:
            out |= (s >= a) & (s < b)
        return out

    def shadow_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """1.0 where the ground point is shadowed (static boxes, canopies), else 0.0 (nearest shadow-map cell)."""
        ny, nx = self.shadow.shape
        ix = np.clip(((x - self.shadow_origin[0]) / self.shadow_res).astype(np.int64), 0, nx - 1)
        iy = np.clip(((y - self.shadow_origin[1]) / self.shadow_res).astype(np.int64), 0, ny - 1)
        return self.shadow[iy, ix].astype(np.float32)

    def texture_at(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Multiplicative texture (about 1 +- 0.1) at surface coordinates (m), anchored to the world."""
        m = self.texture.shape[0] - 1  # 512: a power of two, so & m is the (non-negative) modulo
        iu = np.floor(u * 20.0).astype(np.int64) & m
        iv = np.floor(v * 20.0).astype(np.int64) & m
        return self.texture[iv, iu]

    # ---- boxes --------------------------------------------------------------------------------------------------
    def movers_at(self, t: float) -> Boxes:
        """Boxes (body + cabin) of the moving vehicles at time t (s since the drive start)."""
        m = self.movers
        if m.s0.size == 0:
            return Boxes.empty()
        s = m.s0 + m.v * t
        keep = (s > self.layout.s[0] + 3.0) & (s < self.layout.s[-1] - 3.0)
        if not keep.any():
            return Boxes.empty()
        return vehicle_boxes(
            self.layout, self, s[keep], m.d[keep], m.length[keep], m.width[keep], m.height[keep], m.color[keep]
        )

    def boxes_at(self, t: float) -> Boxes:
        """Static boxes plus the moving vehicles at time t."""
        return Boxes.concat([self.static, self.movers_at(t)])


def vehicle_boxes(
    layout: RoadLayout,
    scene: Scene | None,
    s: np.ndarray,
    d: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    height: np.ndarray,
    color: np.ndarray,
    ground_z: np.ndarray | None = None,
) -> Boxes:
    """A vehicle = a body box (lower 55 %) and a shorter cabin box on top, standing on the ground at (s, d)."""
    p = layout.point(s, d)
    yaw = layout.frame_at(s)["heading"]
    if ground_z is None:
        ground_z, _ = scene.ground(p[:, 0], p[:, 1])
    body_top = ground_z + 0.55 * height
    n = s.shape[0]
    mat = np.full(2 * n, MAT_VEHICLE, dtype=np.int64)
    return Boxes(
        cx=np.concatenate([p[:, 0], p[:, 0]]),
        cy=np.concatenate([p[:, 1], p[:, 1]]),
        yaw=np.concatenate([yaw, yaw]),
        hx=np.concatenate([0.5 * length, 0.27 * length]),
        hy=np.concatenate([0.5 * width, 0.45 * width]),
        z0=np.concatenate([ground_z + 0.05, body_top - 0.01]),
        z1=np.concatenate([body_top, ground_z + height]),
        material=mat,
        color=np.concatenate([color, color * 0.5 + 0.05]).astype(np.float32),
    )


def _max_chord(curvature: float, sagitta: float) -> float:
    """Longest straight chord whose sagitta against a curve of this curvature stays below ``sagitta``."""
    k = abs(curvature)
    return float(np.sqrt(8.0 * sagitta / k)) if k > 1e-6 else 1e9


def _place_along(
    layout: RoadLayout,
    s_a: float,
    s_b: float,
    side: float,
    d_in: float,
    depth: float,
    z0: float,
    z1: float,
    material: int,
    color: np.ndarray,
    sagitta: float = 0.1,
) -> Boxes:
    """Boxes covering [s_a, s_b] on one side from lateral offset d_in outwards, split so they follow the curve."""
    pieces = []
    s = s_a
    while s < s_b - 0.2:
        kmax = float(np.max(np.abs(layout.frame_at(np.linspace(s, min(s + 30.0, s_b), 8))["curvature"])))
        step = min(s_b - s, max(1.0, _max_chord(kmax, sagitta)), 30.0)
        pieces.append((s, s + step))
        s += step
    if not pieces:
        return Boxes.empty()
    a = np.array([p[0] for p in pieces])
    b = np.array([p[1] for p in pieces])
    mid = 0.5 * (a + b)
    f = layout.frame_at(mid)
    # A chord on the inner side of a curve bulges towards the road by its sagitta: push it out by that much.
    sag = (b - a) ** 2 * np.abs(f["curvature"]) / 8.0
    dc = side * (d_in + sag + 0.5 * depth)
    p = layout.point(mid, dc)
    n = mid.shape[0]
    zc = f["z"]
    # On a slope the base reaches below the lowest end of the piece (no gap under the downhill end).
    z_low = np.minimum(np.minimum(layout.frame_at(a)["z"], layout.frame_at(b)["z"]), zc)
    return Boxes(
        cx=p[:, 0],
        cy=p[:, 1],
        yaw=f["heading"],
        hx=0.5 * (b - a) + 0.02,
        hy=np.full(n, 0.5 * depth),
        z0=z_low + z0,
        z1=zc + z1,
        material=np.full(n, material, dtype=np.int64),
        color=np.repeat(np.asarray(color, dtype=np.float32)[None], n, axis=0),
    )


def _intervals(
    rng: np.random.Generator, s_lo: float, s_hi: float, count: int, length: tuple[float, float]
) -> np.ndarray:
    out = []
    for _ in range(count):
        ln = rng.uniform(*length)
        a = rng.uniform(s_lo, max(s_lo, s_hi - ln))
        out.append((a, a + ln))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def _clear_of_path(boxes: Boxes, ego_xy: np.ndarray | None, clearance: float) -> np.ndarray:
    """Mask of boxes whose footprint stays at least ``clearance`` (m) from every ego path sample."""
    if ego_xy is None or len(boxes) == 0:
        return np.ones(len(boxes), dtype=bool)
    from scipy.spatial import cKDTree

    tree = cKDTree(ego_xy)
    keep = np.ones(len(boxes), dtype=bool)
    radius = np.hypot(boxes.hx, boxes.hy) + clearance
    for i, near in enumerate(tree.query_ball_point(np.stack([boxes.cx, boxes.cy], axis=-1), radius)):
        if not near:
            continue
        p = ego_xy[near] - np.array([boxes.cx[i], boxes.cy[i]])
        c, s = np.cos(boxes.yaw[i]), np.sin(boxes.yaw[i])
        ex = np.maximum(np.abs(c * p[:, 0] + s * p[:, 1]) - boxes.hx[i], 0.0)
        ey = np.maximum(np.abs(-s * p[:, 0] + c * p[:, 1]) - boxes.hy[i], 0.0)
        keep[i] = bool(np.min(np.hypot(ex, ey)) >= clearance)
    return keep


def _station_grids(
    layout: RoadLayout, lo: np.ndarray, res: float, nx: int, ny: int, corridor: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """s, d and z_c on the grid, as ``layout.station`` computes them, without a nearest-neighbour search.

    Every centreline sample is swept across the corridor in res/2 steps; each grid node takes one sample that
    swept next to it, then s and d are refined exactly at the node (projection on that sample's heading, error
    ~ along^2 x curvature / 2 < 1 mm).  Nodes outside the corridor (verge) get |d| = corridor and the s of the
    nearest corridor node (Euclidean distance transform), so the ground continues at sidewalk level.
    """
    from scipy.ndimage import distance_transform_edt

    offsets = np.arange(-corridor, corridor + 0.25 * res, 0.5 * res)
    left = np.stack([-np.sin(layout.heading), np.cos(layout.heading)], axis=-1)
    owner = np.full(ny * nx, -1, dtype=np.int64)
    for chunk in np.array_split(np.arange(layout.s.size), max(1, layout.s.size * offsets.size // 2_000_000)):
        px = layout.xy[chunk, None, 0] + offsets[None, :] * left[chunk, None, 0]
        py = layout.xy[chunk, None, 1] + offsets[None, :] * left[chunk, None, 1]
        ix = np.rint((px - lo[0]) / res).astype(np.int64)
        iy = np.rint((py - lo[1]) / res).astype(np.int64)
        ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        owner[(iy * nx + ix)[ok]] = np.broadcast_to(chunk[:, None], ix.shape)[ok]
    near = owner >= 0
    cells = np.nonzero(near)[0]
    cy, cx = np.divmod(cells, nx)
    k = owner[cells]
    h = layout.heading[k]
    dx = lo[0] + res * cx - layout.xy[k, 0]
    dy = lo[1] + res * cy - layout.xy[k, 1]
    s = np.zeros(ny * nx)
    d = np.full(ny * nx, corridor)
    s[cells] = np.clip(layout.s[k] + dx * np.cos(h) + dy * np.sin(h), layout.s[0], layout.s[-1])
    d[cells] = -dx * np.sin(h) + dy * np.cos(h)
    s = s.reshape(ny, nx)
    d = d.reshape(ny, nx)
    if not near.all():
        _, (iy, ix) = distance_transform_edt(~near.reshape(ny, nx), return_indices=True)
        s = s[iy, ix]
        far = ~near.reshape(ny, nx)
        d[far] = np.maximum(np.abs(d[iy, ix][far]), corridor)
    return s, d, np.interp(s, layout.s, layout.z)


def build_scene(
    layout: RoadLayout, seed: int, config: SceneConfig | None = None, ego_xy: np.ndarray | None = None
) -> Scene:
    """Build the street scene around a layout from a seed (same seed, same scene); ``ego_xy`` keeps the path free."""
    cfg = config or SceneConfig()
    lc = layout.config
    rng = np.random.default_rng([seed, 7231])
    hw = layout.road_half_width
    s_lo, s_hi = float(layout.s[0]), float(layout.s[-1])

    # Ground grids over the corridor's bounding box.
    lo = layout.xy.min(axis=0) - cfg.corridor
    hi = layout.xy.max(axis=0) + cfg.corridor
    # Long drives: coarsen the (smooth) grids so they stay below MAX_GRID_CELLS.
    res = max(cfg.grid_res, float(np.sqrt(np.prod(hi - lo) / MAX_GRID_CELLS)))
    nx = int(np.ceil((hi[0] - lo[0]) / res)) + 2
    ny = int(np.ceil((hi[1] - lo[1]) / res)) + 2
    s_grid, d_grid, zc_grid = _station_grids(layout, lo, res, nx, ny, cfg.corridor)

    # Buildings, walls and gaps along each side.
    parts: list[Boxes] = []
    facade = ALBEDO[MAT_BUILDING]
    brick = ALBEDO[MAT_WALL]
    d_front = hw + lc.sidewalk_width
    for side in (-1.0, 1.0):
        s = s_lo
        while s < s_hi:
            ln = rng.uniform(10.0, 30.0)
            kind = rng.uniform()
            col = np.clip(facade * rng.uniform(0.7, 1.25, size=3), 0, 1)
            if kind < cfg.building_prob:
                setback = rng.uniform(0.3, 4.0)
                depth = rng.uniform(8.0, 15.0)
                height = rng.uniform(6.0, 16.0)
                parts.append(
                    _place_along(
                        layout,
                        s,
                        min(s + ln, s_hi),
                        side,
                        d_front + setback,
                        depth,
                        -0.5,
                        height,
                        MAT_BUILDING,
                        col,
                        sagitta=0.3,
                    )
                )
            elif kind < cfg.building_prob + cfg.wall_prob:
                height = rng.uniform(0.8, 2.5)
                wcol = np.clip(brick * rng.uniform(0.8, 1.2, size=3), 0, 1)
                parts.append(
                    _place_along(
                        layout,
                        s,
                        min(s + ln, s_hi),
                        side,
                        d_front + 0.1,
                        0.3,
                        -0.5,
                        height,
                        MAT_WALL,
                        wcol,
                        sagitta=0.05,
                    )
                )
            s += ln + rng.uniform(0.0, 6.0)
    # Poles on the sidewalk next to the curb.
    pole_parts = []
    for side in (-1.0, 1.0):
        s = s_lo + rng.uniform(0.0, cfg.pole_spacing[1])
        while s < s_hi:
            f = layout.frame_at(np.array([s]))
            p = layout.point(np.array([s]), np.array([side * (hw + 0.6)]))
            h = rng.uniform(5.0, 8.0)
            pole_parts.append(
                Boxes(
                    p[:, 0],
                    p[:, 1],
                    f["heading"],
                    np.array([0.1]),
                    np.array([0.1]),
                    f["z"] - 0.5,
                    f["z"] + h,
                    np.array([MAT_POLE]),
                    ALBEDO[MAT_POLE][None].copy(),
                )
            )
            s += rng.uniform(*cfg.pole_spacing)
    parts.extend(pole_parts)
    # Parked vehicles on the sidewalk next to the curb; vehicle_boxes needs the ground, so a scene holding only the
    # ground grids is made first and completed below.
    scene = Scene(
        layout,
        cfg,
        (float(lo[0]), float(lo[1])),
        res,
        zc_grid,
        d_grid,
        s_grid,
        Boxes.empty(),
        Movers(*[np.zeros(0)] * 6, np.zeros((0, 3))),
        np.array([0.0, 0.0, 1.0]),
        1.0,
        0.3,
        (0.0, 0.0),
        1.0,
        np.zeros((1, 1), np.uint8),
        np.zeros((0, 2)),
        np.zeros((0, 2)),
        np.ones((1, 1), np.float32),
    )
    slots = np.arange(s_lo + 5.0, s_hi - 5.0, 6.5)
    for side in (-1.0, 1.0):
        take = slots[rng.uniform(size=slots.size) < cfg.parked_prob]
        n = take.size
        if n == 0:
            continue
        length = rng.uniform(3.8, 4.8, n)
        width = rng.uniform(1.7, 1.9, n)
        height = rng.uniform(1.4, 1.7, n)
        color = rng.uniform(0.05, 0.8, (n, 3))
        d = np.full(n, side * (hw + 1.15))
        parts.append(vehicle_boxes(layout, scene, take, d, length, width, height, color))
    static = Boxes.concat(parts)
    static = _select(static, _clear_of_path(static, ego_xy, 1.2))

    # Moving vehicles: oncoming in the left lanes, same direction in the outer right lane of wide roads.
    n_mov = int(round(cfg.moving_per_100m * (s_hi - s_lo) / 100.0))
    lanes_left = [(-hw + (k + 0.5) * lc.lane_width) for k in range(lc.n_lanes) if -hw + (k + 0.5) * lc.lane_width > 0]
    lane_same = [-hw + 0.5 * lc.lane_width] if lc.n_lanes >= 4 else []
    # One speed per lane and at least 15 m between vehicles of a lane, so that they never run into each other.
    lanes = [(d, -1.0) for d in lanes_left] + [(d, 1.0) for d in lane_same]
    lane_speed = [rng.uniform(6.0, 13.0) for _ in lanes]
    mov = []
    for _ in range(n_mov):
        k = int(rng.integers(len(lanes)))
        d, direction = lanes[k]
        s0 = rng.uniform(s_lo, s_hi)
        if any(abs(m[0] - s0) < 15.0 and m[2] == d for m in mov):
            continue
        mov.append(
            (s0, direction * lane_speed[k], d, rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.8))
        )
    mov_a = np.asarray(mov, dtype=np.float64).reshape(-1, 6)
    movers = Movers(
        mov_a[:, 0],
        mov_a[:, 1],
        mov_a[:, 2],
        mov_a[:, 3],
        mov_a[:, 4],
        mov_a[:, 5],
        rng.uniform(0.05, 0.8, (mov_a.shape[0], 3)),
    )

    # Lighting.
    elev = np.deg2rad(rng.uniform(*cfg.sun_elevation_deg))
    azim = rng.uniform(0.0, 2.0 * np.pi)
    sun = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    exposure = rng.uniform(*cfg.exposure)
    canopies = _intervals(rng, s_lo, s_hi, cfg.canopy_stretches, cfg.canopy_length)
    n_sw = max(1, int(round(cfg.asphalt_sidewalk_fraction * (s_hi - s_lo) / 60.0)))
    asphalt_sw = _intervals(rng, s_lo, s_hi, n_sw, (40.0, 80.0))

    # Texture: smoothed noise, two scales.
    tex = rng.normal(size=(512, 512)).astype(np.float32)
    tex = 0.6 * cv2.GaussianBlur(tex, (0, 0), 1.0) + 0.4 * cv2.GaussianBlur(tex, (0, 0), 6.0) * 4.0
    tex = (1.0 + 0.08 * tex / (tex.std() + 1e-6)).astype(np.float32)

    scene.static = static
    scene.movers = movers
    scene.sun = sun
    scene.sun_intensity = float(0.85 * exposure)
    scene.ambient = float(0.32 * exposure)
    scene.canopies = canopies
    scene.asphalt_sidewalk = asphalt_sw
    scene.texture = tex
    _shadow_map(scene, cfg)
    return scene


def _select(boxes: Boxes, mask: np.ndarray) -> Boxes:
    names = ("cx", "cy", "yaw", "hx", "hy", "z0", "z1", "material", "color")
    return Boxes(*[getattr(boxes, n)[mask] for n in names])


def _shadow_map(scene: Scene, cfg: SceneConfig) -> None:
    """Rasterise the static boxes' shadows (projected along the sun onto their ground level) and the canopies."""
    layout = scene.layout
    margin = layout.road_half_width + layout.config.sidewalk_width + 12.0
    lo = layout.xy.min(axis=0) - margin
    hi = layout.xy.max(axis=0) + margin
    res = max(cfg.shadow_res, float(np.sqrt(np.prod(hi - lo) / MAX_SHADOW_CELLS)))  # long drives: coarser
    nx = int(np.ceil((hi[0] - lo[0]) / res)) + 1
    ny = int(np.ceil((hi[1] - lo[1]) / res)) + 1
    sm = np.zeros((ny, nx), dtype=np.uint8)
    sun = scene.sun
    b = scene.static
    if len(b):
        cxy = b.corners_xy()  # (n, 4, 2)
        # Each top corner's shadow lands where the sun ray through it meets the ground: fixed-point iterations on
        # the landing height (on slopes a low sun throws shadows metres longer or shorter than on the level).
        zl, _ = scene.ground(cxy[..., 0].ravel(), cxy[..., 1].ravel())
        zl = zl.reshape(-1, 4)
        for _ in range(3):
            land = cxy - sun[None, None, :2] / sun[2] * (b.z1[:, None] - zl)[..., None]
            zl, _ = scene.ground(land[..., 0].ravel(), land[..., 1].ravel())
            zl = zl.reshape(-1, 4)
        pts = np.concatenate([cxy, land], axis=1)  # (n, 8, 2)
        # cv2 puts pixel centres at integer coordinates; cell ix spans [lo + ix res, lo + (ix + 1) res): shift by 1/2.
        pix = np.round(((pts - lo[None, None, :]) / res - 0.5) * 16.0).astype(np.int32)  # 4 fractional bits
        for i in range(len(b)):
            hull = cv2.convexHull(pix[i])
            cv2.fillConvexPoly(sm, hull, 1, lineType=cv2.LINE_8, shift=4)
    # Canopies: the corridor between the outer sidewalk edges over the interval.
    w = layout.road_half_width + layout.config.sidewalk_width + 2.0
    for a, c in scene.canopies:
        s = np.linspace(a, c, max(2, int((c - a) / 0.5)))
        left = layout.point(s, np.full_like(s, w))[:, :2]
        right = layout.point(s, np.full_like(s, -w))[:, :2]
        poly = np.concatenate([left, right[::-1]], axis=0)
        pix = np.round(((poly - lo[None, :]) / res - 0.5) * 16.0).astype(np.int32)
        cv2.fillPoly(sm, [pix], 1, lineType=cv2.LINE_8, shift=4)
    scene.shadow = sm
    scene.shadow_origin = (float(lo[0]), float(lo[1]))
    scene.shadow_res = res
