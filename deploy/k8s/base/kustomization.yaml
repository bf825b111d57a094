# The CFNet depth service on Kubernetes (1.29+): what every overlay shares.
# Render an overlay, not this directory: `kubectl kustomize deploy/k8s/overlays/gpu`
# (docs/k8s.md). Every overlay adds an autoscaler, so spec.replicas is left to it.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: cfnet

labels:
  - pairs:
      app.kubernetes.io/part-of: cfnet
    includeSelectors: false

resources:
  - namespace.yaml
  - serviceaccount.yaml
  - weights-pvc.yaml
  - deployment.yaml
  - service-http.yaml
  - service-grpc.yaml
  - pdb.yaml
  - networkpolicy.yaml
  - servicemonitor.yaml
  # Generated from deploy/prometheus/rules/*.yml by deploy/k8s/gen_rules.py (do not edit).
  - prometheusrule.yaml

# The service image (docker/Dockerfile). Overlays pick the tag (gpu, cpu); a site sets its
# registry and version: `kustomize edit set image cfnet-service=registry.example/cfnet-service:1.4.0-gpu`.
images:
  - name: cfnet-service
    newName: cfnet-service
    newTag: gpu
