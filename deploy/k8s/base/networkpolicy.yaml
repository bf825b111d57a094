# Only the ingress controller (HTTP and gRPC) and Prometheus (HTTP, for /metrics) reach the
# pods; nothing else in the cluster can. The selectors match the upstream charts' defaults
# (ingress-nginx in namespace ingress-nginx, kube-prometheus-stack in monitoring): patch them
# for another layout (docs/k8s.md, "Network policy"). Kubelet probes come from the node,
# which NetworkPolicy does not filter. The service opens no connection itself, so all egress
# is denied (replies to allowed ingress are not egress).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: cfnet
  labels:
    app.kubernetes.io/name: cfnet
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: cfnet
      app.kubernetes.io/component: server
  policyTypes:
    - Ingress
    - Egress
  ingress:
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: ingress-nginx
          podSelector:
            matchLabels:
              app.kubernetes.io/name: ingress-nginx
      ports:
        - port: http
          protocol: TCP
        - port: grpc
          protocol: TCP
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
          podSelector:
            matchLabels:
              app.kubernetes.io/name: prometheus
      ports:
        - port: http
          protocol: TCP
  egress: []
