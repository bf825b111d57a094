# The pods meet the "restricted" Pod Security Standard (non-root, no capabilities, seccomp
# RuntimeDefault, no privilege escalation): enforce it for the whole namespace.
apiVersion: v1
kind: Namespace
metadata:
  name: cfnet
  labels:
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
    pod-security.kubernetes.io/warn: restricted
