# Node drains and cluster upgrades take at most one pod at a time; each one drains as on a
# rollout. Pods that never became ready (crash-looping) may be evicted regardless, so a broken
# pod cannot block a node drain.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: cfnet
  labels:
    app.kubernetes.io/name: cfnet
spec:
  maxUnavailable: 1
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: cfnet
      app.kubernetes.io/component: server
