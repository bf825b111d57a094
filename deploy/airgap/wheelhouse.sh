#!/usr/bin/env bash
# Wheels for image builds without an index (docs/deploy.md §2):
#
#   deploy/airgap/wheelhouse.sh fetch cpu|gpu DIR    # on a connected machine: every file of the lock
#   deploy/airgap/wheelhouse.sh serve DIR [PORT]     # serve DIR on http://127.0.0.1:PORT/ (default 8765)
#
# fetch downloads exactly the lock's files (pip checks every hash; the CPU lock's torch from
# PyTorch's CPU index, or from TORCH_CPU_FIND_LINKS, e.g. a folder that has it). Carry DIR to the
# site and build with `make image WHEELS=DIR PIP_NO_INDEX=1` (the wheels are staged into the
# build context), or serve it: `docker build --network host --build-arg
# PIP_FIND_LINKS=http://127.0.0.1:8765/ --build-arg PIP_NO_INDEX=1 ...`.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY="${PY:-python3}"
case "${1:-}" in
    fetch)
        variant="${2:?cpu or gpu}"; dir="${3:?a folder}"
        mkdir -p "$dir"
        links=()
        if [ "$variant" = cpu ]; then
            links=(--find-links "${TORCH_CPU_FIND_LINKS:-https://download.pytorch.org/whl/cpu/torch/}")
        fi
        "$PY" -m pip download --require-hashes --no-deps --only-binary=:all: --python-version 3.11 \
            --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
            --implementation cp --abi cp311 --abi abi3 --abi none --platform any \
            "${links[@]+"${links[@]}"}" -r "docker/requirements/$variant.lock" -d "$dir"
        echo "wheelhouse: $(find "$dir" -name '*.whl' | wc -l) wheels in $dir"
        ;;
    serve)
        dir="${2:?a folder}"; port="${3:-8765}"
        echo "wheelhouse: serving $dir on http://127.0.0.1:$port/ (Ctrl-C stops)"
        exec "$PY" -m http.server --bind 127.0.0.1 --directory "$dir" "$port"
        ;;
    *) sed -n '2,12p' "$0" >&2; exit 2 ;;
esac
