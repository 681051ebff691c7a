"""Simulator worlds: textured rectangles (quads) and solid boxes, plus a walking path.

A `World` is a flat list of oriented rectangles ("quads", one per surface) ready for the ray-casting
kernel, together with the solid axis-aligned boxes they came from (for inside/outside tests) and
`waypoints` (K, 3) metres in G (z up) describing a walking path. Quad q is

    x(u, v) = corner[q] + u * axis_u[q] + v * axis_v[q],   0 <= u <= size[q, 0],  0 <= v <= size[q, 1]

with unit, orthogonal axes and `normal = axis_u x axis_v` (the outward side for box faces). The
surface id of a ray hit is the quad index. (u, v) in metres are the texture coordinates
(textures.py).

Builders: `build_world(name, seed)` for name in WORLD_NAMES ("building", "tunnel", "aggressive",
"demo"). The seed changes textures and clutter placement only; the layout and the path are fixed,
so a path keeps its clearance for every seed (clutter is rejected near the path).

Waypoints are spaced <= 1 m along a polyline whose corners are rounded with circular arcs, so an
interpolating spline through them stays within a few centimetres of the polyline; doorways are
crossed on straight segments perpendicular to the wall.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError
from . import textures as tx

log = logging.getLogger(__name__)

WORLD_NAMES = ("building", "tunnel", "aggressive", "demo")


# --------------------------------------------------------------------------------------------
# The world record
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class World:
    """Quads (surfaces) + solid boxes + a path. Arrays are read-only; see the module docstring."""

    name: str
    seed: int
    corner: np.ndarray  # (Q, 3) f64 m
    axis_u: np.ndarray  # (Q, 3) f64 unit
    axis_v: np.ndarray  # (Q, 3) f64 unit
    size: np.ndarray  # (Q, 2) f64 m (extent along axis_u, axis_v)
    normal: np.ndarray  # (Q, 3) f64 unit = axis_u x axis_v
    tex_kind: np.ndarray  # (Q,) i32 textures.* kind
    tex_seed: np.ndarray  # (Q,) i32
    tex_scale: np.ndarray  # (Q,) f32 m
    tex_params: np.ndarray  # (Q, 4) f32
    colour_a: np.ndarray  # (Q, 3) f32 RGB [0, 1]
    colour_b: np.ndarray  # (Q, 3) f32 RGB [0, 1]
    quad_object: np.ndarray  # (Q,) i32 index of the box the quad belongs to, -1 for panels
    box_min: np.ndarray  # (B, 3) f64 m, solid obstacles
    box_max: np.ndarray  # (B, 3) f64 m
    waypoints: np.ndarray  # (K, 3) f64 m
    info: dict = field(default_factory=dict)

    @property
    def num_surfaces(self) -> int:
        return int(self.corner.shape[0])

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (lo, hi) of all surfaces, metres."""
        pts = self.quad_corners().reshape(-1, 3)
        return pts.min(axis=0), pts.max(axis=0)

    def quad_corners(self) -> np.ndarray:
        """(Q, 4, 3) corners of every quad in G, metres."""
        du = self.axis_u * self.size[:, :1]
        dv = self.axis_v * self.size[:, 1:]
        c = self.corner
        return np.stack([c, c + du, c + du + dv, c + dv], axis=1)

    def path_length(self) -> float:
        """Length of the waypoint polyline, metres."""
        return float(np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1).sum())

    def surface_normal_at(self, surface_id) -> np.ndarray:
        """Unit normal(s) (N, 3) of the given surface id(s) (outward for box faces)."""
        return self.normal[np.asarray(surface_id, np.int64)]

    def surface_point(self, surface_id, u_m, v_m) -> np.ndarray:
        """3-D point(s) in G at quad coordinates (u_m, v_m) metres on the given surface(s)."""
        sid = np.asarray(surface_id, np.int64)
        u = np.asarray(u_m, np.float64)[..., None]
        v = np.asarray(v_m, np.float64)[..., None]
        return self.corner[sid] + u * self.axis_u[sid] + v * self.axis_v[sid]

    def closest_surface(self, points, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
        """Distance (N,) metres from each point to the nearest surface and that surface's id."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        dist = np.full(pts.shape[0], np.inf)
        sid = np.full(pts.shape[0], -1, np.int64)
        for s in range(0, pts.shape[0], chunk):
            d = _point_quad_distance(pts[s:s + chunk], self.corner, self.axis_u, self.axis_v,
                                     self.normal, self.size)
            sid[s:s + chunk] = np.argmin(d, axis=1)
            dist[s:s + chunk] = d[np.arange(d.shape[0]), sid[s:s + chunk]]
        return dist, sid

    def min_distance(self, points) -> np.ndarray:
        """Unsigned distance (N,) metres from each point to the nearest surface."""
        return self.closest_surface(points)[0]

    def inside_solid(self, points) -> np.ndarray:
        """(N,) bool: the point lies strictly inside one of the solid boxes."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        if self.box_min.shape[0] == 0:
            return np.zeros(pts.shape[0], bool)
        inside = np.zeros(pts.shape[0], bool)
        for s in range(0, pts.shape[0], 4096):
            p = pts[s:s + 4096, None, :]
            inside[s:s + 4096] = np.any(np.all((p > self.box_min) & (p < self.box_max), axis=2), axis=1)
        return inside

    def signed_clearance(self, points) -> np.ndarray:
        """Distance (N,) metres to the nearest surface, negative inside a solid box."""
        d = self.min_distance(points)
        return np.where(self.inside_solid(points), -d, d)

    def arrays_for_hash(self) -> tuple[np.ndarray, ...]:
        """Every array of the world (used by determinism checks)."""
        return (self.corner, self.axis_u, self.axis_v, self.size, self.normal, self.tex_kind,
                self.tex_seed, self.tex_scale, self.tex_params, self.colour_a, self.colour_b,
                self.quad_object, self.box_min, self.box_max, self.waypoints)


def _point_quad_distance(p, corner, au, av, nrm, size) -> np.ndarray:
    """(N, Q) Euclidean distance from points to rectangles (exact, including edges/corners)."""
    q = p[:, None, :] - corner[None, :, :]
    a = np.einsum("nqk,qk->nq", q, au)
    b = np.einsum("nqk,qk->nq", q, av)
    h = np.einsum("nqk,qk->nq", q, nrm)
    ea = a - np.clip(a, 0.0, size[None, :, 0])
    eb = b - np.clip(b, 0.0, size[None, :, 1])
    return np.sqrt(ea * ea + eb * eb + h * h)


# --------------------------------------------------------------------------------------------
# Builder
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Material:
    """Texture description for a surface (see textures.py)."""

    kind: int
    colour_a: tuple
    colour_b: tuple
    scale_m: float = 0.3
    params: tuple = (0.0, 0.0, 0.0, 0.0)


class WorldBuilder:
    """Accumulates quads and boxes, then freezes them into a `World`."""

    def __init__(self, name: str, seed: int):
        self.name, self.seed = name, int(seed)
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), _name_key(name)]))
        self._quads: list[tuple] = []
        self._boxes: list[tuple[np.ndarray, np.ndarray]] = []

    # 1. primitives -------------------------------------------------------------------------
    def quad(self, corner, edge_u, edge_v, mat: Material, obj: int = -1) -> int:
        """Add the rectangle corner + [0,1]*edge_u + [0,1]*edge_v (edges orthogonal, metres)."""
        c = np.asarray(corner, np.float64)
        eu, ev = np.asarray(edge_u, np.float64), np.asarray(edge_v, np.float64)
        su, sv = float(np.linalg.norm(eu)), float(np.linalg.norm(ev))
        if su <= 1e-9 or sv <= 1e-9 or abs(float(eu @ ev)) > 1e-9 * su * sv:
            raise ConfigError(f"world {self.name}: quad edges must be non-zero and orthogonal, got {eu}, {ev}")
        tex_seed = int(self.rng.integers(0, 2**31 - 1))
        self._quads.append((c, eu / su, ev / sv, su, sv, mat, tex_seed, obj))
        return len(self._quads) - 1

    def box(self, lo, hi, mat, *, skip: tuple[str, ...] = ()) -> int:
        """Add a solid axis-aligned box [lo, hi] with its 6 faces (outward normals).

        `mat` is one Material or a dict face -> Material (faces "-x", "+x", "-y", "+y", "-z", "+z");
        `skip` omits hidden faces (e.g. "-z" for a box standing on the floor).
        """
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        if np.any(hi - lo <= 0):
            raise ConfigError(f"world {self.name}: box must have positive size, got {lo} .. {hi}")
        obj = len(self._boxes)
        self._boxes.append((lo, hi))
        dx, dy, dz = hi - lo
        ex, ey, ez = np.eye(3)
        faces = {  # corner, edge_u, edge_v with edge_u x edge_v outward; v vertical on side faces
            "-x": ((lo[0], hi[1], lo[2]), -ey * dy, ez * dz),
            "+x": ((hi[0], lo[1], lo[2]), ey * dy, ez * dz),
            "-y": ((lo[0], lo[1], lo[2]), ex * dx, ez * dz),
            "+y": ((hi[0], hi[1], lo[2]), -ex * dx, ez * dz),
            "-z": ((lo[0], lo[1], lo[2]), ey * dy, ex * dx),
            "+z": ((lo[0], lo[1], hi[2]), ex * dx, ey * dy),
        }
        for key, (c, eu, ev) in faces.items():
            if key not in skip:
                m = mat[key] if isinstance(mat, dict) else mat
                self.quad(c, eu, ev, m, obj)
        return obj

    def floor(self, x0, y0, x1, y1, z, mat) -> int:
        """Horizontal panel facing up (+z)."""
        return self.quad((x0, y0, z), (x1 - x0, 0, 0), (0, y1 - y0, 0), mat)

    def ceiling(self, x0, y0, x1, y1, z, mat) -> int:
        """Horizontal panel facing down (-z)."""
        return self.quad((x0, y0, z), (0, y1 - y0, 0), (x1 - x0, 0, 0), mat)

    def wall(self, a, b, *, thickness, height, mat, doors=(), door_height=2.2, z0=0.0,
             skip_top=False) -> None:
        """Axis-aligned wall from 2-D point a to b (centre line) with door gaps and lintels.

        `doors`: (centre along the wall from a, width) in metres. `skip_top` omits the top faces
        (walls that end at the ceiling).
        """
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        axis = 0 if abs(b[1] - a[1]) < 1e-9 else 1
        if abs(b[1 - axis] - a[1 - axis]) > 1e-9:
            raise ConfigError(f"world {self.name}: walls must be axis aligned, got {a} -> {b}")
        s0, s1 = sorted((a[axis], b[axis]))
        cross = a[1 - axis]
        cuts = sorted((s0 + c - w / 2, s0 + c + w / 2) for c, w in doors)
        spans, cur = [], s0
        for d0, d1 in cuts:
            spans.append((cur, d0, z0, height))
            spans.append((d0, d1, door_height, height))  # lintel above the doorway
            cur = d1
        spans.append((cur, s1, z0, height))
        for p0, p1, za, zb in spans:
            if p1 - p0 > 1e-6 and zb - za > 1e-6:
                lo = np.zeros(3)
                hi = np.zeros(3)
                lo[axis], hi[axis] = p0, p1
                lo[1 - axis], hi[1 - axis] = cross - thickness / 2, cross + thickness / 2
                lo[2], hi[2] = za, zb
                skip = (("-z",) if za <= z0 else ()) + (("+z",) if skip_top else ())
                self.box(lo, hi, mat, skip=skip)

    # 2. freeze -----------------------------------------------------------------------------
    def build(self, waypoints: np.ndarray, info: dict | None = None) -> World:
        q = self._quads
        mats = [e[5] for e in q]
        f64 = lambda rows: _ro(np.array(rows, np.float64).reshape(-1, 3))  # noqa: E731
        corner = f64([e[0] for e in q])
        au, av = f64([e[1] for e in q]), f64([e[2] for e in q])
        nrm = np.cross(au, av)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        boxes_lo = np.array([b[0] for b in self._boxes], np.float64).reshape(-1, 3)
        boxes_hi = np.array([b[1] for b in self._boxes], np.float64).reshape(-1, 3)
        wp = np.asarray(waypoints, np.float64).reshape(-1, 3)
        world = World(
            name=self.name, seed=self.seed, corner=corner, axis_u=au, axis_v=av,
            size=_ro(np.array([[e[3], e[4]] for e in q], np.float64).reshape(-1, 2)),
            normal=_ro(nrm),
            tex_kind=_ro(np.array([m.kind for m in mats], np.int32)),
            tex_seed=_ro(np.array([e[6] for e in q], np.int32)),
            tex_scale=_ro(np.array([m.scale_m for m in mats], np.float32)),
            tex_params=_ro(np.array([m.params for m in mats], np.float32).reshape(-1, 4)),
            colour_a=_ro(np.array([m.colour_a for m in mats], np.float32).reshape(-1, 3)),
            colour_b=_ro(np.array([m.colour_b for m in mats], np.float32).reshape(-1, 3)),
            quad_object=_ro(np.array([e[7] for e in q], np.int32)),
            box_min=_ro(boxes_lo), box_max=_ro(boxes_hi), waypoints=_ro(wp), info=dict(info or {}))
        world.info.setdefault("path_length_m", world.path_length())
        world.info.setdefault("num_surfaces", world.num_surfaces)
        return world


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _name_key(name: str) -> int:
    return int.from_bytes(name.encode()[:8].ljust(8, b"\0"), "little") & 0x7FFFFFFF


