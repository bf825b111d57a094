# The fleet's entry point with ingress-nginx: TLS, mutual TLS and the limits of deploy/nginx
# (the compose stack's edge), one Ingress for HTTP and one for gRPC (ingress-nginx takes the
# backend protocol per Ingress). Needs two Secrets in the namespace (docs/k8s.md, "TLS"):
#   cfnet-edge-tls   kubernetes.io/tls: the server certificate robots see (tls.crt, tls.key)
#   cfnet-fleet-ca   ca.crt: the fleet CA that signs the robots' client certificates
# and the host name robots use in place of cfnet.example.com.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

resources:
  - ingress.yaml

# auth-tls-secret is "<namespace>/<name>": take the namespace from the Deployment.
replacements:
  - source:
      kind: Deployment
      name: cfnet
      fieldPath: metadata.namespace
    targets:
      - select:
          kind: Ingress
        fieldPaths:
          - metadata.annotations.[nginx.ingress.kubernetes.io/auth-tls-secret]
        options:
          delimiter: /
          index: 0
