#!/usr/bin/env bash
# Stand-ins for the registry images the Dockerfile and docker-compose.yml name,
# built from Debian packages where no container registry is reachable. They are
# test fixtures: the product's files name the official images unchanged.
#
#   python:3.11-slim   debootstrap --variant=minbase bookworm, imported: Debian's
#                      Python 3.11 with `python` and `pip` on PATH as the official
#                      image has them (pip installs system-wide, as there)
#   postgres:16        that base + Debian's PostgreSQL 15 and an entrypoint that
#                      honours POSTGRES_USER / POSTGRES_PASSWORD / POSTGRES_DB / PGDATA
#   nginx:1.27         that base + Debian's nginx and an entrypoint that renders
#                      /etc/nginx/templates/*.template and exports NGINX_LOCAL_RESOLVERS
#
# Cached by name: an image that exists is not rebuilt (STANDINS_REBUILD=1 rebuilds).
# Needs root, podman, debootstrap, and apt/PyPI reachable from the host network.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
PYTHON_IMAGE="${PYTHON_IMAGE:-python:3.11-slim}"
POSTGRES_IMAGE="${POSTGRES_IMAGE:-postgres:16}"
NGINX_IMAGE="${NGINX_IMAGE:-nginx:1.27}"
MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
# The CA bundle this machine's pip trusts (pip config's `cert`), so builds
# inside reach the package index as the host does.
CA_BUNDLE="${CA_BUNDLE:-$(pip config get global.cert 2>/dev/null || echo /etc/ssl/certs/ca-certificates.crt)}"

exists() { [[ -z "${STANDINS_REBUILD:-}" ]] && podman image exists "$1"; }

if exists "$PYTHON_IMAGE"; then
    echo "standins: $PYTHON_IMAGE exists"
else
    echo "standins: building $PYTHON_IMAGE (debootstrap)"
    root="$(mktemp -d /var/tmp/efiln-rootfs.XXXXXX)"
    trap 'rm -rf "$root"' EXIT
    debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
        bookworm "$root" "$MIRROR" >"$root.log" 2>&1 || { tail -30 "$root.log"; exit 1; }
    rm -f "$root.log"
    cp "$CA_BUNDLE" "$root/etc/ssl/certs/ca-certificates.crt"
    # As the official image: `python` and `pip` on PATH, pip installs into the
    # system (no PEP 668 marker), no apt lists or caches kept.
    ln -sf /usr/bin/python3 "$root/usr/local/bin/python"
    ln -sf /usr/bin/pip3 "$root/usr/local/bin/pip"
    rm -f "$root"/usr/lib/python3.*/EXTERNALLY-MANAGED
    rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/var/cache/apt/archives/*.deb
    tar -C "$root" -c . | podman import --quiet \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'ENV LANG=C.UTF-8' \
        --change 'CMD ["python3"]' \
        - "$PYTHON_IMAGE" >/dev/null
    rm -rf "$root"
    trap - EXIT
fi

for spec in "postgres:$POSTGRES_IMAGE" "nginx:$NGINX_IMAGE"; do
    dir="${spec%%:*}" name="${spec#*:}"
    if exists "$name"; then
        echo "standins: $name exists"
        continue
    fi
    echo "standins: building $name"
    podman build --quiet --format docker --network host --build-arg "BASE=$PYTHON_IMAGE" \
        -t "$name" "$here/$dir" >/dev/null
done
podman images --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep -E "(python|postgres|nginx)" || true