# --------------------------------------------------------------------------------------------
# Paths
# --------------------------------------------------------------------------------------------

def rounded_path(points_xy, z: float, radius_m: float = 0.8, spacing_m: float = 0.5) -> np.ndarray:
    """Polyline through 2-D points with corners rounded by arcs, resampled every <= spacing_m.

    Each corner's arc is tangent to both segments and uses at most 40 % of either segment, so
    straight pieces (doorway crossings) keep their middle part straight. Returns (K, 3) with the
    given height z.
    """
    p = np.asarray(points_xy, np.float64)
    out = [p[0]]
    for i in range(1, len(p) - 1):
        a, b, c = p[i - 1], p[i], p[i + 1]
        d1, d2 = b - a, c - b
        l1, l2 = np.linalg.norm(d1), np.linalg.norm(d2)
        t1, t2 = d1 / l1, d2 / l2
        turn = np.arctan2(t1[0] * t2[1] - t1[1] * t2[0], t1 @ t2)
        if abs(turn) < 1e-6:
            out.append(b)
            continue
        cut = min(radius_m * np.tan(abs(turn) / 2), 0.4 * l1, 0.4 * l2)
        r = cut / np.tan(abs(turn) / 2)
        start = b - t1 * cut
        normal = np.array([-t1[1], t1[0]]) * np.sign(turn)
        centre = start + normal * r
        n_arc = max(2, int(np.ceil(abs(turn) * r / (spacing_m / 2))))
        ang0 = np.arctan2(start[1] - centre[1], start[0] - centre[0])
        for k in range(n_arc + 1):
            ang = ang0 + turn * k / n_arc
            out.append(centre + r * np.array([np.cos(ang), np.sin(ang)]))
    out.append(p[-1])
    return _resample(np.array(out), spacing_m, z)


