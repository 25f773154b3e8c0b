#!/usr/bin/env bash
# Podman on these machines (Debian bookworm, root, no systemd, no registry):
# Debian's podman and runc, the two containers.conf settings it needs here, and
# podman-compose >= 1.6 from the package index in a venv of its own (Debian's
# 1.0.3 knows neither profiles nor deploy.replicas well enough).
#
#   deploy/podman-setup.sh          exit 0: podman and podman-compose ready; 1: not possible here
set -euo pipefail
COMPOSE_VENV="${PODMAN_COMPOSE_VENV:-/opt/podman-compose}"

if [[ "$(id -u)" != 0 ]]; then
    echo "podman-setup: needs root (apt-get, /etc/containers)" >&2
    exit 1
fi
if ! command -v podman >/dev/null || ! command -v runc >/dev/null || ! command -v debootstrap >/dev/null; then
    command -v apt-get >/dev/null || { echo "podman-setup: no podman and no apt-get" >&2; exit 1; }
    export DEBIAN_FRONTEND=noninteractive
    { apt-get update -q && apt-get install -y -q podman runc debootstrap uidmap; } >/tmp/podman-setup-apt.log 2>&1 \
        || { tail -20 /tmp/podman-setup-apt.log >&2; echo "podman-setup: apt-get install failed" >&2; exit 1; }
fi
# The two settings podman needs on these machines (issue 16): default ulimits
# within what the machine grants, and runc as the OCI runtime.
conf=/etc/containers/containers.conf
if [[ ! -e "$conf" ]]; then
    mkdir -p /etc/containers
    cat >"$conf" <<'CONF'
[containers]
default_ulimits = ["nofile=1024:20000", "nproc=1024:1024"]
[engine]
runtime = "runc"
CONF
    echo "podman-setup: wrote $conf"
elif ! grep -q 'runtime *= *"runc"' "$conf"; then
    echo "podman-setup: $conf exists without runtime = \"runc\"; left as it is" >&2
fi
if ! "$COMPOSE_VENV/bin/podman-compose" --version >/dev/null 2>&1; then
    python3 -m venv "$COMPOSE_VENV"
    "$COMPOSE_VENV/bin/pip" install -q 'podman-compose>=1.6' >/tmp/podman-setup-pip.log 2>&1 \
        || { tail -20 /tmp/podman-setup-pip.log >&2; echo "podman-setup: pip install podman-compose failed" >&2; exit 1; }
fi
ln -sf "$COMPOSE_VENV/bin/podman-compose" /usr/local/bin/podman-compose
podman --version
podman-compose --version | head -1
