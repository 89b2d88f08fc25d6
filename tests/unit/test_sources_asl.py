"""zenvio.sources.asl: EuRoC / TUM-VI ASL folders as an ImageSource, on the real micro slice
(tests/data/euroc_micro_v1_01) and on copies of it broken one way at a time."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.unit.test_truth_isolation import _violations
from zenvio.sources import asl
from zenvio.sources.asl import GAP_FACTOR, open_asl
from zenvio.sources.base import ImageSource
from zenvio.sources.calibration import invert, read_kalibr_camera

REPO = Path(__file__).resolve().parents[2]
MICRO = REPO / "tests" / "data" / "euroc_micro_v1_01"
TUM_VI_KALIBR = REPO / "tests" / "data" / "calibration" / "tum_vi_kalibr_imucam_chain.yaml"
T0 = 1403715273262142976  # the first cam0 and IMU stamp of the slice
CAM0_T_BS = np.array([[0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
                      [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
                      [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
                      [0.0, 0.0, 0.0, 1.0]])


@pytest.fixture()
def copy(tmp_path) -> Path:
    """A writable copy of the micro slice (dataset root)."""
    dst = tmp_path / "euroc"
    shutil.copytree(MICRO, dst)
    return dst


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _write_lines(path: Path, lines: list[str]) -> None:
    path.write_text("\n".join(lines) + "\n")


def _yaml_replace(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


# --- the real slice ------------------------------------------------------------------------

def test_cam0_of_the_micro_slice():
    src = open_asl(MICRO)
    assert isinstance(src, ImageSource)
    assert "euroc_micro_v1_01" in src.name and "cam0" in src.name
    assert src.t0_ns == T0
    c = src.calibration
    cam = c.camera
    assert (cam.width, cam.height, cam.model) == (752, 480, "radtan")
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (458.654, 457.296, 367.215, 248.375)
    assert cam.distortion == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
    # EuRoC's body frame is the IMU (T_BS of imu0 = I): T_CtoI is the camera's T_BS.
    np.testing.assert_allclose(c.R_CtoI, CAM0_T_BS[:3, :3], atol=1e-9)
    np.testing.assert_allclose(c.p_CinI, CAM0_T_BS[:3, 3], atol=1e-12)
    np.testing.assert_allclose(c.R_CtoI.T @ c.R_CtoI, np.eye(3), atol=1e-12)
    assert (c.camera_rate_hz, c.imu_rate_hz, c.time_offset_s, c.pixel_sigma, c.gravity_mps2) == (20, 200, 0, 1, 9.81)
    n = c.imu_noise
    assert (n.gyro_white, n.gyro_walk, n.accel_white, n.accel_walk) == (1.6968e-04, 1.9393e-05, 2.0e-3, 3.0e-3)

    assert len(src.imu) == 1201 and src.imu.gyro.shape == src.imu.accel.shape == (1201, 3)
    assert src.imu.t[0] == 0.0 and np.all(np.diff(src.imu.t) > 0)
    np.testing.assert_allclose(src.imu.t[-1], (1403715279262142976 - T0) * 1e-9)
    np.testing.assert_allclose(src.imu.accel[0], [9.0874956666666655, 0.13075533333333333, -3.6938381666666662])
    assert src.gaps == []

    images = list(src.images())
    stamps = [int(line.split(",")[0]) for line in _lines(MICRO / "mav0/cam0/data.csv")[1:]]
    assert [im.t_ns for im in images] == stamps
    np.testing.assert_allclose([im.t for im in images], (np.array(stamps) - T0) * 1e-9)
    for im in images:
        assert im.image.shape == (480, 752) and im.image.dtype == np.uint8
    assert src.skipped == {}
    ref = cv2.imread(str(MICRO / "mav0/cam0/data" / f"{stamps[2]}.png"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(images[2].image, ref)


def test_mav0_itself_is_accepted():
    assert open_asl(MICRO / "mav0").t0_ns == T0


def test_cam1_skips_and_counts_the_listed_frame_without_a_file():
    src = open_asl(MICRO, camera="cam1")
    assert len(src) == 4
    images = list(src.images())
    assert len(images) == 3
    assert src.skipped == {"missing_file": 1}
    list(src.images())  # a second pass counts again from zero
    assert src.skipped == {"missing_file": 1}
    assert src.calibration.camera.fx == 457.587


def test_images_are_read_lazily_one_at_a_time(monkeypatch):
    calls = []
    real = cv2.imdecode
    monkeypatch.setattr(asl.cv2, "imdecode", lambda *a: calls.append(1) or real(*a))
    it = open_asl(MICRO).images()
    assert calls == []
    next(it)
    assert len(calls) == 1
    next(it)
    assert len(calls) == 2


def test_extrinsics_compose_the_imu_and_camera_body_poses(copy):
    # A non-identity IMU T_BS: T_CtoI = T_ItoB^-1 T_CtoB.
    R_ItoB = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T_ItoB = np.eye(4)
    T_ItoB[:3, :3], T_ItoB[:3, 3] = R_ItoB, [0.1, -0.2, 0.3]
    data = ", ".join(repr(float(x)) for x in T_ItoB.reshape(-1))
    text = (copy / "mav0/imu0/sensor.yaml").read_text()
    start = text.index("  data: [1.0")
    end = text.index("]", start) + 1
    (copy / "mav0/imu0/sensor.yaml").write_text(text[:start] + f"  data: [{data}]" + text[end:])
    c = open_asl(copy).calibration
    T = np.linalg.inv(T_ItoB) @ CAM0_T_BS
    np.testing.assert_allclose(c.R_CtoI, T[:3, :3], atol=1e-9)
    np.testing.assert_allclose(c.p_CinI, T[:3, 3], atol=1e-12)


# --- Kalibr override -------------------------------------------------------------------------

def test_kalibr_calibration_overrides_the_camera_model_and_extrinsics(copy):
    src = open_asl(copy, calibration=TUM_VI_KALIBR)
    cam = src.calibration.camera
    assert (cam.width, cam.height, cam.model) == (512, 512, "equidistant")
    assert cam.fx == 190.97847715128717 and cam.distortion[0] == 0.0034823894022493434
    T_ItoC = np.array([[-0.9995250378696743, 0.029615343885863205, -0.008522328211654736, 0.04727988224914392],
                       [0.0075019185074052044, -0.03439736061393144, -0.9993800792498829, -0.047443232143367084],
                       [-0.02989013031643309, -0.998969345370175, 0.03415885127385616, -0.0681999605066297]])
    np.testing.assert_allclose(src.calibration.R_CtoI, T_ItoC[:, :3].T, atol=1e-9)
    np.testing.assert_allclose(src.calibration.p_CinI, -T_ItoC[:, :3].T @ T_ItoC[:, 3], atol=1e-9)
    assert src.calibration.time_offset_s == 0.0 and src.calibration.camera_rate_hz == 20
    # EuRoC's 752x480 frames are not the 512x512 the calibration describes.
    assert list(src.images()) == []
    assert src.skipped == {"size": 6}


def _kalibr_for_the_slice(path: Path, timeshift: float | None) -> Path:
    """The micro slice's cam0 written as a Kalibr camchain-imucam file."""
    T_ItoC = invert(CAM0_T_BS)
    rows = "\n".join(f"    - [{', '.join(repr(float(x)) for x in r)}]" for r in T_ItoC)
    shift = "" if timeshift is None else f"  timeshift_cam_imu: {timeshift!r}\n"
    path.write_text("%YAML:1.0\ncam0:\n  T_cam_imu:\n" + rows + "\n  camera_model: pinhole\n"
                    "  distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]\n"
                    "  distortion_model: radtan\n  intrinsics: [458.654, 457.296, 367.215, 248.375]\n"
                    "  resolution: [752, 480]\n" + shift)
    return path