def _resample(poly: np.ndarray, spacing_m: float, z: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    poly = poly[keep]
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(np.ceil(s[-1] / spacing_m)) + 1)
    si = np.linspace(0.0, s[-1], n)
    xy = np.stack([np.interp(si, s, poly[:, 0]), np.interp(si, s, poly[:, 1])], axis=1)
    return np.column_stack([xy, np.full(n, z)])


def _segment_distance_xy(pts_xy: np.ndarray, path_xy: np.ndarray) -> np.ndarray:
    """(N,) 2-D distance from points to a polyline."""
    a, b = path_xy[:-1], path_xy[1:]
    ab = b - a
    t = np.einsum("nsk,sk->ns", pts_xy[:, None, :] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-12)
    proj = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
    return np.linalg.norm(pts_xy[:, None, :] - proj, axis=2).min(axis=1)


def _box_path_distance_xy(lo, hi, path_xy) -> float:
    """Lower bound of the 2-D distance from an axis-aligned box footprint to the path."""
    # distance from path points (dense) to the rectangle
    d = np.maximum(np.maximum(lo[:2] - path_xy, path_xy - hi[:2]), 0.0)
    return float(np.sqrt((d * d).sum(axis=1)).min())


# --------------------------------------------------------------------------------------------
# Materials
# --------------------------------------------------------------------------------------------

