"""`r2live-mapper`: the command-line front end. Thin: every command calls a library function.

Errors are printed as one line on stderr with exit code 1 (no traceback unless --debug).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
from pathlib import Path

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # keep stdout clean (e.g. for --json)
# the estimator's matrices are small (<= ~160x160): threaded BLAS only spins against Taichi's
# threads (one 157x157 Cholesky took 0.9 s instead of < 1 ms on 2 busy cores); set before numpy loads
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from r2live_ti import __version__  # noqa: E402
from r2live_ti.errors import R2liveError  # noqa: E402

PROG = "r2live-mapper"
log = logging.getLogger(PROG)


class CliError(R2liveError):
    """A usage error detected by the CLI itself."""


# ----------------------------------------------------------------------------------------------
# commands (each is a few lines around a library call)
# ----------------------------------------------------------------------------------------------

def cmd_dump_config(args) -> int:
    from r2live_ti.config import dump_yaml, load_config

    text = dump_yaml(load_config(args.config))
    if args.out:
        _atomic_write_text(Path(args.out), text)
        print(f"wrote {args.out}")
    else:
        sys.stdout.write(text)
    return 0


def cmd_inspect(args) -> int:
    from r2live_ti.config import load_config
    from r2live_ti.io.inspect import inspect

    cfg = load_config(args.config)
    info = inspect(args.path, io_config=cfg.io)
    if args.json:
        keys = ("path", "format", "topics", "warnings", "errors", "truncated", "damage", "calibration")
        print(json.dumps({k: info[k] for k in keys if k in info}, default=_json_default))
    else:
        from .formatting import format_inspect

        print(format_inspect(info))
    return 0


def cmd_convert(args) -> int:
    from r2live_ti.config import load_config
    from r2live_ti.io.convert import convert

    cfg = load_config(args.config)
    summary = convert(args.input, args.output, io_config=cfg.io, compressed_images=args.compressed_images)
    from .formatting import format_convert

    print(format_convert(summary, args.output))
    return 0


def cmd_simulate(args) -> int:
    from r2live_ti import runtime
    from r2live_ti.sim import simulate

    runtime.init(args.arch)
    summary = simulate(args.scenario, args.out, seed=args.seed, duration_s=args.duration, lidar=args.lidar,
                       faults=args.faults or "", compressed_images=args.compressed_images,
                       start_moving=args.start_moving)
    from .formatting import format_simulate

    print(format_simulate(summary, args.out))
    return 0


def cmd_eval(args) -> int:
    from r2live_ti.eval import evaluate_files

    result = evaluate_files(args.estimate, args.ground_truth, align=args.align, max_diff_s=args.max_diff)
    if args.plot:
        from r2live_ti.eval import plot_errors

        plot_errors(result, args.plot)
    if args.json:
        print(json.dumps(result, default=_json_default))
    else:
        from .formatting import format_eval

        print(format_eval(result))
    return 0


def cmd_run(args) -> int:
    from .run import run_command

    return run_command(args)


def cmd_view(args) -> int:
    from .view import view_command

    return view_command(args)


def cmd_export(args) -> int:
    from r2live_ti.io.export.results import export_results

    crop = None
    if args.crop:
        try:
            crop = tuple(float(v) for v in args.crop.split(","))
        except ValueError as exc:
            raise CliError(f"--crop expects xmin,ymin,zmin,xmax,ymax,zmax in metres, got {args.crop!r}") from exc
        if len(crop) != 6:
            raise CliError(f"--crop expects 6 numbers (xmin,ymin,zmin,xmax,ymax,zmax), got {len(crop)}")
    summary = export_results(args.results, args.out, fmt=args.format, voxel_m=args.voxel, crop=crop)
    print(f"wrote {summary['path']}: {summary['points']} points ({summary['format']}, from {summary['source']})")
    return 0


def cmd_report(args) -> int:
    from r2live_ti.io.export.report_html import write_report_html

    print(f"wrote {write_report_html(args.results)}")
    return 0


def cmd_profile(args) -> int:
    from .profile import profile_command

    return profile_command(args)


def cmd_batch(args) -> int:
    from r2live_ti.apps.batch import format_batch, run_batch

    rows = run_batch(args.datasets, args.out, config=args.config, workers=args.workers, arch=args.arch,
                     use_camera=not args.no_camera)
    print(format_batch(rows))
    return 0 if all(r["ok"] for r in rows) else 1


def cmd_demo(args) -> int:
    from .run import demo_command

    return demo_command(args)


# ----------------------------------------------------------------------------------------------
# parser
# ----------------------------------------------------------------------------------------------

def _arch_arg(p) -> None:
    p.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "vulkan", "metal", "auto"],
                   help="Taichi backend for the kernels (default: cpu)")


class _Parser(argparse.ArgumentParser):
    """Usage errors are one line on stderr with exit code 1, like every other CLI error."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(1, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog=PROG, description="ROS-free LiDAR-inertial-visual odometry and dense mapping (R2LIVE).")
    ap.add_argument("--version", action="store_true", help="print the version and the Taichi backend, then exit")
    ap.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("dump-config", help="write the full default config with every parameter documented")
    p.add_argument("--config", help="start from this YAML file instead of the defaults")
    p.add_argument("--out", help="write to this file instead of stdout")
    p.set_defaults(func=cmd_dump_config)

    p = sub.add_parser("inspect", help="topics, rates, roles, point fields and damage of a recording")
    p.add_argument("path")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--config", help="YAML config (io section: topic overrides, units)")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("convert", help="convert any supported recording to a ROS2-CDR MCAP")
    p.add_argument("input")
    p.add_argument("output", help="output .mcap path")
    p.add_argument("--compressed-images", action="store_true", help="store images as JPEG CompressedImage")
    p.add_argument("--config", help="YAML config (io section)")
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("simulate", help="simulate a recording with ground truth (MCAP)")
    p.add_argument("scenario", choices=["building", "tunnel", "aggressive", "demo"])
    p.add_argument("--out", required=True, help="output .mcap path")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=None, help="seconds to simulate (default: the whole path)")
    p.add_argument("--lidar", default="avia", choices=["avia", "velodyne32", "ouster64"])
    p.add_argument("--faults", default="", help="e.g. camera_block:5-10,lidar_block:12-15,time_offset:0.02")
    p.add_argument("--compressed-images", action="store_true", help="store images as JPEG")
    p.add_argument("--start-moving", action="store_true", help="skip the initial 2 s at rest")
    _arch_arg(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("eval", help="ATE/RPE of an estimated trajectory against ground truth")
    p.add_argument("estimate")
    p.add_argument("ground_truth")
    p.add_argument("--align", default="se3", choices=["se3", "sim3", "posyaw", "none"])
    p.add_argument("--max-diff", type=float, default=0.01, help="max stamp difference for association (s)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", help="write an error plot (PNG)")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("run", help="run the estimator on a recording and write a results folder")
    p.add_argument("dataset")
    p.add_argument("--out", required=True, help="results folder")
    p.add_argument("--config", help="YAML config")
    p.add_argument("--no-camera", action="store_true", help="LiDAR-inertial only")
    p.add_argument("--start", type=float, default=None, help="start at this many seconds into the recording")
    p.add_argument("--end", type=float, default=None, help="stop at this many seconds into the recording")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _arch_arg(p)
    from .view import add_live_view_arguments, add_view_arguments

    add_live_view_arguments(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("view", help="open a results folder in the desktop viewer")
    add_view_arguments(p)
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("export", help="re-export the dense map of a results folder (format, voxel, crop)")
    p.add_argument("results", help="results folder of a run")
    p.add_argument("--format", default="ply", choices=["ply", "pcd"])
    p.add_argument("--voxel", type=float, default=None, help="coarser voxel edge (m)")
    p.add_argument("--crop", default=None, help="xmin,ymin,zmin,xmax,ymax,zmax (m, world frame); "
                   "write --crop=-1,... when the first value is negative")
    p.add_argument("--out", default=None, help="output file (default RESULTS/map_export.FORMAT)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("report", help="(re)write report.html of a results folder")
    p.add_argument("results")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("profile", help="run with Taichi's kernel profiler (CPU) and print per-kernel/per-stage tables")
    p.add_argument("dataset")
    p.add_argument("--out", default="r2live_profile", help="results folder")
    p.add_argument("--config", help="YAML config")
    p.add_argument("--no-camera", action="store_true")
    p.add_argument("--start", type=float, default=None)
    p.add_argument("--end", type=float, default=None)
    p.set_defaults(func=cmd_profile)

    p = sub.add_parser("batch", help="headless reconstruction of several recordings, one results folder each")
    p.add_argument("datasets", nargs="+")
    p.add_argument("--out", required=True, help="parent folder of the results folders")
    p.add_argument("--workers", type=int, default=1, help="recordings processed in parallel (processes)")
    p.add_argument("--config", help="YAML config")
    p.add_argument("--no-camera", action="store_true")
    _arch_arg(p)
    p.set_defaults(func=cmd_batch)

    p = sub.add_parser("demo", help="simulate the small demo world, map it, print the summary")
    p.add_argument("--out", default="r2live_demo", help="folder for the recording and the results")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=None, help="seconds of the demo to simulate")
    p.add_argument("--no-camera", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    _arch_arg(p)
    p.set_defaults(func=cmd_demo)
    return ap


def _version_line() -> str:
    from r2live_ti import runtime

    try:
        import taichi as ti  # noqa: PLC0415

        tiv = ".".join(map(str, ti.__version__))
    except Exception as exc:  # noqa: BLE001 - report, don't fail
        tiv = f"unavailable ({exc})"
    return f"{PROG} {__version__} (taichi {tiv}, backend {runtime.describe_default_backend('cpu')})"


def _setup_logging(verbosity: int) -> None:
    level = logging.WARNING if verbosity == 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def _json_default(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    _setup_logging(args.verbose)
    if args.version:
        print(_version_line())
        return 0
    if not getattr(args, "func", None):
        ap.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the CLI turns every error into one line
        if args.debug:
            raise
        kind = "error" if isinstance(exc, R2liveError) else f"internal error ({type(exc).__name__})"
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"{PROG}: {kind}: {msg}", file=sys.stderr)
        return 1


def entry() -> int:
    """The process entry point (`r2live-mapper`, `python -m r2live_ti.apps.mapper`): `main`, then
    SIGINT/SIGTERM ignored for the interpreter's teardown. The outputs are complete by then; Python's
    finalisation resets Python-level handlers to the default action, so a Ctrl-C arriving in that
    last moment would otherwise kill the process (exit status -2) instead of the documented 0/130."""
    try:
        rc = main()
    except KeyboardInterrupt:  # between the run's own handler and main's
        rc = 130
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    return rc


if __name__ == "__main__":
    sys.exit(entry())