def test_kalibr_timeshift_is_the_time_offset_and_the_camera_yaml_is_optional(copy, tmp_path):
    (copy / "mav0/cam0/sensor.yaml").unlink()
    src = open_asl(copy, calibration=_kalibr_for_the_slice(tmp_path / "chain.yaml", 0.004))
    # Kalibr: t_imu = t_cam + timeshift_cam_imu; zenvio: t_imu = t_camera + time_offset_s.
    assert src.calibration.time_offset_s == 0.004
    np.testing.assert_allclose(src.calibration.R_CtoI, CAM0_T_BS[:3, :3], atol=1e-9)
    np.testing.assert_allclose(src.calibration.p_CinI, CAM0_T_BS[:3, 3], atol=1e-9)
    assert src.calibration.camera_rate_hz == pytest.approx(20.0, rel=1e-5)  # the data's median rate
    assert len(list(src.images())) == 6


def test_a_time_offset_moves_frames_out_of_the_imu(copy, tmp_path):
    # The first frame and the first IMU sample share a stamp: a negative shift puts that
    # frame before the IMU on the IMU's clock.
    src = open_asl(copy, calibration=_kalibr_for_the_slice(tmp_path / "chain.yaml", -0.001))
    assert next(im.t_ns for im in src.images()) != T0
    assert src.skipped == {"outside_imu": 1}