P = tx.PALETTE


def _wall_materials(rng) -> Material:
    choices = [
        Material(tx.BRICK, P["mortar"], P["brick"], 0.25, (2.0, 0.08, 0, 0)),
        Material(tx.RECTS, P["plaster"], P["navy"], 0.6, (0.8, 0, 0, 0)),
        Material(tx.BLOBS, P["cream"], P["charcoal"], 0.5, (0.8, 0, 0, 0)),
        Material(tx.NOISE, P["plaster"], P["slate"], 0.7, (3.0, 0, 0, 0)),
        Material(tx.CHECKER, P["white"], P["teal"], 0.4),
        Material(tx.RECTS, P["sand"], P["red"], 0.5, (0.85, 0, 0, 0)),
        Material(tx.BLOBS, P["plaster"], P["green"], 0.45, (0.75, 0, 0, 0)),
    ]
    return choices[int(rng.integers(len(choices)))]


def _floor_material(rng) -> Material:
    choices = [
        Material(tx.TILES, P["charcoal"], P["cream"], 0.6, (0.06, 0, 0, 0)),
        Material(tx.NOISE, P["concrete"], P["charcoal"], 0.5, (3.5, 0, 0, 0)),
        Material(tx.CHECKER, P["black"], P["white"], 0.5),
        Material(tx.BLOBS, P["concrete"], P["black"], 0.4, (0.7, 0, 0, 0)),
    ]
    return choices[int(rng.integers(len(choices)))]


