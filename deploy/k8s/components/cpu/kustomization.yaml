# CPU nodes: one CPU worker per pod, whose intra-op threads equal the pod's CPU limit
# (CFNET_WORKER_THREADS comes from limits.cpu through the downward API, in base). A CPU forward
# pass at full resolution takes seconds: scale out with pods, and tune CFNetLatencyHigh.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

images:
  - name: cfnet-service
    newName: cfnet-service
    newTag: cpu

patches:
  - path: cpu.yaml
