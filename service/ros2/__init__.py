"""A ROS 2 node on the robot's side: a stereo camera's topics in, the service's disparity,
uncertainty, depth and point cloud out (``python -m service.ros2``, ``cfnet-ros2``).

It speaks to the service only through the public client (:mod:`service.client`, gRPC
``StreamPredict`` with stale-frame skipping) and needs ROS 2 Jazzy's rclpy, from PyPI
(``pip install 'cfnet-service[ros]'``, no torch) or an apt install (``docs/ros2.md``).

Modules: :mod:`~service.ros2.node` (topics, callbacks, publishing), :mod:`~service.ros2.bridge`
(the gRPC stream in its own thread, reconnection), :mod:`~service.ros2.camera` (disparity, depth),
:mod:`~service.ros2.cloud` (PointCloud2 packing), :mod:`~service.ros2.outputs` (messages),
:mod:`~service.ros2.diagnostics`, :mod:`~service.ros2.config` (parameters),
:mod:`~service.ros2.environment` (what rclpy needs). Only ``node``, ``outputs``, the message part
of ``diagnostics`` and ``__main__`` import ROS; the rest is numpy and runs without it. Pairing,
images and the camera model are :mod:`cfnet_recordings`, the rule the bag reader shares.
"""
