"""Regenerate the Python protobuf modules from ``protocol/proto/*.proto``.

Run ``python -m zenvio.protocol.generate`` after editing a schema; the generated
``protocol/<name>_pb2.py`` files are committed, so users need no compiler.
Each .proto is self-contained (no imports between them) so the generated modules
import nothing but the protobuf runtime.
"""
from __future__ import annotations

import sys
from pathlib import Path

from grpc_tools import protoc

PROTO_DIR = Path(__file__).resolve().parent / "proto"
OUT_DIR = Path(__file__).resolve().parent


def generate(out_dir: Path = OUT_DIR) -> list[Path]:
    """Compile every schema into ``out_dir``; returns the written files."""

    written = []
    for proto in sorted(PROTO_DIR.glob("*.proto")):
        rc = protoc.main(["protoc", f"-I{PROTO_DIR}", f"--python_out={out_dir}", str(proto)])
        if rc != 0:
            raise RuntimeError(f"protoc failed on {proto} (exit {rc})")
        written.append(out_dir / f"{proto.stem}_pb2.py")
    return written


if __name__ == "__main__":
    for path in generate():
        print(path)
    sys.exit(0)
