"""Datasets in ASL's folder layout (EuRoC MAV, TUM-VI) as an ImageSource.

Layout read (nothing else is opened; ground truth is zenvio.eval.datasets' business)::

    mav0/<camera>/data.csv      #timestamp [ns],filename
    mav0/<camera>/data/*.png    8-bit grey (16-bit or colour converted), loaded one at a time
    mav0/<camera>/sensor.yaml   pinhole intrinsics, distortion, resolution, T_BS, rate_hz
    mav0/imu0/data.csv          #timestamp [ns],w_x,w_y,w_z [rad s^-1],a_x,a_y,a_z [m s^-2]
    mav0/imu0/sensor.yaml       noise densities (Kalibr units), T_BS, rate_hz

Errors (one line each, naming the file and its line or key): a missing folder or file is a
FileNotFoundError; a malformed csv row, a timestamp not after the previous row's (unsorted
or duplicate), an empty stream or a bad calibration value is a ValueError. Frames the
reader can list but not use are skipped and counted by reason (``skipped``, the keys of
zenvio.sources.base.SKIP_REASONS), logged once per reason. IMU gaps (a step over
GAP_FACTOR x the median period) are not an error: ``gaps`` lists them.
"""
from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from zenvio.protocol.recording import from_ns
from zenvio.sensors import Calibration, ImuData
from zenvio.sources.base import SKIP_CORRUPT, SKIP_MISSING_FILE, SKIP_OUTSIDE_IMU, SKIP_SIZE, Image
from zenvio.sources.calibration import invert, load_yaml, number, read_asl_camera, read_asl_imu, read_kalibr_camera

log = logging.getLogger(__name__)

# An IMU step over this many median periods is a gap (dropped samples): EuRoC / TUM-VI
# jitter stays well below 2 periods, a single dropped sample is 2, so 5 flags real outages only.
GAP_FACTOR = 5.0


def resolve_mav0(path: str | Path) -> Path:
    """The ``mav0`` folder of an ASL dataset: ``path`` itself (named mav0, or holding
    imu0/) or ``path/mav0``. FileNotFoundError naming the path otherwise."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such dataset folder")
    if (path / "mav0").is_dir():
        return path / "mav0"
    if path.name == "mav0" or (path / "imu0").is_dir():
        return path
    raise FileNotFoundError(f"{path}: no mav0/ folder (expected an ASL dataset: mav0/cam0, mav0/imu0)")


def _need(path: Path, what: str = "file") -> Path:
    if not (path.is_file() if what == "file" else path.is_dir()):
        raise FileNotFoundError(f"{path}: no such {what}")
    return path


def csv_rows(path: Path, n_cols: int, columns: str, extra_ok: bool = False) -> Iterator[tuple[int, list[str]]]:
    """(line number, fields) of each data row of an ASL CSV: '#' comments and blank lines
    skipped; a row of another width (more is fine with ``extra_ok``, which yields only the
    first n_cols) or with an empty field raises ValueError naming file and line."""
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            fields = [f.strip() for f in s.split(",")]
            if extra_ok:
                fields = fields[:n_cols]
            if len(fields) != n_cols or not all(fields):
                raise ValueError(f"{path}:{lineno}: expected {n_cols} comma-separated columns ({columns}), "
                                 f"got {s[:80]!r}")
            yield lineno, fields


def stamp(field: str, path: Path, lineno: int) -> int:
    """An ASL timestamp field -> int ns; ValueError naming file and line if it is none."""
    try:
        return int(field)
    except ValueError:
        raise ValueError(f"{path}:{lineno}: timestamp {field[:40]!r} is not an integer of nanoseconds") from None


def _check_increasing(t_ns: list[int], lines: list[int], path: Path) -> None:
    a = np.asarray(t_ns, dtype=np.int64)
    bad = np.flatnonzero(np.diff(a) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        what = "repeats" if a[i] == a[i - 1] else "is before"
        raise ValueError(f"{path}:{lines[i]}: timestamp {t_ns[i]} {what} line {lines[i - 1]}'s {t_ns[i - 1]} "
                         f"(rows must be sorted by strictly increasing time)")


def read_camera_csv(path: Path) -> tuple[np.ndarray, list[str]]:
    """A camera ``data.csv`` -> (t_ns (M,) int64, file names relative to data/)."""
    t_ns, names, lines = [], [], []
    for lineno, (ts, name) in csv_rows(path, 2, "timestamp [ns], filename"):
        t_ns.append(stamp(ts, path, lineno))
        names.append(name)
        lines.append(lineno)
    if not t_ns:
        raise ValueError(f"{path}: no frames (empty file or only comments)")
    _check_increasing(t_ns, lines, path)
    return np.asarray(t_ns, dtype=np.int64), names


def read_imu_csv(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An IMU ``data.csv`` -> (t_ns (N,) int64, gyro (N, 3) rad/s, accel (N, 3) m/s^2)."""
    t_ns, vals, lines = [], [], []
    for lineno, fields in csv_rows(path, 7, "timestamp [ns], w_x, w_y, w_z, a_x, a_y, a_z"):
        t_ns.append(stamp(fields[0], path, lineno))
        try:
            v = [float(f) for f in fields[1:]]
        except ValueError:
            raise ValueError(f"{path}:{lineno}: non-numeric value in {','.join(fields)[:80]!r}") from None
        if not all(np.isfinite(v)):
            raise ValueError(f"{path}:{lineno}: non-finite value (nan/inf)")
        vals.append(v)
        lines.append(lineno)
    if len(t_ns) < 2:
        raise ValueError(f"{path}: {len(t_ns)} IMU samples, need at least 2")
    _check_increasing(t_ns, lines, path)
    a = np.asarray(vals, dtype=float)
    return np.asarray(t_ns, dtype=np.int64), np.ascontiguousarray(a[:, :3]), np.ascontiguousarray(a[:, 3:])


