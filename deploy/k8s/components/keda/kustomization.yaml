# The KEDA alternative to components/hpa (use one of the two: KEDA makes its own HPA).
# KEDA queries Prometheus itself, so it needs no prometheus-adapter.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

resources:
  - scaledobject.yaml

# The PromQL selects the pods' namespace by name: take it from the Deployment, so that an
# overlay's `namespace:` moves it too. The queries are split at `"`, and field 3 is the
# namespace's value: namespace="<here>".
replacements:
  - source:
      kind: Deployment
      name: cfnet
      fieldPath: metadata.namespace
    targets:
      - select:
          kind: ScaledObject
          name: cfnet
        fieldPaths:
          - spec.triggers.[name=queue-depth].metadata.query
          - spec.triggers.[name=in-flight].metadata.query
        options:
          delimiter: '"'
          index: 3
