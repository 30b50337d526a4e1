#!/usr/bin/env bash
# Build a local Debian base image with python3 + venv, for engines that cannot pull from a registry.
# debootstrap uses its own default mirror (none is written here); the root fs is imported as an image.
# Usage: docker/build-base-image.sh [TAG]   (default pacekeeper-base:bookworm; skipped if the tag exists)
set -euo pipefail
TAG="${1:-pacekeeper-base:bookworm}"
SUITE="${SUITE:-bookworm}"
if docker image inspect "$TAG" >/dev/null 2>&1 && [ -z "${REBUILD:-}" ]; then
    echo "base image $TAG exists (REBUILD=1 to rebuild)"; exit 0
fi
if [ "$(id -u)" != 0 ]; then
    echo "debootstrap needs root; without it, build on a registry's base: docker build -t pacekeeper:latest ." >&2
    exit 1
fi
if ! command -v debootstrap >/dev/null; then
    echo "installing debootstrap from Debian's packages"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null
fi
ROOT="$(mktemp -d /tmp/pacekeeper-rootfs.XXXXXX)"
trap 'rm -rf "$ROOT"' EXIT
echo "debootstrap $SUITE into $ROOT (about a minute)"
debootstrap --variant=minbase --include=python3,python3-venv "$SUITE" "$ROOT" >"$ROOT.log" 2>&1 \
    || { tail -20 "$ROOT.log"; echo "debootstrap failed; full log: $ROOT.log" >&2; exit 1; }
rm -rf "$ROOT"/var/cache/apt/archives/*.deb "$ROOT"/var/lib/apt/lists/*
tar -C "$ROOT" -c . | docker import --change 'CMD ["/bin/bash"]' - "$TAG" >/dev/null
rm -f "$ROOT.log"
echo "built $TAG: $(docker image inspect -f '{{.Size}}' "$TAG" | awk '{printf "%.0f MB", $1/1e6}')"
