# The CFNet fleet stack on one GPU host: the depth service, nginx in front (the only published
# port: TLS for HTTP and gRPC), Prometheus and Grafana (published on the host's loopback only).
#
#   deploy/certs/make-dev-certs.sh -n <host name robots use>   # or put your own in deploy/certs/dev
#   mkdir -p weights && cp <checkpoint> weights/cfnet.ckpt
#   make image-gpu && docker compose up -d
#
# CPU-only host:   docker compose -f docker-compose.yml -f docker-compose.cpu.yml up -d
# N replicas:      CFNET_REPLICAS=N docker compose -f docker-compose.yml -f docker-compose.scale.yml up -d
# Service settings: any CFNET_ variable in ./cfnet.env (optional file); see docs/deploy.md.
name: cfnet

x-logging: &logging
  driver: json-file
  options:
    max-size: "20m"
    max-file: "5"

services:
  cfnet:
    image: ${CFNET_IMAGE:-cfnet-service:gpu}
    build:
      context: .
      dockerfile: docker/Dockerfile
      args:
        # One Debian base for the CPU and GPU images; the lock picks PyPI's CUDA torch.
        BASE_IMAGE: ${CFNET_BASE_IMAGE:-debian:bookworm-slim}
        LOCK: docker/requirements/gpu.lock
        DEVICES: cuda:0
    env_file:
      - path: ./cfnet.env
        required: false
    environment:
      # Fixed by the stack (nginx and Prometheus use these ports): not overridable in cfnet.env.
      CFNET_HOST: 0.0.0.0
      CFNET_HTTP_PORT: "8080"
      CFNET_GRPC_PORT: "50051"
      # One worker per GPU: list every GPU of the host, e.g. cuda:0,cuda:1,cuda:2,cuda:3.
      CFNET_DEVICES: ${CFNET_DEVICES:-cuda:0}
    volumes:
      - ${CFNET_WEIGHTS_DIR:-./weights}:/weights:ro
    expose:
      - "8080"
      - "50051"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]
    # Images and maps move between the front-end and the workers through shared memory.
    shm_size: 2gb
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    # A replica whose process dies is started again (docker stop / compose stop are not deaths).
    restart: unless-stopped
    # > CFNET_SHUTDOWN_DELAY_S + CFNET_SHUTDOWN_GRACE_S (3 + 130 s): after SIGTERM readiness goes
    # off while requests are still served (the edge stops routing here), then accepted ones drain.
    stop_grace_period: 140s
    healthcheck:
      test: ["CMD", "python", "/usr/local/bin/cfnet-healthcheck"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 300s
    logging: *logging

  nginx:
    # Debian's nginx with the replica watcher (docker/edge/): nginx routes to the replicas whose
    # /readyz answers 200 and reloads when that set changes.
    image: ${EDGE_NGINX_IMAGE:-cfnet-edge:bookworm}
    build:
      context: .
      dockerfile: docker/edge/Dockerfile
      args:
        BASE_IMAGE: ${CFNET_BASE_IMAGE:-debian:bookworm-slim}
    # reaps the watcher's children (nginx -t, wget, getent)
    init: true
    depends_on:
      cfnet:
        condition: service_started
    ports:
      - "${EDGE_PORT:-443}:8443"
    environment:
      # The image renders /etc/nginx/templates/nginx.conf.template into /etc/nginx/nginx.conf.
      NGINX_ENVSUBST_OUTPUT_DIR: /etc/nginx
      NGINX_ENVSUBST_FILTER: ^EDGE_
      EDGE_TLS_LISTEN: "8443"
      EDGE_STATUS_LISTEN: 127.0.0.1:8081
      EDGE_HTTP_UPSTREAM: cfnet:8080
      EDGE_GRPC_UPSTREAM: cfnet:50051
      EDGE_RUN_DIR: /var/cache/nginx
      EDGE_ACCESS_LOG: /dev/stdout
      EDGE_ERROR_LOG: /dev/stderr
      EDGE_READY_PORT: "8080"
      EDGE_WATCH_INTERVAL_S: "1"
    volumes:
      - ./deploy/nginx/nginx.conf.template:/etc/nginx/templates/nginx.conf.template:ro
      # Mutual TLS: EDGE_MTLS=on (robots need a certificate from the fleet CA) or off.
      - ./deploy/nginx/client-auth-${EDGE_MTLS:-on}.conf:/etc/nginx/client-auth.conf:ro
      # server.crt, server.key, ca.crt: deploy/certs/make-dev-certs.sh, or the site's own PKI.
      - ${EDGE_CERTS_DIR:-./deploy/certs/dev}:/etc/nginx/certs:ro
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8081/healthz"]
      interval: 10s
      timeout: 3s
      retries: 3
    logging: *logging

  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus:v3.5.0}
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=${PROMETHEUS_RETENTION:-15d}
    volumes:
      - ./deploy/prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:${PROMETHEUS_PORT:-9090}:9090"
    restart: unless-stopped
    logging: *logging

  grafana:
    image: ${GRAFANA_IMAGE:-grafana/grafana-oss:11.6.0}
    depends_on:
      - prometheus
    environment:
      GF_SECURITY_ADMIN_USER: ${GRAFANA_ADMIN_USER:-admin}
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/cfnet.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:${GRAFANA_PORT:-3000}:3000"
    restart: unless-stopped
    logging: *logging

volumes:
  prometheus-data:
  grafana-data:
