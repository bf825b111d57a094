# Grafana datasource: the stack's Prometheus (compose service `prometheus`). The dashboard
# refers to it by this uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: cfnet-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s
