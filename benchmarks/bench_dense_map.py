"""Dense-map benchmark: stream a long synthetic building walk into DenseMap, then finalize.

Prints time per 1M input points (median / p95 over batches), memory (peak RSS of the process and
the largest RSS growth while streaming), what was streamed to disk, and the finalize cost.

    python3 benchmarks/bench_dense_map.py                       # 20M points, default budget
    python3 benchmarks/bench_dense_map.py --points 100e6 --max-voxels 2e6

The world: a 10 m wide, 3 m high corridor; the sensor walks along it at 2 m per scan for 250 m and back
again (a revisit of flushed tiles), each scan seeing floor, ceiling and walls within 30 m (1 cm
noise), half of the points coloured (camera field of view), all with intensity.
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from r2live_ti.config import MapConfig  # noqa: E402
from r2live_ti.map.dense_map import DenseMap  # noqa: E402


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def scan(rng: np.random.Generator, x_s: float, n: int):
    """n points on the corridor surfaces within 30 m of the sensor at (x_s, 0, 1.5)."""
    x = x_s + rng.uniform(-30.0, 30.0, n)
    surf = rng.integers(0, 4, n)  # floor, ceiling, left wall, right wall
    a = rng.uniform(-5.0, 5.0, n)
    b = rng.uniform(0.0, 3.0, n)
    y = np.where(surf < 2, a, np.where(surf == 2, -5.0, 5.0))
    z = np.where(surf == 0, 0.0, np.where(surf == 1, 3.0, b))
    p = np.stack([x, y, z], axis=1) + rng.normal(0.0, 0.01, (n, 3))
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    mask = (x > x_s) & (np.abs(y) < 5.5)  # "in front of the camera"
    return p.astype(np.float32), rgb, mask, rng.uniform(0, 255, n).astype(np.float32)


def pct(v, q):
    return float(np.percentile(np.asarray(v), q))


def report(args, dm, out: Path, n_batches: int, per_m, cpu_m, add_s: float, base_rss: float, max_rss: float) -> None:
    """Print the results table (and run finalize unless --no-finalize)."""
    st = dm.summary()
    print(f"dense map benchmark: {n_batches * args.batch / 1e6:.1f}M points in {n_batches} scans of {args.batch}, "
          f"voxel {dm.voxel_m} m, tile {dm.tile_m} m, budget {int(args.max_voxels)} voxels / {args.max_tiles} tiles")
    print()
    print("| measure | value |")
    print("|---|---|")
    print(f"| add: time per 1M points, median | {pct(per_m, 50):.3f} s |")
    print(f"| add: time per 1M points, p95 | {pct(per_m, 95):.3f} s |")
    print(f"| add: CPU time per 1M points, median / p95 | {pct(cpu_m, 50):.3f} / {pct(cpu_m, 95):.3f} s |")
    print(f"| add: total wall (excluding point generation) | {add_s:.1f} s |")
    print(f"| peak voxels in memory (incl. pending) | {st['peak_voxels_in_memory']:,} |")
    print(f"| RSS baseline -> max while streaming | {base_rss:.0f} -> {max_rss:.0f} MB (+{max_rss - base_rss:.0f} MB) |")
    print(f"| tiles flushed / segments on disk | {st['tiles_flushed']} / {st['segments_on_disk']} |")
    print(f"| written to disk while streaming | {st['bytes_written'] / 2**20:.0f} MB |")
    if not args.no_finalize:
        t0 = time.perf_counter()
        res = dm.finalize(out / "map.ply")
        fin_s = time.perf_counter() - t0
        size = (out / "map.ply").stat().st_size / 2**20
        print(f"| finalize: time | {fin_s:.1f} s |")
        print(f"| finalize: voxels in map.ply | {res['points']:,} ({size:.0f} MB) |")
        print(f"| finalize: RSS max so far | {max(max_rss, rss_mb()):.0f} MB |")
    print(f"| process peak RSS (ru_maxrss) | {peak_rss_mb():.0f} MB |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=float, default=20e6, help="input points in total")
    ap.add_argument("--batch", type=int, default=100_000, help="points per scan")
    ap.add_argument("--step", type=float, default=2.0, help="sensor motion per scan (m)")
    ap.add_argument("--turn-after", type=float, default=250.0, help="walk back after this many metres")
    ap.add_argument("--voxel", type=float, default=MapConfig().dense_voxel_m)
    ap.add_argument("--tile", type=float, default=MapConfig().dense_tile_m)
    ap.add_argument("--max-voxels", type=float, default=MapConfig().dense_max_voxels_in_memory)
    ap.add_argument("--max-tiles", type=int, default=MapConfig().dense_max_tiles_in_memory)
    ap.add_argument("--out", default=None, help="folder for tiles and map.ply (default: a temporary folder)")
    ap.add_argument("--no-finalize", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    tmp = None if args.out else tempfile.TemporaryDirectory(prefix="bench_dense_")
    out = Path(args.out or tmp.name)
    rng = np.random.default_rng(args.seed)
    n_batches = int(np.ceil(args.points / args.batch))
    scan(rng, 0.0, args.batch)  # warm-up allocation, so the baseline includes one batch
    base_rss = rss_mb()
    dm = DenseMap(None, out / "dense_tiles", voxel_m=args.voxel, tile_m=args.tile,
                  max_tiles=args.max_tiles, max_voxels=int(args.max_voxels))
    per_m, cpu_m, gen_s, max_rss = [], [], 0.0, base_rss
    t_all = time.perf_counter()
    for k in range(n_batches):
        d = (k * args.step) % (2 * args.turn_after)
        x_s = d if d <= args.turn_after else 2 * args.turn_after - d
        t0 = time.perf_counter()
        p, rgb, mask, inten = scan(rng, x_s, args.batch)
        t1, c1 = time.perf_counter(), time.process_time()
        dm.add(p, rgb, inten, sensor_p_G=np.array([x_s, 0.0, 1.5]), rgb_mask=mask)
        t2, c2 = time.perf_counter(), time.process_time()
        cpu_m.append((c2 - c1) / args.batch * 1e6)
        gen_s += t1 - t0
        per_m.append((t2 - t1) / args.batch * 1e6)
        max_rss = max(max_rss, rss_mb())
    add_s = time.perf_counter() - t_all - gen_s
    report(args, dm, out, n_batches, per_m, cpu_m, add_s, base_rss, max_rss)
    dm.close()
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
