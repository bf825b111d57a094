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
              value: cpu
          # Whole CPUs, requests = limits: the worker runs limits.cpu threads, and with the
          # static CPU manager they get these cores to themselves. 384x1248 needs ~2.2 GiB per
          # pair at batch 1 (README, "Speed"); a batch of 4 and /dev/shm fit in 16 GiB.
          resources:
            requests:
              cpu: "8"
              memory: 16Gi
            limits:
              cpu: "8"
              memory: 16Gi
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
