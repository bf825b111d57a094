apiVersion: apps/v1
kind: Deployment
metadata:
  name: cfnet
spec:
  template:
    spec:
      containers:
        - name: cfnet
          env:
            - name: CFNET_DEVICES
              value: cuda:0
          # The front-end decodes images and the worker feeds the GPU: 4 CPUs. Host memory:
          # both processes, the CUDA context and the 2 GiB of /dev/shm (memory-backed).
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: "1"
            limits:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: "1"
