"""Sensor sources: where an agent's images and IMU come from (ARCHITECTURE.md "How data moves").

One reader interface for every source of real sensor data (zenvio.sources.base): dataset
folders in EuRoC / TUM-VI's ASL layout (zenvio.sources.asl), MCAP files (zenvio.sources.mcap_bag), live
streams later. A source gives the calibration, the IMU stream and the images in time
order; ground truth, where a dataset has it, is read by zenvio.eval only.

- ``base``: Image (t s, t_ns, (H, W) uint8), the ImageSource protocol (name, calibration,
  t0_ns, imu, skipped, images()) and the skip reasons.
- ``asl``: open_asl(path, camera="cam0", calibration=None) -> AslSource; resolve_mav0.
- ``mcap_bag``: open_mcap(path, camera="cam0", calibration=None, image_topic=None,
  imu_topic=None) -> McapSource: ROS 2 / Foxglove images and sensor_msgs/Imu of an MCAP file.
- ``open_source``: open_source(path, ...) -> the MCAP reader for ``*.mcap``, else the ASL one.
- ``publisher`` (with ``cli``: ``zenvio publish-sensors``): any source replayed live over
  Zenoh as a raw-image device (zenvio.protocol.sensor_images' keys and schemas).
- ``calibration``: ASL sensor.yaml and Kalibr camchain-imucam readers (load_yaml drops
  OpenCV's ``%YAML:1.0`` line), bad values as ValueError naming the file and key.
"""
