#!/usr/bin/env bash
# Prepares this machine for tests/e2e/test_docker_compose.py (`make test-docker` runs it first):
#   1. a Docker daemon: the running one, or Debian's docker.io installed (root + apt-get) and
#      dockerd started in the background (stop it with docker/e2e/stop.sh);
#   2. a compose: `docker compose` (v2 plugin) or Debian's docker-compose (v1);
#   3. a local stand-in for the public python:3.11-slim base image, for machines that reach no image
#      registry: Debian bookworm from debootstrap (Python 3.11 in a venv on PATH, as the public
#      image has `python` and `pip`), with this machine's trusted CA certificates so that pip inside
#      the build trusts what the host trusts (a TLS-inspecting egress proxy, say); `docker import`ed
#      as $FLOWDANCE_E2E_BASE_IMAGE. The Dockerfiles keep python:3.11-slim; only the test passes this
#      tag as their BASE_IMAGE build argument.
# Never fails: when a step cannot be done it writes why to $STATE/unavailable and exits 0, and the
# test skips with that reason.
set -uo pipefail

STATE="${FLOWDANCE_E2E_STATE:-/tmp/flowdance-docker-e2e}"
BASE_IMAGE="${FLOWDANCE_E2E_BASE_IMAGE:-flowdance-e2e/python:3.11-bookworm}"
SUITE=bookworm
MIRROR="${FLOWDANCE_E2E_DEBIAN_MIRROR:-http://deb.debian.org/debian}"
mkdir -p "$STATE"
rm -f "$STATE/unavailable"

unavailable() {
    echo "docker e2e unavailable: $*" | tee "$STATE/unavailable" >&2
    exit 0
}

as_root_install() {
    # Debian packages, when missing and this is a root shell with apt-get; else say which are missing.
    if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
        unavailable "needs $* (Debian packages) and this is not a root shell with apt-get"
    fi
    echo "prepare: apt-get install $*"
    DEBIAN_FRONTEND=noninteractive apt-get update -q >"$STATE/apt.log" 2>&1 &&
        DEBIAN_FRONTEND=noninteractive apt-get install -y -q "$@" >>"$STATE/apt.log" 2>&1 ||
        unavailable "apt-get install $* failed: $(tail -3 "$STATE/apt.log")"
}

# 1. The daemon.
missing=()
command -v dockerd >/dev/null 2>&1 || missing+=(docker.io)
if ! docker compose version >/dev/null 2>&1 && ! command -v docker-compose >/dev/null 2>&1; then
    missing+=(docker-compose)
fi
command -v debootstrap >/dev/null 2>&1 || missing+=(debootstrap)
[ ${#missing[@]} -eq 0 ] || as_root_install "${missing[@]}"
if ! docker info >/dev/null 2>&1; then
    [ "$(id -u)" = 0 ] || unavailable "no Docker daemon answers and only root can start dockerd"
    echo "prepare: starting dockerd (log: $STATE/dockerd.log)"
    setsid dockerd >"$STATE/dockerd.log" 2>&1 </dev/null &
    echo $! >"$STATE/dockerd.pid"
    for _ in $(seq 60); do
        docker info >/dev/null 2>&1 && break
        kill -0 "$(cat "$STATE/dockerd.pid")" 2>/dev/null || break
        sleep 1
    done
    docker info >/dev/null 2>&1 || unavailable "dockerd did not start: $(tail -5 "$STATE/dockerd.log")"
fi
docker run --rm --help >/dev/null 2>&1 || unavailable "the docker CLI cannot talk to the daemon"

# 2. The local base image.
if docker image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
    echo "prepare: base image $BASE_IMAGE is there"
else
    command -v debootstrap >/dev/null 2>&1 || unavailable "no debootstrap to build the base image $BASE_IMAGE"
    rootfs="$STATE/rootfs"
    rm -rf "$rootfs"
    echo "prepare: debootstrap $SUITE into $rootfs (a few minutes; log: $STATE/debootstrap.log)"
    debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates "$SUITE" "$rootfs" "$MIRROR" \
        >"$STATE/debootstrap.log" 2>&1 || unavailable "debootstrap failed: $(tail -3 "$STATE/debootstrap.log")"
    if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
        cp /usr/local/share/ca-certificates/*.crt "$rootfs/usr/local/share/ca-certificates/"
        chroot "$rootfs" update-ca-certificates >/dev/null
    fi
    chroot "$rootfs" python3 -m venv /opt/python || unavailable "python3 -m venv failed in the base image"
    chroot "$rootfs" apt-get clean
    # PIP_CERT: pip's own certifi bundle would not hold the CAs copied above.
    tar -C "$rootfs" -c . | docker import \
        --change 'ENV PATH=/opt/python/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'ENV LANG=C.UTF-8 PIP_CERT=/etc/ssl/certs/ca-certificates.crt' \
        --change 'CMD ["python3"]' - "$BASE_IMAGE" >/dev/null || unavailable "docker import of $BASE_IMAGE failed"
    rm -rf "$rootfs"
    echo "prepare: built base image $BASE_IMAGE"
fi
echo "prepare: ready (base image $BASE_IMAGE)"
