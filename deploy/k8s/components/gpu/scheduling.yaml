# GPU placement, the knobs a site changes:
#   - nodeSelector: a label only GPU nodes carry. nvidia.com/gpu.present is set by NVIDIA's
#     GPU feature discovery (GPU operator); use your own node pool label otherwise, e.g.
#     cloud.google.com/gke-accelerator or node.kubernetes.io/instance-type.
#   - tolerations: the taint that keeps other pods off GPU nodes (nvidia.com/gpu:NoSchedule
#     is the common convention, and what managed node pools set).
# The nvidia.com/gpu resource itself (gpu.yaml) already restricts the pod to nodes whose
# device plugin advertises a free GPU.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cfnet
spec:
  template:
    spec:
      nodeSelector:
        nvidia.com/gpu.present: "true"
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      # Spread replicas over GPU nodes so that one node's loss or drain takes few of them.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: cfnet
              app.kubernetes.io/component: server
          matchLabelKeys:
            - pod-template-hash
