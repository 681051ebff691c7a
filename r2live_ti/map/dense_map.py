"""Dense coloured map: a fine voxel store, separate from the odometry map, streamed to disk in tiles.

Every voxel of edge `MapConfig.dense_voxel_m` (default 5 cm) keeps one representative point: the
running mean of the points that fell in it (xyz, metres, frame G), the mean colour of the points
that had one, the mean intensity, and the hit counts. Voxels are grouped in cubic tiles of
`V = round(dense_tile_m / dense_voxel_m)` voxels per edge (so the tile edge is an exact multiple of
the voxel). Pure NumPy, vectorised per batch:

1. voxel indices `floor(p / voxel_m)` packed into one int64 per point (relative to the batch's
   minimum, so the key never overflows), sorted once, and reduced run by run (`np.add.reduceat`);
2. the unique voxels are split by tile and appended to that tile's pending list; a tile merges its
   pending cells into its sorted main arrays once they reach half its size (amortised O(1) copies);
3. when more than `dense_max_tiles_in_memory` tiles or `dense_max_voxels_in_memory` voxels are in
   memory, the least recently touched tiles (ties: farthest from the sensor) are written to the tile
   folder as raw `.npy` segments (one structured record per voxel, `SEGMENT_DTYPE`; named
   `tile_<tx>_<ty>_<tz>.<seq>.npy`, written atomically) and dropped.
   A tile seen again later simply starts a new segment; segments of one tile are merged (count-
   weighted means) when the map is read back, so memory stays bounded on arbitrarily long runs.

Memory: about 44 bytes per voxel in memory (int32 key, 3 f32 mean xyz, 3 f32 mean rgb, f32 mean
intensity, 3 u32 counts), up to 1.5x while pending cells wait to be merged.

Export (`finalize`, `export`) streams one tile at a time into a binary PLY (or PCD), optionally
re-voxelised to a coarser `voxel_m` (snapped so it divides the tile edge; exact, no duplicates at
tile borders) and cropped to a box. Voxels that never received a colour get a height colour: a
turbo-like ramp (dark blue -> cyan -> green -> yellow -> red) of z between the 1st and 99th
percentiles of the map's heights (`height_colours`).
"""
from __future__ import annotations

import json
import logging
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..config import MapConfig
from ..errors import ConfigError, DatasetError

log = logging.getLogger(__name__)

TILE_FORMAT = "r2live_ti.dense_tiles"
TILE_FORMAT_VERSION = 1
META_NAME = "meta.json"
_SEG_RE = re.compile(r"^tile_(-?\d+)_(-?\d+)_(-?\d+)\.(\d+)\.npy$")
_COMPACT_MIN = 1 << 16  # pending cells a tile accepts before merging, at least
_SAMPLE = 4096  # voxels sampled per tile for the height-colour range (read through a memory map)
_TILE_BIAS = 1 << 20  # tile coordinates are packed as 21-bit unsigned fields

# Turbo-like ramp, 17 anchors (values of the Turbo colour map, Apache-2.0, Google 2019), RGB.
_RAMP = np.array([[48, 18, 59], [64, 64, 162], [70, 107, 227], [66, 148, 255], [40, 188, 235],
                  [24, 221, 194], [50, 242, 152], [109, 254, 98], [164, 252, 60], [203, 237, 52],
                  [236, 209, 58], [253, 174, 53], [251, 129, 34], [236, 83, 15], [210, 49, 5],
                  [172, 23, 1], [122, 4, 3]], dtype=np.float64)


