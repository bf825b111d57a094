# Parameters of the CFNet stereo depth node (cfnet-ros2, docs/ros2.md), each at its default:
#   cfnet-ros2 --ros-args --params-file cfnet_stereo.yaml
# '/**' matches the node whatever its name and namespace. [live]: takes effect when set on the
# running node (ros2 param set); [reconnect]: reconnects to the service; [resubscribe]: subscribes
# to the inputs again; [start]: read at start only. QoS of every topic:
# qos_overrides.<topic>.<publisher|subscription>.<history|depth|reliability> (read-only).
/**:
  ros__parameters:
    # gRPC target of the service: host:port, dns:///name:port or ipv4:a:p,b:p [reconnect]
    target: "127.0.0.1:50051"
    # no TLS (a local or in-cluster service) [reconnect]
    plaintext: false
    # CA bundle of the service's certificate ('': CFNET_CLIENT_CA, else the system's)
    #   [reconnect]
    ca_file: ""
    # client certificate for mutual TLS ('': CFNET_CLIENT_CERT) [reconnect]
    cert_file: ""
    # client key for mutual TLS ('': CFNET_CLIENT_KEY) [reconnect]
    key_file: ""
    # name to check in the server certificate ('': the target's host) [reconnect]
    server_name: ""
    # per-frame deadline at the service, s (0: none); 0 to 3600 [live]
    timeout: 0.0
    # frames sent to the service and not yet answered; 1 to 16 [live]
    max_in_flight: 2
    # longest wait between reconnection attempts, s; 0.1 to 600 [live]
    reconnect_max_backoff: 10.0
    # px: depth and points NaN where the uncertainty is above it (0: no limit); 0 to 1000 [live]
    max_uncertainty: 0.0
    # also mark pixels above max_uncertainty invalid in DisparityImage [live]
    mask_disparity: false
    # s: an answer whose image stamp is older than this (node clock) when it comes back is
    #   dropped, not published late (0: no limit); 0 to 60 [live]
    max_age: 0.0
    # pair left and right by the nearest stamp within slop (else equal stamps) [live]
    approximate_sync: false
    # s: the largest stamp difference of a pair, and of an image and its camera_info, with
    #   approximate_sync; 0 to 1 [live]
    slop: 0.01
    # unmatched images kept per side; the inputs' QoS depth when first subscribed; 1 to 100
    #   [live]
    queue_size: 5
    # s (node clock) a pair waits for camera_info sent after its images; 0 to 10 [live]
    camera_info_wait: 0.1
    # raw (sensor_msgs/Image) or compressed (<image>/compressed) [resubscribe]
    image_transport: "raw"
    # s (node clock) between /diagnostics messages; 0.05 to 60 [live]
    diagnostics_period: 1.0
    # s (wall time) a frame may wait for its answer before depth_status says depth is
    #   unavailable; 0.1 to 60 [live]
    unavailable_after: 1.0
    # configure and activate at start; false: wait for a lifecycle manager [start]
    autostart: true
