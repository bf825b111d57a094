# The few commands people need; each is one line in the README.
PY ?= .venv/bin/python
# Every package version comes from a lock file (requirements/lock.sh, `make lock`): the CPU build of
# torch and every extra for development and CI. A GPU host: make install LOCK=requirements/dev-gpu.lock
LOCK ?= requirements/dev.lock
# where pip finds the CPU build of torch (PyPI has none for Linux; its hash is in the lock)
TORCH_FIND_LINKS ?= /opt/wheels

.PHONY: install serve test lint typecheck bench bench-service bench-ros2 gpu-check proto architecture deploy-check image image-gpu lock stack-test clean

# A fresh virtual environment exactly as the lock says: pinned, hash-checked (pip refuses anything
# unlisted or with another hash), then this project editable without build isolation (its build
# requirements are in the lock too, so no build step fetches an unpinned setuptools). The lock's
# build tools go first, hash-checked: pip, setuptools and wheel, and poetry-core, the backend of
# compose-go (its release ships no wheel); they build the lock's sdists (empy, which ROS 2's
# rosidl needs, and compose-go) without build isolation, so no build step fetches anything
# unpinned. A clean machine has no pip cache of built wheels: CI runs with PIP_NO_CACHE_DIR=1.
PYTHON ?= python3
SHELL := /bin/bash
# pip's notes about index locations of the machine's pip.conf that do not exist, and setuptools'
# note about editable installs, are not this build's: filtered, keeping pip's exit status
QUIET_PIP = 2>&1 | { grep -v -e "is ignored: it is neither a file nor a directory" || true; }

.venv/.installed: pyproject.toml $(LOCK)
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' || \
		{ echo "the lock files are for CPython 3.11: PYTHON=python3.11 make install" >&2; exit 1; }
	$(PYTHON) -m venv .venv
	awk -v want=" pip setuptools wheel poetry-core " '/^[A-Za-z0-9]/ {split($$1, a, "=="); keep = index(want, " " a[1] " ") > 0} \
		keep' "$(LOCK)" > .venv/build-tools.lock
	set -o pipefail; .venv/bin/pip install -q --require-hashes --no-deps -r .venv/build-tools.lock $(QUIET_PIP)
	set -o pipefail; .venv/bin/pip install -q --require-hashes --no-deps --no-build-isolation \
		--find-links "$(TORCH_FIND_LINKS)" -r "$(LOCK)" $(QUIET_PIP)
	set -o pipefail; PYTHONWARNINGS="ignore:Editable installation" \
		.venv/bin/pip install -q --no-deps --no-build-isolation -e . $(QUIET_PIP)
	.venv/bin/pip check >/dev/null || { .venv/bin/pip check; exit 1; }
	touch $@

install: .venv/.installed  ## set up (idempotent)

serve: .venv/.installed  ## run the service on its default configuration (shipped weights, CPU, :8080 HTTP, :50051 gRPC)
	$(PY) -m service

test: .venv/.installed  ## the whole test suite, as CI runs it
	OMP_WAIT_POLICY=PASSIVE $(PY) -m pytest -q

lint: .venv/.installed  ## ruff, the lock files, the committed gRPC stubs against proto/, the import contracts, the picture
	$(PY) -m ruff check model service cfnet_geometry cfnet_recordings tests bench deploy tools requirements
	$(PY) -m ruff format --check model service cfnet_geometry cfnet_recordings tests bench deploy tools requirements
	$(PY) requirements/check_lock.py check
	$(PY) -m service.wire.proto_gen --check
	$(dir $(PY))lint-imports
	$(PY) tools/import_graph.py --check

typecheck: .venv/.installed
	$(PY) -m mypy model service cfnet_geometry cfnet_recordings

proto: .venv/.installed  ## regenerate the committed gRPC stubs (service/wire/pb/) from proto/; commit them
	$(PY) -m service.wire.proto_gen

architecture: .venv/.installed  ## redraw docs/ARCHITECTURE.md's import graph from the code
	$(PY) tools/import_graph.py

bench: .venv/.installed  ## forward-pass timing table of the README (CPU, 2 threads)
	$(PY) bench/bench_model.py

bench-service: .venv/.installed  ## service overhead and throughput table of the README
	$(PY) bench/bench_service.py

bench-ros2: .venv/.installed  ## the ROS 2 node's overhead per 640x480 frame (docs/ros2.md)
	$(PY) bench/bench_ros2.py

GPU_CHECK_DEVICE ?= cuda
gpu-check:  ## the GPU check into one results file (docs/gpu.md); GPU_CHECK_DEVICE=cpu dry-runs it
	bash bench/gpu_check.sh --device $(GPU_CHECK_DEVICE)

deploy-check: .venv/.installed  ## compose, hadolint, promtool, nginx -t, Grafana JSON
	bash deploy/ci_checks.sh

# Images (docs/deploy.md §2). Offline sites and machines without a registry (like CI's):
#   make image BASE_IMAGE=cfnet-base:bookworm WHEELS=/opt/wheels EXTRA_CA="/usr/local/share/ca-certificates/*.crt"
# after deploy/airgap/base-image.sh. PIP_INDEX_URL / PIP_NO_INDEX=1 reach pip as well.
IMAGE ?= cfnet-service
BASE_IMAGE ?= debian:bookworm-slim
IMAGE_ENV = BASE_IMAGE="$(BASE_IMAGE)" WHEELS="$(WHEELS)" EXTRA_CA="$(EXTRA_CA)" PIP_INDEX_URL="$(PIP_INDEX_URL)" \
	PIP_EXTRA_INDEX_URL="$(PIP_EXTRA_INDEX_URL)" PIP_NO_INDEX="$(PIP_NO_INDEX)" DOCKER_BUILD_ARGS="$(DOCKER_BUILD_ARGS)"

image:  ## the CPU image cfnet-service:cpu (torch 2.13.0+cpu from docker/requirements/cpu.lock)
	$(IMAGE_ENV) bash docker/build.sh cpu $(IMAGE):cpu

image-gpu:  ## the GPU image cfnet-service:gpu (PyPI's CUDA torch from docker/requirements/gpu.lock)
	$(IMAGE_ENV) bash docker/build.sh gpu $(IMAGE):gpu

lock: .venv/.installed  ## the lock files from pyproject.toml (uv, hashes; keeps what still fits, UPGRADE=1 for the newest)
	bash requirements/lock.sh

stack-test: .venv/.installed  ## the compose stack end to end (needs a Docker engine and the CPU image)
	CFNET_STACK_TEST=1 OMP_WAIT_POLICY=PASSIVE $(PY) -m pytest -q -s -p no:cacheprovider tests/stack

clean:
	rm -rf .venv .pytest_cache .mypy_cache .ruff_cache *.egg-info
