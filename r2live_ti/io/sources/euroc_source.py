"""EuRoC / ASL folder source: `mav0/{imu0,cam0,cam1,state_groundtruth_estimate0}` CSV + PNG.

Layout (Burri et al. 2016, ASL dataset format):
    <root>/mav0/imu0/data.csv        #timestamp [ns], w_RS_S_x..z [rad s^-1], a_RS_S_x..z [m s^-2]
    <root>/mav0/imu0/sensor.yaml     noise densities, random walks, rate, T_BS
    <root>/mav0/camN/data.csv        #timestamp [ns], filename     (PNG under camN/data/)
    <root>/mav0/camN/sensor.yaml     T_BS (camera in body), intrinsics, distortion, resolution, rate
    <root>/mav0/state_groundtruth_estimate0/data.csv   t, p_RS_R, q_RS (w x y z), v_RS_R, b_w, b_a

Records: `ImuSample` (topic "imu0"), `CameraFrame` mono8 (topics "cam0", "cam1", ...; each PNG is
read only when its record is produced, so one image per camera is in memory), `PoseStamped`
(topic "ground_truth", with velocity and biases when the CSV has them), merged in time order
(IMU first on equal stamps). The body frame B is the IMU frame I when imu0's T_BS is the identity
(as in every EuRoC sequence); otherwise extrinsics and ground truth are re-expressed in I.

Damage: a malformed CSV row, an out-of-order or duplicate stamp, a missing or unreadable PNG is
skipped and counted in `report` (never fatal). A missing mav0/imu0/data.csv is a DatasetError.
`report` is cleared at the start of every iteration, so it describes the last pass.
"""
from __future__ import annotations

import heapq
import logging
import math
import re
from pathlib import Path
from typing import Iterator

import numpy as np
import yaml

from ...config import IoConfig
from ...errors import ConfigError, DatasetError
from ...types import ROLES, CameraFrame, ImuSample, PoseStamped, Record, TopicInfo
from .base import DamageReport, register

log = logging.getLogger(__name__)

__all__ = ["EurocSource", "probe", "open_euroc", "register_source", "find_mav0"]

IMU_TOPIC = "imu0"
GT_TOPIC = "ground_truth"
GT_DIR = "state_groundtruth_estimate0"
GRAVITY_M_S2 = 9.81
_CAM_RE = re.compile(r"^cam\d+$")
_PRIORITY = {ImuSample: 0, PoseStamped: 1, CameraFrame: 2}   # order of equal stamps
_DISTORTION = {"radial-tangential": "radtan", "radtan": "radtan", "plumb_bob": "radtan",
               "equidistant": "equidistant", "fisheye": "equidistant"}
MAX_DETAILED = 5     # warnings per (stream, reason); further ones are only counted


def find_mav0(path: Path) -> Path | None:
    """The mav0 folder for `path` (the folder itself or its `mav0` child), or None."""
    path = Path(path)
    if not path.is_dir():
        return None
    if (path / "mav0").is_dir():
        return path / "mav0"
    if path.name == "mav0" or (path / "imu0").is_dir():
        return path
    return None


def probe(path: Path) -> bool:
    """A folder that contains mav0/ or is mav0 (imu0/ present)."""
    m = find_mav0(Path(path))
    return m is not None and ((m / "imu0").is_dir() or any(_CAM_RE.match(p.name) for p in m.iterdir()))


