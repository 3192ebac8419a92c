"""vivla: ROS 2 (Jazzy) nodes for one-shot video-conditioned manipulation.

This package's __init__ imports nothing heavy (no rclpy, no torch): plain modules such as
``vivla_ros.constants`` and ``vivla_ros.core`` are usable without ROS.
"""

__version__ = "0.1.0"
