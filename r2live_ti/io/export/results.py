"""Re-export the dense map of a results folder: another format, a coarser voxel, a crop.

Reads, in this order of preference, the tile folder `dense_tiles/` (the full-resolution dense map
with per-voxel hit counts; `r2live_ti.map.dense_map`) or `map.ply`. Streams tile by tile (or chunk
by chunk), so re-exporting a map larger than memory works.
"""
from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np

from ...errors import ConfigError, DatasetError

log = logging.getLogger(__name__)

FORMATS = ("ply", "pcd")


def export_results(results_dir: str | Path, out_path: str | Path | None = None, fmt: str = "ply",
                   voxel_m: float | None = None, crop=None) -> dict:
    """Write the results folder's dense map to `out_path` (default `<results_dir>/map_export.<fmt>`).

    fmt: "ply" (binary, x y z f32, rgb u8, intensity f32) or "pcd" (binary v0.7, x y z rgb
    intensity); voxel_m: coarser voxel edge in m (None = as stored); crop: (xmin, ymin, zmin, xmax,
    ymax, zmax) in m, frame G. Returns {"path", "format", "points", "source", "voxel_m", "crop",
    "bounds_m", ...}. Raises DatasetError when the folder holds no dense map, ConfigError for a bad
    format, voxel or crop.
    """
    from ...map.dense_map import DenseMap, _check_crop  # noqa: PLC0415 - keep `import r2live_ti.io` light

    fmt = str(fmt).lower()
    if fmt not in FORMATS:
        raise ConfigError(f"unknown export format {fmt!r}; use one of {', '.join(FORMATS)}")
    if voxel_m is not None and not (np.isfinite(voxel_m) and voxel_m > 0):
        raise ConfigError(f"voxel_m must be a positive number of metres, got {voxel_m!r}")
    _check_crop(crop)
    rd = Path(results_dir)
    if not rd.is_dir():
        raise DatasetError(f"results folder {rd} does not exist")
    out = Path(out_path) if out_path is not None else rd / f"map_export.{fmt}"
    tiles, ply = rd / "dense_tiles", rd / "map.ply"
    if (tiles / "meta.json").is_file():
        dm = DenseMap.open(tiles)
        if dm.num_segments:
            summary = dm.export(out, fmt, voxel_m=voxel_m, crop=crop)
            return {**summary, "source": str(tiles)}
        log.warning("%s holds no tile segments; falling back to %s", tiles, ply)
    if ply.is_file():
        return {**_export_from_ply(ply, out, fmt, voxel_m, crop), "source": str(ply)}
    raise DatasetError(f"{rd} holds no dense map: neither dense_tiles/ (with meta.json) nor map.ply; "
                       "run with output.write_map: true")


def _export_from_ply(ply: Path, out: Path, fmt: str, voxel_m, crop) -> dict:
    """Stream map.ply through a crop and, for a coarser voxel, a temporary DenseMap (bounded memory)."""
    from ...map.dense_map import DenseMap, _check_crop, _inside  # noqa: PLC0415
    from .pcd import PcdWriter  # noqa: PLC0415
    from .ply import PlyWriter, iter_ply  # noqa: PLC0415

    box = _check_crop(crop)
    if voxel_m is not None:
        with tempfile.TemporaryDirectory(prefix="r2live_export_") as tmp:
            dm = DenseMap(None, Path(tmp) / "tiles", voxel_m=float(voxel_m))
            for ch in iter_ply(ply):
                keep = _inside(ch.xyz, box) if box is not None else slice(None)
                dm.add(ch.xyz[keep], None if ch.rgb is None else ch.rgb[keep],
                       None if ch.intensity is None else ch.intensity[keep])
            # every point of map.ply already carries a colour (height colours were baked in at export)
            summary = dm.export(out, fmt)
            summary["crop"] = None if crop is None else [float(x) for x in crop]
            return summary
    writer = PlyWriter(out) if fmt == "ply" else PcdWriter(out)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    with writer:
        for ch in iter_ply(ply):
            keep = _inside(ch.xyz, box) if box is not None else np.ones(len(ch), bool)
            if keep.any():
                xyz = ch.xyz[keep]
                writer.write(xyz, None if ch.rgb is None else ch.rgb[keep],
                             None if ch.intensity is None else ch.intensity[keep])
                lo, hi = np.minimum(lo, xyz.min(axis=0)), np.maximum(hi, xyz.max(axis=0))
    n = writer.count
    return {"path": str(out), "format": fmt, "points": n, "voxel_m": None,
            "crop": None if crop is None else [float(x) for x in crop],
            "bounds_m": [lo.tolist(), hi.tolist()] if n else None}
