# Opt-in: let clients inside the cluster (robot gateways, simulators, batch jobs) call the
# pods directly over the headless gRPC Service, dns:///cfnet-grpc.<namespace>.svc.cluster.local:50051
# with round_robin, and HTTP on the cfnet Service. Only pods labelled cfnet.io/client: "true"
# (in any namespace) get in; every other pod stays shut out by base/networkpolicy.yaml.
# Traffic to the pods is plaintext: TLS and mTLS terminate at the ingress.
#   components:
#     - ../../components/in-cluster-clients
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

resources:
  - networkpolicy.yaml
