# HTTP (POST /disparity, /v1/model, health, /metrics) inside the cluster, and the ingress's
# backend. Its name is Prometheus' `job` label through the ServiceMonitor: the rules of
# deploy/prometheus/rules select job="cfnet".
apiVersion: v1
kind: Service
metadata:
  name: cfnet
  labels:
    app.kubernetes.io/name: cfnet
    app.kubernetes.io/component: http
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: cfnet
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
      appProtocol: http