def _read_yaml(path: Path) -> dict:
    """ASL sensor.yaml (OpenCV-style `%YAML:1.0` first line is dropped), parsed safely."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return {}
    lines = [ln for ln in text.splitlines() if not ln.lstrip().startswith("%YAML")]
    try:
        data = yaml.safe_load("\n".join(lines))
    except yaml.YAMLError as exc:
        log.warning("%s: unreadable YAML (%s)", path, exc)
        return {}
    return data if isinstance(data, dict) else {}


def _matrix44(node) -> np.ndarray | None:
    """T_BS node {rows, cols, data} (or a nested list) -> 4x4 float64."""
    if node is None:
        return None
    data = node.get("data") if isinstance(node, dict) else node
    try:
        T = np.asarray(data, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        return None
    return T if np.all(np.isfinite(T)) else None


class EurocSource:
    """`Source` over an EuRoC/ASL folder. Options: `roles` (subset of ROLES), `io_config`
    (IoConfig: topic choice via camera_topic etc., accel_in_g, max_time_jump_s), `topics`
    ({role: topic} override, e.g. {"camera": "cam1"}), `cameras` (names to yield, default all;
    "camera" in `topics`/io_config picks one), `start_s`/`end_s` (seconds from the first stamp)."""

    kind = "euroc"

    def __init__(self, path, *, roles=None, io_config: IoConfig | None = None, topics: dict | None = None,
                 cameras=None, start_s: float | None = None, end_s: float | None = None, **unused):
        self.path = Path(path)
        self.report = DamageReport()
        self.io_config = io_config or IoConfig()
        if unused:
            log.debug("EurocSource ignores options %s", sorted(unused))
        mav0 = find_mav0(self.path)
        if mav0 is None:
            raise DatasetError(f"{self.path}: not an EuRoC/ASL folder (expected a mav0/ folder with imu0/data.csv)")
        self.mav0 = mav0
        if not (mav0 / "imu0" / "data.csv").is_file():
            raise DatasetError(f"{mav0 / 'imu0' / 'data.csv'}: missing; an EuRoC folder needs the IMU CSV "
                               "(check the folder was fully extracted)")
        roles = tuple(ROLES) if roles is None else tuple(roles)
        bad = [r for r in roles if r not in ROLES]
        if bad:
            raise ConfigError(f"unknown roles {bad}; use a subset of {ROLES}")
        self.roles = roles
        self._start_s, self._end_s = start_s, end_s
        self.camera_names = self._select_cameras(cameras, topics or {})
        self._topics_cache: list[TopicInfo] | None = None
        self._imu_yaml = _read_yaml(mav0 / "imu0" / "sensor.yaml")
        self._T_BI = _matrix44(self._imu_yaml.get("T_BS"))
        if self._T_BI is not None and np.allclose(self._T_BI, np.eye(4), atol=1e-12):
            self._T_BI = None                         # body == IMU (every EuRoC sequence)
        self._check_topic_overrides(topics or {})

    # ---- selection ------------------------------------------------------------------------
    def _select_cameras(self, cameras, topics: dict) -> list[str]:
        present = sorted((p.name for p in self.mav0.iterdir() if p.is_dir() and _CAM_RE.match(p.name)),
                         key=lambda s: int(s[3:]))
        want = topics.get("camera") or self.io_config.camera_topic or None
        if want:
            want = str(want).strip("/")
            if want not in present:
                raise ConfigError(f"camera topic {want!r} not in {self.mav0}; available: {present}")
            return [want]
        if cameras is not None:
            missing = [c for c in cameras if c not in present]
            if missing:
                raise ConfigError(f"cameras {missing} not in {self.mav0}; available: {present}")
            return list(cameras)
        return present

    def _check_topic_overrides(self, topics: dict) -> None:
        for role, name, have in (("imu", self.io_config.imu_topic, IMU_TOPIC),
                                 ("ground_truth", self.io_config.ground_truth_topic, GT_TOPIC)):
            want = str(topics.get(role) or name or "").strip("/")
            if want and want != have:
                raise ConfigError(f"{role} topic {want!r} does not exist in an EuRoC folder; it is {have!r}")

    @property
    def _gt_csv(self) -> Path:
        return self.mav0 / GT_DIR / "data.csv"

    # ---- Source protocol ------------------------------------------------------------------
    def topics(self) -> list[TopicInfo]:
        """Counts, roles and spans of imu0, the cameras and ground truth (scans the CSVs once)."""
        if self._topics_cache is None:
            out = [self._topic_info(IMU_TOPIC, "euroc/imu csv", "imu", self.mav0 / "imu0" / "data.csv", 7)]
            for cam in self.camera_names:
                out.append(self._camera_info(cam))
            if self._gt_csv.is_file():
                out.append(self._topic_info(GT_TOPIC, "euroc/state_groundtruth_estimate csv", "ground_truth",
                                            self._gt_csv, (8, 17)))
            self._topics_cache = out
        return list(self._topics_cache)

    def _topic_info(self, topic, msgtype, role, csv_path, ncols, details=None) -> TopicInfo:
        stamps = [ns for ns, _ in _csv_rows(csv_path, ncols, None, topic)]
        role = role if role in self.roles else None
        return TopicInfo(topic, msgtype, len(stamps), role, stamps[0] if stamps else None,
                         stamps[-1] if stamps else None, dict(details or {}))

    def _camera_info(self, cam: str) -> TopicInfo:
        rows = list(_camera_rows(self.mav0 / cam, None))
        missing = sum(1 for _, f in rows if not f.is_file())
        cal = self._camera_yaml(cam)
        det = {"missing_files": missing, "resolution": cal.get("resolution"), "encoding": "mono8"}
        return TopicInfo(cam, "euroc/image png", len(rows), "camera" if "camera" in self.roles else None,
                         rows[0][0] if rows else None, rows[-1][0] if rows else None, det)

    def _camera_yaml(self, cam: str) -> dict:
        return _read_yaml(self.mav0 / cam / "sensor.yaml")

    def calibration(self) -> dict:
        """Canonical keys (T_IC and camera from the first selected camera, imu noise, topics,
        gravity) plus "cameras": {name: {T_BS, T_IC, intrinsics, distortion_model,
        distortion_coefficients, resolution, rate_hz}}. Matrices are nested lists of floats."""
        cal: dict = {"gravity_m_s2": GRAVITY_M_S2}
        imu = {}
        for ours, theirs in (("gyro_noise_density", "gyroscope_noise_density"),
                             ("accel_noise_density", "accelerometer_noise_density"),
                             ("gyro_random_walk", "gyroscope_random_walk"),
                             ("accel_random_walk", "accelerometer_random_walk"), ("rate_hz", "rate_hz")):
            if isinstance(self._imu_yaml.get(theirs), (int, float)):
                imu[ours] = float(self._imu_yaml[theirs])
        if imu:
            cal["imu"] = imu
        cams = {}
        for cam in self.camera_names:
            c = self._camera_calibration(cam)
            if c:
                cams[cam] = c
        if cams:
            cal["cameras"] = cams
            first = cams[self.camera_names[0]] if self.camera_names[0] in cams else next(iter(cams.values()))
            if "T_IC" in first:
                cal["T_IC"] = first["T_IC"]
            if "intrinsics" in first and "resolution" in first:
                cal["camera"] = {"model": first.get("model", "pinhole"),
                                 "distortion_model": first.get("distortion_model", "radtan"),
                                 "width": int(first["resolution"][0]), "height": int(first["resolution"][1]),
                                 "intrinsics": list(first["intrinsics"]),
                                 "distortion": list(first.get("distortion_coefficients", [0.0] * 4))}
        topics = {"imu": IMU_TOPIC}
        if self.camera_names:
            topics["camera"] = self.camera_names[0]
        if self._gt_csv.is_file():
            topics["ground_truth"] = GT_TOPIC
        cal["topics"] = topics
        return cal

    def _camera_calibration(self, cam: str) -> dict:
        y = self._camera_yaml(cam)
        out: dict = {}
        T_BS = _matrix44(y.get("T_BS"))
        if T_BS is not None:
            out["T_BS"] = T_BS.tolist()
            T_IC = T_BS if self._T_BI is None else np.linalg.inv(self._T_BI) @ T_BS
            out["T_IC"] = T_IC.tolist()
        if isinstance(y.get("intrinsics"), list) and len(y["intrinsics"]) == 4:
            out["intrinsics"] = [float(v) for v in y["intrinsics"]]
        if y.get("camera_model"):
            out["model"] = str(y["camera_model"])
        if y.get("distortion_model"):
            raw = str(y["distortion_model"])
            out["distortion_model"] = _DISTORTION.get(raw, raw)
        if isinstance(y.get("distortion_coefficients"), list):
            out["distortion_coefficients"] = [float(v) for v in y["distortion_coefficients"]]
        if isinstance(y.get("resolution"), list) and len(y["resolution"]) == 2:
            out["resolution"] = [int(v) for v in y["resolution"]]
        if isinstance(y.get("rate_hz"), (int, float)):
            out["rate_hz"] = float(y["rate_hz"])
        return out

    def __iter__(self) -> Iterator[Record]:
        """Selected streams merged in time order (heap merge of lazy per-stream iterators)."""
        rep = self.report
        rep.skipped.clear(), rep.repaired.clear(), rep.warnings.clear(), rep.errors.clear()
        streams = []
        if "imu" in self.roles:
            streams.append(self._imu_records())
        if "camera" in self.roles:
            streams += [self._camera_records(cam) for cam in self.camera_names]
        if "ground_truth" in self.roles and self._gt_csv.is_file():
            streams.append(self._gt_records())
        merged = heapq.merge(*streams, key=lambda r: (r.stamp_ns, _PRIORITY[type(r)]))
        yield from self._window(merged)

    def _window(self, records: Iterator[Record]) -> Iterator[Record]:
        if self._start_s is None and self._end_s is None:
            yield from records
            return
        t0 = None
        for r in records:
            t0 = r.stamp_ns if t0 is None else t0
            t = (r.stamp_ns - t0) * 1e-9
            if self._start_s is not None and t < self._start_s:
                continue
            if self._end_s is not None and t > self._end_s:
                return
            yield r

    def close(self) -> None:
        """Nothing stays open between records (each CSV is closed when its stream ends)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- streams --------------------------------------------------------------------------
    def _accel_scale(self) -> float:
        """1 for m/s^2, g for data in g: forced by io_config.accel_in_g, else detected from the
        median |a| of the first 200 samples (0.5..1.5 -> g)."""
        mode = self.io_config.accel_in_g
        if mode == "g":
            return GRAVITY_M_S2
        if mode == "m_s2":
            return 1.0
        norms = []
        for _, vals in _csv_rows(self.mav0 / "imu0" / "data.csv", 7, None, IMU_TOPIC):
            norms.append(math.sqrt(vals[3] ** 2 + vals[4] ** 2 + vals[5] ** 2))
            if len(norms) >= 200:
                break
        if norms and 0.5 < float(np.median(norms)) < 1.5:
            self.report.warn(f"{IMU_TOPIC}: accelerometer looks like it is in g (median |a| "
                             f"{np.median(norms):.3f}); converting to m/s^2")
            return GRAVITY_M_S2
        return 1.0

    def _imu_records(self) -> Iterator[ImuSample]:
        scale = self._accel_scale()
        checker = _StampChecker(IMU_TOPIC, self.report, self.io_config.max_time_jump_s)
        for ns, v in _csv_rows(self.mav0 / "imu0" / "data.csv", 7, self.report, IMU_TOPIC):
            if checker.ok(ns):
                yield ImuSample(ns, v[0:3], np.asarray(v[3:6]) * scale, IMU_TOPIC)

    def _camera_records(self, cam: str) -> Iterator[CameraFrame]:
        import cv2  # noqa: PLC0415 - only needed when images are read

        checker = _StampChecker(cam, self.report, self.io_config.max_time_jump_s)
        limit = self.io_config.max_message_bytes
        for ns, png in _camera_rows(self.mav0 / cam, self.report):
            if not checker.ok(ns):
                continue
            try:
                size = png.stat().st_size
            except OSError:
                _damage(self.report, cam, "missing_image", f"{png} listed in {cam}/data.csv does not exist")
                continue
            if size > limit:
                _damage(self.report, cam, "oversized_image", f"{png}: {size} bytes > io.max_message_bytes")
                continue
            img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
            if img is None or img.size == 0:
                _damage(self.report, cam, "undecodable_image", f"{png}: not a readable image")
                continue
            yield CameraFrame(ns, img, "mono8", cam)

    def _gt_records(self) -> Iterator[PoseStamped]:
        checker = _StampChecker(GT_TOPIC, self.report, self.io_config.max_time_jump_s)
        T_BI = self._T_BI
        if T_BI is not None and np.linalg.norm(T_BI[:3, 3]) > 0:
            self.report.warn("imu0 T_BS has a lever arm: ground-truth velocities are not lever-arm corrected")
        from ...geometry.so3 import quat_wxyz_to_rot, rot_to_quat_xyzw  # noqa: PLC0415

        for ns, v in _csv_rows(self._gt_csv, (8, 17), self.report, GT_TOPIC):
            q_wxyz = np.asarray(v[3:7])
            if not np.linalg.norm(q_wxyz) > 1e-9:
                _damage(self.report, GT_TOPIC, "malformed_row", f"{self._gt_csv}: zero quaternion at {ns}")
                continue
            if not checker.ok(ns):
                continue
            p, q_xyzw = v[0:3], (v[4], v[5], v[6], v[3])
            if T_BI is not None:                    # T_GI = T_GB T_BI
                R = quat_wxyz_to_rot(q_wxyz)
                p, q_xyzw = np.asarray(p) + R @ T_BI[:3, 3], rot_to_quat_xyzw(R @ T_BI[:3, :3])
            full = len(v) == 16
            yield PoseStamped(ns, p, q_xyzw, v[7:10] if full else None,
                              v[10:13] if full else None, v[13:16] if full else None, GT_TOPIC)


