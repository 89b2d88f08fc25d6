"""MCAP image sources (zenvio.sources.mcap_bag): the real EuRoC slice written as a ROS 2 bag and
as a Foxglove recording, with the well-kept writers (mcap_ros2, mcap_protobuf), gives the
folder run's tracks and IMU; topic selection, calibration and bad input."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer
from scipy.spatial.transform import Rotation

from zenvio.agent.dataset_sensors import DatasetOptions, dataset_sensors
from zenvio.cli.main import main
from zenvio.sources.asl import open_asl, read_camera_csv, read_imu_csv
from zenvio.sources.calibration import load_yaml
from zenvio.sources.mcap_bag import open_mcap

DATA = Path(__file__).resolve().parents[1] / "data" / "euroc_micro_v1_01"
MAV0 = DATA / "mav0"

SEP = "=" * 80 + "\n"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
VEC3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
QUAT = "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
IMAGE_DEF = ("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
             "uint32 step\nuint8[] data\n" + SEP + HEADER + SEP + TIME)
IMU_DEF = ("std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n"
           "geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n"
           "geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n"
           + SEP + HEADER + SEP + TIME + SEP + QUAT + SEP + VEC3)
CAMINFO_DEF = ("std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
               "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
               "sensor_msgs/RegionOfInterest roi\n" + SEP + HEADER + SEP + TIME + SEP
               + "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\n"
                 "uint32 width\nbool do_rectify\n")
TF_DEF = ("geometry_msgs/TransformStamped[] transforms\n" + SEP
          + "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
            "geometry_msgs/Transform transform\n" + SEP + HEADER + SEP + TIME + SEP
          + "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n"
          + SEP + VEC3 + SEP + QUAT)


def _header(t_ns: int, frame: str) -> dict:
    return {"stamp": {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}, "frame_id": frame}


def _euroc():
    """(frame stamps, grey images, imu t_ns, gyro, accel) of the slice's cam0 and imu0."""
    t_cam, names = read_camera_csv(MAV0 / "cam0" / "data.csv")
    imgs = [cv2.imread(str(MAV0 / "cam0" / "data" / n), cv2.IMREAD_GRAYSCALE) for n in names]
    return t_cam, imgs, *read_imu_csv(MAV0 / "imu0" / "data.csv")


def _imu_msg(t_ns, g, a) -> dict:
    z9 = [0.0] * 9
    return {"header": _header(int(t_ns), "imu0"), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            "orientation_covariance": [-1.0] + z9[1:], "angular_velocity": dict(zip("xyz", map(float, g))),
            "angular_velocity_covariance": z9, "linear_acceleration": dict(zip("xyz", map(float, a))),
            "linear_acceleration_covariance": z9}


