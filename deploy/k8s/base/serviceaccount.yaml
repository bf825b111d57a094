# The service never talks to the Kubernetes API: no token is mounted.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: cfnet
  labels:
    app.kubernetes.io/name: cfnet
automountServiceAccountToken: false
