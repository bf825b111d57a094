# GPU fleet: one NVIDIA GPU per pod, HPA on queue depth through prometheus-adapter, the
# ingress-nginx entry point. `kubectl apply -k deploy/k8s/overlays/gpu` (docs/k8s.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - ../../base

components:
  - ../../components/gpu
  - ../../components/hpa
  - ../../components/ingress-nginx