def _ceiling_material(rng) -> Material:
    if rng.random() < 0.5:
        return Material(tx.TILES, P["slate"], P["white"], 0.6, (0.05, 0, 0, 0))
    return Material(tx.RECTS, P["white"], P["charcoal"], 0.8, (0.5, 0, 0, 0))


def _clutter_material(rng) -> Material:
    choices = [
        Material(tx.CHECKER, P["black"], P["mustard"], 0.15),
        Material(tx.RECTS, P["wood"], P["cream"], 0.25, (0.9, 0, 0, 0)),
        Material(tx.BLOBS, P["teal"], P["white"], 0.2, (0.8, 0, 0, 0)),
        Material(tx.NOISE, P["wood"], P["black"], 0.2, (3.0, 0, 0, 0)),
        Material(tx.BRICK, P["charcoal"], P["red"], 0.12, (2.0, 0.1, 0, 0)),
    ]
    return choices[int(rng.integers(len(choices)))]


def _add_clutter(bld: WorldBuilder, region, n: int, path_xy: np.ndarray, *, min_path_m=1.3,
                 size_range=((0.4, 1.4), (0.4, 1.4), (0.4, 2.0)), margin_m=0.15, avoid=()) -> list:
    """Up to n random floor-standing boxes inside region (x0, y0, x1, y1), >= min_path_m (2-D)
    from the path and 0.3 m apart from each other and from the boxes in `avoid`."""
    x0, y0, x1, y1 = region
    placed, rng = [], bld.rng
    for _ in range(n * 30):
        if len(placed) >= n:
            break
        sx, sy, sz = (rng.uniform(*size_range[0]), rng.uniform(*size_range[1]), rng.uniform(*size_range[2]))
        if x1 - x0 - 2 * margin_m < sx or y1 - y0 - 2 * margin_m < sy:
            continue
        cx = rng.uniform(x0 + margin_m + sx / 2, x1 - margin_m - sx / 2)
        cy = rng.uniform(y0 + margin_m + sy / 2, y1 - margin_m - sy / 2)
        lo, hi = np.array([cx - sx / 2, cy - sy / 2, 0.0]), np.array([cx + sx / 2, cy + sy / 2, sz])
        if _box_path_distance_xy(lo, hi, path_xy) < min_path_m:
            continue
        if any(np.all(lo[:2] < b_hi[:2] + 0.3) and np.all(hi[:2] > b_lo[:2] - 0.3)
               for b_lo, b_hi in list(placed) + list(avoid)):
            continue
        bld.box(lo, hi, _clutter_material(rng), skip=("-z",))
        placed.append((lo, hi))
    return placed


def _dense_xy(waypoints: np.ndarray, step_m: float = 0.1) -> np.ndarray:
    return _resample(waypoints[:, :2], step_m, 0.0)[:, :2]


# --------------------------------------------------------------------------------------------
# Worlds
# --------------------------------------------------------------------------------------------

def build_world(name: str, seed: int = 0) -> World:
    """Build one of WORLD_NAMES deterministically from `seed` (textures, clutter)."""
    builders = {"building": _build_building, "tunnel": _build_tunnel,
                "aggressive": _build_aggressive, "demo": _build_demo}
    if name not in builders:
        raise ConfigError(f"unknown world {name!r}; choose one of {', '.join(WORLD_NAMES)}")
    world = builders[name](int(seed))
    log.debug("built world %s seed %d: %d surfaces, path %.1f m", name, seed, world.num_surfaces,
              world.path_length())
    return world


def _room_shell(bld: WorldBuilder, rooms, height: float) -> None:
    """Floor and ceiling panels for disjoint rectangles (x0, y0, x1, y1)."""
    for r in rooms:
        bld.floor(*r, 0.0, _floor_material(bld.rng))
        bld.ceiling(*r, height, _ceiling_material(bld.rng))


