"""Multi-agent visual-inertial simulator (worlds, trajectories, IMU, camera).

Public API (others code against it):

- ``zenvio.sim.scenario.load_scenario(name_or_path, **overrides) -> ScenarioConfig``
  (built-ins ``ar_table``, ``ar_session``, ``building``, ``room``; any TOML file by path);
- ``zenvio.sim.simulate.simulate(config, seed) -> SimResult`` with ``sensors``
  (list[zenvio.sensors.AgentSensors]), ``truth`` (list[zenvio.sim.types.AgentTruth]),
  ``landmarks`` (zenvio.sim.types.Landmarks);
- ``zenvio.sim.simulation_file.write_recording(path, result)``, ``read_truth(path)``;
  ``zenvio.protocol.recording.read_sensors(path)`` for the sensor channels only;
- ``zenvio.sim.cli.add_source_args(parser)``, ``config_from_args(args)``.

Channel table of the MCAP recordings: sim/RECORDING.md.
"""