def write_ros2(path: Path, *, imu: bool = True, image_topics=("/cam0/image_raw",), frame_order=None,
               encoding: str = "mono8", extra_imu_topic: str | None = None, camera_info: bool = False,
               tf: bool = False) -> Path:
    """The slice as a ROS 2 bag: sensor_msgs/Image on image_topics, sensor_msgs/Imu on /imu0."""
    t_cam, imgs, t_imu, gyro, accel = _euroc()
    order = list(range(len(t_cam))) if frame_order is None else frame_order
    with path.open("wb") as fh:
        w = Ros2Writer(fh)
        s_img = w.register_msgdef("sensor_msgs/msg/Image", IMAGE_DEF)
        s_imu = w.register_msgdef("sensor_msgs/msg/Imu", IMU_DEF)
        if camera_info:
            cam = load_yaml(MAV0 / "cam0" / "sensor.yaml")
            fu, fv, cu, cv = cam["intrinsics"]
            s_info = w.register_msgdef("sensor_msgs/msg/CameraInfo", CAMINFO_DEF)
            w.write_message("/cam0/camera_info", s_info, {
                "header": _header(int(t_cam[0]), "cam0"), "height": 480, "width": 752,
                "distortion_model": "plumb_bob", "d": list(cam["distortion_coefficients"]) + [0.0],
                "k": [fu, 0.0, cu, 0.0, fv, cv, 0.0, 0.0, 1.0], "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                "p": [fu, 0.0, cu, 0.0, 0.0, fv, cv, 0.0, 0.0, 0.0, 1.0, 0.0], "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}},
                log_time=int(t_cam[0]))
        if tf:  # EuRoC: the camera and the IMU as children of the body frame (their T_BS)
            s_tf = w.register_msgdef("tf2_msgs/msg/TFMessage", TF_DEF)
            tfs = []
            for child in ("cam0", "imu0"):
                doc = load_yaml(MAV0 / child / "sensor.yaml")
                T = np.asarray(doc["T_BS"]["data"], dtype=float).reshape(4, 4)
                q = Rotation.from_matrix(T[:3, :3]).as_quat()
                tfs.append({"header": _header(int(t_cam[0]), "body"), "child_frame_id": child, "transform": {
                    "translation": dict(zip("xyz", map(float, T[:3, 3]))),
                    "rotation": dict(zip("xyzw", map(float, q)))}})
            w.write_message("/tf_static", s_tf, {"transforms": tfs}, log_time=int(t_cam[0]))
        if imu:
            for topic in ("/imu0",) + ((extra_imu_topic,) if extra_imu_topic else ()):
                for t, g, a in zip(t_imu, gyro, accel):
                    w.write_message(topic, s_imu, _imu_msg(t, g, a), log_time=int(t))
        for k, i in enumerate(order):
            img = imgs[i]
            if encoding == "bgr8":
                data, step = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR).tobytes(), img.shape[1] * 3
            elif encoding == "mono16":
                data, step = (img.astype(np.uint16) << 8).tobytes(), img.shape[1] * 2
            else:
                data, step = img.tobytes(), img.shape[1]
            msg = {"header": _header(int(t_cam[i]), "cam0"), "height": img.shape[0], "width": img.shape[1],
                   "encoding": encoding, "is_bigendian": 0, "step": step, "data": data}
            for topic in image_topics:  # log time in file order: out-of-order stamps stay out of order
                w.write_message(topic, s_img, msg, log_time=int(t_cam[0]) + k * 50_000_000 + 1)
        w.finish()
    return path


def write_foxglove(path: Path, tmp: Path) -> Path:
    """The slice as a Foxglove recording: foxglove.RawImage (protobuf) on /cam0/image and the
    ROS 2 sensor_msgs/Imu channel (CDR, copied from a ROS 2 bag) on /imu0."""
    t_cam, imgs, *_ = _euroc()
    ros = write_ros2(tmp / "imu_only.mcap", image_topics=())
    with path.open("wb") as fh, ros.open("rb") as rh:
        w = McapWriter(fh)
        w.start(profile="", library="zenvio tests")
        s_img = register_schema(w, RawImage)
        c_img = w.register_channel("/cam0/image", "protobuf", s_img)
        ids = {}
        for schema, channel, m in make_reader(rh).iter_messages():
            if channel.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = w.register_channel(channel.topic, channel.message_encoding, sid)
            w.add_message(ids[channel.topic], log_time=m.log_time, publish_time=m.publish_time, data=m.data)
        for t, img in zip(t_cam, imgs):
            msg = RawImage(frame_id="cam0", width=img.shape[1], height=img.shape[0], encoding="mono8",
                           step=img.shape[1], data=img.tobytes())
            msg.timestamp.FromNanoseconds(int(t))
            w.add_message(c_img, log_time=int(t), publish_time=int(t), data=msg.SerializeToString())
        w.finish()
    return path


@pytest.fixture(scope="module")
def folder_run():
    return dataset_sensors(DATA, 0)


