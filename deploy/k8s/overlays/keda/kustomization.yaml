# GPU fleet scaled by KEDA instead of an HPA on prometheus-adapter metrics (same policy).
# For CPU nodes, put ../../components/cpu in place of ../../components/gpu.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - ../../base

components:
  - ../../components/gpu
  - ../../components/keda
  - ../../components/ingress-nginx
