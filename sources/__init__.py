"""Sensor sources: where an agent's images and IMU come from (ARCHITECTURE.md "How data moves").

One reader interface for every source of real sensor data (zenvio.sources.base): dataset
folders in EuRoC / TUM-VI's ASL layout (zenvio.sources.asl) now, MCAP files and live
streams later. A source gives the calibration, the IMU stream and the images in time
order; ground truth, where a dataset has it, is read by zenvio.eval only.

- ``base``: Image (t s, t_ns, (H, W) uint8), the ImageSource protocol (name, calibration,
  t0_ns, imu, skipped, images()) and the skip reasons.
- ``asl``: open_asl(path, camera="cam0", calibration=None) -> AslSource; resolve_mav0.
- ``calibration``: ASL sensor.yaml and Kalibr camchain-imucam readers (load_yaml drops
  OpenCV's ``%YAML:1.0`` line), bad values as ValueError naming the file and key.
"""
