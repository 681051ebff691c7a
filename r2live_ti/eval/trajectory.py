"""Trajectories for evaluation: the `Trajectory` record, readers and atomic writers.

Formats
- TUM: one pose per line, `stamp_s x y z qx qy qz qw` (spaces or commas), `#` comments.
- KITTI: one 3x4 pose matrix per line (12 numbers, row-major); stamps come from a separate
  times file (one stamp in seconds per line) or, without one, are the frame indices.
- EuRoC/ASL CSV: `#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [],
  q_RS_y [], q_RS_z [], v..., b_w..., b_a...` (17 columns, ground truth) and the 8-column
  `timestamp, p, q` variant. Quaternions are w x y z unless the header names them x y z w.
- Recordings (.mcap, .bag, ROS2 bag folders): PoseStamped records read through
  `r2live_ti.io.sources.open_source` (ground-truth role by default).

A pose is that of the body frame in the world: x_world = R p_body + p. Writers go through a
temporary file and `os.replace`, so a reader never sees a half-written trajectory.
"""
from __future__ import annotations

import logging
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..errors import DatasetError
from ..geometry.so3 import quat_wxyz_to_xyzw, quat_xyzw_to_rot, quat_xyzw_to_wxyz, rot_to_quat_xyzw
from ..types import PoseStamped

log = logging.getLogger(__name__)

__all__ = ["Trajectory", "read_tum", "read_kitti", "read_euroc_csv", "read_trajectory",
           "read_trajectory_from_source", "write_tum", "write_kitti", "write_euroc_csv",
           "write_trajectory", "trajectory_from_poses", "FORMATS"]

FORMATS = ("tum", "kitti", "euroc", "source")


