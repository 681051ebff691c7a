"""The one protocol every data source implements, the damage report, and the explicit registry.

A source is opened from a path, yields records (`ImuSample`, `LidarScan`, `CameraFrame`,
`PoseStamped`) in time order with bounded memory, and keeps a `DamageReport` of what it skipped
or repaired. Per-message damage never raises; a source that cannot be opened at all raises
`DatasetError`.
"""
from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Protocol, runtime_checkable

from ...errors import DatasetError
from ...types import Record, TopicInfo

log = logging.getLogger(__name__)


@dataclass
class DamageReport:
    """Counts of skipped/repaired items, human-readable warnings and errors, truncation flag."""

    skipped: Counter = field(default_factory=Counter)  # reason -> count, e.g. "undecodable", "out_of_order"
    repaired: Counter = field(default_factory=Counter)  # reason -> count, e.g. "nan_points_dropped"
    warnings: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    truncated: bool = False

    def skip(self, reason: str, n: int = 1) -> None:
        self.skipped[reason] += n

    def repair(self, reason: str, n: int = 1) -> None:
        self.repaired[reason] += n

    def warn(self, message: str) -> None:
        if message not in self.warnings:
            self.warnings.append(message)
            log.warning(message)

    def error(self, message: str) -> None:
        if message not in self.errors:
            self.errors.append(message)
            log.error(message)

    def as_dict(self) -> dict:
        return {"skipped": dict(self.skipped), "repaired": dict(self.repaired),
                "warnings": list(self.warnings), "errors": list(self.errors), "truncated": self.truncated}


@runtime_checkable
class Source(Protocol):
    """A recording opened for reading."""

    path: Path
    report: DamageReport

    def topics(self) -> list[TopicInfo]:
        """Every topic with its type, message count, role and time span (may scan the file)."""

    def calibration(self) -> dict:
        """Calibration stored in the recording (extrinsics, intrinsics, noise), possibly empty."""

    def __iter__(self) -> Iterator[Record]:
        """Records of the selected roles in time order, damaged messages skipped and counted."""

    def close(self) -> None:
        """Release file handles."""


# name -> (probe(path) -> bool, opener(path, **options) -> Source)
_REGISTRY: dict[str, tuple[Callable[[Path], bool], Callable[..., Source]]] = {}


def register(name: str, probe: Callable[[Path], bool], opener: Callable[..., Source]) -> None:
    """Add a source kind to the registry. Probes are tried in registration order."""
    _REGISTRY[name] = (probe, opener)


def registered() -> list[str]:
    return list(_REGISTRY)


def open_source(path: str | Path, kind: str | None = None, **options) -> Source:
    """Open a recording, guessing its kind from the path unless `kind` is given.

    `options` are passed to the source (e.g. `io_config=IoConfig(...)`, `roles=("imu","lidar")`).
    """
    from . import _load_builtin_sources  # noqa: PLC0415 - registration happens on first use
    _load_builtin_sources()
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such file or folder")
    if kind is not None:
        if kind not in _REGISTRY:
            raise DatasetError(f"unknown source kind {kind!r}; known: {', '.join(_REGISTRY)}")
        return _REGISTRY[kind][1](p, **options)
    for _name, (probe, opener) in _REGISTRY.items():
        if probe(p):
            return opener(p, **options)
    raise DatasetError(f"{p}: not a recognised recording (supported: {', '.join(_REGISTRY)}); "
                       "expected an .mcap file, a ROS1 .bag, a ROS2 bag folder or an EuRoC/ASL folder")
