#!/usr/bin/env bash
# Regenerate the lock files from pyproject.toml (what `make lock` runs), with uv, for CPython 3.11
# on x86-64 manylinux_2_28, with every file's sha256, and stamp each with the digest of the
# requirements it came from (requirements/check_lock.py, which `make lint` runs):
#   requirements/dev.lock         [dev] (every extra) + requirements/dev.in: `make install`, CI
#   requirements/dev-gpu.lock     [dev] + requirements/dev-gpu.in (PyPI's CUDA torch): a GPU dev host
#   docker/requirements/cpu.lock  [service] + docker/requirements/cpu.in (torch 2.13.0+cpu)
#   docker/requirements/gpu.lock  [service] + docker/requirements/gpu.in (PyPI's CUDA torch)
# uv keeps every version the lock already has that the requirements still allow (a new or changed
# requirement moves only what it must); UPGRADE=1 re-resolves to the newest releases. Either way
# it is a deliberate commit: `make lock` (or `bash requirements/lock.sh dev` for one), then the
# whole CI.
#   TORCH_CPU_FIND_LINKS  where the CPU build of torch lies (PyPI has none for Linux; default
#                         /opt/wheels; elsewhere e.g. https://download.pytorch.org/whl/cpu/torch/)
#   TORCH_GPU_INDEX       another index for the GPU lock's torch, e.g.
#                         https://download.pytorch.org/whl/cu126 for drivers older than CUDA 13.0's
#   UV                    the uv binary (default: the project venv's, from the dev lock)
set -euo pipefail
cd "$(dirname "$0")/.."
UV="${UV:-.venv/bin/uv}"
PY="${PY:-.venv/bin/python}"
find_links="${TORCH_CPU_FIND_LINKS:-/opt/wheels}"
# The host's CA store (it holds a TLS-intercepting proxy's CA where there is one).
export SSL_CERT_FILE="${SSL_CERT_FILE:-/etc/ssl/certs/ca-certificates.crt}"
common=(--generate-hashes --python-version 3.11 --python-platform x86_64-manylinux_2_28 --no-header --quiet)

# The other locks take the dev lock's version of every package they share with it (torch aside), so
# the images and a GPU host run what CI tested: dev is compiled first, the rest constrained by it.
# (a fixed relative path: uv names it in the locks' "via" comments)
shared=requirements/.dev-pins.txt
trap 'rm -f "$shared"' EXIT

variants=("$@")
[ "${#variants[@]}" -gt 0 ] || variants=(dev dev-gpu cpu gpu)
for variant in "${variants[@]}"; do
    extra_args=()
    case "$variant" in
        dev) out=requirements/dev.lock; in=requirements/dev.in; extra=dev
             extra_args=(--find-links "$find_links") ;;
        dev-gpu) out=requirements/dev-gpu.lock; in=requirements/dev-gpu.in; extra=dev
             if [ -n "${TORCH_GPU_INDEX:-}" ]; then
                 extra_args=(--extra-index-url "$TORCH_GPU_INDEX" --index-strategy unsafe-best-match)
             fi ;;
        cpu) out=docker/requirements/cpu.lock; in=docker/requirements/cpu.in; extra=service
             extra_args=(--find-links "$find_links") ;;
        gpu) out=docker/requirements/gpu.lock; in=docker/requirements/gpu.in; extra=service
             if [ -n "${TORCH_GPU_INDEX:-}" ]; then
                 extra_args=(--extra-index-url "$TORCH_GPU_INDEX" --index-strategy unsafe-best-match)
             fi ;;
        *) echo "lock.sh: unknown variant '$variant' (dev, dev-gpu, cpu, gpu)" >&2; exit 2 ;;
    esac
    if [ "$variant" != dev ]; then
        [ -f requirements/dev.lock ] || { echo "lock.sh: lock dev first" >&2; exit 1; }
        "$PY" requirements/check_lock.py constraints requirements/dev.lock --exclude torch >"$shared"
        extra_args+=(--constraint "$shared")
    fi
    if [ -f "$out" ] && [ "${UPGRADE:-0}" != 1 ]; then
        cp "$out" "$out.tmp"  # uv prefers the versions of an existing output file
    else
        rm -f "$out.tmp"
    fi
    "$UV" pip compile pyproject.toml "$in" --extra "$extra" "${common[@]}" "${extra_args[@]+"${extra_args[@]}"}" \
        -o "$out.tmp"
    {
        echo "# Pinned with hashes by requirements/lock.sh (make lock) from pyproject.toml [$extra] + $in,"
        echo "# CPython 3.11, x86-64 manylinux_2_28. Do not edit: change pyproject.toml or $in and re-lock."
        cat "$out.tmp"
    } >"$out"
    rm -f "$out.tmp"
    "$PY" requirements/check_lock.py stamp "$out"
    echo "lock: $out ($(grep -cE '^[a-z0-9]' "$out") packages)"
done
"$PY" requirements/check_lock.py check
