#!/usr/bin/env bash
# The project image without a registry: local Debian base (debootstrap), host-built wheelhouse,
# then an offline `docker build`. Usage: docker/build-image.sh [IMAGE_TAG]  (default pacekeeper:latest)
set -euo pipefail
cd "$(dirname "$0")/.."
TAG="${1:-pacekeeper:latest}"
BASE="${BASE_IMAGE:-pacekeeper-base:bookworm}"
docker/build-base-image.sh "$BASE"
docker/build-wheelhouse.sh
docker build --network none --build-arg BASE_IMAGE="$BASE" -t "$TAG" .
echo "built $TAG on $BASE"
