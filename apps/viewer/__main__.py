"""The viewer process: `python -m r2live_ti.apps.viewer results DIR ...` or `... live` (stdin stream).

Started by `view_results` / `LiveViewer` (which run it as a child so that Open3D's crash on exit
never reaches the caller); usable by hand too. Exit codes: 0 closed normally, 1 viewer failure,
2 bad arguments / no display / unreadable results folder.
"""
from __future__ import annotations

import argparse
import logging
import sys

from r2live_ti.errors import R2liveError


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m r2live_ti.apps.viewer", description="r2live_ti desktop viewer")
    sub = ap.add_subparsers(dest="mode", required=True)
    for name in ("results", "live"):
        p = sub.add_parser(name)
        if name == "results":
            p.add_argument("results_dir")
            p.add_argument("--play", action="store_true", help="start replaying at once")
            p.add_argument("--speed", type=float, default=1.0, help="replay speed (x real time)")
            p.add_argument("--all-at-once", action="store_true", help="show the whole map during replay")
            p.add_argument("--color", default="auto", choices=["auto", "rgb", "height", "intensity"])
            p.add_argument("--max-points", type=int, default=3_000_000, help="display at most this many map points")
            p.add_argument("--reveal-radius", type=float, default=10.0,
                           help="replay reveals a map point once the trajectory came this close (m)")
        else:
            p.add_argument("--title", default="r2live_ti - live")
            p.add_argument("--max-points", type=int, default=2_000_000)
        p.add_argument("--screenshot", default=None, help="write the 3D view to this PNG once it is shown")
        p.add_argument("--exit-after", type=float, default=None, help="close after this many seconds")
        p.add_argument("--point-size", type=float, default=3.0)
        p.add_argument("--size", default="1280x800", help="window size WxH")
    return ap


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise R2liveError(f"--size must look like 1280x800, got {text!r}") from None
    return w, h


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="viewer %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    from .display import require_display  # noqa: PLC0415

    try:
        require_display()
        w, h = _size(args.size)
        common = dict(screenshot=args.screenshot, exit_after_s=args.exit_after, point_size=args.point_size,
                      width=w, height=h)
        if args.mode == "results":
            from .model import load_results  # noqa: PLC0415
            from .window import ResultsWindow  # noqa: PLC0415

            data = load_results(args.results_dir, max_points=args.max_points, color_mode=args.color,
                                reveal_radius_m=args.reveal_radius)
            win = ResultsWindow(data, play=args.play, speed=args.speed, progressive=not args.all_at_once, **common)
        else:
            from .window import LiveWindow  # noqa: PLC0415

            win = LiveWindow(sys.stdin.buffer, title=args.title, max_points=args.max_points, **common)
    except R2liveError as exc:
        print(f"r2live-viewer: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except Exception:  # noqa: BLE001 - once Open3D is up, a normal interpreter exit may crash
        logging.getLogger("r2live_ti.apps.viewer").exception("the viewer window could not be created")
        from .window import exit_process  # noqa: PLC0415

        exit_process(1)
    win.run()  # exits the process itself
    return 0


if __name__ == "__main__":
    sys.exit(main())