def _build_building(seed: int) -> World:
    """Multi-room building (44 m x 26 m) with a corridor, 6 rooms, a pillared hall, outdoor loop.

    Plan (x east, y north, metres): south rooms S1..S4 = [0,11],[11,22],[22,33],[33,44] x [0,10],
    connected by doors in the walls x = 11, 22, 33 at y = 5; corridor y in [10, 13] over the full
    length with exterior doors at both ends; hall [0,22] x [13,26] with pillars; rooms N1 [22,33]
    and N2 [33,44] x [13,26]. The path starts outdoors west of the building, tours the south rooms,
    N2, N1 and the hall, leaves by the west door and walks a loop around the façades, ending 1 m
    from its start.
    """
    bld = WorldBuilder("building", seed)
    H, T_OUT, T_IN, W_OUT = 3.0, 0.3, 0.15, 3.4
    door = 1.6
    path = _building_path()
    wp = rounded_path(path, z=1.4, radius_m=0.9, spacing_m=0.5)
    dense = _dense_xy(wp)
    # 1. floors / ceilings of the disjoint interior regions
    rooms = [(0, 0, 11, 10), (11, 0, 22, 10), (22, 0, 33, 10), (33, 0, 44, 10), (0, 10, 44, 13),
             (0, 13, 22, 26), (22, 13, 33, 26), (33, 13, 44, 26)]
    _room_shell(bld, rooms, H)
    # 2. exterior walls (façade brick outside is the same box: one material per wall)
    facade = Material(tx.BRICK, P["mortar"], P["brick"], 0.25, (2.0, 0.08, 0, 0))
    bld.wall((0, 0), (44, 0), thickness=T_OUT, height=W_OUT, mat=facade)
    bld.wall((0, 26), (44, 26), thickness=T_OUT, height=W_OUT, mat=facade)
    bld.wall((0, 0), (0, 26), thickness=T_OUT, height=W_OUT, mat=facade, doors=((11.5, door),))
    bld.wall((44, 0), (44, 26), thickness=T_OUT, height=W_OUT, mat=facade, doors=((11.5, door),))
    # 3. interior walls with doorways
    m = lambda: _wall_materials(bld.rng)  # noqa: E731
    inner = dict(thickness=T_IN, height=H, skip_top=True)
    bld.wall((0, 10), (44, 10), mat=m(), doors=((5.5, door), (38.5, door)), **inner)
    bld.wall((0, 13), (44, 13), mat=m(), doors=((11.0, door), (38.5, door)), **inner)
    for x in (11, 22, 33):
        bld.wall((x, 0), (x, 10), mat=m(), doors=((5.0, door),), **inner)
    bld.wall((22, 13), (22, 26), mat=m(), doors=((7.0, door),), **inner)
    bld.wall((33, 13), (33, 26), mat=m(), doors=((7.0, door),), **inner)
    # 4. hall pillars (0.5 m square) on a grid, off the path
    pillar = Material(tx.CHECKER, P["black"], P["white"], 0.25)
    placed = []
    for px in (4.0, 8.5, 13.0, 17.5):
        for py in (16.5, 20.0, 23.5):
            lo, hi = np.array([px - 0.25, py - 0.25, 0.0]), np.array([px + 0.25, py + 0.25, H])
            if _box_path_distance_xy(lo, hi, dense) >= 1.0:
                bld.box(lo, hi, pillar, skip=("-z", "+z"))
                placed.append((lo, hi))
    # 5. clutter in every room
    for r in [(0, 0, 11, 10), (11, 0, 22, 10), (22, 0, 33, 10), (33, 0, 44, 10), (22, 13, 33, 26),
              (33, 13, 44, 26), (0, 13, 22, 26)]:
        inner = (r[0] + 0.2, r[1] + 0.2, r[2] - 0.2, r[3] - 0.2)
        _add_clutter(bld, inner, 5, dense, avoid=placed)
    # 6. outdoors: ground ring around the building, neighbour blocks, posts and parked boxes
    _outdoor(bld, dense)
    return bld.build(wp, {"kind": "building", "footprint_m": (44.0, 26.0), "ceiling_m": H})


