"""zenvio's wire: schemas (proto/), message dataclasses (messages), encode / decode (codec),
key expressions (keys), Zenoh configuration, MCAP I/O of sensor channels (recording) and of
Zenoh traffic (traffic), and the record / replay commands.

Imports only the ground floor of zenvio (ARCHITECTURE.md "Floors"); outside it numpy,
scipy (the covariance factor), protobuf, isal (CRC-32), mcap and zenoh.
"""
