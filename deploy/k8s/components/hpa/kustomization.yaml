# Autoscaling on the service's own queue, through the custom metrics API that
# prometheus-adapter serves from Prometheus (its rules: deploy/k8s/prometheus-adapter/values.yaml).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

resources:
  - hpa.yaml
