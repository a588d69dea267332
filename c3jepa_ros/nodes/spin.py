"""Shared start-up helpers of the nodes: parameter files and rclpy arguments."""

from __future__ import annotations

import argparse
from pathlib import Path


def params_dir() -> Path:
    """The params/ folder: the source tree's, else the installed share directory."""
    source = Path(__file__).resolve().parents[2] / "params"
    if source.is_dir():
        return source
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory("c3jepa_ros")) / "params"


def ros_args_with_params(args: argparse.Namespace, default_file: str) -> list[str]:
    """rclpy.init arguments: the node's default parameter YAML first, then the user's
    --params-file and --ros-args (later entries win, as with ros2 run)."""
    ros_args = list(getattr(args, "ros_args", []) or [])
    files = []
    default = params_dir() / default_file
    if default.is_file():
        files.append(str(default))
    if getattr(args, "params_file", ""):
        files.append(str(args.params_file))
    extra = [item for f in files for item in ("--params-file", f)]
    if not extra:
        return ["c3jepa", *ros_args]
    if ros_args:
        return ["c3jepa", ros_args[0], *extra, *ros_args[1:]]
    return ["c3jepa", "--ros-args", *extra]


def spin_node(args: argparse.Namespace, make_node, default_file: str) -> int:
    """rclpy.init with the node's parameter files, build it, spin until Ctrl-C, clean up."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init(args=ros_args_with_params(args, default_file))
    node = make_node({"checkpoint": args.checkpoint})
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0
