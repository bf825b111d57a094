# The CFNet depth service: one pod = one front-end process (HTTP :8080, gRPC :50051) and one
# worker process per device in CFNET_DEVICES. Overlays set the device, image tag and resources.
#
# Shutdown, in order (docs/k8s.md, "Rollouts"):
#   1. the pod is deleted: the endpoints controller takes it out of both Services (and out of
#      the headless DNS answer) while the preStop hook sleeps, and the pod still serves;
#   2. SIGTERM: the service drains (readiness 503, gRPC health NOT_SERVING, new requests 503 /
#      UNAVAILABLE, bidirectional streams end after their received frames), accepted requests
#      finish within CFNET_SHUTDOWN_GRACE_S, the process exits 0;
#   3. SIGKILL only after terminationGracePeriodSeconds, which covers 1 and 2:
#      preStop 15 s + CFNET_SHUTDOWN_GRACE_S 130 s (>= CFNET_MAX_TIMEOUT_S 120 s) + 20 s for the
#      workers to stop. tests/deploy/test_k8s.py checks these sums against service/settings.py.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cfnet
  labels:
    app.kubernetes.io/name: cfnet
    app.kubernetes.io/component: server
spec:
  # spec.replicas is owned by the autoscaler of the overlay (HPA or KEDA): leaving it out keeps
  # `kubectl apply` from resetting the count on every deploy.
  revisionHistoryLimit: 5
  # A new pod loads the weights and warms a worker up before it is ready (minutes on a cold
  # node: image pull, CUDA init); > CFNET_WORKER_START_TIMEOUT_S (600 s).
  progressDeadlineSeconds: 900
  minReadySeconds: 10
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Never below the current capacity: a new pod must be ready before an old one drains.
      maxUnavailable: 0
      maxSurge: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: cfnet
      app.kubernetes.io/component: server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: cfnet
        app.kubernetes.io/component: server
    spec:
      serviceAccountName: cfnet
      automountServiceAccountToken: false
      # Kubernetes would otherwise inject CFNET_PORT, CFNET_SERVICE_HOST, ... for the Service
      # named cfnet: variables in the service's own CFNET_ namespace.
      enableServiceLinks: false
      terminationGracePeriodSeconds: 165
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: cfnet
          image: cfnet-service
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          env:
            # Set here rather than taken from the image, so that the probes, Services and
            # NetworkPolicy below always match what the process binds.
            - name: CFNET_HOST
              value: "0.0.0.0"
            - name: CFNET_HTTP_PORT
              value: "8080"
            - name: CFNET_GRPC_PORT
              value: "50051"
            - name: CFNET_CHECKPOINT
              value: /weights/cfnet.ckpt
            - name: CFNET_LOG_FORMAT
              value: json
            # The longest deadline a request may ask for, and the drain after SIGTERM; the
            # grace period above is derived from both.
            - name: CFNET_MAX_TIMEOUT_S
              value: "120"
            - name: CFNET_SHUTDOWN_GRACE_S
              value: "130"
            # One intra-op thread per CPU of the limit (the downward API rounds up to whole
            # CPUs). Without it the worker would size its pool from the node's cores, which the
            # CFS quota of the limit does not change.
            - name: CFNET_WORKER_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: cfnet
                  resource: limits.cpu
                  divisor: "1"
          # Overlays set the real sizes; requests equal limits (Guaranteed QoS: with the
          # kubelet's static CPU manager the pod gets whole cores of its own).
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
            limits:
              cpu: "2"
              memory: 8Gi
          # The process answers /healthz as soon as it listens (the workers load and warm up in
          # the background); the budget covers the interpreter and torch import on a slow node.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 60
          # /readyz: 200 only while a worker is warm and the service is not draining (503 while
          # loading, while a crashed worker restarts, and from SIGTERM on).
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            successThreshold: 1
            failureThreshold: 2
          # /healthz: the event loop answers. A minute of silence means a hung process.
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            preStop:
              # Keep serving while the endpoint removal reaches kube-proxy, ingress-nginx and
              # the headless DNS answer; SIGTERM comes after it. The image's own interpreter
              # (its ENTRYPOINT) runs the sleep, so the hook needs nothing else in the image;
              # the native `sleep` action would need Kubernetes 1.30.
              exec:
                command: ["python", "-c", "import time; time.sleep(15)"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            capabilities:
              drop: ["ALL"]
            seccompProfile:
              type: RuntimeDefault
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            # Images and maps move between the front-end and the workers through POSIX shared
            # memory; the runtime's default /dev/shm is 64 MiB.
            - name: dshm
              mountPath: /dev/shm
            - name: weights
              mountPath: /weights
              readOnly: true
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
        # Memory-backed: counts against the container's memory limit.
        - name: dshm
          emptyDir:
            medium: Memory
            sizeLimit: 2Gi
        - name: weights
          persistentVolumeClaim:
            claimName: cfnet-weights
            readOnly: true
