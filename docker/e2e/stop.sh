#!/usr/bin/env bash
# Stops the dockerd that docker/e2e/prepare.sh started (none otherwise); images stay for the next run.
set -uo pipefail
STATE="${FLOWDANCE_E2E_STATE:-/tmp/flowdance-docker-e2e}"
[ -f "$STATE/dockerd.pid" ] || exit 0
pid="$(cat "$STATE/dockerd.pid")"
if kill -0 "$pid" 2>/dev/null; then
    echo "stop: stopping dockerd (pid $pid)"
    kill "$pid"
    for _ in $(seq 30); do kill -0 "$pid" 2>/dev/null || break; sleep 1; done
fi
rm -f "$STATE/dockerd.pid"