@pytest.mark.parametrize("key, value, match", [
    ("camera_model", "omni", r"chain.yaml: cam0.camera_model: 'omni' is not supported"),
    ("distortion_model", "fov", r"chain.yaml: cam0.distortion_model: 'fov'"),
    ("intrinsics", "[1.0, 2.0]", r"chain.yaml: cam0.intrinsics: expected 4 numbers, got 2"),
    ("timeshift_cam_imu", "soon", r"chain.yaml: cam0.timeshift_cam_imu: expected a number"),
])
def test_bad_kalibr_values_name_the_file_and_key(copy, tmp_path, key, value, match):
    path = _kalibr_for_the_slice(tmp_path / "chain.yaml", 0.0)
    lines = [f"  {key}: {value}" if line.startswith(f"  {key}:") else line for line in _lines(path)]
    _write_lines(path, lines)
    with pytest.raises(ValueError, match=match):
        open_asl(copy, calibration=path)


def test_kalibr_errors_name_the_file_and_key(copy, tmp_path):
    with pytest.raises(ValueError, match=r"tum_vi_kalibr_imucam_chain.yaml: missing key 'cam2'"):
        read_kalibr_camera(TUM_VI_KALIBR, "cam2")
    path = _kalibr_for_the_slice(tmp_path / "chain.yaml", None)
    _write_lines(path, [line for line in _lines(path) if "intrinsics" not in line])
    with pytest.raises(ValueError, match=r"chain.yaml: missing key 'cam0.intrinsics'"):
        open_asl(copy, calibration=path)
    bad = _kalibr_for_the_slice(tmp_path / "rot.yaml", None)
    _yaml_replace(bad, "    - [0.0, 0.0, 0.0, 1.0]", "    - [0.0, 0.0, 0.0, 2.0]")
    with pytest.raises(ValueError, match=r"rot.yaml: cam0.T_cam_imu: last row"):
        open_asl(copy, calibration=bad)
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        open_asl(copy, calibration=tmp_path / "nope.yaml")


# --- missing parts -------------------------------------------------------------------------

@pytest.mark.parametrize("remove", ["mav0", "mav0/cam0", "mav0/cam0/data.csv", "mav0/cam0/sensor.yaml",
                                    "mav0/cam0/data", "mav0/imu0", "mav0/imu0/data.csv", "mav0/imu0/sensor.yaml"])
def test_a_missing_folder_part_names_the_path(copy, remove):
    target = copy / remove
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    with pytest.raises(FileNotFoundError, match=remove.replace("mav0/", "") if remove != "mav0" else "no mav0"):
        open_asl(copy)


def test_a_missing_dataset_folder_or_camera_names_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        open_asl(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="cam7"):
        open_asl(MICRO, camera="cam7")


# --- bad csv --------------------------------------------------------------------------------

@pytest.mark.parametrize("csv", ["cam0", "imu0"])
@pytest.mark.parametrize("kind", ["unsorted", "duplicate"])
def test_unsorted_or_duplicate_timestamps_name_the_file_and_line(copy, csv, kind):
    path = copy / "mav0" / csv / "data.csv"
    lines = _lines(path)
    # lines[0] is the header: data row k sits on file line k + 1.
    lines[4] = lines[3] if kind == "duplicate" else lines[1]
    _write_lines(path, lines)
    with pytest.raises(ValueError, match=rf"{csv}/data.csv:5: timestamp \d+ (repeats|is before) line 4's"):
        open_asl(copy)