def _median_rate(t_ns: np.ndarray) -> float | None:
    return 1e9 / float(np.median(np.diff(t_ns))) if len(t_ns) > 1 else None


def _to_grey(img: np.ndarray | None) -> np.ndarray | None:
    """(H, W) uint8 from a decoded image (grey, BGR, BGRA; 8 or 16 bit), None if none of those."""
    if img is None or img.size == 0 or img.dtype not in (np.uint8, np.uint16):
        return None
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    elif img.ndim != 2:
        return None
    if img.dtype == np.uint16:
        # 16-bit grey (TUM-VI's *_16 exports): keep the top 8 bits, as ROS mono16 -> mono8.
        img = (img >> 8).astype(np.uint8)
    return np.ascontiguousarray(img)


class AslSource:
    """One camera and the IMU of an ASL dataset folder (an ImageSource, zenvio.sources.base).

    name, calibration, t0_ns, imu (t s since t0_ns), skipped: as ImageSource.
    camera: the camera folder's name. mav0: the dataset's mav0 folder.
    frame_t_ns (M,) int64: every row of the camera's data.csv (M >= the images yielded).
    imu_t_ns (N,) int64: the IMU stamps. gaps: [(t_before, t_after) s since t0] for every
    IMU step over GAP_FACTOR x the median period (counted, not an error).
    ``skipped`` restarts at each ``images()`` pass and counts that pass's skips.
    """

    def __init__(self, mav0: Path, camera: str, calibration: Calibration, frame_t_ns: np.ndarray,
                 frame_files: list[Path], imu_t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray):
        self.mav0 = mav0
        self.camera = camera
        self.name = f"ASL folder {mav0.parent} ({camera})"
        self.calibration = calibration
        self.frame_t_ns = frame_t_ns
        self._files = frame_files
        self.imu_t_ns = imu_t_ns
        self.t0_ns = int(min(frame_t_ns[0], imu_t_ns[0]))
        self.imu = ImuData(from_ns(imu_t_ns, self.t0_ns), gyro, accel)  # as a recording reads them back
        dt = np.diff(imu_t_ns)
        big = np.flatnonzero(dt > GAP_FACTOR * np.median(dt))
        self.gaps: list[tuple[float, float]] = [(float(self.imu.t[i]), float(self.imu.t[i + 1])) for i in big]
        if self.gaps:
            log.warning("%s: %d IMU gap(s) over %g x the median period, the first at t = %.3f s",
                        self.name, len(self.gaps), GAP_FACTOR, self.gaps[0][0])
        self.skipped: dict[str, int] = {}
        self._logged: set[str] = set()

    def __len__(self) -> int:
        return len(self.frame_t_ns)

    def _skip(self, reason: str, what: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1
        if reason not in self._logged:  # once per reason: a long dataset may skip thousands
            self._logged.add(reason)
            log.warning("%s: skipping %s (%s; further ones counted, not logged)", self.name, what, reason)

    def images(self) -> Iterator[Image]:
        """The usable images in time order, read lazily one at a time."""
        self.skipped.clear()
        cam = self.calibration.camera
        # A frame needs IMU on both sides of it, on the IMU's clock: t_imu = t_cam + offset.
        offset_ns = round(self.calibration.time_offset_s * 1e9)
        lo, hi = int(self.imu_t_ns[0]), int(self.imu_t_ns[-1])
        for t_ns, path in zip(self.frame_t_ns.tolist(), self._files):
            if not lo <= t_ns + offset_ns <= hi:
                self._skip(SKIP_OUTSIDE_IMU, f"{path.name}: t = {t_ns} ns outside the IMU's {lo}..{hi} ns")
                continue
            if not path.is_file():
                self._skip(SKIP_MISSING_FILE, f"{path}: listed in data.csv, no such file")
                continue
            try:
                img = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
            except (cv2.error, OSError, ValueError):
                img = None
            grey = _to_grey(img)
            if grey is None:
                self._skip(SKIP_CORRUPT, f"{path}: not a readable image")
                continue
            if grey.shape != (cam.height, cam.width):
                self._skip(SKIP_SIZE, f"{path}: {grey.shape[1]}x{grey.shape[0]}, the calibration's "
                                      f"{cam.width}x{cam.height}")
                continue
            yield Image(float(from_ns(t_ns, self.t0_ns)), t_ns, grey)


def open_asl(path: str | Path, camera: str = "cam0", calibration: str | Path | None = None) -> AslSource:
    """Open one camera and the IMU of an ASL dataset (EuRoC, TUM-VI) as an ImageSource.

    path: the dataset root (holding mav0/) or mav0 itself. camera: the camera folder
    ("cam0", "cam1"). calibration: a Kalibr camchain-imucam YAML whose ``camera`` section
    (intrinsics, distortion, resolution, T_cam_imu, timeshift_cam_imu) replaces the camera's
    sensor.yaml model and extrinsics; the camera's sensor.yaml is then optional (its rate_hz
    is used if present).

    Calibration: R_CtoI, p_CinI from T_ItoB^-1 T_CtoB (the sensor.yaml T_BS of the IMU and
    the camera), or T_ItoC^-1 (Kalibr). time_offset_s = Kalibr's timeshift_cam_imu (both
    are t_imu = t_cam + shift), else 0. Rates: the sensor.yaml rate_hz, else the data's
    median rate. pixel_sigma 1 px, gravity 9.81 m/s^2.
    """
    mav0 = resolve_mav0(path)
    cam_dir = _need(mav0 / camera, "folder")
    imu_dir = _need(mav0 / "imu0", "folder")
    cam_csv = _need(cam_dir / "data.csv")
    imu_csv = _need(imu_dir / "data.csv")
    imu_cal = read_asl_imu(_need(imu_dir / "sensor.yaml"))
    if calibration is None:
        cam_cal = read_asl_camera(_need(cam_dir / "sensor.yaml"))
        model, cam_rate, offset = cam_cal.model, cam_cal.rate_hz, 0.0
        T_CtoI = invert(imu_cal.T_ItoB) @ cam_cal.T_CtoB
    else:
        kal = read_kalibr_camera(Path(calibration), camera)
        model, offset = kal.model, kal.timeshift_s
        T_CtoI = invert(kal.T_ItoC)
        cam_yaml = cam_dir / "sensor.yaml"
        cam_rate = None
        if cam_yaml.is_file():
            doc = load_yaml(cam_yaml)
            cam_rate = number(doc, "rate_hz", cam_yaml) if "rate_hz" in doc else None
    _need(cam_dir / "data", "folder")
    frame_t_ns, names = read_camera_csv(cam_csv)
    imu_t_ns, gyro, accel = read_imu_csv(imu_csv)
    calib = Calibration(
        camera=model, R_CtoI=T_CtoI[:3, :3].copy(), p_CinI=T_CtoI[:3, 3].copy(), imu_noise=imu_cal.noise,
        pixel_sigma=1.0,
        imu_rate_hz=imu_cal.rate_hz or _median_rate(imu_t_ns),
        camera_rate_hz=cam_rate or _median_rate(frame_t_ns) or Calibration.camera_rate_hz,
        time_offset_s=offset, gravity_mps2=9.81)
    return AslSource(mav0, camera, calib, frame_t_ns, [cam_dir / "data" / n for n in names],
                     imu_t_ns, gyro, accel)
