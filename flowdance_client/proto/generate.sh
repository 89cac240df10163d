#!/usr/bin/env sh
# Regenerates flowdance_client/proto/*_pb2.py from its *.proto. Run from anywhere; needs grpcio-tools
# (`pip install -e '.[dev]'`). Paths are given relative to the repository root so that the
# generated modules import each other as `from flowdance_client.proto import common_pb2`.
set -eu
cd "$(dirname "$0")/../.."
PY="${PYTHON:-.venv/bin/python}"
D=flowdance_client/proto
"$PY" -m grpc_tools.protoc -I . --python_out=. --pyi_out=. $D/common.proto $D/flow.proto $D/reward.proto
echo "regenerated: $(ls $D/*_pb2.py | tr '\n' ' ')"