@pytest.mark.parametrize("csv, row, match", [
    ("cam0", "1403715273412143104", r"cam0/data.csv:5: expected 2 comma-separated columns"),
    ("cam0", "1403715273412143104,", r"cam0/data.csv:5: expected 2"),
    ("cam0", "14037152734.5,1403715273412143104.png", r"cam0/data.csv:5: timestamp '14037152734.5' is not an integer"),
    ("imu0", "1403715273282142976,0,0,0,9.8,0", r"imu0/data.csv:5: expected 7 comma-separated columns"),
    ("imu0", "1403715273282142976,0,0,x,9.8,0,0", r"imu0/data.csv:5: non-numeric value"),
    ("imu0", "1403715273282142976,0,0,nan,9.8,0,0", r"imu0/data.csv:5: non-finite value"),
])
def test_malformed_rows_name_the_file_and_line(copy, csv, row, match):
    path = copy / "mav0" / csv / "data.csv"
    lines = _lines(path)
    lines[4] = row
    _write_lines(path, lines)
    with pytest.raises(ValueError, match=match):
        open_asl(copy)


def test_an_empty_stream_is_an_error(copy):
    _write_lines(copy / "mav0/cam0/data.csv", ["#timestamp [ns],filename"])
    with pytest.raises(ValueError, match=r"cam0/data.csv: no frames"):
        open_asl(copy)
    _write_lines(copy / "mav0/cam0/data.csv", _lines(MICRO / "mav0/cam0/data.csv"))
    _write_lines(copy / "mav0/imu0/data.csv", _lines(MICRO / "mav0/imu0/data.csv")[:2])
    with pytest.raises(ValueError, match=r"imu0/data.csv: 1 IMU samples, need at least 2"):
        open_asl(copy)


# --- bad sensor.yaml ------------------------------------------------------------------------

@pytest.mark.parametrize("sensor, old, new, match", [
    ("cam0", "intrinsics: [458.654", "intrinsix: [458.654", r"cam0/sensor.yaml: missing key 'intrinsics'"),
    ("cam0", "camera_model: pinhole", "camera_model: omni", r"cam0/sensor.yaml: camera_model: 'omni' is not supported"),
    ("cam0", "distortion_model: radial-tangential", "distortion_model: fov", r"distortion_model: 'fov'"),
    ("cam0", "resolution: [752, 480]", "resolution: [752]", r"resolution: expected 2 numbers"),
    ("cam0", "0.0, 0.0, 0.0, 1.0]", "0.0, 0.0, 1.0]", r"cam0/sensor.yaml: T_BS: expected 16 numbers, got 15"),
    ("cam0", "rate_hz: 20", "rate_hz: [20", r"cam0/sensor.yaml: not valid YAML"),
    ("imu0", "gyroscope_random_walk: 1.9393e-05", "gyroscope_random_walk: -1",
     r"imu0/sensor.yaml: gyroscope_random_walk: expected a positive finite number"),
    ("imu0", "accelerometer_noise_density", "accel_noise_density", r"missing key 'accelerometer_noise_density'"),
    ("imu0", "T_BS:", "T_XY:", r"imu0/sensor.yaml: missing key 'T_BS'"),
    ("imu0", "  data: [1.0", "  dta: [1.0", r"imu0/sensor.yaml: missing key 'T_BS.data'"),
    ("imu0", "  data: [1.0, 0.0", "  data: [2.0, 0.0", r"imu0/sensor.yaml: T_BS: the rotation block is not a rotation"),
])
def test_bad_sensor_yaml_names_the_file_and_key(copy, sensor, old, new, match):
    _yaml_replace(copy / "mav0" / sensor / "sensor.yaml", old, new)
    with pytest.raises(ValueError, match=match):
        open_asl(copy)


def test_the_opencv_yaml_header_and_matrix_tag_are_read(copy):
    path = copy / "mav0/cam0/sensor.yaml"
    assert path.read_text().startswith("%YAML:1.0")
    text = path.read_text().replace("T_BS:\n", "T_BS: !!opencv-matrix\n")
    path.write_text(text)
    np.testing.assert_allclose(open_asl(copy).calibration.R_CtoI, CAM0_T_BS[:3, :3], atol=1e-9)


# --- frames skipped -------------------------------------------------------------------------

def _frame(copy: Path, k: int) -> Path:
    return sorted((copy / "mav0/cam0/data").glob("*.png"))[k]


