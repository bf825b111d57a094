apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: cfnet-in-cluster-clients
  labels:
    app.kubernetes.io/name: cfnet
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: cfnet
      app.kubernetes.io/component: server
  policyTypes:
    - Ingress
  ingress:
    - from:
        - namespaceSelector: {}
          podSelector:
            matchLabels:
              cfnet.io/client: "true"
      ports:
        - port: grpc
          protocol: TCP
        - port: http
          protocol: TCP
