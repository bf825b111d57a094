# Prometheus (prometheus-operator, e.g. kube-prometheus-stack) scrapes every pod behind the
# `cfnet` Service directly; the job label is the Service's name, `cfnet`, as in the compose
# stack's prometheus.yml, so deploy/prometheus/rules apply unchanged. kube-prometheus-stack
# selects ServiceMonitors by its release label: set it to your release's name.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: cfnet
  labels:
    app.kubernetes.io/name: cfnet
    release: kube-prometheus-stack
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: cfnet
      app.kubernetes.io/component: http
  endpoints:
    - port: http
      path: /metrics
      scheme: http
      # As in deploy/prometheus/prometheus.yml: the autoscaler reads the queue from here.
      interval: 5s
      scrapeTimeout: 4s
