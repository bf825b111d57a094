# CPU fleet: the cfnet-service:cpu image, threads = CPU limit, HPA on queue depth through
# prometheus-adapter, the ingress-nginx entry point. `kubectl apply -k deploy/k8s/overlays/cpu`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - ../../base

components:
  - ../../components/cpu
  - ../../components/hpa
  - ../../components/ingress-nginx
