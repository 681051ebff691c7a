"""`r2live-mapper view DIR` and the glue for `r2live-mapper run --view`.

Wiring (cli.py / run.py):

    # cli.py
    from .view import add_view_arguments, add_live_view_arguments
    p = sub.add_parser("view", help="open a results folder in the desktop viewer")
    add_view_arguments(p); p.set_defaults(func=cmd_view)       # cmd_view -> view.view_command(args)
    add_live_view_arguments(run_parser)                         # --view, --view-exit-after, --view-screenshot

    # run.py, execute_run(..., viewer=None)
    kw = dict(use_camera=..., start_s=..., end_s=..., on_progress=update, stop=stop)
    if viewer is not None:
        kw = viewer.pipeline_kwargs(kw)          # subscribes the viewer, chains on_progress, binds stop
    result = pipeline.run(dataset, out, cfg, **kw)

    # run.py, run_command(args)
    viewer = live_viewer_for(args)               # None without --view; fails fast without a display
    try:
        result = execute_run(..., viewer=viewer)
        print(format_run_summary(result))
        finish_live_view(viewer, result)         # keeps the window until the user closes it
    finally:
        if viewer is not None:
            viewer.close()
"""
from __future__ import annotations

import sys
from pathlib import Path

from r2live_ti.errors import R2liveError


def add_view_arguments(p) -> None:
    """Arguments of `r2live-mapper view`."""
    p.add_argument("results_dir", metavar="DIR", help="a results folder written by `run`")
    p.add_argument("--screenshot", metavar="PNG", help="write the 3D view to this image, then exit "
                   "(with --exit-after: exit after that many seconds)")
    p.add_argument("--exit-after", type=float, default=None, metavar="S", help="close the window after S seconds")
    p.add_argument("--play", action="store_true", help="start replaying the trajectory at once")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed, x real time (default 1)")
    p.add_argument("--all-at-once", action="store_true", help="show the whole map during the replay")
    p.add_argument("--color", default="auto", choices=["auto", "rgb", "height", "intensity"],
                   help="map colours (auto: the map's colours when it has them, else height)")
    p.add_argument("--max-points", type=int, default=3_000_000, help="display at most this many map points")
    p.add_argument("--reveal-radius", type=float, default=10.0, metavar="M",
                   help="the replay reveals a map point once the trajectory came within M metres (default 10)")


def add_live_view_arguments(p) -> None:
    """Arguments `run` gains for the live viewer."""
    p.add_argument("--view", action="store_true", help="show the map, trajectory and health live in a window")
    p.add_argument("--view-exit-after", type=float, default=None, metavar="S",
                   help="close the live window S seconds after it opened (closing it stops the run)")
    p.add_argument("--view-screenshot", metavar="PNG", default=None,
                   help="write the live 3D view to this image when the run has finished")


def view_command(args) -> int:
    from r2live_ti.apps.viewer import view_results

    shot = view_results(args.results_dir, screenshot=args.screenshot, exit_after_s=args.exit_after,
                        play=getattr(args, "play", False), speed=getattr(args, "speed", 1.0),
                        progressive=not getattr(args, "all_at_once", False), color=getattr(args, "color", "auto"),
                        max_points=getattr(args, "max_points", 3_000_000),
                        reveal_radius_m=getattr(args, "reveal_radius", 10.0))
    if shot is not None:
        print(f"wrote {shot}")
    return 0


def live_viewer_for(args):
    """A started LiveViewer when `args.view`, else None. Raises R2liveError without a display."""
    if not getattr(args, "view", False):
        return None
    from r2live_ti.apps.viewer import LiveViewer, pipeline_accepts_subscribers

    if not pipeline_accepts_subscribers():
        raise R2liveError("--view needs pipeline.run(..., subscribers=[...]) to feed the viewer; "
                          "this build's pipeline has no such parameter")
    name = Path(str(getattr(args, "dataset", "") or "run")).name
    return LiveViewer(title=f"r2live_ti - {name}", exit_after_s=getattr(args, "view_exit_after", None),
                      screenshot=getattr(args, "view_screenshot", None)).start()


def finish_live_view(viewer, result=None) -> None:
    """After the run: show the final state and wait until the window is closed (no-op without a viewer)."""
    if viewer is None:
        return
    viewer.finish(getattr(result, "report", None))
    if viewer.running:
        print("r2live-mapper: results written; close the viewer window to exit", file=sys.stderr)
        viewer.wait()
