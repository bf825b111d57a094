#!/usr/bin/env bash
# Build the service image (what `make image` and `make image-gpu` run):
#
#   docker/build.sh cpu|gpu [TAG]          # TAG default cfnet-service:cpu / cfnet-service:gpu
#
# Environment (all optional; docs/deploy.md §2):
#   BASE_IMAGE        the Debian base (default debian:bookworm-slim; offline:
#                     cfnet-base:bookworm from deploy/airgap/base-image.sh)
#   WHEELS            a folder of wheels; the ones the lock names are staged into docker/site/wheels
#                     (the CPU torch wheel where PyPI carries only the CUDA build)
#   EXTRA_CA          PEM files pip trusts during the build (a TLS-intercepting proxy's CA)
#   PIP_INDEX_URL, PIP_EXTRA_INDEX_URL, PIP_TRUSTED_HOST, PIP_NO_INDEX   passed to pip
#   DOCKER_BUILD_ARGS more `docker build` arguments (e.g. --no-cache)
# Prints the build's wall time and the image's size.
set -euo pipefail
cd "$(dirname "$0")/.."

variant="${1:-}"
case "$variant" in
    cpu) devices=cpu ;;
    gpu) devices=cuda:0 ;;
    *) sed -n '2,15p' "$0" >&2; exit 2 ;;
esac
tag="${2:-cfnet-service:$variant}"
lock="docker/requirements/$variant.lock"
DOCKER="${DOCKER:-$( [ -x /usr/bin/docker ] && echo /usr/bin/docker || command -v docker )}"

# ---- the site folder: only what this build needs
site=docker/site
rm -rf "$site/wheels" "$site/ca"
mkdir -p "$site/wheels" "$site/ca"
if [ -n "${WHEELS:-}" ]; then
    python3 - "$lock" "$WHEELS" "$site/wheels" <<'EOF'
import os, re, shutil, sys
from pathlib import Path
lock, src, dst = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
norm = lambda s: re.sub(r"[-_.]+", "_", s).lower()
pins = {norm(n): v for n, v in re.findall(r"^([A-Za-z0-9._-]+)==(\S+)", lock.read_text(), re.M)}
staged = []
for wheel in sorted(src.glob("*.whl")):
    name, version = wheel.name.split("-")[:2]
    if pins.get(norm(name)) == version:
        target = dst / wheel.name
        try:
            os.link(wheel, target)
        except OSError:
            shutil.copyfile(wheel, target)
        staged.append(wheel.name)
print(f"build: {len(staged)} wheel(s) from {src}: {', '.join(staged) or 'none the lock names'}")
EOF
fi
ca_args=()
if [ -n "${EXTRA_CA:-}" ]; then
    # shellcheck disable=SC2086 # EXTRA_CA is a list of files (or globs)
    cat ${EXTRA_CA} >"$site/ca/extra.pem"
    ca_args=(--build-arg EXTRA_CA_CERTS=ca/extra.pem)
    echo "build: trusting $(grep -c 'BEGIN CERTIFICATE' "$site/ca/extra.pem") extra CA certificate(s) during the build"
fi
# PyPI has no CPU build of torch for Linux: without a wheel folder or an index of its own, the CPU
# image takes it from PyPI's companion index at download.pytorch.org (the lock checks its hash).
if [ "$variant" = cpu ] && [ -z "${WHEELS:-}" ] && [ -z "${PIP_INDEX_URL:-}${PIP_EXTRA_INDEX_URL:-}${PIP_NO_INDEX:-}" ]; then
    PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
fi
pip_args=()
for var in PIP_INDEX_URL PIP_EXTRA_INDEX_URL PIP_TRUSTED_HOST PIP_NO_INDEX; do
    if [ -n "${!var:-}" ]; then pip_args+=(--build-arg "$var=${!var}"); fi
done

start=$(date +%s)
# shellcheck disable=SC2086 # DOCKER_BUILD_ARGS is a list of arguments
DOCKER_BUILDKIT=1 "$DOCKER" build -f docker/Dockerfile \
    --build-arg "BASE_IMAGE=${BASE_IMAGE:-debian:bookworm-slim}" \
    --build-arg "LOCK=$lock" \
    --build-arg "DEVICES=$devices" \
    "${ca_args[@]}" "${pip_args[@]+"${pip_args[@]}"}" ${DOCKER_BUILD_ARGS:-} \
    -t "$tag" .
elapsed=$(( $(date +%s) - start ))
size=$("$DOCKER" image inspect -f '{{.Size}}' "$tag")
echo "build: $tag in ${elapsed} s, $(python3 -c "print(f'{$size / 1e9:.2f} GB ({$size / 2**30:.2f} GiB)')")"