# ---- CSV helpers ----------------------------------------------------------------------------

def _damage(report: DamageReport | None, stream: str, reason: str, detail: str) -> None:
    if report is None:
        return
    report.skip(reason)
    report.skip(f"{stream}:{reason}")
    if report.skipped[f"{stream}:{reason}"] <= MAX_DETAILED:
        report.warn(f"{stream}: skipped ({reason}): {detail}")


def _csv_rows(path: Path, ncols, report: DamageReport | None, stream: str) -> Iterator[tuple[int, list[float]]]:
    """(stamp_ns, values) per well-formed data row; `ncols` is the allowed column count(s) incl.
    the stamp. Comment/blank lines are ignored; malformed rows are skipped and counted."""
    allowed = (ncols,) if isinstance(ncols, int) else tuple(ncols)
    try:
        fh = open(path, "r", encoding="utf-8", errors="replace", newline="")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot open ({exc})") from exc
    with fh:
        for lineno, line in enumerate(fh, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = [x.strip() for x in s.split(",")]
            try:
                if len(parts) not in allowed:
                    raise ValueError(f"{len(parts)} columns, expected {' or '.join(map(str, allowed))}")
                ns = int(parts[0])
                vals = [float(x) for x in parts[1:]]
                if not math.isfinite(sum(vals)):            # any nan/inf (cheap check)
                    raise ValueError("non-finite value")
            except ValueError as exc:
                _damage(report, stream, "malformed_row", f"{path.name} line {lineno}: {exc}")
                continue
            yield ns, vals


def _camera_rows(cam_dir: Path, report: DamageReport | None) -> Iterator[tuple[int, Path]]:
    """(stamp_ns, png path) from camN/data.csv (`timestamp, filename` or just `timestamp`); when
    the CSV is absent, from the PNG names in camN/data/."""
    csv_path, data = cam_dir / "data.csv", cam_dir / "data"
    if not csv_path.is_file():
        if report is not None:
            report.warn(f"{cam_dir.name}: no data.csv; using the PNG file names in {data}")
        names = sorted(p for p in data.glob("*.png") if p.stem.isdigit()) if data.is_dir() else []
        for p in sorted(names, key=lambda p: int(p.stem)):
            yield int(p.stem), p
        return
    with open(csv_path, "r", encoding="utf-8", errors="replace", newline="") as fh:
        for lineno, line in enumerate(fh, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = [x.strip() for x in s.split(",")]
            try:
                if len(parts) not in (1, 2):
                    raise ValueError(f"{len(parts)} columns, expected 2")
                ns = int(parts[0])
                name = parts[1] if len(parts) == 2 and parts[1] else f"{ns}.png"
                if "/" in name or "\\" in name or name.startswith(".."):
                    raise ValueError(f"file name {name!r} leaves the data folder")
            except ValueError as exc:
                _damage(report, cam_dir.name, "malformed_row", f"data.csv line {lineno}: {exc}")
                continue
            yield ns, data / name


class _StampChecker:
    """Per-stream stamp discipline: duplicates and out-of-order stamps are skipped and counted;
    forward jumps over `max_jump_s` are counted and warned about."""

    def __init__(self, stream: str, report: DamageReport, max_jump_s: float):
        self.stream, self.report, self.max_jump_ns = stream, report, int(max_jump_s * 1e9)
        self.last: int | None = None

    def ok(self, ns: int) -> bool:
        last = self.last
        if last is not None and ns <= last:
            reason = "duplicate_stamp" if ns == last else "out_of_order"
            _damage(self.report, self.stream, reason, f"stamp {ns} after {last}")
            return False
        if last is not None and self.max_jump_ns > 0 and ns - last > self.max_jump_ns:
            self.report.repair(f"{self.stream}:time_jump")
            if self.report.repaired[f"{self.stream}:time_jump"] <= MAX_DETAILED:
                self.report.warn(f"time jump of {(ns - last) * 1e-9:.3f} s on {self.stream}")
        self.last = ns
        return True


def open_euroc(path, **options) -> EurocSource:
    return EurocSource(path, **options)


def register_source() -> None:
    """Register the EuRoC folder source with the source registry (called by the package)."""
    register("euroc", probe, open_euroc)
