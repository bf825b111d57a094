# Scale on queue depth per pod (cfnet_queue_depth: requests waiting for a worker), averaged
# over a minute by the adapter rule. With the default CFNET_MAX_BATCH_SIZE of 4 and one worker
# per pod, 4 waiting requests are one whole batch queued behind the running one: beyond that
# latency grows by a batch time per 4 requests, so the HPA adds pods.
#
# Queue depth is 0 whenever a pod keeps up, even at 99 % of its capacity, so on its own it
# would scale a busy fleet down to the minimum and oscillate. The second metric,
# cfnet_requests_in_flight (queued + decoding + running), holds the replicas that the load
# needs; the HPA follows whichever metric asks for more pods. Scale-down is slow on purpose:
# a removed pod drains for up to CFNET_SHUTDOWN_GRACE_S and a new GPU pod needs a minute or
# more to load and warm up.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: cfnet
  labels:
    app.kubernetes.io/name: cfnet
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: cfnet
  minReplicas: 2
  maxReplicas: 16
  metrics:
    - type: Pods
      pods:
        metric:
          name: cfnet_queue_depth
        target:
          type: AverageValue
          averageValue: "4"
    - type: Pods
      pods:
        metric:
          name: cfnet_requests_in_flight
        target:
          type: AverageValue
          averageValue: "8"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      selectPolicy: Max
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
        - type: Percent
          value: 50
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 600
      selectPolicy: Min
      policies:
        - type: Pods
          value: 1
          periodSeconds: 180