@dataclass(eq=False)
class Trajectory:
    """A timed sequence of poses (body in world), float64.

    stamps_s:   (N,) seconds, strictly increasing after `sorted()` (readers sort and drop duplicates).
    p:          (N, 3) positions, metres.
    quat_xyzw:  (N, 4) unit quaternions, x y z w order, canonical sign w >= 0.
    cov:        optional (N, 6, 6) covariance of the pose error [dr, dp] (rad, m): the true pose is
                (R Exp(dr), p + dp), i.e. dr is a right (body-frame) rotation error and dp a
                world-frame position error, matching the estimator's error state.
    stamps_ns:  optional (N,) int64 exact stamps (kept when the source had them; writers prefer them).
    meta:       free-form facts about where it came from (format, path, skipped rows, ...).
    """

    stamps_s: np.ndarray
    p: np.ndarray
    quat_xyzw: np.ndarray
    cov: np.ndarray | None = None
    stamps_ns: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.stamps_s = np.asarray(self.stamps_s, np.float64).reshape(-1)
        n = self.stamps_s.shape[0]
        self.p = np.asarray(self.p, np.float64).reshape(n, 3)
        q = np.asarray(self.quat_xyzw, np.float64).reshape(n, 4)
        norm = np.linalg.norm(q, axis=1, keepdims=True)
        if n and (not np.all(np.isfinite(norm)) or np.any(norm < 1e-9)):
            raise ValueError("quat_xyzw holds zero or non-finite quaternions")
        q = q / np.where(norm > 0, norm, 1.0)
        self.quat_xyzw = np.where(q[:, 3:4] < 0.0, -q, q)
        if self.cov is not None:
            self.cov = np.asarray(self.cov, np.float64).reshape(n, 6, 6)
        if self.stamps_ns is not None:
            self.stamps_ns = np.asarray(self.stamps_ns, np.int64).reshape(n)

    # ---- construction ----------------------------------------------------------------------
    @classmethod
    def from_rotations(cls, stamps_s, p, R, cov=None, stamps_ns=None, meta=None) -> "Trajectory":
        """Build from rotation matrices (N, 3, 3)."""
        return cls(stamps_s, p, rot_to_quat_xyzw(np.asarray(R, np.float64)), cov, stamps_ns, dict(meta or {}))

    @classmethod
    def from_matrices(cls, stamps_s, T, **kw) -> "Trajectory":
        """Build from homogeneous matrices (N, 4, 4) or (N, 3, 4)."""
        T = np.asarray(T, np.float64)
        return cls.from_rotations(stamps_s, T[:, :3, 3], T[:, :3, :3], **kw)

    # ---- views -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.stamps_s.shape[0])

    @property
    def rotations(self) -> np.ndarray:
        """(N, 3, 3) rotation matrices."""
        return quat_xyzw_to_rot(self.quat_xyzw) if len(self) else np.zeros((0, 3, 3))

    def matrices(self) -> np.ndarray:
        """(N, 4, 4) homogeneous pose matrices."""
        T = np.tile(np.eye(4), (len(self), 1, 1))
        T[:, :3, :3] = self.rotations
        T[:, :3, 3] = self.p
        return T

    def path_lengths(self) -> np.ndarray:
        """(N,) cumulative distance travelled along the positions, metres (0 at the first pose)."""
        if len(self) == 0:
            return np.zeros(0)
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.p, axis=0), axis=1))])

    def subset(self, idx) -> "Trajectory":
        """The poses at integer indices (or a boolean mask) `idx`."""
        idx = np.asarray(idx)
        return Trajectory(self.stamps_s[idx], self.p[idx], self.quat_xyzw[idx],
                          None if self.cov is None else self.cov[idx],
                          None if self.stamps_ns is None else self.stamps_ns[idx], dict(self.meta))

    def sorted(self) -> "Trajectory":
        """Stamps strictly increasing: sorted, and of equal stamps only the first kept."""
        order = np.argsort(self.stamps_s, kind="stable")
        s = self.stamps_s[order]
        keep = np.concatenate([[True], np.diff(s) > 0]) if len(s) else np.zeros(0, bool)
        n_dup = int(len(s) - keep.sum())
        out = self.subset(order[keep])
        if n_dup:
            out.meta["duplicate_stamps_dropped"] = out.meta.get("duplicate_stamps_dropped", 0) + n_dup
        return out

    def transformed(self, R, t, s: float = 1.0) -> "Trajectory":
        """Apply x -> s R x + t to the world frame: p' = s R p + t, R' = R R_pose.

        Covariances of [dr, dp] follow: dr (body frame) is unchanged, dp is rotated and scaled.
        """
        R = np.asarray(R, np.float64)
        t = np.asarray(t, np.float64).reshape(3)
        p = s * self.p @ R.T + t
        rots = R @ self.rotations
        cov = None
        if self.cov is not None:
            M = np.eye(6)
            M[3:, 3:] = s * R
            cov = M @ self.cov @ M.T
        return Trajectory(self.stamps_s.copy(), p, rot_to_quat_xyzw(rots), cov,
                          None if self.stamps_ns is None else self.stamps_ns.copy(), dict(self.meta))


# ---- parsing helpers --------------------------------------------------------------------------

_SPLIT = re.compile(r"[,\s]+")


def _numeric_rows(path: Path, ncols: Sequence[int]) -> tuple[list[list[float]], list[str], int, list[str]]:
    """Split non-comment lines into fields; rows whose field count is not in `ncols` or that do
    not parse as numbers are skipped and counted. Returns (rows as floats, header_lines, skipped,
    first fields as text - for exact integer stamps)."""
    rows, header, skipped, first = [], [], 0, []
    try:
        fh = open(path, "r", encoding="utf-8", errors="replace")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot open trajectory file ({exc})") from exc
    with fh:
        for line in fh:
            s = line.strip()
            if not s:
                continue
            if s.startswith("#") or s.startswith("%"):
                header.append(s)
                continue
            parts = [x for x in _SPLIT.split(s) if x]
            if len(parts) not in ncols:
                skipped += 1
                continue
            try:
                vals = [float(x) for x in parts]
            except ValueError:
                if not rows and not skipped and not header:
                    header.append(s)     # an uncommented header line
                else:
                    skipped += 1
                continue
            rows.append(vals)
            first.append(parts[0])
    return rows, header, skipped, first


