# Each annotation mirrors a line of deploy/nginx/nginx.conf.template (tests/deploy/test_k8s.py
# compares them). What ingress-nginx cannot say per Ingress without snippets (disabled by
# default): the JSON/gRPC-shaped edge errors, the client certificate's subject as the rate-limit
# key and the X-Client-DN header, GET-only on the other paths, and the 300 s client body
# timeout of streams (set client-body-timeout in the controller's ConfigMap).
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: cfnet-http
  labels:
    app.kubernetes.io/name: cfnet
  annotations:
    nginx.ingress.kubernetes.io/backend-protocol: HTTP
    # Mutual TLS on (client-auth-on.conf): only robots with a certificate from the fleet CA.
    nginx.ingress.kubernetes.io/auth-tls-secret: cfnet/cfnet-fleet-ca
    nginx.ingress.kubernetes.io/auth-tls-verify-client: "on"
    nginx.ingress.kubernetes.io/auth-tls-verify-depth: "2"
    nginx.ingress.kubernetes.io/auth-tls-pass-certificate-to-upstream: "false"
    # = CFNET_MAX_UPLOAD_BYTES (64 MiB).
    nginx.ingress.kubernetes.io/proxy-body-size: 64m
    nginx.ingress.kubernetes.io/client-body-buffer-size: 1m
    # The whole body first, so that a slow upload never holds a worker slot and a retry can resend it.
    nginx.ingress.kubernetes.io/proxy-request-buffering: "on"
    nginx.ingress.kubernetes.io/proxy-connect-timeout: "2"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "60"
    # > CFNET_MAX_TIMEOUT_S (120 s).
    nginx.ingress.kubernetes.io/proxy-read-timeout: "130"
    # POST /disparity is a pure function of its body: resend it to another pod when the
    # connection failed or broke, the connect timed out or the pod answered 503 (no worker
    # ready, draining), within the first 10 s only (a read timeout is never retried).
    nginx.ingress.kubernetes.io/proxy-next-upstream: error timeout http_503 non_idempotent
    nginx.ingress.kubernetes.io/proxy-next-upstream-tries: "3"
    nginx.ingress.kubernetes.io/proxy-next-upstream-timeout: "10"
    # Per client address: 30 requests/s with a burst of 60, 32 connections.
    nginx.ingress.kubernetes.io/limit-rps: "30"
    nginx.ingress.kubernetes.io/limit-burst-multiplier: "2"
    nginx.ingress.kubernetes.io/limit-connections: "32"
spec:
  ingressClassName: nginx
  tls:
    - hosts:
        - cfnet.example.com
      secretName: cfnet-edge-tls
  rules:
    - host: cfnet.example.com
      http:
        # /metrics is not routed: per-pod metrics are for Prometheus only.
        paths:
          - path: /disparity
            pathType: Exact
            backend:
              service:
                name: cfnet
                port:
                  name: http
          - path: /v1/model
            pathType: Exact
            backend:
              service:
                name: cfnet
                port:
                  name: http
          - path: /healthz
            pathType: Exact
            backend:
              service:
                name: cfnet
                port:
                  name: http
          - path: /readyz
            pathType: Exact
            backend:
              service:
                name: cfnet
                port:
                  name: http
          - path: /docs
            pathType: Prefix
            backend:
              service:
                name: cfnet
                port:
                  name: http
          - path: /openapi.json
            pathType: Exact
            backend:
              service:
                name: cfnet
                port:
                  name: http
---
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: cfnet-grpc
  labels:
    app.kubernetes.io/name: cfnet
  annotations:
    nginx.ingress.kubernetes.io/backend-protocol: GRPC
    nginx.ingress.kubernetes.io/auth-tls-secret: cfnet/cfnet-fleet-ca
    nginx.ingress.kubernetes.io/auth-tls-verify-client: "on"
    nginx.ingress.kubernetes.io/auth-tls-verify-depth: "2"
    nginx.ingress.kubernetes.io/auth-tls-pass-certificate-to-upstream: "false"
    # A stream's body is the sum of its frames: no limit here, the service limits each message
    # (CFNET_GRPC_MAX_MESSAGE_BYTES, RESOURCE_EXHAUSTED).
    nginx.ingress.kubernetes.io/proxy-body-size: "0"
    nginx.ingress.kubernetes.io/proxy-connect-timeout: "2"
    # grpc_read_timeout / grpc_send_timeout: a stream may wait this long for a frame.
    nginx.ingress.kubernetes.io/proxy-read-timeout: "300"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "300"
    # As deploy/nginx's grpc_next_upstream: another pod when the connection failed or the
    # connect timed out, within 10 s. (Whether the controller also emits grpc_next_upstream
    # from these, and not only proxy_next_upstream, depends on its version: check the
    # generated nginx.conf of yours.)
    nginx.ingress.kubernetes.io/proxy-next-upstream: error timeout non_idempotent
    nginx.ingress.kubernetes.io/proxy-next-upstream-tries: "3"
    nginx.ingress.kubernetes.io/proxy-next-upstream-timeout: "10"
    nginx.ingress.kubernetes.io/limit-rps: "30"
    nginx.ingress.kubernetes.io/limit-burst-multiplier: "2"
    nginx.ingress.kubernetes.io/limit-connections: "32"
spec:
  ingressClassName: nginx
  tls:
    - hosts:
        - cfnet.example.com
      secretName: cfnet-edge-tls
  rules:
    - host: cfnet.example.com
      http:
        # ingress-nginx balances every call (HTTP/2 stream) across the pods itself: robots
        # outside the cluster need no client-side balancing.
        paths:
          - path: /cfnet.v1.StereoDepthService
            pathType: Prefix
            backend:
              service:
                name: cfnet-grpc
                port:
                  name: grpc
          - path: /grpc.health.v1.Health
            pathType: Prefix
            backend:
              service:
                name: cfnet-grpc
                port:
                  name: grpc
          - path: /grpc.reflection.v1alpha.ServerReflection
            pathType: Prefix
            backend:
              service:
                name: cfnet-grpc
                port:
                  name: grpc
          - path: /grpc.reflection.v1.ServerReflection
            pathType: Prefix
            backend:
              service:
                name: cfnet-grpc
                port:
                  name: grpc
