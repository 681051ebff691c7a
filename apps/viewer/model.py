"""What the viewer shows, without any GUI: colours, the display map, map reveal order, playback,
results-folder loading, readouts and feature overlays. Pure NumPy (OpenCV for drawing), so it is
unit-tested headless; window.py only copies these arrays into Open3D.
"""
from __future__ import annotations

import csv
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from r2live_ti.errors import DatasetError

log = logging.getLogger(__name__)

# ---- colours -----------------------------------------------------------------------------------

# A perceptual blue -> cyan -> green -> yellow -> red ramp (sampled "turbo"-like anchors).
_RAMP = np.array([[48, 18, 59], [70, 107, 227], [40, 188, 235], [50, 242, 152], [164, 252, 60],
                  [238, 205, 58], [250, 130, 35], [210, 50, 10], [122, 4, 3]], dtype=np.float64)


def ramp_colors(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """uint8 (N, 3) colours of `values` on the ramp, `lo` -> first anchor, `hi` -> last."""
    v = np.asarray(values, np.float64).reshape(-1)
    span = hi - lo if hi > lo else 1.0
    s = np.clip((v - lo) / span, 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.minimum(s.astype(np.int64), len(_RAMP) - 2)
    f = (s - i)[:, None]
    return np.rint(_RAMP[i] * (1.0 - f) + _RAMP[i + 1] * f).astype(np.uint8)


def robust_range(values: np.ndarray, min_span: float = 1.0) -> tuple[float, float]:
    """2nd-98th percentile range, widened to at least `min_span`."""
    v = np.asarray(values, np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0, min_span
    lo, hi = (float(x) for x in np.percentile(v, [2.0, 98.0]))
    if hi - lo < min_span:
        mid = 0.5 * (lo + hi)
        lo, hi = mid - 0.5 * min_span, mid + 0.5 * min_span
    return lo, hi


def has_real_colors(rgb: np.ndarray | None) -> bool:
    """False for no colours or one colour everywhere (e.g. the PLY writer's grey default)."""
    if rgb is None or len(rgb) == 0:
        return False
    return bool(np.any(rgb != rgb[0]))


def map_colors(xyz, rgb=None, intensity=None, mode: str = "auto") -> np.ndarray:
    """Display colours: mode "rgb" | "height" | "intensity" | "auto" (rgb when real, else height)."""
    if mode == "auto":
        mode = "rgb" if has_real_colors(rgb) else "height"
    if mode == "rgb" and rgb is not None:
        return np.asarray(rgb, np.uint8)
    if mode == "intensity" and intensity is not None:
        return ramp_colors(intensity, *robust_range(intensity, 1e-3))
    z = np.asarray(xyz, np.float64).reshape(-1, 3)[:, 2]
    return ramp_colors(z, *robust_range(z, 1.0))


# ---- display map (bounded) ---------------------------------------------------------------------

def voxel_keys(xyz: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(int64 (N,) one key per voxel of size `voxel_m`, int64 (N, 3) voxel coordinates)."""
    ijk = np.floor(np.asarray(xyz, np.float64).reshape(-1, 3) / voxel_m).astype(np.int64)
    if ijk.shape[0] == 0:
        return np.zeros(0, np.int64), ijk
    rel = ijk - ijk.min(axis=0)
    dims = rel.max(axis=0) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0 ** 62:
        return (rel[:, 0] * dims[1] + rel[:, 1]) * dims[2] + rel[:, 2], ijk
    _, inv = np.unique(ijk, axis=0, return_inverse=True)  # astronomically large extents only
    return inv.reshape(-1).astype(np.int64), ijk


def voxel_first_indices(xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """Sorted indices of the first point in each voxel of size `voxel_m` (deterministic)."""
    keys, _ = voxel_keys(xyz, voxel_m)
    _, first = np.unique(keys, return_index=True)
    return np.sort(first)


@dataclass
class Chunk:
    id: int
    xyz: np.ndarray  # f32 (n, 3)
    rgb: np.ndarray  # u8 (n, 3)


class DisplayMap:
    """The live map as the GUI shows it: chunks appended per update, at most `max_points` in all.

    When the cap is exceeded, or there are more than `max_chunks` chunks, everything is merged into
    one chunk (voxel-decimated with a voxel that doubles until the map fits in half the cap) and
    `generation` increases: the GUI then drops its geometries and re-adds `chunks`.
    """

    def __init__(self, max_points: int = 2_000_000, max_chunks: int = 48, voxel_m: float = 0.05):
        self.max_points, self.max_chunks, self.voxel_m = int(max_points), int(max_chunks), float(voxel_m)
        self.chunks: list[Chunk] = []
        self.generation = 0
        self._next_id = 0
        self.z_range: tuple[float, float] | None = None
        self.decimated = 0

    @property
    def num_points(self) -> int:
        return sum(c.xyz.shape[0] for c in self.chunks)

    def _colors(self, xyz: np.ndarray, rgb) -> np.ndarray:
        if rgb is not None:
            return np.asarray(rgb, np.uint8).reshape(-1, 3)
        if self.z_range is None:  # fixed at the first chunk so colours stay stable as the map grows
            self.z_range = robust_range(xyz[:, 2], 2.0)
        return ramp_colors(xyz[:, 2], *self.z_range)

    def add(self, xyz, rgb=None) -> None:
        """Append one chunk (points in G, f32; colours u8 or None = by height)."""
        self.add_many([(xyz, rgb)])

    def add_many(self, parts: list) -> None:
        """Append several (xyz, rgb | None) parts as ONE chunk (one GUI geometry)."""
        xs, cs = [], []
        for xyz, rgb in parts:
            xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
            if xyz.shape[0]:
                xs.append(xyz)
                cs.append(self._colors(xyz, rgb))
        if not xs:
            return
        self.chunks.append(Chunk(self._next_id, np.concatenate(xs), np.concatenate(cs)))
        self._next_id += 1
        if self.num_points > self.max_points or len(self.chunks) > self.max_chunks:
            self._merge()

    def _merge(self) -> None:
        xyz = np.concatenate([c.xyz for c in self.chunks])
        rgb = np.concatenate([c.rgb for c in self.chunks])
        n0 = xyz.shape[0]
        while xyz.shape[0] > self.max_points // 2:
            keep = voxel_first_indices(xyz, self.voxel_m)
            xyz, rgb = xyz[keep], rgb[keep]
            if xyz.shape[0] > self.max_points // 2:
                self.voxel_m *= 2.0
        self.decimated += n0 - xyz.shape[0]
        self.chunks = [Chunk(self._next_id, xyz, rgb)]
        self._next_id += 1
        self.generation += 1


# ---- progressive reveal ------------------------------------------------------------------------

def reveal_order(xyz: np.ndarray, poses_p: np.ndarray, radius_m: float = 10.0, voxel_m: float = 1.0,
                 spacing_m: float = 0.25) -> np.ndarray:
    """For each map point, the index of the first trajectory pose that plausibly saw it.

    The map file has no per-point time, so "seen" is approximated: points are grouped in voxels of
    `voxel_m`; for each voxel centre, among the (up to 32) nearest poses within `radius_m` of a
    trajectory subsampled every `spacing_m`, the earliest one; with none in range, the nearest
    pose. Returns int64 (N,) indices into `poses_p`.
    """
    from scipy.spatial import cKDTree  # noqa: PLC0415

    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    P = np.asarray(poses_p, np.float64).reshape(-1, 3)
    if xyz.shape[0] == 0 or P.shape[0] == 0:
        return np.zeros(xyz.shape[0], np.int64)
    sub = _subsample_path(P, spacing_m)
    keys, ijk = voxel_keys(xyz, voxel_m)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    centres = (ijk[first] + 0.5) * voxel_m
    tree = cKDTree(P[sub])
    k = min(32, sub.size)
    d, j = tree.query(centres, k=k, distance_upper_bound=radius_m)
    d, j = d.reshape(len(centres), k), j.reshape(len(centres), k)
    big = np.iinfo(np.int64).max
    idx = np.where(np.isfinite(d), sub[np.minimum(j, sub.size - 1)], big).min(axis=1)
    none = idx == big
    if np.any(none):
        idx[none] = sub[tree.query(centres[none], k=1)[1]]
    return idx[inverse.reshape(-1)]


def _subsample_path(P: np.ndarray, spacing_m: float) -> np.ndarray:
    """Indices of poses at least `spacing_m` apart along the path (first and last kept)."""
    keep, last = [0], P[0]
    for i in range(1, P.shape[0]):
        if np.linalg.norm(P[i] - last) >= spacing_m:
            keep.append(i)
            last = P[i]
    if keep[-1] != P.shape[0] - 1:
        keep.append(P.shape[0] - 1)
    return np.asarray(keep, np.int64)


# ---- playback ----------------------------------------------------------------------------------

class Playback:
    """Replay clock over trajectory stamps `t_s` (relative seconds, increasing).

    State: `t` (s), `playing`, `speed` (x real time). `index` is the last pose at or before `t`.
    Opens at the end (everything visible), paused.
    """

    def __init__(self, t_s: np.ndarray, speed: float = 1.0):
        self.t_s = np.asarray(t_s, np.float64).reshape(-1)
        self.speed = float(speed)
        self.playing = False
        self.t = float(self.t_s[-1]) if self.t_s.size else 0.0

    @property
    def start(self) -> float:
        return float(self.t_s[0]) if self.t_s.size else 0.0

    @property
    def end(self) -> float:
        return float(self.t_s[-1]) if self.t_s.size else 0.0

    @property
    def index(self) -> int:
        if self.t_s.size == 0:
            return -1
        return int(max(0, np.searchsorted(self.t_s, self.t + 1e-6, side="right") - 1))

    def play(self) -> None:
        if self.t >= self.end:
            self.t = self.start  # replay from the beginning
        self.playing = self.t_s.size > 1

    def pause(self) -> None:
        self.playing = False

    def toggle(self) -> None:
        self.pause() if self.playing else self.play()

    def seek(self, t: float) -> None:
        self.t = float(min(max(t, self.start), self.end))

    def step(self, frames: int = 1) -> None:
        """Pause and move `frames` poses forward (negative: back)."""
        self.playing = False
        if self.t_s.size:
            i = int(np.clip(self.index + frames, 0, self.t_s.size - 1))
            self.t = float(self.t_s[i])

    def advance(self, wall_dt_s: float) -> bool:
        """Move the clock when playing; returns True when `t` changed. Pauses at the end."""
        if not self.playing:
            return False
        self.t = min(self.t + wall_dt_s * self.speed, self.end)
        if self.t >= self.end:
            self.playing = False
        return True


# ---- results folder ----------------------------------------------------------------------------

@dataclass
class ResultsData:
    """A results folder prepared for display. Map points are sorted by reveal index."""

    path: Path
    xyz: np.ndarray  # f32 (N, 3) sorted by `first_seen`
    rgb: np.ndarray  # u8 (N, 3) display colours
    first_seen: np.ndarray  # int64 (N,), non-decreasing: index of the pose that reveals each point
    t_s: np.ndarray  # (M,) trajectory stamps, seconds from the first pose
    p: np.ndarray  # (M, 3)
    R: np.ndarray  # (M, 3, 3)
    stamp0_s: float  # absolute stamp of the first pose
    health: list[dict] = field(default_factory=list)  # one row per frame when it matches the trajectory
    report: dict = field(default_factory=dict)
    map_points_total: int = 0  # in the file, before any display subsampling

    def revealed_count(self, index: int) -> int:
        """Points visible when the playback is at pose `index`."""
        return int(np.searchsorted(self.first_seen, index, side="right"))

    def health_at(self, index: int) -> dict:
        if not self.health or index < 0:
            return {}
        return self.health[min(index, len(self.health) - 1)]


def load_results(results_dir, *, max_points: int = 3_000_000, color_mode: str = "auto",
                 reveal_radius_m: float = 10.0) -> ResultsData:
    """Read map.ply, trajectory.tum, health.csv and report.json (each optional, not all absent)."""
    d = Path(results_dir)
    if not d.is_dir():
        raise DatasetError(f"results folder {d} does not exist; pass the --out folder of a `run`")
    ply, tum = d / "map.ply", d / "trajectory.tum"
    if not ply.is_file() and not tum.is_file():
        raise DatasetError(f"{d} holds neither map.ply nor trajectory.tum; is it a results folder of `run`?")
    xyz, rgb, total = _load_map(ply, max_points, color_mode)
    t, p, R, stamp0 = _load_trajectory(tum)
    first = reveal_order(xyz, p, radius_m=reveal_radius_m) if len(p) else np.zeros(len(xyz), np.int64)
    order = np.argsort(first, kind="stable")
    report = _load_json(d / "report.json")
    health = _load_health(d / "health.csv", len(t))
    return ResultsData(d, xyz[order], rgb[order], first[order], t, p, R, stamp0, health, report, total)


def _load_map(ply: Path, max_points: int, color_mode: str):
    if not ply.is_file():
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), 0
    from r2live_ti.io.export.ply import read_ply  # noqa: PLC0415

    cloud = read_ply(ply)
    xyz, rgb, inten = cloud.xyz, cloud.rgb, cloud.intensity
    ok = np.all(np.isfinite(xyz), axis=1)
    total = int(xyz.shape[0])
    stride = max(1, math.ceil(int(ok.sum()) / max_points)) if max_points > 0 else 1
    sel = np.flatnonzero(ok)[::stride]
    if stride > 1:
        log.info("map.ply: showing every %d-th point (%d of %d)", stride, sel.size, total)
    xyz = xyz[sel]
    rgb = None if rgb is None else rgb[sel]
    inten = None if inten is None else inten[sel]
    return xyz, map_colors(xyz, rgb, inten, color_mode), total


def _load_trajectory(tum: Path):
    if not tum.is_file():
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3)), 0.0
    from r2live_ti.eval.trajectory import read_tum  # noqa: PLC0415

    tr = read_tum(tum)
    if len(tr.stamps_s) == 0:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3)), 0.0
    s0 = float(tr.stamps_s[0])
    return tr.stamps_s - s0, tr.p.copy(), tr.rotations, s0


def _load_json(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        log.warning("cannot read %s (%s); no report shown", path, exc)
        return {}
    return data if isinstance(data, dict) else {}


def _load_health(path: Path, n_poses: int) -> list[dict]:
    """health.csv rows (numbers parsed); dropped unless there is one row per trajectory pose."""
    if not path.is_file():
        return []
    try:
        with open(path, newline="") as f:
            rows = [{k: _num(v) for k, v in r.items() if k} for r in csv.DictReader(f)]
    except (OSError, csv.Error) as exc:
        log.warning("cannot read %s (%s); no health readouts", path, exc)
        return []
    if len(rows) != n_poses:
        log.warning("health.csv has %d rows for %d poses; health readouts are not aligned and are hidden",
                    len(rows), n_poses)
        return []
    return rows


def _num(v):
    if v is None or v == "":
        return None
    try:
        f = float(v)
    except ValueError:
        return v
    return int(f) if f.is_integer() and "." not in v and "e" not in v.lower() else f


# ---- readouts and overlays ---------------------------------------------------------------------

def _fmt(v, spec: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    try:
        return format(v, spec)
    except (TypeError, ValueError):
        return str(v)


def _pos_min_eig(h: dict):
    if "info_pos_eig_0" in h:
        return h["info_pos_eig_0"]
    v = h.get("info_pos_eig")
    if isinstance(v, (list, tuple)) and v:
        vals = [x for x in v if x is not None]
        return min(vals) if vals else None
    return v


def readouts(health: dict | None, *, rtf=None, map_points=None, t_s=None, frame=None) -> list[tuple[str, str]]:
    """(label, text) pairs for the side panel, from one frame's health dict (FrameProcessed.health
    or a health.csv row) and run-level figures. Missing values show as '-'."""
    h = health or {}
    degenerate = h.get("degenerate")
    rows = [("time", _fmt(t_s, ".2f") + " s" if t_s is not None else "-"),
            ("frame", "-" if frame is None else str(frame)),
            ("LiDAR inliers", _fmt(h.get("n_inliers"), ".0f")),
            ("min eigenvalue", _fmt(h.get("info_min_eig"), ".3g")),
            ("min pos. eigenvalue", _fmt(_pos_min_eig(h), ".3g")),
            ("degenerate", "-" if degenerate is None else ("yes" if degenerate else "no")),
            ("ESIKF iterations", _fmt(h.get("iterations"), ".0f")),
            ("realtime factor", "-" if rtf is None else _fmt(rtf, ".2f") + "x"),
            ("map points", "-" if map_points is None else f"{int(map_points):,}")]
    return rows


_FEATURE_COLORS = np.array([[255, 80, 80], [80, 255, 80], [80, 160, 255], [255, 220, 60], [255, 80, 255],
                            [60, 255, 255]], np.uint8)


def draw_features(image: np.ndarray, features_px: np.ndarray, ids: np.ndarray | None = None,
                  encoding: str = "bgr8") -> np.ndarray:
    """An RGB uint8 (H, W, 3) copy of `image` with a circle per feature (coloured by track id)."""
    import cv2  # noqa: PLC0415

    im = np.asarray(image, np.uint8)
    if im.ndim == 2:
        rgb = cv2.cvtColor(im, cv2.COLOR_GRAY2RGB)
    elif encoding == "bgr8":
        rgb = cv2.cvtColor(im, cv2.COLOR_BGR2RGB)
    else:
        rgb = im.copy()
    rgb = np.ascontiguousarray(rgb)
    feats = np.asarray(features_px, np.float64).reshape(-1, 2)
    radius = max(2, int(round(rgb.shape[1] / 160)))
    for k, (u, v) in enumerate(feats):
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        c = _FEATURE_COLORS[(int(ids[k]) if ids is not None else k) % len(_FEATURE_COLORS)]
        cv2.circle(rgb, (int(round(u)), int(round(v))), radius, tuple(int(x) for x in c), 1, cv2.LINE_AA)
    return rgb
