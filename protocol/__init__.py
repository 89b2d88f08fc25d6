"""zenvio wire and recording protocol: schemas, codecs, key expressions, MCAP I/O.

Depends only on numpy, protobuf and mcap (DESIGN.md "Layout").
"""
