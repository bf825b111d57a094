#!/usr/bin/env bash
# The stack's other images from Debian packages, for sites without an image registry:
#
#   deploy/airgap/edge-images.sh [BASE_IMAGE]     # default cfnet-base:bookworm (base-image.sh)
#
# builds cfnet-edge:bookworm (nginx, docker/edge/Dockerfile: the compose default) and
# cfnet-prometheus:bookworm (docker/prometheus/Dockerfile; compose: PROMETHEUS_IMAGE=...).
# Grafana has no Debian package: the offline stack runs without it (docs/deploy.md §2).
set -euo pipefail
cd "$(dirname "$0")/../.."
base="${1:-cfnet-base:bookworm}"
DOCKER="${DOCKER:-$( [ -x /usr/bin/docker ] && echo /usr/bin/docker || command -v docker )}"
for spec in edge:docker/edge/Dockerfile prometheus:docker/prometheus/Dockerfile; do
    name="cfnet-${spec%%:*}:bookworm"
    start=$(date +%s)
    DOCKER_BUILDKIT=1 "$DOCKER" build -q -f "${spec#*:}" --build-arg "BASE_IMAGE=$base" -t "$name" . >/dev/null
    echo "edge: $name in $(( $(date +%s) - start )) s, $("$DOCKER" image inspect -f '{{.Size}}' "$name" | awk '{printf "%.0f MB", $1 / 1e6}')"
done
