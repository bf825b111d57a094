# The checkpoint, mounted read-only at /weights in every pod (CFNET_CHECKPOINT=/weights/cfnet.ckpt).
# ReadOnlyMany: bind this claim to a volume that already holds cfnet.ckpt and that many nodes
# can mount, e.g. a static PersistentVolume on an NFS/CephFS export or a disk made from a
# snapshot (docs/k8s.md, "Weights"). An empty dynamically provisioned volume will not do: the
# service refuses to start when the checkpoint file is missing (exit 2, "is not a file").
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: cfnet-weights
  labels:
    app.kubernetes.io/name: cfnet
spec:
  accessModes:
    - ReadOnlyMany
  resources:
    requests:
      storage: 1Gi
