"""Plain-Python cores of the ROS nodes: everything a node does except message conversion.

Each core is driven by the node's callbacks and is tested without a ROS graph.
"""
