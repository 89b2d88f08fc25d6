"""Multi-agent visual-inertial simulator (worlds, trajectories, IMU, camera).

Public API (others code against it):

- ``sim.scenario.load_scenario(name_or_path, **overrides) -> ScenarioConfig``
  (built-ins ``ar_table``, ``building``, ``room``; any TOML file by path);
- ``sim.simulate.simulate(config, seed) -> SimResult`` with ``sensors``
  (list[protocol.sensors.AgentSensors]), ``truth`` (list[sim.types.AgentTruth]),
  ``landmarks`` (sim.types.Landmarks);
- ``sim.recording.write_recording(path, result)``, ``read_truth(path)``;
  ``protocol.recording.read_sensors(path)`` for the sensor channels only;
- ``sim.cli.add_source_args(parser)``, ``config_from_args(args)``.

Channel table of the MCAP recordings: sim/RECORDING.md.
"""
