# The fleet's edge: Debian's nginx with the official image's template rendering and a watcher
# that reloads nginx when the replicas behind a compose service name change (docs/deploy.md §5).
#   docker build -f docker/edge/Dockerfile -t cfnet-edge:bookworm .
# Open-source nginx resolves an upstream's name only when it (re)loads: without the watcher a
# replica restarted on a new address gets no traffic, and a stopped one's address keeps costing
# a connect timeout per trial request.
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}
ENV DEBIAN_FRONTEND=noninteractive
# nginx-light: the HTTP/2, SSL, gRPC and stub_status modules the template uses; gettext-base:
# envsubst; wget: the compose healthcheck.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends nginx-light gettext-base wget ca-certificates \
    && rm -rf /var/lib/apt/lists/* /etc/nginx/sites-enabled/* \
    && mkdir -p /etc/nginx/templates /var/cache/nginx \
    && ln -sf /dev/stdout /var/log/nginx/access.log \
    && ln -sf /dev/stderr /var/log/nginx/error.log
COPY docker/edge/entrypoint.sh /usr/local/bin/cfnet-edge-entrypoint
EXPOSE 8443
STOPSIGNAL SIGQUIT
ENTRYPOINT ["/usr/local/bin/cfnet-edge-entrypoint"]
CMD ["nginx", "-g", "daemon off;"]
