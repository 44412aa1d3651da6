"""Launches registration_node with config/registration_node.yaml (full ROS 2 installs only).

Usage: ``ros2 launch relato_ros registration.launch.py`` (remap ``points`` to your driver's
topic, e.g. by adding ``remappings=[('points', '/velodyne_points')]`` below).
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch_ros.actions import Node

from launch import LaunchDescription

__all__ = ['generate_launch_description']


def generate_launch_description() -> LaunchDescription:
    config = Path(get_package_share_directory('relato_ros')) / 'config' / 'registration_node.yaml'
    return LaunchDescription(
        [
            Node(
                package='relato_ros',
                executable='registration_node',
                name='registration_node',
                parameters=[str(config)],
                output='screen',
            )
        ]
    )
