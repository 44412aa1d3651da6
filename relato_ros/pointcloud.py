"""PointCloud2 <-> numpy for the node: the ROS-free implementation lives in relato_core.

``relato_core.pointcloud2`` is duck-typed over rclpy and rosbags messages alike, so the bag
tools of relato_core use it without importing anything from relato_ros.
"""

from relato_core.pointcloud2 import *  # noqa: F403
from relato_core.pointcloud2 import __all__  # noqa: F401
