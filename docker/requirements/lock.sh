#!/usr/bin/env bash
# Regenerate the images' lock files from pyproject.toml (what `make lock` runs):
#   docker/requirements/cpu.lock  the service's dependencies + cpu.in (torch 2.13.0+cpu)
#   docker/requirements/gpu.lock  the service's dependencies + gpu.in (PyPI's CUDA torch)
# with uv, for CPython 3.11 (Debian bookworm's python3) on x86-64 manylinux_2_28, with every
# file's sha256. PyPI has no CPU build of torch for Linux: TORCH_CPU_FIND_LINKS names where it is
# (default /opt/wheels; elsewhere e.g. https://download.pytorch.org/whl/cpu/torch/).
#   TORCH_GPU_INDEX  another index for the GPU lock's torch, e.g. https://download.pytorch.org/whl/cu126
#                 for drivers older than CUDA 13.0's (default: PyPI's build)
#   LOCK_EXTRAS   the pyproject extras the image serves with (default: service)
#   UV            the uv binary (default: the project venv's; `make lock` installs it)
set -euo pipefail
cd "$(dirname "$0")/../.."
UV="${UV:-.venv/bin/uv}"
extras=(${LOCK_EXTRAS:-service})
find_links="${TORCH_CPU_FIND_LINKS:-/opt/wheels}"
# The host's CA store (it holds a TLS-intercepting proxy's CA where there is one).
export SSL_CERT_FILE="${SSL_CERT_FILE:-/etc/ssl/certs/ca-certificates.crt}"
common=(--generate-hashes --python-version 3.11 --python-platform x86_64-manylinux_2_28 --no-header --quiet)
for e in "${extras[@]}"; do common+=(--extra "$e"); done
for variant in cpu gpu; do
    extra_args=()
    [ "$variant" = cpu ] && extra_args=(--find-links "$find_links")
    if [ "$variant" = gpu ] && [ -n "${TORCH_GPU_INDEX:-}" ]; then
        extra_args=(--extra-index-url "$TORCH_GPU_INDEX" --index-strategy unsafe-best-match)
    fi
    out="docker/requirements/$variant.lock"
    "$UV" pip compile pyproject.toml "docker/requirements/$variant.in" "${common[@]}" "${extra_args[@]+"${extra_args[@]}"}" \
        -o "$out.tmp"
    {
        echo "# The $variant image's dependencies, pinned with hashes: docker/requirements/lock.sh"
        echo "# (make lock) from pyproject.toml [${extras[*]}] + docker/requirements/$variant.in, CPython 3.11, x86-64."
        cat "$out.tmp"
    } >"$out"
    rm -f "$out.tmp"
    echo "lock: docker/requirements/$variant.lock ($(grep -cE '^[a-z0-9]' "docker/requirements/$variant.lock") packages)"
done
