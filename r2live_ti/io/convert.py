"""`convert(in_path, out_path)`: any supported recording -> a ROS2-CDR MCAP file.

The input is read through `open_source` (so damaged inputs are converted as far as they can be
read, and the damage report comes back), every record is written with `Ros2McapWriter` on its
original topic (records -> standard ROS2 messages, see `messages.encode_record`), and the
calibration is stored as MCAP metadata "calibration" ({"json": ...}, the convention of
`mcap_writer`). Other metadata records of an MCAP input (e.g. the simulator's "truth" and
"faults") are copied too. The output is written atomically: an interrupted conversion leaves no
file under `out_path`.
"""
from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

from ..config import IoConfig
from ..errors import DatasetError
from .sources import open_source

log = logging.getLogger(__name__)


def convert(in_path: str | Path, out_path: str | Path, *, io_config: IoConfig | None = None,
            roles: tuple[str, ...] | None = None, compressed_images: bool = False,
            compression: str | None = "zstd", topics: dict[str, str] | None = None,
            start_s: float | None = None, end_s: float | None = None) -> dict:
    """Convert a recording; returns {"input", "output", "format", "counts": {topic: n},
    "messages", "calibration_keys", "metadata_copied", "damage"}.

    `roles`: which roles to keep (default all four). `compressed_images`: write camera frames as
    JPEG CompressedImage instead of raw Image. `topics` / `start_s` / `end_s`: as for
    `open_source`. `compression`: MCAP chunk compression ("zstd", "lz4" or None).
    """
    from .mcap_writer import Ros2McapWriter  # noqa: PLC0415

    src_p, out_p = Path(in_path), Path(out_path)
    if out_p.exists() and src_p.exists() and out_p.resolve() == src_p.resolve():
        raise DatasetError(f"{out_p}: output would overwrite the input; choose another output path")
    src = open_source(src_p, io_config=io_config, roles=roles, topics=topics, start_s=start_s, end_s=end_s)
    counts: Counter = Counter()
    try:
        cal = src.calibration()
        extra = _other_metadata(src)
        with Ros2McapWriter(out_p, compression=compression,
                            image_format="jpeg" if compressed_images else None) as writer:
            if cal:
                writer.add_json_metadata("calibration", cal)
            for name, data in extra.items():
                writer.add_json_metadata(name, data)
            for rec in src:
                writer.write(rec.topic, rec)
                counts[rec.topic] += 1
        report = src.report.as_dict()
    finally:
        src.close()
    log.info("converted %s -> %s: %d messages on %d topics", src_p, out_p, sum(counts.values()), len(counts))
    return {"input": str(src_p), "output": str(out_p), "format": getattr(src, "kind", type(src).__name__),
            "counts": dict(sorted(counts.items())), "messages": int(sum(counts.values())),
            "calibration_keys": sorted(cal), "metadata_copied": sorted(extra), "damage": report}


def _other_metadata(src) -> dict[str, dict]:
    """Metadata records other than the calibration (MCAP inputs only)."""
    meta = getattr(src, "metadata", None)
    if not callable(meta):
        return {}
    return {name: data for name, data in meta().items()
            if name not in ("calibration", "r2live_calibration") and isinstance(data, dict)}


__all__ = ["convert"]
