"""Sensor sources: where an agent's images and IMU come from (ARCHITECTURE.md "How data moves").

One reader interface for every source of real sensor data (zenvio.sources.base): dataset
folders in EuRoC / TUM-VI's ASL layout (zenvio.sources.asl) now, MCAP files and live
streams later. A source gives the calibration, the IMU stream and the images in time
order; ground truth, where a dataset has it, is read by zenvio.eval only.
"""
