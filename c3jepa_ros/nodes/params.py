"""Typed ROS parameter declaration with descriptors, shared by the nodes."""

from __future__ import annotations

from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node


def declare(node: Node, name: str, default: Any, description: str, *,
            min_value: float | None = None, max_value: float | None = None, read_only: bool = True) -> Any:
    """Declare one parameter with a descriptor (description, range, read-only) and return its value."""
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if min_value is not None or max_value is not None:
        if isinstance(default, bool):
            pass
        elif isinstance(default, int):
            descriptor.integer_range = [IntegerRange(from_value=int(min_value if min_value is not None else -2**31),
                                                     to_value=int(max_value if max_value is not None else 2**31 - 1), step=0)]
        elif isinstance(default, float):
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=float(min_value if min_value is not None else -1e300),
                to_value=float(max_value if max_value is not None else 1e300), step=0.0)]
    return node.declare_parameter(name, default, descriptor).value
