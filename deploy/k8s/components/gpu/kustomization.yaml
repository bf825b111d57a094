# One NVIDIA GPU per pod and one worker on it: the device plugin exposes the pod's GPU as its
# only CUDA device, so CFNET_DEVICES is always cuda:0. Scale with pods, not with devices per pod.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

images:
  - name: cfnet-service
    newName: cfnet-service
    newTag: gpu

patches:
  - path: gpu.yaml
  # Where GPU pods may run: edit this file, or patch it again in your own overlay.
  - path: scheduling.yaml
