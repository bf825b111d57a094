# The same policy as components/hpa/hpa.yaml (read its comment): queue depth per pod, with
# requests in flight holding the capacity the load needs, slow scale-down. With metricType
# AverageValue KEDA divides each query's fleet-wide sum by the replica count. The job label is
# the `cfnet` Service's name (the ServiceMonitor's default).
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: cfnet
  labels:
    app.kubernetes.io/name: cfnet
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: cfnet
  minReplicaCount: 2
  maxReplicaCount: 16
  pollingInterval: 15
  # If Prometheus cannot be read three times in a row, hold 4 replicas rather than guess.
  fallback:
    failureThreshold: 3
    replicas: 4
  advanced:
    horizontalPodAutoscalerConfig:
      name: cfnet-keda
      behavior:
        scaleUp:
          stabilizationWindowSeconds: 0
          selectPolicy: Max
          policies:
            - type: Pods
              value: 2
              periodSeconds: 60
            - type: Percent
              value: 50
              periodSeconds: 60
        scaleDown:
          stabilizationWindowSeconds: 600
          selectPolicy: Min
          policies:
            - type: Pods
              value: 1
              periodSeconds: 180
  triggers:
    - type: prometheus
      name: queue-depth
      metricType: AverageValue
      metadata:
        # kube-prometheus-stack's Prometheus service; change it for yours.
        serverAddress: http://prometheus-operated.monitoring.svc:9090
        query: sum(avg_over_time(cfnet_queue_depth{job="cfnet",namespace="cfnet"}[1m]))
        threshold: "4"
        ignoreNullValues: "false"
    - type: prometheus
      name: in-flight
      metricType: AverageValue
      metadata:
        serverAddress: http://prometheus-operated.monitoring.svc:9090
        query: sum(avg_over_time(cfnet_requests_in_flight{job="cfnet",namespace="cfnet"}[1m]))
        threshold: "8"
        ignoreNullValues: "false"
