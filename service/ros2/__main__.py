"""``python -m service.ros2`` / ``cfnet-ros2``: run the stereo depth node.

    cfnet-ros2 --ros-args -r __ns:=/stereo -p target:=depth.fleet.example:443 \\
        -p ca_file:=/etc/cfnet/ca.crt -p cert_file:=/etc/cfnet/robot.crt -p key_file:=/etc/cfnet/robot.key
    cfnet-ros2 --ros-args -p target:=127.0.0.1:50051 -p plaintext:=true -p approximate_sync:=true

Parameters: :mod:`service.ros2.config` (and ``docs/ros2.md``). Exit status 0 after SIGINT or
SIGTERM, 2 when the parameters or TLS files cannot work, or rclpy cannot load.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import sys
from collections.abc import Sequence

from service.ros2.environment import ensure_rclpy, keep_freed_memory

NODE_NAME = "cfnet_stereo"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the node until shutdown; ``argv`` as after the program name (default: ``sys.argv[1:]``)."""
    args = [sys.argv[0], *(sys.argv[1:] if argv is None else argv)]
    if "-h" in args[1:] or "--help" in args[1:]:
        sys.stdout.write(__doc__ or "")
        return 0
    try:
        ensure_rclpy()
    except SystemExit as exc:
        sys.stderr.write(f"{exc}\n")
        return 2
    keep_freed_memory()
    import rclpy
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from service.client import TlsConfig, TlsConfigError
    from service.ros2.config import config_from_parameters, declare_parameters, describe
    from service.ros2.node import StereoDepthNode

    # The bridge's own (rare) errors go to stderr beside rclpy's log lines.
    logging.basicConfig(level=logging.WARNING, format="[%(levelname)s] [%(name)s]: %(message)s")
    rclpy.init(args=args)
    node = rclpy.create_node(NODE_NAME)
    log = node.get_logger()
    stereo = None
    try:
        # Dynamic typing: `-p timeout:=5` (an int) is as good as 5.0; config_from_parameters checks.
        descriptor = ParameterDescriptor(dynamic_typing=True)
        values = declare_parameters(lambda name, default: node.declare_parameter(name, default, descriptor))
        try:
            config = config_from_parameters(values)
            s = config.service
            TlsConfig.resolve(
                plaintext=s.plaintext, ca_file=s.ca_file, cert_file=s.cert_file, key_file=s.key_file,
                server_name=s.server_name,
            )  # fmt: skip
        except (ValueError, TlsConfigError) as exc:
            log.error(f"bad configuration: {exc}")
            return 2
        log.info(f"configuration: {describe(config)}")
        stereo = StereoDepthNode(node, config)
        stereo.start()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        # The ~60 000 objects of the imports and set-up live as long as the node: out of the
        # collector's reach, an occasional full collection no longer holds the GIL for ~30 ms.
        gc.freeze()
        with contextlib.suppress(KeyboardInterrupt, ExternalShutdownException):  # SIGINT, SIGTERM
            executor.spin()
        return 0
    finally:
        if stereo is not None:
            stereo.close()
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