def _finish(traj: Trajectory, path: Path, fmt: str, skipped: int) -> Trajectory:
    finite = np.all(np.isfinite(traj.p), axis=1) & np.all(np.isfinite(traj.quat_xyzw), axis=1) & np.isfinite(traj.stamps_s)
    if not np.all(finite):
        skipped += int((~finite).sum())
        traj = traj.subset(finite)
    if skipped:
        log.warning("%s: skipped %d malformed trajectory rows", path, skipped)
    traj.meta.update({"format": fmt, "path": str(path), "skipped_rows": skipped})
    if len(traj) and np.any(np.diff(traj.stamps_s) <= 0):
        traj = traj.sorted()
    return traj


def _safe_quats(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mask of rows with a usable quaternion, and those quaternions (bad rows set to identity)."""
    n = np.linalg.norm(q, axis=1)
    ok = np.isfinite(n) & (n > 1e-9)
    q = q.copy()
    q[~ok] = [0.0, 0.0, 0.0, 1.0]
    return ok, q


def read_tum(path) -> Trajectory:
    """TUM file `stamp_s x y z qx qy qz qw` -> Trajectory (malformed rows skipped and counted)."""
    path = Path(path)
    rows, _, skipped, _ = _numeric_rows(path, (8,))
    a = np.array(rows, dtype=np.float64).reshape(-1, 8)
    ok, q = _safe_quats(a[:, 4:8])
    skipped += int((~ok).sum())
    a, q = a[ok], q[ok]
    return _finish(Trajectory(a[:, 0], a[:, 1:4], q), path, "tum", skipped)


def _find_times_file(path: Path) -> Path | None:
    for cand in (path.with_name(path.stem + "_times.txt"), path.with_name("times.txt")):
        if cand.is_file() and cand != path:
            return cand
    return None


def read_kitti(path, times_path=None) -> Trajectory:
    """KITTI poses (3x4 row-major per line). Stamps from `times_path` (seconds, one per line), else
    from `<stem>_times.txt` or `times.txt` beside the file, else the frame index (meta["stamps"] =
    "index"). Rotations are re-orthonormalised when converted to quaternions."""
    path = Path(path)
    rows, _, skipped, _ = _numeric_rows(path, (12,))
    if skipped:
        raise DatasetError(f"{path}: {skipped} lines are not 12 numbers; KITTI poses must be complete "
                           "(a skipped row would shift every later stamp)")
    a = np.array(rows, dtype=np.float64).reshape(-1, 3, 4)
    times = Path(times_path) if times_path is not None else _find_times_file(path)
    meta = {}
    if times is not None:
        trows, _, tskip, _ = _numeric_rows(times, (1,))
        stamps = np.array(trows, dtype=np.float64).reshape(-1)
        if tskip or stamps.shape[0] != a.shape[0]:
            raise DatasetError(f"{times}: {stamps.shape[0]} stamps ({tskip} malformed) for {a.shape[0]} poses in {path}; "
                               "pass the times file that belongs to these poses")
        meta["times_path"] = str(times)
    else:
        stamps = np.arange(a.shape[0], dtype=np.float64)
        meta["stamps"] = "index"
    from ..geometry.so3 import normalize_rotation  # noqa: PLC0415
    traj = Trajectory.from_rotations(stamps, a[:, :, 3], normalize_rotation(a[:, :, :3]), meta=meta)
    return _finish(traj, path, "kitti", 0)


_EUROC_XYZW = re.compile(r"q\w*_x.*q\w*_y.*q\w*_z.*q\w*_w|qx.*qy.*qz.*qw", re.IGNORECASE)


def read_euroc_csv(path) -> Trajectory:
    """EuRoC/ASL CSV (17-column ground truth, or 8-column `t, p, q`) -> Trajectory.

    Stamps above 1e12 are nanoseconds (kept exactly in `stamps_ns`), others seconds. Quaternions
    are w x y z unless the header lists them as x y z w. Velocities and biases are ignored.
    """
    path = Path(path)
    rows, header, skipped, t_raw = _numeric_rows(path, (8, 17))
    head = " ".join(header)
    xyzw = bool(_EUROC_XYZW.search(head))
    n = len(rows)
    a = np.array([r[1:8] for r in rows], dtype=np.float64).reshape(n, 7)
    q = a[:, 3:7] if xyzw else quat_wxyz_to_xyzw(a[:, 3:7])
    ok, q = _safe_quats(q)
    skipped += int((~ok).sum())
    stamps_ns = None
    t_float = np.array([r[0] for r in rows], dtype=np.float64)
    if n and np.nanmax(np.abs(t_float)) > 1e12:
        stamps_ns = np.array([int(x) if x.lstrip("-").isdigit() else int(round(float(x))) for x in t_raw], np.int64)
        stamps_s = stamps_ns.astype(np.float64) * 1e-9
    else:
        stamps_s = t_float
    traj = Trajectory(stamps_s[ok], a[ok, 0:3], q[ok], None, None if stamps_ns is None else stamps_ns[ok],
                      {"quat_order": "xyzw" if xyzw else "wxyz"})
    return _finish(traj, path, "euroc", skipped)


def trajectory_from_poses(poses: Iterable[PoseStamped], topic: str | None = None) -> Trajectory:
    """PoseStamped records (e.g. simulator ground truth) -> Trajectory with exact ns stamps."""
    ps = [r for r in poses if isinstance(r, PoseStamped) and (topic is None or r.topic == topic)]
    ns = np.array([r.stamp_ns for r in ps], dtype=np.int64)
    p = np.array([r.p_GI for r in ps], dtype=np.float64).reshape(-1, 3)
    q = np.array([r.quat_GI_xyzw for r in ps], dtype=np.float64).reshape(-1, 4)
    traj = Trajectory(ns.astype(np.float64) * 1e-9, p, q, None, ns, {"format": "poses"})
    return traj.sorted() if len(traj) and np.any(np.diff(ns) <= 0) else traj


def read_trajectory_from_source(path, topic: str | None = None, **options) -> Trajectory:
    """PoseStamped records of a recording (MCAP, ROS bags, EuRoC folder) -> Trajectory.

    Reads the ground-truth role; `topic` picks one pose topic when there are several.
    """
    from ..io.sources import open_source  # noqa: PLC0415 - io is optional for pure file evaluation

    if topic:
        options.setdefault("topics", {"ground_truth": topic})
    src = open_source(path, roles=("ground_truth",), **options)
    try:
        traj = trajectory_from_poses(src, topic=topic)
    finally:
        src.close()
    if len(traj) == 0:
        raise DatasetError(f"{path}: no ground-truth poses{f' on topic {topic!r}' if topic else ''}; "
                           "check the topic names with `r2live-mapper inspect`")
    traj.meta.update({"format": "source", "path": str(path)})
    return traj


def _sniff(path: Path) -> str:
    suffix = path.suffix.lower()
    if path.is_dir() or suffix in (".mcap", ".bag", ".db3"):
        return "source"
    if suffix == ".csv":
        return "euroc"
    if suffix in (".tum",):
        return "tum"
    if suffix in (".kitti",):
        return "kitti"
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        for line in fh:
            s = line.strip()
            if not s or s[0] in "#%":
                continue
            parts = [x for x in _SPLIT.split(s) if x]
            if len(parts) == 12:
                return "kitti"
            if len(parts) == 8 and "," in s and float(parts[0]) > 1e12:
                return "euroc"
            if len(parts) == 8:
                return "tum"
            if len(parts) == 17 and "," in s:
                return "euroc"
            break
    raise DatasetError(f"{path}: cannot tell the trajectory format; pass fmt='tum'|'kitti'|'euroc'")


def read_trajectory(path, fmt: str | None = None, **options) -> Trajectory:
    """Read any supported trajectory; `fmt` in FORMATS, guessed from the suffix/content when None.

    Options: `times_path` (KITTI), `topic` (recordings) and source options (`io_config=`).
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such trajectory file")
    fmt = (fmt or _sniff(path)).lower()
    if fmt == "tum":
        return read_tum(path)
    if fmt == "kitti":
        return read_kitti(path, options.get("times_path"))
    if fmt in ("euroc", "euroc_csv", "csv"):
        return read_euroc_csv(path)
    if fmt in ("source", "mcap", "bag"):
        return read_trajectory_from_source(path, **options)
    raise DatasetError(f"unknown trajectory format {fmt!r}; use one of {', '.join(FORMATS)}")


# ---- writers ----------------------------------------------------------------------------------

def _stamp_strings(traj: Trajectory) -> list[str]:
    if traj.stamps_ns is not None:
        ns = traj.stamps_ns.astype(np.int64)
        return [f"{'-' if v < 0 else ''}{abs(int(v)) // 1_000_000_000}.{abs(int(v)) % 1_000_000_000:09d}" for v in ns]
    return [repr(float(s)) for s in traj.stamps_s]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _atomic_write(path, lines: Iterable[str]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=str(path.parent))
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            for line in lines:
                fh.write(line)
                fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; give the file normal permissions
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def _g(x: float) -> str:
    return repr(float(x))


def write_tum(traj: Trajectory, path) -> Path:
    """`# timestamp tx ty tz qx qy qz qw`, full float precision, atomically."""
    stamps = _stamp_strings(traj)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [" ".join([stamps[i]] + [_g(v) for v in traj.p[i]] + [_g(v) for v in traj.quat_xyzw[i]])
              for i in range(len(traj))]
    return _atomic_write(path, lines)


def write_kitti(traj: Trajectory, path, times_path=None) -> Path:
    """3x4 row-major poses, one per line; the stamps go to `times_path` when given (seconds)."""
    T = traj.matrices()[:, :3, :]
    out = _atomic_write(path, (" ".join(_g(v) for v in T[i].reshape(-1)) for i in range(len(traj))))
    if times_path is not None:
        _atomic_write(times_path, _stamp_strings(traj))
    return out


def write_euroc_csv(traj: Trajectory, path) -> Path:
    """ASL CSV `#timestamp [ns],p_RS_R_x [m],...,q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []`."""
    ns = traj.stamps_ns if traj.stamps_ns is not None else np.round(traj.stamps_s * 1e9).astype(np.int64)
    q = quat_xyzw_to_wxyz(traj.quat_xyzw)
    lines = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"]
    lines += [",".join([str(int(ns[i]))] + [_g(v) for v in traj.p[i]] + [_g(v) for v in q[i]]) for i in range(len(traj))]
    return _atomic_write(path, lines)


def write_trajectory(traj: Trajectory, path, fmt: str | None = None) -> Path:
    """Write in `fmt` (tum|kitti|euroc), guessed from the suffix when None (.csv -> euroc,
    .kitti -> kitti, otherwise tum)."""
    path = Path(path)
    fmt = fmt or {".csv": "euroc", ".kitti": "kitti"}.get(path.suffix.lower(), "tum")
    if fmt == "tum":
        return write_tum(traj, path)
    if fmt == "kitti":
        return write_kitti(traj, path)
    if fmt in ("euroc", "euroc_csv", "csv"):
        return write_euroc_csv(traj, path)
    raise ValueError(f"unknown trajectory format {fmt!r}; use tum, kitti or euroc")