def _same_as_folder(mcap_run, folder_run):
    (s, fe), (ref, ref_fe) = mcap_run, folder_run
    assert s.t0_ns == ref.t0_ns
    assert len(s.frames) == len(ref.frames) == 6 and all(len(f.track_ids) > 50 for f in ref.frames)
    for f, g in zip(s.frames, ref.frames):
        assert f.t == g.t
        np.testing.assert_array_equal(f.track_ids, g.track_ids)
        np.testing.assert_array_equal(f.uv, g.uv)
        np.testing.assert_array_equal(f.descriptors, g.descriptors)
    np.testing.assert_array_equal(s.imu.t, ref.imu.t)
    np.testing.assert_array_equal(s.imu.gyro, ref.imu.gyro)
    np.testing.assert_array_equal(s.imu.accel, ref.imu.accel)
    c, r = s.calibration, ref.calibration
    assert c.camera == r.camera and c.imu_noise == r.imu_noise and c.imu_rate_hz == r.imu_rate_hz
    np.testing.assert_allclose(c.R_CtoI, r.R_CtoI, atol=1e-12)
    np.testing.assert_allclose(c.p_CinI, r.p_CinI, atol=1e-12)
    assert fe["frames"] == ref_fe["frames"] and fe["tracks_per_frame_mean"] == ref_fe["tracks_per_frame_mean"]


def test_ros2_bag_gives_the_folder_tracks(tmp_path, folder_run):
    bag = write_ros2(tmp_path / "v101.mcap")
    run = dataset_sensors(bag, 0, DatasetOptions(calibration=str(MAV0)))  # topics auto-detected
    _same_as_folder(run, folder_run)
    assert run[1]["skipped"] == {}


def test_foxglove_recording_gives_the_folder_tracks(tmp_path, folder_run):
    rec = write_foxglove(tmp_path / "v101_foxglove.mcap", tmp_path)
    src = open_mcap(rec, calibration=MAV0)
    assert (src.image_topic, src.imu_topic) == ("/cam0/image", "/imu0")
    _same_as_folder(dataset_sensors(rec, 0, DatasetOptions(calibration=str(MAV0))), folder_run)


def test_bgr8_and_mono16_give_the_mono8_images(tmp_path):
    mono = [im.image for im in open_mcap(write_ros2(tmp_path / "m.mcap"), calibration=MAV0).images()]
    for enc in ("bgr8", "mono16"):
        got = [im.image for im in open_mcap(write_ros2(tmp_path / f"{enc}.mcap", encoding=enc),
                                            calibration=MAV0).images()]
        assert len(got) == 6
        for a, b in zip(got, mono):
            np.testing.assert_array_equal(a, b)


def test_unread_encoding_is_skipped_and_counted(tmp_path):
    src = open_mcap(write_ros2(tmp_path / "bayer.mcap", encoding="bayer_rggb8"), calibration=MAV0)
    assert list(src.images()) == [] and src.skipped == {"encoding": 6}
    with pytest.raises(ValueError, match="no image could be tracked"):
        dataset_sensors(tmp_path / "bayer.mcap", 0, DatasetOptions(calibration=str(MAV0)))


def test_topic_selection_and_ambiguous_topics(tmp_path):
    bag = write_ros2(tmp_path / "two.mcap", image_topics=("/cam0/image_raw", "/cam1/image_raw"),
                     extra_imu_topic="/imu1")
    with pytest.raises(ValueError) as e:
        open_mcap(bag, calibration=MAV0)
    msg = str(e.value)
    assert "\n" not in msg and "/cam0/image_raw" in msg and "/cam1/image_raw" in msg and "--image-topic" in msg
    with pytest.raises(ValueError, match=r"2 IMU channels \(/imu0, /imu1\).*--imu-topic"):
        open_mcap(bag, calibration=MAV0, image_topic="/cam1/image_raw")
    src = open_mcap(bag, calibration=MAV0, image_topic="/cam1/image_raw", imu_topic="/imu1")
    assert (src.image_topic, src.imu_topic) == ("/cam1/image_raw", "/imu1") and len(list(src.images())) == 6
    with pytest.raises(ValueError, match="--image-topic /nope: no image channel"):
        open_mcap(bag, calibration=MAV0, image_topic="/nope")