@pytest.mark.parametrize("content", [b"", b"\x89PNG\r\n\x1a\n not really a png", b"GIF89a" + bytes(100)])
def test_a_corrupt_image_is_skipped(copy, content):
    _frame(copy, 3).write_bytes(content)
    src = open_asl(copy)
    images = list(src.images())
    assert len(images) == 5 and src.skipped == {"corrupt": 1}
    assert _frame(copy, 3).stem not in [str(im.t_ns) for im in images]


def test_an_image_of_another_size_is_skipped(copy):
    img = cv2.imread(str(_frame(copy, 1)), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(_frame(copy, 1)), img[:, :700])
    src = open_asl(copy)
    assert len(list(src.images())) == 5 and src.skipped == {"size": 1}


def test_colour_and_16_bit_images_become_grey_uint8(copy):
    grey = cv2.imread(str(_frame(copy, 0)), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(_frame(copy, 0)), cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
    cv2.imwrite(str(_frame(copy, 1)), grey.astype(np.uint16) * 257)
    images = list(open_asl(copy).images())
    assert len(images) == 6
    for im in images[:2]:
        assert im.image.dtype == np.uint8 and im.image.shape == (480, 752)
    assert np.abs(images[0].image.astype(int) - grey).max() <= 1  # BGR -> grey rounding
    np.testing.assert_array_equal(images[1].image, grey)  # (g * 257) >> 8 == g


def test_frames_outside_the_imu_are_skipped(copy):
    path = copy / "mav0/imu0/data.csv"
    lines = _lines(path)
    t = np.array([int(line.split(",")[0]) for line in lines[1:]])
    keep = (t >= T0 + 70_000_000) & (t <= T0 + 180_000_000)  # covers the frames at 0.10 and 0.15 s
    _write_lines(path, [lines[0]] + [line for line, k in zip(lines[1:], keep) if k])
    src = open_asl(copy)
    assert src.t0_ns == T0  # the first camera stamp, earlier than the IMU's
    assert src.imu.t[0] == pytest.approx(0.07, abs=0.006)
    images = list(src.images())
    np.testing.assert_allclose([im.t for im in images], [0.1, 0.150000128])
    assert src.skipped == {"outside_imu": 4}


def test_imu_gaps_are_counted_not_an_error(copy):
    path = copy / "mav0/imu0/data.csv"
    lines = _lines(path)
    t = [int(line.split(",")[0]) for line in lines[1:]]
    # rows 300..319 gone: a 0.105 s step (21 periods); rows 600, 601 gone: 3 periods, not a gap
    drop = set(range(300, 320)) | {600, 601}
    _write_lines(path, [lines[0]] + [line for i, line in enumerate(lines[1:]) if i not in drop])
    src = open_asl(copy)
    assert len(src.imu) == 1201 - 22
    assert len(src.gaps) == 1
    (a, b), = src.gaps
    assert a == pytest.approx((t[299] - T0) * 1e-9) and b == pytest.approx((t[320] - T0) * 1e-9)
    assert b - a > GAP_FACTOR * 0.005
    assert len(list(src.images())) == 6


# --- ground truth stays out -----------------------------------------------------------------

def test_the_reader_never_opens_ground_truth(copy):
    for folder in ("mocap0", "state_groundtruth_estimate0"):
        (copy / "mav0" / folder).mkdir()
        (copy / "mav0" / folder / "data.csv").write_text("#timestamp\n1,0,0,0,1,0,0,0\n")
    opened: list[str] = []
    recording = [True]

    def hook(event, args):
        if recording[0] and event == "open" and args and isinstance(args[0], (str, bytes, Path)):
            opened.append(str(args[0]))

    sys.addaudithook(hook)  # cannot be removed: `recording` switches it off after the test
    try:
        src = open_asl(copy)
        images = list(src.images())
    finally:
        recording[0] = False
    assert len(images) == 6
    assert any(p.endswith("imu0/data.csv") for p in opened)  # the hook sees the reader's files
    assert not [p for p in opened if "mocap0" in p or "groundtruth" in p]


def test_sources_hold_to_truth_isolation():
    found = []
    for path in sorted((REPO / "sources").rglob("*.py")):
        found += _violations(path)
        text = path.read_text()
        found += [f"{path.name} names {w}" for w in ("mocap0", "state_groundtruth", "zenvio.sim") if w in text]
    assert not found, found
