#!/usr/bin/env sh
# Regenerates proto/*_pb2.py from proto/*.proto. Run from anywhere; needs grpcio-tools
# (`pip install -e '.[dev]'`). Paths are given relative to the repository root so that the
# generated modules import each other as `from proto import common_pb2`.
set -eu
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"
"$PY" -m grpc_tools.protoc -I . --python_out=. --pyi_out=. proto/common.proto proto/flow.proto proto/reward.proto
echo "regenerated: $(ls proto/*_pb2.py | tr '\n' ' ')"