def test_no_imu_or_no_images_is_one_line(tmp_path):
    bag = write_ros2(tmp_path / "noimu.mcap", imu=False)
    with pytest.raises(ValueError) as e:
        open_mcap(bag, calibration=MAV0)
    assert str(e.value).startswith(f"{bag}: no IMU channel") and "\n" not in str(e.value)
    bag = write_ros2(tmp_path / "noimg.mcap", image_topics=())
    with pytest.raises(ValueError, match="no image channel") as e:
        open_mcap(bag, calibration=MAV0)
    assert "\n" not in str(e.value)


def test_out_of_order_stamps_are_skipped_and_counted(tmp_path):
    bag = write_ros2(tmp_path / "ooo.mcap", frame_order=[0, 1, 3, 2, 4, 5])
    src = open_mcap(bag, calibration=MAV0)
    got = [im.t_ns for im in src.images()]
    t_cam, _ = read_camera_csv(MAV0 / "cam0" / "data.csv")
    assert got == [int(t_cam[i]) for i in (0, 1, 3, 4, 5)]
    assert src.skipped == {"out_of_order": 1}


def test_calibration_from_camera_info_and_tf_static(tmp_path):
    ref = open_asl(DATA).calibration
    bag = write_ros2(tmp_path / "info.mcap", camera_info=True)
    with pytest.raises(ValueError, match="no camera-IMU extrinsics.*pass --calibration") as e:
        open_mcap(bag)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="no CameraInfo channel; pass --calibration"):
        open_mcap(write_ros2(tmp_path / "bare.mcap"))
    c = open_mcap(write_ros2(tmp_path / "info_tf.mcap", camera_info=True, tf=True)).calibration
    assert c.camera == ref.camera
    np.testing.assert_allclose(c.R_CtoI, ref.R_CtoI, atol=1e-9)
    np.testing.assert_allclose(c.p_CinI, ref.p_CinI, atol=1e-9)


def test_zenvio_run_on_an_mcap_reports_the_folder_run(tmp_path, capsys):
    bag = write_ros2(tmp_path / "v101.mcap")
    out = {}
    for name, src in (("folder", str(DATA)), ("mcap", str(bag))):
        rep = tmp_path / f"{name}.json"
        rc = main(["run", "--dataset", src, "--calibration", str(MAV0), "--report", str(rep)] if name == "mcap"
                  else ["run", "--dataset", src, "--report", str(rep)])
        assert rc == 0
        out[name] = json.loads(rep.read_text())["agents"][0]
    assert out["mcap"]["frames"] == out["folder"]["frames"] > 0
    assert out["mcap"]["frontend"]["tracks_per_frame_mean"] == out["folder"]["frontend"]["tracks_per_frame_mean"] > 50


def test_compressed_png_gives_the_raw_images(tmp_path):
    t_cam, imgs, *_ = _euroc()
    bag = write_ros2(tmp_path / "png.mcap", image_topics=())
    raw = tmp_path / "png_full.mcap"
    with raw.open("wb") as fh, bag.open("rb") as rh:  # the IMU bag plus a CompressedImage channel
        w = Ros2Writer(fh)
        s_imu = w.register_msgdef("sensor_msgs/msg/Imu", IMU_DEF)
        s_c = w.register_msgdef("sensor_msgs/msg/CompressedImage",
                                "std_msgs/Header header\nstring format\nuint8[] data\n" + SEP + HEADER + SEP + TIME)
        for _s, _c, m, msg in make_reader(rh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            w.write_message("/imu0", s_imu, _imu_msg(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec,
                                                     [msg.angular_velocity.x, msg.angular_velocity.y,
                                                      msg.angular_velocity.z],
                                                     [msg.linear_acceleration.x, msg.linear_acceleration.y,
                                                      msg.linear_acceleration.z]), log_time=m.log_time)
        for t, img in zip(t_cam, imgs):
            w.write_message("/cam0/image_raw/compressed", s_c, {
                "header": _header(int(t), "cam0"), "format": "png",
                "data": cv2.imencode(".png", img)[1].tobytes()}, log_time=int(t))
        w.finish()
    got = list(open_mcap(raw, calibration=MAV0).images())
    assert len(got) == 6
    for a, b in zip(got, imgs):
        np.testing.assert_array_equal(a.image, b)
