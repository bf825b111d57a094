# Helm values for prometheus-adapter (prometheus-community/prometheus-adapter): the custom
# metrics the HorizontalPodAutoscaler of deploy/k8s/components/hpa reads, per pod.
#
#   helm install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/k8s/prometheus-adapter/values.yaml
#   kubectl get --raw "/apis/custom.metrics.k8s.io/v1beta1/namespaces/cfnet/pods/*/cfnet_queue_depth"
#
# The series come from the ServiceMonitor (prometheus-operator adds the namespace and pod
# labels); the names are the service's own gauges (service/metrics.py), checked against a
# running service's /metrics by tests/deploy/test_k8s.py. Averaging over 1 m smooths the
# queue's spikes between scrapes (every 5 s).
prometheus:
  # kube-prometheus-stack's Prometheus service; change it for yours.
  url: http://prometheus-operated.monitoring.svc
  port: 9090
rules:
  default: false
  custom:
    - seriesQuery: 'cfnet_queue_depth{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: ^cfnet_queue_depth$
        as: cfnet_queue_depth
      metricsQuery: sum by (<<.GroupBy>>) (avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m]))
    - seriesQuery: 'cfnet_requests_in_flight{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: ^cfnet_requests_in_flight$
        as: cfnet_requests_in_flight
      metricsQuery: sum by (<<.GroupBy>>) (avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m]))