def height_colours(z: np.ndarray, z_lo: float, z_hi: float) -> np.ndarray:
    """uint8 (N,3) RGB: z mapped linearly from [z_lo, z_hi] (clipped) onto the turbo-like ramp."""
    z = np.asarray(z, np.float64)
    span = z_hi - z_lo if np.isfinite(z_hi - z_lo) and z_hi > z_lo else 1.0
    u = np.clip((z - z_lo) / span, 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.minimum(u.astype(np.int64), len(_RAMP) - 2)
    f = (u - i)[:, None]
    return np.rint(_RAMP[i] * (1.0 - f) + _RAMP[i + 1] * f).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# voxel aggregates
# ----------------------------------------------------------------------------------------------

@dataclass
class Cells:
    """Aggregates of voxels of one tile (parallel arrays). `keys` = (lx*V + ly)*V + lz."""

    keys: np.ndarray  # int32/int64 (n,)
    xyz: np.ndarray  # float32 (n,3) mean position, m
    n: np.ndarray  # uint32 (n,) points merged
    rgb: np.ndarray  # float32 (n,3) mean colour of the coloured points (0..255)
    nrgb: np.ndarray  # uint32 (n,) coloured points merged
    inten: np.ndarray  # float32 (n,) mean intensity of the points that had one
    ni: np.ndarray  # uint32 (n,)

    FIELDS = ("keys", "xyz", "n", "rgb", "nrgb", "inten", "ni")

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    def take(self, idx) -> "Cells":
        return Cells(*(getattr(self, f)[idx] for f in self.FIELDS))

    @staticmethod
    def concat(parts: list["Cells"]) -> "Cells":
        if len(parts) == 1:
            return parts[0]
        return Cells(*(np.concatenate([getattr(p, f) for p in parts]) for f in Cells.FIELDS))

    def copy(self) -> "Cells":
        return Cells(*(getattr(self, f).copy() for f in self.FIELDS))

    def nbytes(self) -> int:
        return sum(getattr(self, f).nbytes for f in self.FIELDS)


def segment_dtype(key_dtype) -> np.dtype:
    """One voxel record of a tile segment on disk (little endian, 44 or 48 bytes)."""
    k = "<i4" if np.dtype(key_dtype) == np.int32 else "<i8"
    return np.dtype([("key", k), ("xyz", "<f4", (3,)), ("n", "<u4"), ("rgb", "<f4", (3,)), ("nrgb", "<u4"),
                     ("inten", "<f4"), ("ni", "<u4")])


def _segment_mean(values: np.ndarray, w: np.ndarray, start: np.ndarray, wsum: np.ndarray) -> np.ndarray:
    """Per-run weighted means of sorted values (runs begin at `start`); 0 where a run's weight is 0."""
    v = values.astype(np.float64)
    sums = np.add.reduceat(v * (w[:, None] if v.ndim == 2 else w), start, axis=0)
    den = wsum[:, None] if v.ndim == 2 else wsum
    return np.divide(sums, den, out=np.zeros_like(sums), where=den > 0)


def run_starts(sorted_keys: np.ndarray) -> np.ndarray:
    """Indices where a new key begins in a sorted key array."""
    if sorted_keys.shape[0] == 0:
        return np.zeros(0, np.int64)
    return np.flatnonzero(np.concatenate([[True], sorted_keys[1:] != sorted_keys[:-1]]))


def reduce_cells(c: Cells) -> Cells:
    """Merge cells with equal keys (count-weighted means); result sorted by key.

    The sort is stable, so concatenated runs that are already sorted (pending batches of a tile)
    are merged cheaply (timsort) and equal keys are combined in arrival order (deterministic).
    """
    order = np.argsort(c.keys, kind="stable")
    s = c.take(order)
    start = run_starts(s.keys)
    if start.shape[0] == len(s):
        return s
    n = np.add.reduceat(s.n.astype(np.float64), start)
    nrgb = np.add.reduceat(s.nrgb.astype(np.float64), start)
    ni = np.add.reduceat(s.ni.astype(np.float64), start)
    xyz = _segment_mean(s.xyz, s.n.astype(np.float64), start, n)
    rgb = _segment_mean(s.rgb, s.nrgb.astype(np.float64), start, nrgb)
    inten = _segment_mean(s.inten, s.ni.astype(np.float64), start, ni)
    return Cells(s.keys[start], xyz.astype(np.float32), n.astype(np.uint32), rgb.astype(np.float32),
                 nrgb.astype(np.uint32), inten.astype(np.float32), ni.astype(np.uint32))


def _blend(m1: np.ndarray, w1: np.ndarray, m2: np.ndarray, w2: np.ndarray) -> np.ndarray:
    """Count-weighted mean of two means (f64), 0 where both counts are 0."""
    w1, w2 = w1.astype(np.float64), w2.astype(np.float64)
    tot = w1 + w2
    f = np.divide(w2, tot, out=np.zeros_like(tot), where=tot > 0)
    if m1.ndim == 2:
        f = f[:, None]
    return m1 + (m2.astype(np.float64) - m1) * f


def merge_sorted(main: Cells, new: Cells) -> Cells:
    """Merge `new` into `main` (both sorted, unique keys): O(len(main) + len(new) log len(main)).

    Voxels present in both are combined in place (count-weighted means); the others are inserted
    at their sorted positions. `main`'s arrays are modified; the returned Cells may be new arrays.
    """
    pos = np.searchsorted(main.keys, new.keys)
    hit = pos < len(main)
    hit[hit] = main.keys[pos[hit]] == new.keys[hit]
    if hit.any():
        i = pos[hit]
        nm, nn = main.take(i), new.take(hit)
        main.xyz[i] = _blend(nm.xyz.astype(np.float64), nm.n, nn.xyz, nn.n)
        main.rgb[i] = _blend(nm.rgb.astype(np.float64), nm.nrgb, nn.rgb, nn.nrgb)
        main.inten[i] = _blend(nm.inten.astype(np.float64), nm.ni, nn.inten, nn.ni)
        main.n[i], main.nrgb[i], main.ni[i] = nm.n + nn.n, nm.nrgb + nn.nrgb, nm.ni + nn.ni
    if hit.all():
        return main
    miss = ~hit
    ins = pos[miss]
    return Cells(*(np.insert(getattr(main, f), ins, getattr(new, f)[miss], axis=0) for f in Cells.FIELDS))


class _Tile:
    """One in-memory tile: sorted unique main cells plus pending (unmerged) cell batches."""

    __slots__ = ("coords", "main", "pending", "n_pending", "last_touch")

    def __init__(self, coords: tuple[int, int, int]):
        self.coords = coords
        self.main: Cells | None = None
        self.pending: list[Cells] = []
        self.n_pending = 0
        self.last_touch = 0

    @property
    def size(self) -> int:
        return (len(self.main) if self.main is not None else 0) + self.n_pending

    def append(self, cells: Cells) -> None:
        self.pending.append(cells)
        self.n_pending += len(cells)
        if self.n_pending > max(_COMPACT_MIN, (len(self.main) if self.main is not None else 0) // 2):
            self.compact()

    def compact(self) -> Cells | None:
        if self.pending:
            new = reduce_cells(Cells.concat(self.pending))
            self.main = new if self.main is None else merge_sorted(self.main, new)
            self.pending, self.n_pending = [], 0
        return self.main


@dataclass(frozen=True)
class DenseChunk:
    """Representative points of one tile: xyz f32 (N,3) m, rgb uint8 (N,3) (zeros where not
    `has_rgb`), has_rgb bool (N,), intensity f32 (N,) (0 where no point had one), count uint32
    (N,) points merged per voxel."""

    xyz: np.ndarray
    rgb: np.ndarray
    has_rgb: np.ndarray
    intensity: np.ndarray
    count: np.ndarray
    tile: tuple[int, int, int]

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def _pack_tiles(t: np.ndarray) -> np.ndarray:
    b = t + _TILE_BIAS
    return (b[:, 0] << 42) | (b[:, 1] << 21) | b[:, 2]


def _unpack_tile(k: int) -> tuple[int, int, int]:
    m = (1 << 21) - 1
    return (int(k >> 42) - _TILE_BIAS, int((k >> 21) & m) - _TILE_BIAS, int(k & m) - _TILE_BIAS)


def _sort_voxels(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Order that sorts int64 voxel indices (n,3) lexicographically (x, then y, then z), and the
    starts of runs of equal voxels in that order. Uses one packed int64 key relative to the batch
    minimum (never overflows for real scans); an absurdly spread batch takes np.lexsort."""
    vmin = v.min(axis=0)
    span = v.max(axis=0) - vmin + 1
    if int(span[0]) * int(span[1]) * int(span[2]) < (1 << 62):
        r = v - vmin
        key = (r[:, 0] * span[1] + r[:, 1]) * span[2] + r[:, 2]
        order = np.argsort(key)
        return order, run_starts(key[order])
    order = np.lexsort((v[:, 2], v[:, 1], v[:, 0]))
    vs = v[order]
    new = np.concatenate([[True], np.any(vs[1:] != vs[:-1], axis=1)])
    return order, np.flatnonzero(new)


def _weighted_percentiles(values: np.ndarray, weights: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    order = np.argsort(values, kind="stable")
    v, w = values[order], weights[order]
    c = np.cumsum(w)
    return [float(v[min(np.searchsorted(c, q * c[-1]), len(v) - 1)]) for q in qs]


def _check_crop(crop) -> np.ndarray | None:
    if crop is None:
        return None
    box = np.asarray(crop, np.float64).reshape(-1)
    if box.shape != (6,) or not np.all(np.isfinite(box)) or np.any(box[3:] < box[:3]):
        raise ConfigError(f"crop must be (xmin, ymin, zmin, xmax, ymax, zmax) with max >= min, got {crop!r}")
    return box


def _inside(xyz: np.ndarray, box: np.ndarray) -> np.ndarray:
    return np.all((xyz >= box[:3]) & (xyz <= box[3:]), axis=1)


class DenseMap:
    """Fine coloured voxel store with bounded memory; tiles stream to `tile_dir`.

    `tile_dir` is owned by the map: existing tile segments in it are deleted when a map is created
    (use `DenseMap.open(tile_dir)` to read an existing folder). With `tile_dir=None` a temporary
    folder is used and removed by `close()`.
    """

    def __init__(self, cfg: MapConfig | None = None, tile_dir: str | Path | None = None, *,
                 voxel_m: float | None = None, tile_m: float | None = None,
                 max_tiles: int | None = None, max_voxels: int | None = None):
        cfg = cfg or MapConfig()
        self._setup(float(voxel_m or cfg.dense_voxel_m), float(tile_m or cfg.dense_tile_m))
        self.max_tiles = int(max_tiles or cfg.dense_max_tiles_in_memory)
        self.max_voxels = int(max_voxels or cfg.dense_max_voxels_in_memory)
        if self.max_tiles < 1 or self.max_voxels < 1:
            raise ConfigError("map.dense_max_tiles_in_memory and map.dense_max_voxels_in_memory must be >= 1")
        self._tmpdir = tempfile.TemporaryDirectory(prefix="r2live_dense_") if tile_dir is None else None
        self.tile_dir = Path(self._tmpdir.name if self._tmpdir else tile_dir)
        self.read_only = False
        self._init_folder()

    def _setup(self, voxel_m: float, tile_m: float, tile_vox: int | None = None) -> None:
        if not (np.isfinite(voxel_m) and voxel_m > 0 and np.isfinite(tile_m) and tile_m > 0):
            raise ConfigError(f"map.dense_voxel_m ({voxel_m}) and map.dense_tile_m ({tile_m}) must be positive")
        V = int(tile_vox or max(1, round(tile_m / voxel_m)))
        if V > (1 << 20):
            raise ConfigError(f"map.dense_tile_m / map.dense_voxel_m = {V} voxels per tile edge is too many "
                              f"(max {1 << 20}); use larger voxels or smaller tiles")
        self.voxel_m, self.tile_vox, self.tile_m = voxel_m, V, V * voxel_m
        self._key_dtype = np.int32 if V ** 3 < (1 << 31) else np.int64
        self._tiles: dict[tuple[int, int, int], _Tile] = {}
        self._segments: dict[tuple[int, int, int], list[Path]] = {}
        self._seq = 0
        self._touch = 0
        self._tmpdir = None
        self.stats = {"points_in": 0, "points_added": 0, "dropped_nonfinite": 0, "dropped_out_of_range": 0,
                      "batches": 0, "tiles_flushed": 0, "segments_written": 0, "bytes_written": 0,
                      "segments_consolidated": 0, "damaged_segments": 0, "peak_voxels_in_memory": 0}

    def _init_folder(self) -> None:
        self.tile_dir.mkdir(parents=True, exist_ok=True)
        for f in self.tile_dir.iterdir():
            if _SEG_RE.match(f.name) or f.name == META_NAME or f.name.endswith(".npy.tmp"):
                f.unlink()
        meta = {"format": TILE_FORMAT, "version": TILE_FORMAT_VERSION, "voxel_m": self.voxel_m,
                "tile_m": self.tile_m, "tile_vox": self.tile_vox,
                "key": "(lx*tile_vox + ly)*tile_vox + lz, local voxel index inside the tile",
                "tile_origin": "tile (tx, ty, tz) covers [t*tile_m, (t+1)*tile_m) per axis, frame G"}
        tmp = self.tile_dir / (META_NAME + ".tmp")
        tmp.write_text(json.dumps(meta, indent=2))
        os.replace(tmp, self.tile_dir / META_NAME)

    @classmethod
    def open(cls, tile_dir: str | Path) -> "DenseMap":
        """Open an existing tile folder read-only (for export)."""
        d = Path(tile_dir)
        try:
            meta = json.loads((d / META_NAME).read_text())
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{d}: not a dense-map tile folder (cannot read {META_NAME}: {exc})") from exc
        if meta.get("format") != TILE_FORMAT or int(meta.get("version", 0)) > TILE_FORMAT_VERSION:
            raise DatasetError(f"{d}/{META_NAME}: unsupported tile format {meta.get('format')!r} "
                               f"version {meta.get('version')!r} (this r2live_ti reads version {TILE_FORMAT_VERSION})")
        self = cls.__new__(cls)
        try:
            self._setup(float(meta["voxel_m"]), float(meta["tile_m"]), int(meta["tile_vox"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{d}/{META_NAME}: missing or invalid voxel_m/tile_m/tile_vox ({exc})") from exc
        self.max_tiles, self.max_voxels = 1, 1
        self.tile_dir, self.read_only = d, True
        for f in sorted(d.iterdir()):
            m = _SEG_RE.match(f.name)
            if m:
                coords = (int(m.group(1)), int(m.group(2)), int(m.group(3)))
                self._segments.setdefault(coords, []).append(f)
                self._seq = max(self._seq, int(m.group(4)))
        return self

    # ------------------------------------------------------------------------------------------
    # insertion
    # ------------------------------------------------------------------------------------------

    @property
    def voxels_in_memory(self) -> int:
        """Voxels held in memory (pending cells not yet merged count once each)."""
        return sum(t.size for t in self._tiles.values())

    @property
    def tiles_in_memory(self) -> int:
        return len(self._tiles)

    @property
    def num_segments(self) -> int:
        return sum(len(v) for v in self._segments.values())

    def add(self, points_G, rgb=None, intensity=None, sensor_p_G=None, rgb_mask=None) -> int:
        """Merge points (f32 (N,3), m, frame G) into the map; returns how many were used.

        rgb: uint8 (N,3) or None; rgb_mask: bool (N,) marking which points' colours are valid
        (e.g. inside the camera image), default all; intensity: f32 (N,) or None; sensor_p_G (3,)
        m: the current sensor position, used to pick far tiles to flush. Non-finite points and
        points beyond +-2^20 tiles are dropped and counted in `stats`.
        """
        if self.read_only:
            raise DatasetError(f"dense map {self.tile_dir} was opened read-only; create a DenseMap to add points")
        p, rgb, has_rgb, inten = self._check_batch(points_G, rgb, intensity, rgb_mask)
        self.stats["batches"] += 1
        if p.shape[0] == 0:
            return 0
        self._touch += 1
        for coords, cells in self._batch_cells(p, rgb, has_rgb, inten):
            tile = self._tiles.get(coords)
            if tile is None:
                tile = self._tiles[coords] = _Tile(coords)
            tile.append(cells)
            tile.last_touch = self._touch
        self.stats["points_added"] += int(p.shape[0])
        self.stats["peak_voxels_in_memory"] = max(self.stats["peak_voxels_in_memory"], self.voxels_in_memory)
        self._enforce_budget(sensor_p_G)
        return int(p.shape[0])

    def _check_batch(self, points_G, rgb, intensity, rgb_mask):
        p = np.asarray(points_G, dtype=np.float64).reshape(-1, 3)
        n = p.shape[0]
        for name, a, shape in (("rgb", rgb, (n, 3)), ("intensity", intensity, (n,)), ("rgb_mask", rgb_mask, (n,))):
            if a is not None and np.shape(a) != shape:
                raise ValueError(f"DenseMap.add: {name} must have shape {shape} to match points_G, got {np.shape(a)}")
        self.stats["points_in"] += n
        finite = np.all(np.isfinite(p), axis=1)
        if intensity is not None:
            intensity = np.asarray(intensity, np.float64)
            finite &= np.isfinite(intensity)
        in_range = np.all(np.abs(p) < (_TILE_BIAS - 1) * self.tile_m, axis=1)
        keep = finite & in_range
        self.stats["dropped_nonfinite"] += int(n - finite.sum())
        self.stats["dropped_out_of_range"] += int((finite & ~in_range).sum())
        has_rgb = None
        if rgb is not None:
            has_rgb = np.ones(n, bool) if rgb_mask is None else np.asarray(rgb_mask, bool)
            rgb = np.asarray(rgb)
        if not keep.all():
            p = p[keep]
            rgb, has_rgb = (rgb[keep], has_rgb[keep]) if rgb is not None else (None, None)
            intensity = intensity[keep] if intensity is not None else None
        return p, rgb, has_rgb, intensity

    def _batch_cells(self, p, rgb, has_rgb, inten) -> Iterator[tuple[tuple[int, int, int], Cells]]:
        """Steps 1-2 of the module doc: reduce a batch to unique voxels, split them by tile.

        Voxels come out sorted lexicographically; the local key (lx*V + ly)*V + lz keeps that order
        inside a tile, so every tile receives a sorted run of unique keys."""
        V = self.tile_vox
        v = np.floor(p / self.voxel_m).astype(np.int64)
        order, start = _sort_voxels(v)
        m = start.shape[0]
        cnt = np.diff(np.append(start, len(order))).astype(np.float64)
        xyz = np.add.reduceat(p[order], start, axis=0) / cnt[:, None]
        rgb_mean, nrgb = np.zeros((m, 3), np.float32), np.zeros(m, np.uint32)
        if rgb is not None and has_rgb.any():
            w = has_rgb[order].astype(np.float64)
            nr = np.add.reduceat(w, start)
            rgb_mean = _segment_mean(rgb[order], w, start, nr).astype(np.float32)
            nrgb = nr.astype(np.uint32)
        inten_mean, ni = np.zeros(m, np.float32), np.zeros(m, np.uint32)
        if inten is not None:
            inten_mean = (np.add.reduceat(inten[order], start) / cnt).astype(np.float32)
            ni = cnt.astype(np.uint32)
        vox = v[order[start]]
        tile = np.floor_divide(vox, V)
        loc = vox - tile * V
        lkey = ((loc[:, 0] * V + loc[:, 1]) * V + loc[:, 2]).astype(self._key_dtype)
        tk = _pack_tiles(tile)
        by_tile = np.argsort(tk, kind="stable")  # one permutation; each tile is then a contiguous, sorted slice
        tk = tk[by_tile]
        cells = Cells(lkey, xyz.astype(np.float32), cnt.astype(np.uint32), rgb_mean, nrgb, inten_mean, ni).take(by_tile)
        bounds = np.append(run_starts(tk), m)
        for a, b in zip(bounds[:-1], bounds[1:]):
            yield _unpack_tile(int(tk[a])), cells.take(slice(a, b)).copy()  # copy: don't pin the whole batch

    def _enforce_budget(self, sensor_p_G) -> None:
        """Step 3: flush least recently touched tiles (ties: farthest from the sensor) over budget."""
        n_tiles, n_vox = len(self._tiles), self.voxels_in_memory
        if n_tiles <= self.max_tiles and n_vox <= self.max_voxels:
            return
        tiles = list(self._tiles.values())
        touch = np.array([t.last_touch for t in tiles])
        dist = np.zeros(len(tiles))
        if sensor_p_G is not None:
            centres = (np.array([t.coords for t in tiles], np.float64) + 0.5) * self.tile_m
            dist = np.linalg.norm(centres - np.asarray(sensor_p_G, np.float64).reshape(1, 3), axis=1)
        for i in np.lexsort((-dist, touch)):  # oldest touch first, then farthest
            if n_tiles <= self.max_tiles and n_vox <= self.max_voxels:
                break
            n_tiles, n_vox = n_tiles - 1, n_vox - tiles[i].size
            self._flush_tile(tiles[i])

    def _flush_tile(self, tile: _Tile) -> None:
        cells = tile.compact()
        del self._tiles[tile.coords]
        if cells is not None and len(cells):
            self._write_segment(tile.coords, cells)
        self.stats["tiles_flushed"] += 1

    def flush(self) -> None:
        """Write every in-memory tile to the tile folder (the folder then holds the whole map)."""
        if self.read_only:
            return
        for coords in sorted(self._tiles):
            self._flush_tile(self._tiles[coords])

    # ------------------------------------------------------------------------------------------
    # tile segments on disk
    # ------------------------------------------------------------------------------------------

    def _write_segment(self, coords: tuple[int, int, int], cells: Cells) -> Path:
        self._seq += 1
        path = self.tile_dir / f"tile_{coords[0]}_{coords[1]}_{coords[2]}.{self._seq:06d}.npy"
        rec = np.empty(len(cells), segment_dtype(self._key_dtype))
        for name, field in (("key", "keys"), ("xyz", "xyz"), ("n", "n"), ("rgb", "rgb"), ("nrgb", "nrgb"),
                            ("inten", "inten"), ("ni", "ni")):
            rec[name] = getattr(cells, field)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            np.save(f, rec, allow_pickle=False)
        os.replace(tmp, path)
        self._segments.setdefault(coords, []).append(path)
        self.stats["segments_written"] += 1
        self.stats["bytes_written"] += path.stat().st_size
        return path

    def _open_segment(self, path: Path, mmap: bool = False) -> np.ndarray | None:
        """The record array of one segment; a damaged one is skipped, counted and logged (never fatal)."""
        try:
            rec = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
            if rec.ndim != 1 or rec.dtype.names is None or set(rec.dtype.names) != set(segment_dtype(np.int64).names):
                raise ValueError(f"unexpected record layout {rec.dtype}")
            return rec
        except (OSError, ValueError, EOFError) as exc:
            self.stats["damaged_segments"] += 1
            log.warning("dense map: skipping damaged tile segment %s (%s)", path, exc)
            return None

    def _load_segment(self, path: Path) -> Cells | None:
        rec = self._open_segment(path)
        if rec is None:
            return None
        keys = rec["key"].astype(np.int64)
        if len(rec) and (keys.min() < 0 or keys.max() >= self.tile_vox ** 3):
            self.stats["damaged_segments"] += 1
            log.warning("dense map: skipping tile segment %s with voxel keys outside the tile", path)
            return None
        return Cells(keys.astype(self._key_dtype), rec["xyz"].astype(np.float32), rec["n"].astype(np.uint32),
                     rec["rgb"].astype(np.float32), rec["nrgb"].astype(np.uint32), rec["inten"].astype(np.float32),
                     rec["ni"].astype(np.uint32))

    def _tile_cells(self, coords: tuple[int, int, int]) -> Cells | None:
        """All cells of one tile (segments on disk + memory), merged."""
        paths = list(self._segments.get(coords, []))
        parts = [c for c in (self._load_segment(p) for p in paths) if c is not None]
        tile = self._tiles.get(coords)
        if tile is not None and tile.compact() is not None:
            parts.append(tile.main.copy() if not parts else tile.main)  # never hand out the live arrays
        if not parts:
            return None
        return reduce_cells(Cells.concat(parts)) if len(parts) > 1 else parts[0]

    # ------------------------------------------------------------------------------------------
    # reading and export
    # ------------------------------------------------------------------------------------------

    def _coarse_grid(self, voxel_m: float | None) -> tuple[int, float] | None:
        if voxel_m is None:
            return None
        voxel_m = float(voxel_m)
        if not np.isfinite(voxel_m) or voxel_m < self.voxel_m * (1 - 1e-9):
            raise ConfigError(f"export voxel_m={voxel_m} must be >= the dense map's voxel ({self.voxel_m} m); "
                              "a map cannot be refined")
        vc = max(1, round(self.tile_m / voxel_m))
        if vc == self.tile_vox:
            return None
        edge = self.tile_m / vc
        if abs(edge - voxel_m) > 1e-9 * voxel_m:
            log.info("dense map export: voxel %.4f m snapped to %.4f m so that it divides the %.2f m tile",
                     voxel_m, edge, self.tile_m)
        return vc, edge

    def effective_voxel_m(self, voxel_m: float | None = None) -> float:
        """The voxel edge an export with `voxel_m` actually uses (snapped to divide the tile)."""
        g = self._coarse_grid(voxel_m)
        return self.voxel_m if g is None else g[1]

    def _revoxelise(self, cells: Cells, coords, grid: tuple[int, float]) -> Cells:
        vc, edge = grid
        origin = np.asarray(coords, np.float64) * self.tile_m
        q = np.clip(np.floor((cells.xyz.astype(np.float64) - origin) / edge).astype(np.int64), 0, vc - 1)
        key = q[:, 0] + vc * (q[:, 1] + vc * q[:, 2])
        return reduce_cells(Cells(key, cells.xyz, cells.n, cells.rgb, cells.nrgb, cells.inten, cells.ni))

    def _tile_intersects(self, coords, box: np.ndarray) -> bool:
        lo = np.asarray(coords, np.float64) * self.tile_m
        return bool(np.all(lo <= box[3:]) and np.all(lo + self.tile_m >= box[:3]))

    def iter_points(self, voxel_m: float | None = None, crop=None) -> Iterator[DenseChunk]:
        """Stream the map tile by tile (sorted tile order; one tile in memory at a time).

        voxel_m: optional coarser voxel (snapped to divide the tile edge); crop: optional
        (xmin, ymin, zmin, xmax, ymax, zmax) in m applied to the fine representative points.
        """
        grid, box = self._coarse_grid(voxel_m), _check_crop(crop)
        for coords in sorted(set(self._tiles) | set(self._segments)):
            if box is not None and not self._tile_intersects(coords, box):
                continue
            cells = self._tile_cells(coords)
            if cells is None or not len(cells):
                continue
            if box is not None:
                cells = cells.take(_inside(cells.xyz, box))
            if grid is not None and len(cells):
                cells = self._revoxelise(cells, coords, grid)
            if len(cells):
                has = cells.nrgb > 0
                rgb = np.clip(np.rint(cells.rgb), 0, 255).astype(np.uint8)
                rgb[~has] = 0
                yield DenseChunk(cells.xyz, rgb, has, cells.inten, cells.n, coords)

    def height_range(self, crop=None) -> tuple[float, float]:
        """1st and 99th percentile of the map's heights (z, m), from up to 4096 voxels per segment
        (read through a memory map, weighted by the segment's size)."""
        box = _check_crop(crop)
        vals, wts = [], []
        for coords in sorted(set(self._tiles) | set(self._segments)):
            sources = [self._open_segment(p, mmap=True) for p in self._segments.get(coords, [])]
            sources = [r["xyz"] for r in sources if r is not None]
            tile = self._tiles.get(coords)
            if tile is not None and tile.compact() is not None:
                sources.append(tile.main.xyz)
            for xyz in sources:
                if len(xyz):
                    idx = np.linspace(0, len(xyz) - 1, min(len(xyz), _SAMPLE)).astype(np.int64)
                    vals.append(np.asarray(xyz[idx], np.float64))
                    wts.append(np.full(len(idx), len(xyz) / len(idx)))
        if not vals:
            return 0.0, 1.0
        xyz, w = np.concatenate(vals), np.concatenate(wts)
        if box is not None:
            m = _inside(xyz, box)
            xyz, w = xyz[m], w[m]
        if not len(xyz):
            return 0.0, 1.0
        lo, hi = _weighted_percentiles(xyz[:, 2], w, (0.01, 0.99))
        return (lo, hi) if hi > lo else (lo - 0.5, lo + 0.5)

    def export(self, path: str | Path, fmt: str = "ply", voxel_m: float | None = None, crop=None,
               height_range: tuple[float, float] | None = None) -> dict:
        """Write the map to a binary PLY or PCD (streamed, atomic). Returns a summary dict."""
        from ..io.export.pcd import PcdWriter  # noqa: PLC0415 - map -> io.export only for the writers
        from ..io.export.ply import PlyWriter  # noqa: PLC0415

        if fmt not in ("ply", "pcd"):
            raise ConfigError(f"unknown map export format {fmt!r}; use 'ply' or 'pcd'")
        z_lo, z_hi = height_range if height_range is not None else self.height_range(crop)
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        coloured = 0
        writer = PlyWriter(path, comments=("r2live_ti dense map", f"voxel_m {self.effective_voxel_m(voxel_m):.6g}")) \
            if fmt == "ply" else PcdWriter(path)
        with writer:
            for ch in self.iter_points(voxel_m, crop):
                rgb = ch.rgb
                miss = ~ch.has_rgb
                if miss.any():
                    rgb[miss] = height_colours(ch.xyz[miss, 2], z_lo, z_hi)
                writer.write(ch.xyz, rgb, ch.intensity)
                coloured += int(ch.has_rgb.sum())
                lo, hi = np.minimum(lo, ch.xyz.min(axis=0)), np.maximum(hi, ch.xyz.max(axis=0))
        n = writer.count
        return {"path": str(path), "format": fmt, "points": n, "coloured_points": coloured,
                "height_coloured_points": n - coloured, "voxel_m": self.effective_voxel_m(voxel_m),
                "crop": None if crop is None else [float(x) for x in crop],
                "height_range_m": [float(z_lo), float(z_hi)],
                "bounds_m": [lo.tolist(), hi.tolist()] if n else None,
                "damaged_segments": self.stats["damaged_segments"]}

    def consolidate(self) -> int:
        """Merge every tile that has several segments on disk into one segment; returns how many
        tiles were rewritten. The merged segment is written before the old ones are removed (a
        crash in between leaves duplicates whose means are unchanged)."""
        if self.read_only:
            return 0
        done = 0
        for coords in sorted(self._segments):
            paths = list(self._segments[coords])
            if len(paths) < 2 or coords in self._tiles:
                continue
            parts = [c for c in (self._load_segment(p) for p in paths) if c is not None]
            self._segments[coords] = []
            if parts:
                self._write_segment(coords, reduce_cells(Cells.concat(parts)))
            for p in paths:
                p.unlink(missing_ok=True)
            self.stats["segments_consolidated"] += len(paths)
            done += 1
        return done

    def finalize(self, out_ply_path: str | Path, voxel_m: float | None = None, crop=None) -> dict:
        """Flush every tile to the tile folder, consolidate each tile to one segment, and merge all
        tiles into one binary PLY (atomic). The tile folder then holds the whole map (for re-export),
        and the output no longer depends on how tiles were flushed during the run. The map stays
        usable (more points may be added)."""
        self.flush()
        self.consolidate()
        out = self.export(out_ply_path, "ply", voxel_m, crop)
        out["stats"] = dict(self.stats)
        return out

    def summary(self) -> dict:
        return {**self.stats, "voxel_m": self.voxel_m, "tile_m": self.tile_m, "tiles_in_memory": self.tiles_in_memory,
                "voxels_in_memory": self.voxels_in_memory, "segments_on_disk": self.num_segments,
                "tile_dir": str(self.tile_dir)}

    def close(self) -> None:
        """Drop in-memory tiles (without flushing) and remove the folder if it was temporary."""
        self._tiles.clear()
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None

    def __enter__(self) -> "DenseMap":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
