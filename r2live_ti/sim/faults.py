"""Sensor faults injected by the simulator, parsed from a comma-separated spec string.

Grammar (times in seconds of recording time, t = 0 at the first message; whitespace ignored):

    camera_block:T0-T1   camera covered: frames whose exposure time is in [T0, T1) are still
                         published but black (sensor read noise on a level of ~2 DN), like a hand
                         over the lens (the paper's Fig. 7e)
    lidar_block:T0-T1    LiDAR blocked: every scan whose sweep [start, end] overlaps [T0, T1) is
                         omitted (no message at all)
    imu_gap:T0-T1        IMU samples whose time is in [T0, T1) are omitted
    time_offset:S        camera stamps are late by S seconds vs the IMU clock
                         (stamp = true exposure time + S; calibration "camera_time_offset_s" = S)
    jitter:S             every sensor stamp (IMU, LiDAR, camera; not ground truth) gets Gaussian
                         noise of standard deviation S seconds, clipped at +-4 S

Block/gap kinds may repeat (several windows); time_offset and jitter at most once. Example:
"camera_block:5-8,lidar_block:12-15,time_offset:0.01,jitter:0.0005".
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..errors import ConfigError

WINDOW_KINDS = ("camera_block", "lidar_block", "imu_gap")
VALUE_KINDS = ("time_offset", "jitter")
JITTER_CLIP_SIGMAS = 4.0


@dataclass(frozen=True)
class TimeWindow:
    """Half-open window [start_s, end_s) of recording time."""

    start_s: float
    end_s: float

    def contains(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s

    def overlaps(self, t0_s: float, t1_s: float) -> bool:
        """Does the closed interval [t0_s, t1_s] meet the window?"""
        return t0_s < self.end_s and t1_s >= self.start_s


@dataclass(frozen=True)
class FaultSpec:
    """Typed faults; `FaultSpec()` means none. Build with `parse_faults`."""

    camera_block: tuple[TimeWindow, ...] = field(default_factory=tuple)
    lidar_block: tuple[TimeWindow, ...] = field(default_factory=tuple)
    imu_gap: tuple[TimeWindow, ...] = field(default_factory=tuple)
    time_offset_s: float = 0.0
    jitter_s: float = 0.0

    def camera_blocked(self, t_s: float) -> bool:
        return any(w.contains(t_s) for w in self.camera_block)

    def lidar_blocked(self, t0_s: float, t1_s: float) -> bool:
        return any(w.overlaps(t0_s, t1_s) for w in self.lidar_block)

    def imu_dropped(self, t_s: float) -> bool:
        return any(w.contains(t_s) for w in self.imu_gap)

    @property
    def empty(self) -> bool:
        return self == FaultSpec()

    def to_spec(self) -> str:
        """The canonical spec string (parse_faults(spec.to_spec()) == spec)."""
        parts = [f"{k}:{w.start_s:g}-{w.end_s:g}" for k in WINDOW_KINDS for w in getattr(self, k)]
        if self.time_offset_s:
            parts.append(f"time_offset:{self.time_offset_s:g}")
        if self.jitter_s:
            parts.append(f"jitter:{self.jitter_s:g}")
        return ",".join(parts)

    def to_dict(self) -> dict:
        d = {k: [[w.start_s, w.end_s] for w in getattr(self, k)] for k in WINDOW_KINDS}
        d.update(time_offset_s=self.time_offset_s, jitter_s=self.jitter_s, spec=self.to_spec())
        return d


def _number(text: str, item: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ConfigError(f"fault '{item}': {text!r} is not a number of seconds") from None
    if not math.isfinite(v):
        raise ConfigError(f"fault '{item}': {text!r} must be finite")
    return v


def _window(arg: str, item: str) -> TimeWindow:
    # split at the '-' that separates two non-negative numbers (no leading sign allowed)
    a, sep, b = arg.partition("-")
    if not sep or not a or not b:
        raise ConfigError(f"fault '{item}': expected a window T0-T1 in seconds, e.g. "
                          f"'{item.split(':')[0]}:5-8'")
    t0, t1 = _number(a, item), _number(b, item)
    if t0 < 0 or t1 <= t0:
        raise ConfigError(f"fault '{item}': need 0 <= T0 < T1, got {t0:g}-{t1:g}")
    return TimeWindow(t0, t1)


def parse_faults(spec: "str | FaultSpec | None") -> FaultSpec:
    """Parse a fault spec string (see the module docstring); raises ConfigError on bad input."""
    if spec is None:
        return FaultSpec()
    if isinstance(spec, FaultSpec):
        return spec
    if not isinstance(spec, str):
        raise ConfigError(f"faults must be a spec string, got {type(spec).__name__}")
    windows: dict[str, list[TimeWindow]] = {k: [] for k in WINDOW_KINDS}
    values: dict[str, float] = {}
    for raw in spec.split(","):
        item = "".join(raw.split())
        if not item:
            continue
        kind, sep, arg = item.partition(":")
        if kind not in WINDOW_KINDS + VALUE_KINDS:
            raise ConfigError(f"unknown fault kind {kind!r} in {spec!r}; known: "
                              f"{', '.join(WINDOW_KINDS + VALUE_KINDS)}")
        if not sep or not arg:
            raise ConfigError(f"fault '{item}' needs an argument after ':'")
        if kind in WINDOW_KINDS:
            windows[kind].append(_window(arg, item))
            continue
        if kind in values:
            raise ConfigError(f"fault '{kind}' given twice in {spec!r}")
        v = _number(arg, item)
        if kind == "jitter" and not 0 <= v <= 0.05:
            raise ConfigError(f"fault '{item}': jitter sigma must be in [0, 0.05] s")
        if kind == "time_offset" and abs(v) > 1.0:
            raise ConfigError(f"fault '{item}': |time_offset| must be <= 1 s")
        values[kind] = v
    return FaultSpec(**{k: tuple(sorted(v, key=lambda w: w.start_s)) for k, v in windows.items()},
                     time_offset_s=values.get("time_offset", 0.0), jitter_s=values.get("jitter", 0.0))


__all__ = ["TimeWindow", "FaultSpec", "parse_faults", "WINDOW_KINDS", "VALUE_KINDS",
           "JITTER_CLIP_SIGMAS"]
