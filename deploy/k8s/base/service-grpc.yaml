# gRPC, headless: DNS answers with one A record per ready pod, so a client balances per call
# across pods (a ClusterIP would pin each long-lived HTTP/2 channel to one pod). Robots and
# services in the cluster use
#   dns:///cfnet-grpc.<namespace>.svc.cluster.local:50051   with the round_robin policy.
# Not-ready and terminating pods are left out of the answer (publishNotReadyAddresses: false).
apiVersion: v1
kind: Service
metadata:
  name: cfnet-grpc
  labels:
    app.kubernetes.io/name: cfnet
    app.kubernetes.io/component: grpc
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: cfnet
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
