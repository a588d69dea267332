"""c3jepa_ros: the Underwater C3-JEPA world model as a ROS 2 Jazzy node suite."""

__version__ = "0.1.0"
