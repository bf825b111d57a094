"""``python -m service.ros2`` / ``cfnet-ros2``: run the stereo depth node.

    cfnet-ros2 --ros-args -r __ns:=/stereo -p target:=depth.fleet.example:443 \\
        -p ca_file:=/etc/cfnet/ca.crt -p cert_file:=/etc/cfnet/robot.crt -p key_file:=/etc/cfnet/robot.key
    cfnet-ros2 --ros-args -p target:=127.0.0.1:50051 -p plaintext:=true -p approximate_sync:=true

    cfnet-ros2 --ros-args --params-file cfnet_stereo.yaml -p autostart:=false   # for a lifecycle manager

Parameters: :mod:`service.ros2.config` (and ``docs/ros2.md``; an example file beside this one,
``cfnet_stereo.yaml``). With ``autostart`` (the default) the node configures and activates
itself; without, it waits for the lifecycle services. Exit status 0 after SIGINT, SIGTERM or the
shutdown transition, 2 when the parameters or TLS files cannot work at start, or rclpy cannot load.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import sys
from collections.abc import Sequence

from service.ros2.environment import ensure_rclpy, keep_freed_memory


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
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.lifecycle import TransitionCallbackReturn

    from service.ros2.node import StereoDepthNode

    # The bridge's own (rare) errors go to stderr beside rclpy's log lines.
    logging.basicConfig(level=logging.WARNING, format="[%(levelname)s] [%(name)s]: %(message)s")
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = StereoDepthNode()
        except ParameterException as exc:  # a value of another type, or out of its range
            sys.stderr.write(f"bad parameter: {exc}\n")
            return 2
        if node.autostart:
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                return 2  # the reason is logged
            node.trigger_activate()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        # The ~60 000 objects of the imports and set-up live as long as the node: out of the
        # collector's reach, an occasional full collection no longer holds the GIL for ~30 ms.
        gc.freeze()
        with contextlib.suppress(KeyboardInterrupt, ExternalShutdownException):  # SIGINT, SIGTERM
            # The shutdown transition ends the process: it is a service call, so spin_once returns
            # right after it. No timeout: with one, rclpy makes a timer for every wait.
            while rclpy.ok() and not node.finalized:
                executor.spin_once()
        return 0
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
