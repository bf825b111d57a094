# The CFNet depth service image. One Debian base for both variants; the lock file picks the torch:
#
#   make image       # cfnet-service:cpu  LOCK=docker/requirements/cpu.lock  (torch 2.13.0+cpu)
#   make image-gpu   # cfnet-service:gpu  LOCK=docker/requirements/gpu.lock  (PyPI's CUDA torch)
#
# The GPU variant needs no CUDA base image: PyPI's torch wheel brings its CUDA libraries
# (nvidia-* wheels) and the host's driver comes in through the NVIDIA Container Toolkit
# (NVIDIA_* variables below). Build arguments for sites without internet (docs/deploy.md §2):
#   BASE_IMAGE           any Debian/Ubuntu image with apt and python3 >= 3.10
#                        (deploy/airgap/base-image.sh builds one from a Debian mirror)
#   PIP_INDEX_URL, PIP_EXTRA_INDEX_URL, PIP_TRUSTED_HOST, PIP_NO_INDEX
#                        pip's own settings, for the build stage only
#   PIP_FIND_LINKS       a wheel directory (default /site/wheels = docker/site/wheels of the
#                        build context, which `make image WHEELS=DIR` fills) or an URL
#   EXTRA_CA_CERTS       a PEM file under docker/site/ (e.g. ca/proxy.pem) trusted by pip during
#                        the build, for TLS-intercepting proxies; never copied into the image
#   LOCK                 the lock file (hashes checked: pip --require-hashes)
# Configuration at run time is CFNET_ environment variables only; weights are mounted
# read-only at /weights (CFNET_CHECKPOINT=/weights/cfnet.ckpt by default).

ARG BASE_IMAGE=debian:bookworm-slim

# ---------------------------------------------------------------- base: python, nothing else
FROM ${BASE_IMAGE} AS base
ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -c 'import sys; assert sys.version_info >= (3, 10), sys.version'

# ---------------------------------------------------------------- build: venv, sources
FROM base AS build
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3-venv \
    && rm -rf /var/lib/apt/lists/*
ARG LOCK=docker/requirements/gpu.lock
ARG PIP_INDEX_URL=https://pypi.org/simple
ARG PIP_EXTRA_INDEX_URL=
ARG PIP_TRUSTED_HOST=
ARG PIP_NO_INDEX=
ARG PIP_FIND_LINKS=/site/wheels
ARG EXTRA_CA_CERTS=
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_INDEX_URL=${PIP_INDEX_URL} \
    PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL} \
    PIP_TRUSTED_HOST=${PIP_TRUSTED_HOST} \
    PIP_FIND_LINKS=${PIP_FIND_LINKS}
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY docker/requirements/ docker/requirements/
# Every dependency at the lock's version and hash (pip fails on anything unlisted). pip
# byte-compiles what it installs and skips files written for newer Pythons (torch ships
# torch/testing/_internal/py312_intrinsics.py, 3.12-only syntax), which a blanket
# `compileall` of the venv does not: it fails the build on Python 3.10/3.11.
RUN --mount=type=bind,source=docker/site,target=/site \
    if [ -n "${EXTRA_CA_CERTS}" ]; then \
        cat /etc/ssl/certs/ca-certificates.crt "/site/${EXTRA_CA_CERTS}" >/tmp/ca-bundle.pem \
        && export PIP_CERT=/tmp/ca-bundle.pem; \
    fi \
    && if [ -n "${PIP_NO_INDEX}" ]; then export PIP_NO_INDEX=1; fi \
    && pip install --require-hashes -r "${LOCK}" \
    && pip check \
    && rm -f /tmp/ca-bundle.pem
# The gRPC stubs are committed (service/wire/pb/): the build checks them against proto/ with the
# service's own generator (standard library and grpcio-tools, in the lock for this step only),
# so an image never carries stubs its proto/ does not give; grpcio-tools then leaves the venv.
COPY proto/ proto/
COPY service/__init__.py service/
COPY service/wire/ service/wire/
RUN python -m service.wire.proto_gen --check \
    && pip uninstall -y grpcio-tools
COPY cfnet_geometry/ cfnet_geometry/
COPY model/ model/
COPY service/ service/
# The sources are compiled with hash-checked .pyc: the runtime filesystem is read-only, and
# timestamp-checked caches would go stale with the copy's mtimes.
RUN python -m compileall -q --invalidation-mode unchecked-hash cfnet_geometry model service

# ---------------------------------------------------------------- runtime
FROM base AS runtime
RUN groupadd --system --gid 10001 cfnet \
    && useradd --system --uid 10001 --gid cfnet --home-dir /app --no-create-home --shell /usr/sbin/nologin cfnet \
    && mkdir -p /weights \
    && chown cfnet:cfnet /weights
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
COPY --from=build /src/cfnet_geometry /app/cfnet_geometry
COPY --from=build /src/model /app/model
COPY --from=build /src/service /app/service
COPY --from=build /src/proto /app/proto
COPY docker/healthcheck.py /usr/local/bin/cfnet-healthcheck
ARG DEVICES=cuda:0
ENV PATH=/opt/venv/bin:$PATH \
    HOME=/tmp \
    OMP_WAIT_POLICY=PASSIVE \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility \
    CFNET_HOST=0.0.0.0 \
    CFNET_HTTP_PORT=8080 \
    CFNET_GRPC_PORT=50051 \
    CFNET_CHECKPOINT=/weights/cfnet.ckpt \
    CFNET_DEVICES=${DEVICES} \
    CFNET_LOG_FORMAT=json
USER 10001:10001
EXPOSE 8080 50051
# /readyz: a worker is warm and the service is not draining. Loading and warming up a worker
# takes up to a minute on a GPU (longer on CPU): the start period covers it.
HEALTHCHECK --interval=10s --timeout=3s --start-period=300s --retries=3 \
    CMD ["python", "/usr/local/bin/cfnet-healthcheck"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["python", "-m", "service"]