def _building_path() -> list:
    """Key points of the building tour (2-D, metres); corners are rounded later."""
    return [
        (-6.0, 11.5), (-1.5, 11.5), (1.5, 11.5), (5.5, 11.5),            # west door, corridor
        (5.5, 8.0), (3.0, 7.0), (2.5, 2.5), (8.5, 2.5), (8.5, 5.0),       # S1 (entered at x=5.5)
        (9.5, 5.0), (12.5, 5.0), (14.0, 7.5), (19.5, 7.5), (19.5, 5.0),   # door x=11 -> S2
        (20.5, 5.0), (23.5, 5.0), (25.0, 2.5), (30.5, 2.5), (30.5, 5.0),  # door x=22 -> S3
        (31.5, 5.0), (34.5, 5.0), (36.0, 2.5), (41.5, 2.5), (41.5, 7.5),  # door x=33 -> S4
        (38.5, 8.0), (38.5, 11.5), (38.5, 15.0),                          # S4 -> corridor -> N2
        (41.5, 17.0), (41.5, 23.5), (36.0, 23.5), (35.0, 20.0),           # loop in N2
        (34.5, 20.0), (31.5, 20.0),                                       # door x=33 at y=20 -> N1
        (30.5, 23.5), (24.5, 23.5), (24.5, 20.0), (23.5, 20.0),           # N1
        (20.5, 20.0), (19.5, 21.8), (15.25, 21.8), (15.25, 18.25),        # door x=22 -> hall
        (10.75, 18.25), (10.75, 21.8), (6.25, 21.8), (6.25, 18.25),       # weave between pillars
        (2.0, 18.25), (2.0, 15.0), (11.0, 15.0), (11.0, 11.5),            # hall door -> corridor
        (1.5, 11.5), (-1.5, 11.5), (-4.0, 11.5),                          # leave by the west door
        (-4.0, -4.5), (48.5, -4.5), (48.5, 30.5), (-4.0, 30.5),           # façade loop
        (-4.0, 14.5), (-6.0, 12.5),                                       # back near the start
    ]


def _outdoor(bld: WorldBuilder, dense_xy: np.ndarray) -> None:
    """Ground ring around the 44 x 26 m building, neighbour buildings, posts and parked boxes."""
    ground = Material(tx.NOISE, P["asphalt"], P["concrete"], 0.8, (3.0, 0, 0, 0))
    grass = Material(tx.BLOBS, P["grass"], P["sand"], 0.6, (0.7, 0, 0, 0))
    g0, g1 = (-22.0, -22.0), (66.0, 48.0)
    bld.floor(g0[0], g0[1], g1[0], 0.0, 0.0, ground)
    bld.floor(g0[0], 26.0, g1[0], g1[1], 0.0, ground)
    bld.floor(g0[0], 0.0, 0.0, 26.0, 0.0, grass)
    bld.floor(44.0, 0.0, g1[0], 26.0, 0.0, grass)
    block = lambda: _wall_materials(bld.rng)  # noqa: E731
    for lo, hi in [((-20, -20, 0), (-10, 0, 9)), ((-2, -20, 0), (20, -12, 6)), ((28, -21, 0), (60, -13, 12)),
                   ((56, -4, 0), (64, 30, 7)), ((-20, 8, 0), (-13, 40, 10)), ((0, 37, 0), (30, 46, 8)),
                   ((38, 38, 0), (62, 46, 15))]:
        bld.box(lo, hi, block(), skip=("-z",))
    post = Material(tx.CHECKER, P["black"], P["mustard"], 0.2)
    for k in range(16):
        x, y = -7.0 + 3.6 * k, -7.5
        lo, hi = np.array([x - 0.08, y - 0.08, 0.0]), np.array([x + 0.08, y + 0.08, 3.5])
        if _box_path_distance_xy(lo, hi, dense_xy) >= 1.0:
            bld.box(lo, hi, post, skip=("-z",))
    for region in [(-12, -12, -7, 40), (51, -12, 55, 36), (-8, 33, 52, 36), (2, -11, 44, -8)]:
        _add_clutter(bld, region, 6, dense_xy, min_path_m=1.5,
                     size_range=((1.6, 4.5), (1.6, 2.0), (1.3, 1.8)))


def _build_tunnel(seed: int) -> World:
    """A 180 m x 3 m x 3 m corridor along x (geometrically degenerate along its axis).

    Flat, textured floor, walls and ceiling; end walls with a few boxes near each end are the only
    geometry that constrains x (like the R2LIVE MTR-station experiment). The path runs along the
    centre line from x = 3 m to x = 177 m at 1.4 m height.
    """
    bld = WorldBuilder("tunnel", seed)
    L, W, H = 180.0, 3.0, 3.0
    y0, y1 = -W / 2, W / 2
    wall_mat = [Material(tx.RECTS, P["cream"], P["navy"], 0.5, (0.85, 0, 0, 0)),
                Material(tx.BLOBS, P["plaster"], P["charcoal"], 0.4, (0.8, 0, 0, 0)),
                Material(tx.BRICK, P["mortar"], P["brick"], 0.22, (2.0, 0.08, 0, 0))]
    # long surfaces are split into 10 m panels (the same plane; only their textures' seeds differ)
    for x in np.arange(0.0, L, 10.0):  # normals point into the tunnel
        bld.quad((x + 10.0, y0, 0.0), (-10.0, 0, 0), (0, 0, H), wall_mat[int(bld.rng.integers(3))])
        bld.quad((x, y1, 0.0), (10.0, 0, 0), (0, 0, H), wall_mat[int(bld.rng.integers(3))])
        bld.floor(x, y0, x + 10.0, y1, 0.0, _floor_material(bld.rng))
        bld.ceiling(x, y0, x + 10.0, y1, H, _ceiling_material(bld.rng))
    end = Material(tx.CHECKER, P["black"], P["white"], 0.3)
    bld.quad((0.0, y0, 0.0), (0, W, 0), (0, 0, H), end)  # x = 0 end, normal +x
    bld.quad((L, y1, 0.0), (0, -W, 0), (0, 0, H), end)  # x = L end, normal -x
    for x in (0.6, L - 1.2):
        bld.box((x, y0, 0.0), (x + 0.6, y0 + 0.6, 1.0), _clutter_material(bld.rng), skip=("-z",))
        bld.box((x, y1 - 0.5, 0.0), (x + 0.6, y1, 1.6), _clutter_material(bld.rng), skip=("-z",))
    wp = rounded_path([(3.0, 0.0), (L - 3.0, 0.0)], z=1.4, spacing_m=1.0)
    return bld.build(wp, {"kind": "tunnel", "length_m": L, "width_m": W, "height_m": H})


def _build_aggressive(seed: int) -> World:
    """An 8 m x 6 m x 3 m cluttered room for handheld shaking; a small loop around its middle."""
    bld = WorldBuilder("aggressive", seed)
    H = 3.0
    _room_shell(bld, [(0, 0, 8, 6)], H)
    for a, b in [((0, 0), (8, 0)), ((8, 0), (8, 6)), ((0, 6), (8, 6)), ((0, 0), (0, 6))]:
        bld.wall(a, b, thickness=0.2, height=H, mat=_wall_materials(bld.rng))
    key = [(2.6, 2.3), (5.4, 2.3), (5.4, 3.7), (2.6, 3.7), (2.6, 2.3), (5.4, 2.3), (5.4, 3.7), (3.4, 3.7)]
    wp = rounded_path(key, z=1.3, radius_m=0.5, spacing_m=0.25)
    _add_clutter(bld, (0.15, 0.15, 7.85, 5.85), 14, _dense_xy(wp), min_path_m=1.0,
                 size_range=((0.3, 1.2), (0.3, 1.2), (0.3, 2.2)))
    return bld.build(wp, {"kind": "aggressive", "room_m": (8.0, 6.0, H)})


def _build_demo(seed: int) -> World:
    """Two 6 m x 5 m rooms joined by a doorway; a ~22 m walk (about 20 s) ending near its start."""
    bld = WorldBuilder("demo", seed)
    H = 2.8
    _room_shell(bld, [(0, 0, 6, 5), (6, 0, 12, 5)], H)
    for a, b in [((0, 0), (12, 0)), ((12, 0), (12, 5)), ((0, 5), (12, 5)), ((0, 0), (0, 5))]:
        bld.wall(a, b, thickness=0.2, height=H, mat=_wall_materials(bld.rng))
    bld.wall((6, 0), (6, 5), thickness=0.15, height=H, mat=_wall_materials(bld.rng), doors=((2.5, 1.6),))
    key = [(2.0, 1.5), (2.0, 3.5), (4.4, 3.5), (4.4, 2.5), (7.6, 2.5), (10.4, 1.4), (10.4, 3.6),
           (8.2, 3.6), (7.6, 2.5), (4.4, 2.5), (3.2, 1.4), (2.5, 1.4)]
    wp = rounded_path(key, z=1.4, radius_m=0.7, spacing_m=0.4)
    _add_clutter(bld, (0.15, 0.15, 11.85, 4.85), 8, _dense_xy(wp), min_path_m=1.0,
                 size_range=((0.3, 1.0), (0.3, 1.0), (0.4, 1.8)))
    return bld.build(wp, {"kind": "demo"})
